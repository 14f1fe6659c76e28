"""A causal Butterworth filter over a stream of samples."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy import signal

from sonoflow.messages import Sample
from sonoflow.operator import Context, Operator, Yields


def design_butterworth(
    *, cutoff_hz: float, sample_rate_hz: float, order: int, btype: str = "lowpass"
) -> np.ndarray:
    """Second-order sections of a digital Butterworth filter (sos form is stable at high order)."""
    return np.asarray(signal.butter(order, cutoff_hz, btype=btype, fs=sample_rate_hz, output="sos"))


class StreamingSos:
    """Filters one sample at a time, keeping the state between calls, so a stream equals a batch.

    The same transposed direct form II as ``scipy.signal.sosfilt``, in plain Python floats: a
    call of sosfilt per sample cost ~40 us, this ~1 us (benchmarks/bench_replay.py).
    """

    def __init__(self, sos: np.ndarray) -> None:
        self._sections = [tuple(float(c) for c in row) for row in sos]
        self._state = [[0.0, 0.0] for _ in self._sections]

    def step(self, value: float) -> float:
        x = float(value)
        for (b0, b1, b2, _a0, a1, a2), z in zip(self._sections, self._state, strict=True):
            y = b0 * x + z[0]
            z[0] = b1 * x - a1 * y + z[1]
            z[1] = b2 * x - a2 * y
            x = y
        return x


class ButterworthFilter(Operator):
    """Low- or high-pass filters ``signal``; the output keeps each input's header."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        cutoff_hz: float = Field(5.0, gt=0)
        sample_rate_hz: float = Field(250.0, gt=0)
        order: int = Field(4, ge=1, le=12)
        btype: Literal["lowpass", "highpass"] = "lowpass"

        @model_validator(mode="after")
        def _below_nyquist(self) -> ButterworthFilter.Config:
            if self.cutoff_hz >= self.sample_rate_hz / 2:
                raise ValueError(
                    f"cutoff_hz {self.cutoff_hz} must be below Nyquist ({self.sample_rate_hz / 2} Hz)"
                )
            return self

    inputs = {"signal": Sample}
    outputs = {"filtered": Sample}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        sos = design_butterworth(
            cutoff_hz=cfg.cutoff_hz, sample_rate_hz=cfg.sample_rate_hz, order=cfg.order, btype=cfg.btype
        )
        self._filter = StreamingSos(sos)

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        yield "filtered", Sample(header=msg.header, value=self._filter.step(msg.value))
