"""The demo flow's source and sink: a noisy tone and 800x600 mono8 frames, and a summary."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sonoflow.errors import MessageError
from sonoflow.messages import (
    Image,
    Sample,
    Summary,
    Tick,
    array_from_image,
    header,
    image_from_array,
    stamp_ns_of,
)
from sonoflow.operator import Context, Emitted, Operator, Yields


def demo_frame(index: int, *, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """A bright bar sweeping across noise: cheap, recognisable, and different every frame."""
    frame = rng.integers(0, 64, size=(height, width), dtype=np.uint8)
    col = (index * 8) % width
    frame[:, col : col + 16] = 255
    return frame


def tone_sample(stamp_ns: int, *, tone_hz: float, noise_std: float, rng: np.random.Generator) -> float:
    return math.sin(2 * math.pi * tone_hz * stamp_ns * 1e-9) + noise_std * float(rng.standard_normal())


class DemoSource(Operator):
    """Publishes a frame per ``frame_tick`` and a sample per ``sample_tick`` until ``duration_s``."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        duration_s: float = Field(5.0, gt=0)
        width: int = Field(800, gt=0)
        height: int = Field(600, gt=0)
        tone_hz: float = 2.0
        noise_std: float = Field(0.3, ge=0)

    inputs = {"frame_tick": Tick, "sample_tick": Tick}
    outputs = {"image": Image, "signal": Sample}

    def setup(self, ctx: Context) -> None:
        self._t0_ns: int | None = None

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        cfg = ctx.config
        stamp_ns = stamp_ns_of(msg) or 0
        if self._t0_ns is None:  # the first tick: 0 in sim time, now in wall time
            self._t0_ns = stamp_ns
        if stamp_ns - self._t0_ns >= cfg.duration_s * 1e9:
            ctx.finish()
            return
        if port == "frame_tick":
            frame = demo_frame(int(msg.index), width=cfg.width, height=cfg.height, rng=ctx.rng)
            yield "image", image_from_array(frame, stamp_ns=stamp_ns, frame_id="demo_camera")
        else:
            value = tone_sample(stamp_ns, tone_hz=cfg.tone_hz, noise_std=cfg.noise_std, rng=ctx.rng)
            yield "signal", Sample(header=header(stamp_ns, "demo_sensor"), value=value)


class SummarySink(Operator):
    """Counts frames and samples and reports their statistics when the stream ends."""

    inputs = {"image": Image, "signal": Sample}
    outputs = {"summary": Summary}

    def setup(self, ctx: Context) -> None:
        self._frames = 0
        self._image_sum = 0.0
        self._values: list[float] = []
        self._last_stamp_ns = 0

    def on_input(self, port: str, msg: Any, ctx: Context) -> Emitted:
        self._last_stamp_ns = max(self._last_stamp_ns, stamp_ns_of(msg) or 0)
        if port == "image":
            pixels = array_from_image(msg)
            if pixels.size == 0:
                raise MessageError(f"image stamped {stamp_ns_of(msg) or 0} ns has no pixels "
                                   f"({msg.width}x{msg.height} {msg.encoding})")
            self._frames += 1
            self._image_sum += float(pixels.mean())
        else:
            self._values.append(float(msg.value))
        return None

    def on_stop(self, ctx: Context) -> Yields:
        values = np.asarray(self._values)
        summary = Summary(
            header=header(self._last_stamp_ns, "summary"),
            frames=self._frames,
            samples=len(values),
            signal_mean=float(values.mean()) if len(values) else 0.0,
            signal_std=float(values.std()) if len(values) else 0.0,
            image_mean=self._image_sum / self._frames if self._frames else 0.0,
        )
        ctx.log.info(
            "summary: %d frames (mean grey %.2f), %d samples (mean %.4f, std %.4f)",
            summary.frames, summary.image_mean, summary.samples, summary.signal_mean, summary.signal_std,
        )
        yield "summary", summary
