"""Fault injection: an operator that fails on purpose, for testing supervision and recording."""

from __future__ import annotations

import os
import time
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from sonoflow.messages import Sample, header
from sonoflow.operator import Context, Operator, Source, SourceIO, Yields


class InjectedFault(RuntimeError):
    """Raised by FaultyPassThrough where its config says so."""


class FaultyPassThrough(Operator):
    """Passes samples through; can hang or raise in setup, raise on the n-th message of an instance,
    or vanish there: end the process with exit code 0 at once, as if its last messages (its
    acknowledgements, its goodbye) had died with it."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        fail_in: Literal["never", "setup", "message", "vanish"] = "message"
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
        if ctx.config.fail_in == "vanish" and self._seen > ctx.config.after_messages:
            os._exit(0)
        yield "signal", msg


class CountingSource(Source):
    """A device stand-in: emits ``count`` samples from its own thread, ``period_s`` apart, stamped on
    receipt; then returns (the device ran out), raises, or waits for the stop, as configured."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        count: int = Field(20, ge=0)
        period_s: float = Field(0.005, ge=0)
        then: Literal["end", "fail", "wait"] = "end"

    outputs = {"signal": Sample}

    def run_source(self, ctx: Context, io: SourceIO) -> None:
        cfg = ctx.config
        for index in range(cfg.count):
            if io.wait(cfg.period_s):
                return
            io.emit("signal", Sample(header=header(io.receive_stamp_ns(), "device"), value=float(index)))
        if cfg.then == "fail":
            raise InjectedFault(f"device of {ctx.operator_id!r} fails after {cfg.count} samples as configured")
        while cfg.then == "wait" and not io.wait(0.05):
            pass
