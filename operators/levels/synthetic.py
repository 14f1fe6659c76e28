"""Synthetic spines and sweeps with a known answer, for tests and benchmarks (not a model of a back).

A spine is a row of spinous processes at given positions; a sweep moves the probe along it at
constant speed after a static start and yields the time series the rig would publish: poses at
100 Hz, a tangential force with a drift and a bump at each process, and a classifier's
probability at the frame rate. Everything is a function of the arguments and a seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from operators.levels.labels import VERTEBRAE

FloatArray = NDArray[np.float64]


def synthetic_truth(tips_m: Sequence[float], half_lengths_m: Sequence[float] | float = 0.009) -> dict[str, Any]:
    """A ground truth shaped like ``Patient.ground_truth()`` for spinous tips S1, L5..L1, T12 (7 values)."""
    levels = (*VERTEBRAE, "T12")
    if len(tips_m) != len(levels):
        raise ValueError(f"need {len(levels)} tips ({', '.join(levels)}), got {len(tips_m)}")
    halves = [float(half_lengths_m)] * len(levels) if np.isscalar(half_lengths_m) else list(half_lengths_m)  # type: ignore[arg-type]
    gaps = []
    for k in range(len(levels) - 1):
        top = tips_m[k] + halves[k]
        bottom = tips_m[k + 1] - halves[k + 1]
        gaps.append({"name": f"{levels[k + 1]}-{levels[k]}", "caudal": levels[k], "cranial": levels[k + 1],
                     "y_m": 0.5 * (top + bottom)})
    return {
        "levels": list(levels),
        "spinous_y_m": {lv: float(y) for lv, y in zip(levels, tips_m, strict=True)},
        "spinous_x_m": dict.fromkeys(levels, 0.0),
        "spinous_depth_m": dict.fromkeys(levels, 0.02),
        "spinous_half_length_m": {lv: h for lv, h in zip(levels, halves, strict=True)},
        "gaps": gaps,
    }


def jittered_tips(seed: int, *, spacing_m: float = 0.038, jitter_m: float = 0.004) -> list[float]:
    """Tips S1..T12 from 0 at a mean spacing with seeded jitter (a different spine per seed)."""
    rng = np.random.default_rng(seed)
    steps = spacing_m + rng.uniform(-jitter_m, jitter_m, size=6)
    return [0.0, *np.cumsum(steps).tolist()]


@dataclass(frozen=True)
class SyntheticSweep:
    pose_stamps_ns: NDArray[np.int64]
    positions_m: FloatArray  # (n, 3) probe tip, patient frame
    force_n: FloatArray  # (n,) tangential force at the pose stamps
    frame_stamps_ns: NDArray[np.int64]
    probability: FloatArray  # (m,) at the frame stamps
    frame_positions_m: FloatArray  # (m, 3)


def synthetic_sweep(truth: dict[str, Any], *, seed: int = 0, speed_mps: float = 0.02, start_m: float = 0.0,
                    length_m: float | None = None, static_s: float = 1.0, pose_hz: float = 100.0,
                    frame_hz: float = 30.0, bump_n: float = 1.5, drift_n_per_s: float = 0.4,
                    force_noise_n: float = 0.05, probability_noise: float = 0.1) -> SyntheticSweep:
    """A sweep over ``truth``: still for ``static_s``, then at ``speed_mps`` from ``start_m``.

    Force: a Gaussian bump of ``bump_n`` (sigma 6 mm) at each tip (half of it at S1, as the rig's
    sacral crest), a linear drift in time and white noise. Probability: 0.9 over a spinous process
    (within its half length; everything caudal of the S1 crest's top is sacrum, as in
    ``Patient.vertebra_at``), 0.1 elsewhere, plus noise, clipped to [0, 1].
    """
    rng = np.random.default_rng(seed)
    tips = np.array([truth["spinous_y_m"][lv] for lv in truth["levels"]])
    halves = np.array([truth["spinous_half_length_m"][lv] for lv in truth["levels"]])
    end_m = start_m + length_m if length_m is not None else float(truth["gaps"][-1]["y_m"]) + 0.01
    move_s = (end_m - start_m) / speed_mps
    total_s = static_s + move_s

    def position(t_s: FloatArray) -> FloatArray:
        return np.asarray(start_m + speed_mps * np.clip(t_s - static_s, 0.0, move_s), dtype=np.float64)

    t_pose = np.arange(0.0, total_s, 1.0 / pose_hz)
    y_pose = position(t_pose)
    heights = np.ones_like(tips)
    heights[0] = 0.5
    bumps = np.sum(heights * np.exp(-0.5 * ((y_pose[:, None] - tips[None, :]) / 0.006) ** 2), axis=1)
    force = bump_n * bumps + drift_n_per_s * t_pose + rng.normal(0.0, force_noise_n, t_pose.size)
    t_frame = np.arange(0.0, total_s, 1.0 / frame_hz)
    y_frame = position(t_frame)
    under = np.any(np.abs(y_frame[:, None] - tips[None, :]) <= halves[None, :], axis=1) | (y_frame <= halves[0])
    prob = np.clip(np.where(under, 0.9, 0.1) + rng.normal(0.0, probability_noise, t_frame.size), 0.0, 1.0)

    def points(y: FloatArray) -> FloatArray:
        return np.column_stack([np.zeros_like(y), y, np.full_like(y, -0.001)])

    return SyntheticSweep(
        pose_stamps_ns=np.round(t_pose * 1e9).astype(np.int64), positions_m=points(y_pose), force_n=force,
        frame_stamps_ns=np.round(t_frame * 1e9).astype(np.int64), probability=prob,
        frame_positions_m=points(y_frame),
    )
