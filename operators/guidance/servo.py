"""Visual servoing on the transverse image (seed ch. 4.3, Fig. 4.4), as pure functions and a small state.

Each servo period the probe dithers along the spine around its base (a triangle of +-``dither_m``)
and every frame adds one sample: where the probe was along the spine, the classifier's vertebra
probability there, the spinous process's lateral offset in the image (``operators.guidance.image``)
and the force.  At the period's end the errors are

- along the spine: the probability-weighted centre of the samples minus the base (a mean-shift
  step: for a vertebra the weight is P(vertebra), for a gap 1 - P), so the base climbs to the
  middle of the target's stretch of the probability profile;
- across: the median lateral offset of the frames that show a process (P >= 0.5);

and the base moves by ``gain`` times the error, at most ``max_step_m`` (the controller's target
takes the displacement, Fig. 4.4).  A period in which the force went over ``max_force_n`` moves
nothing.  Servoing ends when both errors are under their tolerances (``converged``), after
``time_limit_ns`` (``time_limit``), or after ``max_force_periods`` periods over the force limit in a
row (``force_limit``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ServoConfig:
    gain: float = 0.8
    max_step_m: float = 0.004
    dither_m: float = 0.010
    dither_speed_mps: float = 0.010
    along_tol_m: float = 0.002
    lateral_tol_m: float = 0.0015
    time_limit_ns: int = 20_000_000_000
    max_force_n: float = 12.0
    max_force_periods: int = 3
    min_weight: float = 2.0
    min_lateral_frames: int = 3
    settle_ns: int = 150_000_000
    """After each period the probe rests at the base this long, so the last frames of the period
    (which reach the planner with the feedback lag) are in before the update."""

    def __post_init__(self) -> None:
        if not (self.gain > 0 and self.max_step_m > 0 and self.dither_m > 0 and self.dither_speed_mps > 0):
            raise ValueError("servo gain, step limit, dither amplitude and speed must be positive")
        if not (self.along_tol_m > 0 and self.lateral_tol_m > 0 and self.time_limit_ns > 0 and self.max_force_n > 0):
            raise ValueError("servo tolerances, time limit and force limit must be positive")

    @property
    def period_ns(self) -> int:
        return round(4 * self.dither_m / self.dither_speed_mps * 1e9)


def dither_offset_m(t_ns: int, cfg: ServoConfig) -> float:
    """Triangle along the spine: 0 -> +D -> -D -> 0 over one period, at ``dither_speed_mps``."""
    period = cfg.period_ns
    if t_ns <= 0 or t_ns >= period:
        return 0.0
    u = 4.0 * t_ns / period  # 0..4
    d = cfg.dither_m
    if u < 1:
        return d * u
    if u < 3:
        return d * (2.0 - u)
    return d * (u - 4.0)


@dataclass(frozen=True)
class ServoSample:
    y_m: float  # probe along the spine at the frame
    probability: float  # P(vertebra) of the frame
    lateral_m: float | None  # the process's offset across the spine, patient x (None: none seen)
    force_n: float


def along_error_m(samples: list[ServoSample], base_y_m: float, kind: str, cfg: ServoConfig) -> float | None:
    """Weighted centre of the samples along the spine minus the base (None: too little weight)."""
    if not samples:
        return None
    y = np.array([s.y_m for s in samples])
    p = np.clip(np.array([s.probability for s in samples]), 0.0, 1.0)
    w = p if kind == "vertebra" else 1.0 - p
    if float(w.sum()) < cfg.min_weight:
        return None
    return float((w * y).sum() / w.sum() - base_y_m)


def lateral_error_m(samples: list[ServoSample], cfg: ServoConfig) -> float | None:
    """Median lateral offset over the frames that show a process (None: fewer than needed)."""
    seen = [s.lateral_m for s in samples if s.lateral_m is not None and s.probability >= 0.5]
    if len(seen) < cfg.min_lateral_frames:
        return None
    return float(np.median(seen))


def limited_step(lateral: float | None, along: float | None, cfg: ServoConfig) -> tuple[float, float]:
    """(dx, dy) = gain * error, its length at most ``max_step_m``; an unknown error moves nothing."""
    dx = cfg.gain * (lateral or 0.0)
    dy = cfg.gain * (along or 0.0)
    norm = math.hypot(dx, dy)
    if norm > cfg.max_step_m:
        dx, dy = dx * cfg.max_step_m / norm, dy * cfg.max_step_m / norm
    return dx, dy


def converged(lateral: float | None, along: float | None, kind: str, cfg: ServoConfig) -> bool:
    """Both errors under tolerance; a gap's lateral error may be unknown (no process in its view)."""
    if along is None or abs(along) > cfg.along_tol_m:
        return False
    if lateral is None:
        return kind == "gap"
    return abs(lateral) <= cfg.lateral_tol_m


@dataclass
class ServoUpdate:
    stamp_ns: int
    along_m: float | None
    lateral_m: float | None
    step_m: tuple[float, float]
    frames: int
    over_force: bool


@dataclass
class Servo:
    """The servo's state between ticks: call :meth:`setpoint` each tick, :meth:`add` per frame."""

    cfg: ServoConfig
    kind: str
    base_x_m: float
    base_y_m: float
    start_ns: int
    period_start_ns: int = -1
    samples: list[ServoSample] = field(default_factory=list)
    updates: list[ServoUpdate] = field(default_factory=list)
    outcome: str | None = None
    force_periods: int = 0

    def __post_init__(self) -> None:
        if self.period_start_ns < 0:
            self.period_start_ns = self.start_ns

    def add(self, stamp_ns: int, sample: ServoSample) -> None:
        """A frame's sample; only frames of the current period (by stamp) count."""
        if self.period_start_ns <= stamp_ns <= self.period_start_ns + self.cfg.period_ns:
            self.samples.append(sample)

    def setpoint(self, now_ns: int) -> tuple[float, float]:
        """(x, y) the probe should be at now; runs the update when a period (and its settle) is over."""
        if self.outcome is None:
            elapsed = now_ns - self.period_start_ns
            if elapsed >= self.cfg.period_ns + self.cfg.settle_ns:
                self._update(now_ns)
                self.period_start_ns = now_ns
                elapsed = 0
            if self.outcome is None and now_ns - self.start_ns >= self.cfg.time_limit_ns:
                self.outcome = "time_limit"
            if self.outcome is None:
                return self.base_x_m, self.base_y_m + dither_offset_m(elapsed, self.cfg)
        return self.base_x_m, self.base_y_m

    def _update(self, now_ns: int) -> None:
        cfg = self.cfg
        over = any(s.force_n > cfg.max_force_n for s in self.samples)
        along = along_error_m(self.samples, self.base_y_m, self.kind, cfg)
        lateral = lateral_error_m(self.samples, cfg)
        step = (0.0, 0.0) if over else limited_step(lateral, along, cfg)
        self.updates.append(ServoUpdate(now_ns, along, lateral, step, len(self.samples), over))
        self.samples = []
        self.force_periods = self.force_periods + 1 if over else 0
        if self.force_periods >= cfg.max_force_periods:
            self.outcome = "force_limit"
        elif not over and converged(lateral, along, self.kind, cfg):
            self.outcome = "converged"
        else:
            self.base_x_m += step[0]
            self.base_y_m += step[1]

    @property
    def last_errors(self) -> tuple[float | None, float | None]:
        """(lateral, along) of the newest update (None before any)."""
        if not self.updates:
            return None, None
        return self.updates[-1].lateral_m, self.updates[-1].along_m
