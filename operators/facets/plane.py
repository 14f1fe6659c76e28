"""Facet plane identification (seed ch. 6.2.8): the probe pose of the most confident run of facet frames.

A sweep along the spine gives one facet probability per frame.  Frames at or above ``threshold``
form runs of consecutive frames; runs shorter than ``min_run_frames`` are blips and are dropped;
the most confident run is the one with the largest summed probability (long and sure beats short
or hesitant).  The plane is the pose at the run's probability-weighted centre: the position is the
weighted mean of the run's probe positions, the orientation that of the run's frame nearest to it.
A sweep with no qualifying run has no facet plane: :class:`NoFacetPlane` says why.

A 50 mm sweep can catch the neighbouring joint at one end (lumbar joints lie 35-45 mm apart), and
its run can be the more confident one.  Given the position where the robot expected the target
joint (``expected_position_m``, the sweep's centre), runs whose centre lies more than
``max_offset_m`` from it along the array are dropped (default 17.5 mm: half the smallest spacing,
so the nearer joint is always the target's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class FacetPlaneError(ValueError):
    """Probabilities or poses that cannot be used (shape, range, non-finite): says which and where."""


class NoFacetPlane(FacetPlaneError):
    """The sweep has no run of facet frames: the guidance must stop with this reason."""


@dataclass(frozen=True)
class FacetPlane:
    """The chosen plane: ``pose`` (4x4 patient_from_probe) and the run it came from."""

    pose: FloatArray
    centre_index: int  # the run's frame nearest to the weighted centre
    start: int  # first frame of the run
    stop: int  # one past its last frame
    score: float  # summed probability of the run
    mean_probability: float


def facet_runs(probability: FloatArray, threshold: float, min_run_frames: int) -> list[tuple[int, int]]:
    """``(start, stop)`` of each run of consecutive frames with probability >= ``threshold``."""
    above = np.concatenate([[False], probability >= threshold, [False]])
    edges = np.flatnonzero(np.diff(above.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a >= min_run_frames]


MAX_OFFSET_M = 0.0175


def _run_centre_m(p: FloatArray, m: FloatArray, run: tuple[int, int]) -> FloatArray:
    w = p[run[0]:run[1]]
    return np.asarray((w[:, None] * m[run[0]:run[1], :3, 3]).sum(axis=0) / w.sum(), dtype=np.float64)


def _run_offset_m(p: FloatArray, m: FloatArray, run: tuple[int, int], expected: FloatArray) -> float:
    """The run's centre from ``expected`` along the array (probe x of the run's first frame)."""
    return float(np.dot(_run_centre_m(p, m, run) - expected, m[run[0], :3, 0]))


def identify_plane(probability: ArrayLike, poses: ArrayLike, *, threshold: float = 0.5,
                   min_run_frames: int = 3, expected_position_m: ArrayLike | None = None,
                   max_offset_m: float = MAX_OFFSET_M) -> FacetPlane:
    """The facet plane of one sweep from per-frame facet ``probability`` (n,) and ``poses`` (n, 4, 4);
    with ``expected_position_m`` (3,), only runs within ``max_offset_m`` of it along the array."""
    p = np.asarray(probability, dtype=np.float64)
    m = np.asarray(poses, dtype=np.float64)
    if p.ndim != 1:
        raise FacetPlaneError(f"probability: expected one value per frame (n,), got shape {p.shape}")
    if m.shape != (len(p), 4, 4):
        raise FacetPlaneError(f"poses: expected ({len(p)}, 4, 4) for {len(p)} probabilities, got {m.shape}")
    bad = np.flatnonzero(~np.isfinite(p) | (p < 0) | (p > 1))
    if bad.size:
        raise FacetPlaneError(f"probability[{bad[0]}] = {p[bad[0]]}: probabilities must be finite in [0, 1]")
    bad_pose = np.flatnonzero(~np.isfinite(m).all(axis=(1, 2)))
    if bad_pose.size:
        raise FacetPlaneError(f"poses[{bad_pose[0]}] is not finite")
    if not 0 < threshold <= 1 or min_run_frames < 1:
        raise FacetPlaneError(f"threshold {threshold} must be in (0, 1] and min_run_frames {min_run_frames} >= 1")
    if len(p) == 0:
        raise NoFacetPlane("the sweep has no frames")
    runs = facet_runs(p, threshold, min_run_frames)
    if not runs:
        peak = int(np.argmax(p))
        longest = max((b - a for a, b in facet_runs(p, threshold, 1)), default=0)
        raise NoFacetPlane(f"no run of at least {min_run_frames} frames with facet probability >= {threshold:g} "
                           f"in {len(p)} frames (highest {p[peak]:.2f} at frame {peak}; longest run {longest})")
    if expected_position_m is not None:
        expected = np.asarray(expected_position_m, dtype=np.float64)
        if expected.shape != (3,) or not np.isfinite(expected).all():
            raise FacetPlaneError(f"expected_position_m: a finite (3,) position, got {expected!r}")
        offsets = [_run_offset_m(p, m, run, expected) for run in runs]
        near = [run for run, off in zip(runs, offsets, strict=True) if abs(off) <= max_offset_m]
        if not near:
            listed = ", ".join(f"{off * 1000:+.1f} mm" for off in offsets)
            raise NoFacetPlane(f"{len(runs)} facet run(s) in {len(p)} frames, all farther than "
                               f"{max_offset_m * 1000:.1f} mm from the expected joint along the array ({listed})")
        runs = near
    start, stop = max(runs, key=lambda r: (float(p[r[0]:r[1]].sum()), -r[0]))
    w = p[start:stop]
    position = _run_centre_m(p, m, (start, stop))
    nearest = start + int(np.argmin(np.linalg.norm(m[start:stop, :3, 3] - position, axis=1)))
    pose = m[nearest].copy()
    pose[:3, 3] = position
    return FacetPlane(pose=pose, centre_index=nearest, start=start, stop=stop, score=float(w.sum()),
                      mean_probability=float(w.mean()))
