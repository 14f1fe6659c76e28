"""Signals in space instead of time: resampled at equal spacing along the spine (seed ch. 6.2.5-6.2.6).

The grid is anchored in the patient frame (grid point ``k`` lies at ``k * spacing_m`` along the
spine, patient y), so the force and the probability, sampled at different rates, land on the same
positions and fuse index by index. The probe's progress is the running maximum of its position:
stick-slip or a tremor that moves it back a little does not sample a position twice. A grid point
takes the value interpolated linearly between the last sample before the probe crossed it and the
first one at or past it; the stream (:class:`SpatialResampler`) and the batch
(:func:`resample_along_spine`) give the same numbers.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections import deque

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

SPINE_AXIS = 1
"""Patient y runs cranially along the spine (``simrig.patient``)."""


def _check_spacing(spacing_m: float) -> float:
    if not (math.isfinite(spacing_m) and spacing_m > 0.0):
        raise ValueError(f"spacing must be a positive length in m, got {spacing_m}")
    return float(spacing_m)


class SpatialResampler:
    """Turns (position, values) samples in time order into values at grid points as the probe passes them."""

    def __init__(self, spacing_m: float) -> None:
        self.spacing_m = _check_spacing(spacing_m)
        self._q: float | None = None  # progress so far (running max of the position)
        self._v: FloatArray | None = None  # values of the latest sample

    def push(self, position_m: float, values: ArrayLike) -> list[tuple[int, FloatArray]]:
        """Add one sample; return ``(grid index, interpolated values)`` for each grid point passed."""
        v = np.atleast_1d(np.asarray(values, dtype=np.float64))
        p = float(position_m)
        if not math.isfinite(p):
            raise ValueError(f"position must be finite, got {position_m}")
        out: list[tuple[int, FloatArray]] = []
        if self._q is None or self._v is None:
            self._q, self._v = p, v
            return out
        if p > self._q:
            first = math.floor(self._q / self.spacing_m) + 1
            last = math.floor(p / self.spacing_m)
            for k in range(first, last + 1):
                w = (k * self.spacing_m - self._q) / (p - self._q)
                out.append((k, (1.0 - w) * self._v + w * v))
            self._q = p
        self._v = v
        return out


def resample_along_spine(positions_m: ArrayLike, values: ArrayLike, spacing_m: float) -> tuple[IntArray, FloatArray]:
    """Batch version of :class:`SpatialResampler`: grid indices (M,) and values (M,) or (M, K)."""
    spacing = _check_spacing(spacing_m)
    p = np.asarray(positions_m, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if p.ndim != 1 or v.shape[:1] != p.shape:
        raise ValueError(f"positions {p.shape} and values {v.shape} must have one sample per row")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"position {int(np.flatnonzero(~np.isfinite(p))[0])} is not finite")
    if p.size < 2:
        return np.zeros(0, np.int64), np.zeros((0, *v.shape[1:]))
    q = np.maximum.accumulate(p)
    first = math.floor(q[0] / spacing) + 1
    last = math.floor(q[-1] / spacing)
    k = np.arange(first, last + 1, dtype=np.int64)
    if k.size == 0:
        return k, np.zeros((0, *v.shape[1:]))
    grid = k * spacing
    # the sample at which the stream passes grid point k: the first whose floor(progress / spacing)
    # reaches k (the same floor as the stream's, so rounding at a grid point cannot split them)
    cells = np.floor(q / spacing).astype(np.int64)
    i = np.searchsorted(cells, k, side="left")
    w = (grid - q[i - 1]) / (q[i] - q[i - 1])
    w = w.reshape(-1, *([1] * (v.ndim - 1)))
    return k, (1.0 - w) * v[i - 1] + w * v[i]


class PoseTrack:
    """Recent probe poses by stamp: the position at any stamp between them, interpolated.

    Inputs arrive in stamp order (the runtime merges them), so a sample stamped before the newest
    pose can be placed at once; one stamped after it waits (:meth:`covers`). Poses older than
    ``keep_ns`` before the newest are forgotten.
    """

    def __init__(self, keep_ns: int = 2_000_000_000) -> None:
        self.keep_ns = int(keep_ns)
        self._stamps: deque[int] = deque()
        self._positions: deque[FloatArray] = deque()
        self._rotations: deque[FloatArray] = deque()

    def __len__(self) -> int:
        return len(self._stamps)

    @property
    def latest_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    def add(self, stamp_ns: int, position_m: ArrayLike, rotation: ArrayLike | None = None) -> None:
        """A pose (position (3,), patient_from_probe rotation (3, 3)); a repeated stamp replaces it."""
        pos = np.asarray(position_m, dtype=np.float64).reshape(3)
        rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        if self._stamps and stamp_ns < self._stamps[-1]:
            raise ValueError(f"pose stamp {stamp_ns} ns is older than the previous {self._stamps[-1]} ns")
        if self._stamps and stamp_ns == self._stamps[-1]:
            self._positions[-1], self._rotations[-1] = pos, rot
            return
        self._stamps.append(int(stamp_ns))
        self._positions.append(pos)
        self._rotations.append(rot)
        while len(self._stamps) > 2 and self._stamps[1] < stamp_ns - self.keep_ns:
            self._stamps.popleft()
            self._positions.popleft()
            self._rotations.popleft()

    def covers(self, stamp_ns: int) -> bool:
        return bool(self._stamps) and stamp_ns <= self._stamps[-1]

    def position_at(self, stamp_ns: int) -> FloatArray:
        """Linear interpolation between the poses around ``stamp_ns``; held beyond the ends."""
        if not self._stamps:
            raise LookupError("no probe pose yet")
        j = bisect_left(self._stamps, stamp_ns)
        if j <= 0:
            return self._positions[0].copy()
        if j >= len(self._stamps):
            return self._positions[-1].copy()
        t0, t1 = self._stamps[j - 1], self._stamps[j]
        w = (stamp_ns - t0) / (t1 - t0)
        return np.asarray((1.0 - w) * self._positions[j - 1] + w * self._positions[j], dtype=np.float64)

    def rotation_at(self, stamp_ns: int) -> FloatArray:
        """The rotation of the pose nearest ``stamp_ns`` (it changes little between 100 Hz poses)."""
        if not self._stamps:
            raise LookupError("no probe pose yet")
        j = bisect_left(self._stamps, stamp_ns)
        if j >= len(self._stamps):
            return self._rotations[-1].copy()
        if j > 0 and stamp_ns - self._stamps[j - 1] < self._stamps[j] - stamp_ns:
            j -= 1
        return self._rotations[j].copy()
