"""Test-only operators: the rig's emulator made slow, to show sim time waits instead of dropping."""

from __future__ import annotations

import time
from typing import Any

from pydantic import Field

from simrig.ops.us_emulator import UsEmulator
from sonoflow.operator import Context, Yields


class SlowUsEmulator(UsEmulator):
    """The emulator, sleeping ``delay_ms`` before each frame (a stand-in for a slow model)."""

    class Config(UsEmulator.Config):
        delay_ms: float = Field(50.0, ge=0)

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        if port == "frame_tick":
            time.sleep(ctx.config.delay_ms / 1000)
        yield from super().on_input(port, msg, ctx) or ()
