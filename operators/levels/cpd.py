"""The seed's conventional peak detector (CPD, ch. 6.3.2): each peak of the signal is the next level.

The fused signal is the sum of the force and image signals (each in [0, 1]), normalised again to
[0, 1] so that the amplitude threshold means the same (half the span) whichever signals are summed;
``normalise_sum=False`` keeps the raw sum in [0, 2]. Peaks above the threshold (0.5) and at least
``min_distance`` samples (10) apart are found with ``scipy.signal.find_peaks``; the probe starts on
the sacrum, so the first peak is L5 (``first_level``) and each further peak advances one level.
A level is counted from the midpoint with the peak before to the midpoint with the peak after;
the first and last extend half the median peak spacing outwards (within the sweep).

One addition to the seed's text: a peak closer than ``min_distance`` to either end of the signal
is not counted (``edge_samples``). At the start it is a wobble of the still probe on the sacrum's
plateau; at the live end it is where the probe is now, and a higher sample within the minimum
distance may still come and replace it: a level is confirmed ``min_distance`` samples after its peak.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from operators.levels.force import normalise
from operators.levels.labels import NUM_CLASSES, VERTEBRAE, LevelSegment, vertebra_class

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

THRESHOLD = 0.5
MIN_DISTANCE_SAMPLES = 10
FIRST_LEVEL = "L5"


def fuse_sum(channels: Mapping[str, ArrayLike] | Sequence[ArrayLike], *, normalise_sum: bool = True) -> FloatArray:
    """Sum of the signals (one: itself), min-max normalised again unless ``normalise_sum`` is False."""
    items = channels.values() if isinstance(channels, Mapping) else channels
    arrays = [np.asarray(c, dtype=np.float64) for c in items]
    if not arrays:
        raise ValueError("no signal to fuse")
    if len({a.shape for a in arrays}) != 1 or arrays[0].ndim != 1:
        raise ValueError(f"signals must be 1-D of one length, got {[a.shape for a in arrays]}")
    total = np.sum(arrays, axis=0)
    return normalise(total) if normalise_sum else total


def detect_peaks(values: ArrayLike, *, threshold: float = THRESHOLD, min_distance: int = MIN_DISTANCE_SAMPLES,
                 edge_samples: int | None = None) -> IntArray:
    """Indices of the peaks at least ``threshold`` high and ``min_distance`` samples apart, and at
    least ``edge_samples`` (default: ``min_distance``; 0: all) from either end."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"signal must be 1-D, got shape {x.shape}")
    if min_distance < 1:
        raise ValueError(f"min_distance must be at least 1 sample, got {min_distance}")
    edge = min_distance if edge_samples is None else int(edge_samples)
    peaks, _ = signal.find_peaks(x, height=threshold, distance=min_distance)
    peaks = peaks[(peaks >= edge) & (peaks < x.size - edge)]
    return np.asarray(peaks, dtype=np.int64)


def cpd_levels(values: ArrayLike, positions_m: ArrayLike, *, threshold: float = THRESHOLD,
               min_distance: int = MIN_DISTANCE_SAMPLES, first_level: str = FIRST_LEVEL,
               edge_samples: int | None = None) -> tuple[IntArray, list[LevelSegment]]:
    """Levels counted by the peaks of ``values`` sampled at ``positions_m`` (equally spaced).

    Returns the per-position class (the vertebra class of the level a position is counted in; the
    level below the first peak before its segment; above L1: ``T12-L1``) and one segment per peak
    up to L1, its position at the peak.
    """
    x = np.asarray(values, dtype=np.float64)
    y = np.asarray(positions_m, dtype=np.float64)
    if y.shape != x.shape:
        raise ValueError(f"positions {y.shape} and signal {x.shape} differ")
    k0 = VERTEBRAE.index(first_level) if first_level in VERTEBRAE else -1
    if k0 < 1:
        raise ValueError(f"first_level must be one of {', '.join(VERTEBRAE[1:])}, got {first_level!r}")
    classes = np.full(x.shape, vertebra_class(VERTEBRAE[k0 - 1]), dtype=np.int64)
    peaks = detect_peaks(x, threshold=threshold, min_distance=min_distance,
                         edge_samples=edge_samples)[: len(VERTEBRAE) - k0]
    if peaks.size == 0 or x.size == 0:
        return classes, []
    half = 0.5 * float(y[1] - y[0]) if y.size > 1 else 0.0
    lo_m, hi_m = float(y[0]) - half, float(y[-1]) + half
    pos = y[peaks]
    step = float(np.median(np.diff(pos))) if pos.size > 1 else np.inf
    bounds = np.concatenate([[max(lo_m, pos[0] - 0.5 * step)], 0.5 * (pos[1:] + pos[:-1]),
                             [min(hi_m, pos[-1] + 0.5 * step)]])
    segments = []
    for j, p in enumerate(pos):
        level = VERTEBRAE[k0 + j]
        segments.append(LevelSegment(level, float(bounds[j]), float(bounds[j + 1]), float(p)))
        classes[(y >= bounds[j]) & (y < bounds[j + 1])] = vertebra_class(level)
    after = k0 + len(pos)
    above = vertebra_class(VERTEBRAE[after]) if after < len(VERTEBRAE) else NUM_CLASSES - 1
    classes[y >= bounds[-1]] = above
    return classes, segments
