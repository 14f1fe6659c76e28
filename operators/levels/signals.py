"""A whole sweep, offline: raw force and probabilities in time -> signals along the spine -> levels.

What the dataset, training and evaluation commands call; the operators (``ops``) compute the same
numbers sample by sample (the causal chain) and at the end of a sweep (zero phase).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from operators.levels.cpd import FIRST_LEVEL, MIN_DISTANCE_SAMPLES, THRESHOLD, cpd_levels, fuse_sum
from operators.levels.force import (
    DRIFT_CUTOFF_HZ,
    FILTER_ORDER,
    SMOOTH_CUTOFF_HZ,
    normalise,
    process_force,
    process_probability,
)
from operators.levels.labels import SIGNAL_CHANNELS, LevelSegment, segments_from_classes
from operators.levels.spatial import SPINE_AXIS, resample_along_spine

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

DEFAULT_SPACING_M = 0.001


def _along_spine(positions_m: ArrayLike, n: int) -> tuple[FloatArray, FloatArray]:
    """(y along the spine, (n, 3) points); a 1-D input is y alone (x = z = 0)."""
    p = np.asarray(positions_m, dtype=np.float64)
    if p.ndim == 1:
        p = np.column_stack([np.zeros_like(p), p, np.zeros_like(p)])
    if p.shape != (n, 3):
        raise ValueError(f"positions have shape {p.shape}; expected ({n},) or ({n}, 3) for {n} samples")
    return p[:, SPINE_AXIS], p


@dataclass(frozen=True)
class SpatialSignals:
    """Signals on one grid along the spine: ``channels[name][i]`` at (start_index + i) * spacing_m."""

    spacing_m: float
    start_index: int
    channels: dict[str, FloatArray]
    points_m: FloatArray = field(repr=False)
    """(N, 3) probe tip in the patient frame at each grid point."""

    @property
    def size(self) -> int:
        return int(self.points_m.shape[0])

    @property
    def positions_m(self) -> FloatArray:
        return np.asarray((self.start_index + np.arange(self.size)) * self.spacing_m, dtype=np.float64)

    def stack(self, mode: str) -> NDArray[np.float32]:
        """The (C, N) float32 input of ``mode`` (image, force or fusion), channels in SIGNAL_CHANNELS order."""
        if mode not in SIGNAL_CHANNELS:
            raise ValueError(f"signals must be one of {', '.join(SIGNAL_CHANNELS)}, got {mode!r}")
        missing = [c for c in SIGNAL_CHANNELS[mode] if c not in self.channels]
        if missing:
            raise ValueError(f"mode {mode!r} needs the {', '.join(missing)} signal")
        return np.stack([self.channels[c] for c in SIGNAL_CHANNELS[mode]]).astype(np.float32)


def force_along_spine(force_n: ArrayLike, positions_m: ArrayLike, sample_rate_hz: float, *,
                      spacing_m: float = DEFAULT_SPACING_M, zero_phase: bool = True,
                      drift_cutoff_hz: float = DRIFT_CUTOFF_HZ, smooth_cutoff_hz: float = SMOOTH_CUTOFF_HZ,
                      order: int = FILTER_ORDER) -> tuple[IntArray, FloatArray, FloatArray]:
    """Tangential force (N, one per sample at ``sample_rate_hz``) -> (grid indices, [0, 1] values, points).

    Drift removed, smoothed and normalised over the sweep in time, then resampled in space.
    """
    f = np.asarray(force_n, dtype=np.float64)
    y, points = _along_spine(positions_m, f.size)
    processed = normalise(process_force(f, sample_rate_hz, zero_phase=zero_phase, drift_cutoff_hz=drift_cutoff_hz,
                                        smooth_cutoff_hz=smooth_cutoff_hz, order=order))
    idx, vals = resample_along_spine(y, np.column_stack([processed, points]), spacing_m)
    return idx, vals[:, 0], vals[:, 1:]


def probability_along_spine(probability: ArrayLike, positions_m: ArrayLike, sample_rate_hz: float, *,
                            spacing_m: float = DEFAULT_SPACING_M, zero_phase: bool = True,
                            smooth_cutoff_hz: float = SMOOTH_CUTOFF_HZ, order: int = FILTER_ORDER,
                            normalised: bool = False) -> tuple[IntArray, FloatArray, FloatArray]:
    """Per-frame probability -> (grid indices, values, points): low-passed in time, clipped to
    [0, 1] (or min-max normalised with ``normalised``), resampled in space."""
    p = np.asarray(probability, dtype=np.float64)
    y, points = _along_spine(positions_m, p.size)
    smooth = process_probability(p, sample_rate_hz, zero_phase=zero_phase, smooth_cutoff_hz=smooth_cutoff_hz,
                                 order=order)
    smooth = normalise(smooth) if normalised else np.clip(smooth, 0.0, 1.0)
    idx, vals = resample_along_spine(y, np.column_stack([smooth, points]), spacing_m)
    return idx, vals[:, 0], vals[:, 1:]


def align(spacing_m: float, **signals: tuple[IntArray, FloatArray, FloatArray]) -> SpatialSignals:
    """Signals from the functions above on their common grid span (points from the first given)."""
    if not signals:
        raise ValueError("no signals to align")
    lo = max(int(idx[0]) if idx.size else 0 for idx, _, _ in signals.values())
    hi = min(int(idx[-1]) if idx.size else -1 for idx, _, _ in signals.values())
    channels: dict[str, FloatArray] = {}
    points: FloatArray | None = None
    for name, (idx, vals, pts) in signals.items():
        if idx.size and np.any(np.diff(idx) != 1):
            raise ValueError(f"signal {name!r} skips grid points")
        keep = slice(lo - int(idx[0]), hi - int(idx[0]) + 1) if idx.size and hi >= lo else slice(0, 0)
        channels[name] = np.asarray(vals[keep], dtype=np.float64)
        if points is None:
            points = np.asarray(pts[keep], dtype=np.float64)
    assert points is not None
    return SpatialSignals(float(spacing_m), lo if hi >= lo else 0, channels, points)


def sweep_signals(*, force_n: ArrayLike | None = None, force_positions_m: ArrayLike | None = None,
                  force_rate_hz: float = 100.0, probability: ArrayLike | None = None,
                  probability_positions_m: ArrayLike | None = None, probability_rate_hz: float = 30.0,
                  spacing_m: float = DEFAULT_SPACING_M, zero_phase: bool = True) -> SpatialSignals:
    """Both (or either) signals of one sweep on a common grid along the spine."""
    found: dict[str, tuple[IntArray, FloatArray, FloatArray]] = {}
    if force_n is not None:
        if force_positions_m is None:
            raise ValueError("force needs its positions")
        found["force"] = force_along_spine(force_n, force_positions_m, force_rate_hz, spacing_m=spacing_m,
                                           zero_phase=zero_phase)
    if probability is not None:
        if probability_positions_m is None:
            raise ValueError("probability needs its positions")
        found["probability"] = probability_along_spine(probability, probability_positions_m, probability_rate_hz,
                                                       spacing_m=spacing_m, zero_phase=zero_phase)
    return align(spacing_m, **found)


@dataclass(frozen=True)
class LevelsEstimate:
    classes: IntArray
    segments: list[LevelSegment]
    positions_m: FloatArray


def estimate_levels(signals: SpatialSignals, *, method: Literal["cpd", "tcn"], mode: str,
                    model: Any = None, threshold: float = THRESHOLD,
                    min_distance: int = MIN_DISTANCE_SAMPLES, first_level: str = FIRST_LEVEL,
                    normalise_sum: bool = True, edge_samples: int | None = None) -> LevelsEstimate:
    """Levels of one sweep by the peak detector or a trained MS-TCN (``model``) on ``mode``'s signals."""
    x = signals.stack(mode)
    y = signals.positions_m
    if method == "cpd":
        classes, segments = cpd_levels(fuse_sum(list(x), normalise_sum=normalise_sum), y, threshold=threshold,
                                       min_distance=min_distance, first_level=first_level,
                                       edge_samples=edge_samples)
    elif method == "tcn":
        if model is None:
            raise ValueError("method 'tcn' needs a model (operators.levels.tcn.load_tcn)")
        from operators.levels.tcn import tcn_classes

        classes = tcn_classes(model, x)
        segments = segments_from_classes(classes, y)
    else:
        raise ValueError(f"method must be cpd or tcn, got {method!r}")
    return LevelsEstimate(classes, segments, y)


def renormalised(channels: Mapping[str, ArrayLike], names: tuple[str, ...]) -> dict[str, FloatArray]:
    """Min-max normalise the named channels (the live fusion's view of the raw signals so far)."""
    return {k: (normalise(v) if k in names else np.asarray(v, dtype=np.float64)) for k, v in channels.items()}
