"""The load scenario's operators (sonoflow/faults/load.py): a robot-like 1 kHz force source, a 30 Hz
camera and a slow classifier-like consumer.

They stand in for the rig's robot, emulator and vertebra classifier with the same rates, message
types and payload sizes but none of the physics, so the scenario measures the runtime under load
and not the rig's own CPU (on a shared two-core machine the physics alone would use a core).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sonoflow.messages import (
    Image,
    Pose,
    ProbeCommand,
    Quaternion,
    Tick,
    Vector3,
    VertebraLabel,
    Wrench,
    WrenchStamped,
    array_from_image,
    header,
    image_from_array,
    stamp_ns_of,
)
from sonoflow.messages import Point as PointMsg
from sonoflow.operator import Context, Operator, Yields


class _Span:
    """A source's run: ``duration_s`` from the stamp of its first tick (wall-time ticks, so the
    run lasts that long in real time however late the source started)."""

    def __init__(self, duration_s: float) -> None:
        self.duration_s = duration_s
        self.first_ns: int | None = None

    def ended(self, stamp_ns: int) -> bool:
        """Whether ``stamp_ns`` falls past the run; the first stamp seen starts it."""
        if self.first_ns is None:
            self.first_ns = stamp_ns
        return stamp_ns - self.first_ns >= self.duration_s * 1e9


class LoadRig(Operator):
    """The robot's side: a force sample per ``force_tick`` (1 kHz) and a control command per
    ``command_tick`` (100 Hz), for ``duration_s`` from its first tick."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        duration_s: float = Field(10.0, gt=0)
        force_n: float = Field(5.0, gt=0)

    inputs = {"force_tick": Tick, "command_tick": Tick}
    outputs = {"wrench": WrenchStamped, "command": ProbeCommand}

    def setup(self, ctx: Context) -> None:
        self._span = _Span(ctx.config.duration_s)

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if self._span.ended(stamp_ns):
            ctx.finish()
            return
        if port == "force_tick":
            noise_n = 0.05 * float(ctx.rng.standard_normal())
            yield "wrench", WrenchStamped(
                header=header(stamp_ns, "probe"),
                wrench=Wrench(force=Vector3(x=0.0, y=0.0, z=ctx.config.force_n + noise_n),
                              torque=Vector3(x=0.0, y=0.0, z=0.0)),
            )
        else:
            target = Pose(position=PointMsg(x=0.0, y=0.0, z=0.1), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
            yield "command", ProbeCommand(header=header(stamp_ns, "patient"), target=target,
                                          force_n=ctx.config.force_n)


class LoadCamera(Operator):
    """An 800x600 mono8 frame per ``frame_tick`` (30 Hz) for ``duration_s``: ``distinct_frames``
    noise images drawn once from the seed and cycled, so the camera costs encoding, not drawing."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        duration_s: float = Field(10.0, gt=0)
        width: int = Field(800, gt=0)
        height: int = Field(600, gt=0)
        distinct_frames: int = Field(8, ge=1)

    inputs = {"frame_tick": Tick}
    outputs = {"image": Image}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self._frames = [ctx.rng.integers(0, 256, size=(cfg.height, cfg.width), dtype=np.uint8)
                        for _ in range(cfg.distinct_frames)]
        self._span = _Span(ctx.config.duration_s)

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if self._span.ended(stamp_ns):
            ctx.finish()
            return
        frame = self._frames[int(msg.index) % len(self._frames)]
        yield "image", image_from_array(frame, stamp_ns=stamp_ns, frame_id="load_camera")


def frames_skipped(previous_ns: int | None, stamp_ns: int, period_ns: int) -> int:
    """Frames of a ``period_ns`` camera published between two handled ones (from their stamps,
    which a wall-time timer makes exact multiples of the period)."""
    if previous_ns is None:
        return 0
    return max(0, round((stamp_ns - previous_ns) / period_ns) - 1)


class SlowClassifier(Operator):
    """A classifier-like consumer: ``work_ms`` per frame (10 Hz at 100 ms, a stand-in for a CNN
    that sleeps instead of burning a core of this shared machine), one label per handled frame.

    Its status fields say how many camera frames it skipped between the frames it handled, from
    their stamps: a consumer that takes only the latest frame skips about two of every three at
    30 Hz in, while one working through a queue skips none and falls ever further behind.
    """

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        work_ms: float = Field(100.0, ge=0)
        frame_period_ns: int = Field(1_000_000_000 // 30, gt=0)

    inputs = {"image": Image}
    outputs = {"label": VertebraLabel}

    def setup(self, ctx: Context) -> None:
        self._previous_ns: int | None = None
        self.handled = 0
        self.skipped = 0
        self.back_to_back = 0
        """Handled frames that directly followed the previous handled one (none skipped)."""
        self.max_skip = 0

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        skip = frames_skipped(self._previous_ns, stamp_ns, ctx.config.frame_period_ns)
        if self._previous_ns is not None:
            self.skipped += skip
            self.back_to_back += skip == 0
            self.max_skip = max(self.max_skip, skip)
        self._previous_ns = stamp_ns
        self.handled += 1
        time.sleep(ctx.config.work_ms / 1000)
        bright = float(array_from_image(msg)[::16, ::16].mean()) > 127.5
        yield "label", VertebraLabel(header=header(stamp_ns, "load_camera"), present=bright, level="")

    def status_fields(self) -> dict[str, Any]:
        return {"handled": self.handled, "skipped": self.skipped, "back_to_back": self.back_to_back,
                "max_skip": self.max_skip}
