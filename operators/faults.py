"""Fault injection: an operator that fails on purpose, for testing supervision and recording."""

from __future__ import annotations

import time
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from sonoflow.messages import Sample
from sonoflow.operator import Context, Operator, Yields


class InjectedFault(RuntimeError):
    """Raised by FaultyPassThrough where its config says so."""


class FaultyPassThrough(Operator):
    """Passes samples through; can hang or raise in setup, or raise on the n-th message of an instance."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        fail_in: Literal["never", "setup", "message"] = "message"
        after_messages: int = Field(10, ge=0)
        setup_delay_s: float = Field(0.0, ge=0, description="hang in setup, to test start deadlines")

    inputs = {"signal": Sample}
    outputs = {"signal": Sample}

    def setup(self, ctx: Context) -> None:
        time.sleep(ctx.config.setup_delay_s)  # a stand-in for a device that is slow to open
        if ctx.config.fail_in == "setup":
            raise InjectedFault(f"setup of {ctx.operator_id!r} fails as configured")
        self._seen = 0

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        self._seen += 1
        if ctx.config.fail_in == "message" and self._seen > ctx.config.after_messages:
            raise InjectedFault(f"message {self._seen} makes {ctx.operator_id!r} fail as configured")
        yield "signal", msg
