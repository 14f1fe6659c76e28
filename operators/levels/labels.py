"""The level classes along the spine, the ground truth as per-position labels, and level segments.

One class list for every method: from the sacrum up, each vertebra followed by the gap above it
(seed ch. 6.2.7: the TCN regresses "the vertebral level associated with each input sample"; the
frames of Datasets I-II are labelled vertebra or gap). ``S1`` holds everything caudal of the S1
crest's top, ``T12-L1`` everything cranial of L1's spinous process (the sweep ends past that gap).

A *level segment* is where a level is counted: its vertebra plus half of each gap beside it (the
true one between the gap midpoints of ``Patient.ground_truth()``). The seed scores a level right
when the predicted and true segments overlap with IoU > 0.5 (ch. 6.3.2); see ``metrics``.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

VERTEBRAE: tuple[str, ...] = ("S1", "L5", "L4", "L3", "L2", "L1")
"""The vertebrae a sweep counts, caudal to cranial (S1 is where the probe starts)."""
SCORED_LEVELS: tuple[str, ...] = ("L5", "L4", "L3", "L2", "L1")
"""The levels the seed scores (5 per subject, ch. 6.3.2)."""
CLASSES: tuple[str, ...] = (
    "S1", "L5-S1", "L5", "L4-L5", "L4", "L3-L4", "L3", "L2-L3", "L2", "L1-L2", "L1", "T12-L1",
)
"""Per-position classes: vertebra ``k`` is class ``2k``, the gap above it ``2k + 1``."""
NUM_CLASSES = len(CLASSES)

SIGNAL_CHANNELS: dict[str, tuple[str, ...]] = {
    "image": ("probability",),
    "force": ("force",),
    "fusion": ("force", "probability"),
}
"""The signals each mode reads, in channel order (seed ch. 6.3.2: image only, force only, fusion)."""

#: Without half lengths in the truth, a vertebra is assumed to cover this fraction of the spacing
#: to the next (the rig's spinous processes cover 40-60 %, ``Patient.vertebrae``).
_DEFAULT_VERTEBRA_FRACTION = 0.5


class LevelLabelError(ValueError):
    """Ground truth or a class sequence that cannot be turned into levels."""


def vertebra_class(level: str) -> int:
    """Class index of a vertebra (``"L3"`` -> 6)."""
    if level not in VERTEBRAE:
        raise LevelLabelError(f"unknown vertebra {level!r}; known: {', '.join(VERTEBRAE)}")
    return 2 * VERTEBRAE.index(level)


def is_vertebra_class(cls: int) -> bool:
    return cls % 2 == 0


@dataclass(frozen=True)
class TruthLevels:
    """Where each vertebra of a subject is along the spine (patient y, m).

    ``tips_m``: spinous tips; ``extents_m``: (caudal, cranial) ends of each spinous process (the
    frames a classifier calls "vertebra"); ``gap_mid_m``: middle of the gap above each vertebra,
    the last one the T12-L1 gap. All in ``VERTEBRAE`` order. ``exact`` says whether the extents
    came from the subject or were assumed (see :meth:`from_ground_truth`).
    """

    tips_m: tuple[float, ...]
    extents_m: tuple[tuple[float, float], ...]
    gap_mid_m: tuple[float, ...]
    spinous_x_m: tuple[float, ...]
    spinous_depth_m: tuple[float, ...]
    exact: bool

    @classmethod
    def from_patient(cls, patient: Any) -> TruthLevels:
        """Exact truth of a ``simrig.patient.Patient`` (its ground truth plus the process lengths)."""
        truth = dict(patient.ground_truth())
        truth.setdefault("spinous_half_length_m", {v.level: v.spinous_half_length_m for v in patient.vertebrae})
        return cls.from_ground_truth(truth)

    @classmethod
    def from_ground_truth(cls, truth: Mapping[str, Any]) -> TruthLevels:
        """From ``Patient.ground_truth()`` (or the JSON of a recorded ``GroundTruth`` message).

        Its gap midpoints fix the level segments exactly; the vertebra/gap boundary inside a level
        needs the spinous half lengths (key ``spinous_half_length_m``): where the truth lacks them
        the vertebra is assumed to cover half of each spacing around its tip, clipped at the gap
        midpoints, and ``exact`` is False.
        """
        try:
            tips_by = {str(k): float(v) for k, v in truth["spinous_y_m"].items()}
            gaps_by = {str(g["name"]): float(g["y_m"]) for g in truth["gaps"]}
            x_by = {str(k): float(v) for k, v in truth.get("spinous_x_m", {}).items()}
            depth_by = {str(k): float(v) for k, v in truth.get("spinous_depth_m", {}).items()}
        except (KeyError, TypeError, ValueError) as exc:
            raise LevelLabelError(f"ground truth lacks spinous_y_m or gaps ({type(exc).__name__}: {exc})") from exc
        missing = [lv for lv in (*VERTEBRAE, "T12") if lv not in tips_by]
        gap_names = [f"{up}-{lo}" for lo, up in zip(VERTEBRAE, (*VERTEBRAE[1:], "T12"), strict=True)]
        missing += [g for g in gap_names if g not in gaps_by]
        if missing:
            raise LevelLabelError(f"ground truth has no {', '.join(missing)}")
        tips = tuple(tips_by[lv] for lv in VERTEBRAE)
        gap_mid = tuple(gaps_by[g] for g in gap_names)
        if any(b <= a for a, b in itertools.pairwise(tips)):
            raise LevelLabelError(f"spinous tips are not increasing along the spine: {tips}")
        halves = truth.get("spinous_half_length_m")
        extents: list[tuple[float, float]] = []
        for k, level in enumerate(VERTEBRAE):
            lo_gap = gap_mid[k - 1] if k > 0 else -np.inf
            hi_gap = gap_mid[k]
            if halves is not None:
                half = float(halves[level])
                lo, hi = tips[k] - half, tips[k] + half
            else:
                below = tips[k] - tips[k - 1] if k > 0 else tips[1] - tips[0]
                above = (tips[k + 1] if k + 1 < len(tips) else tips_by["T12"]) - tips[k]
                lo = tips[k] - 0.5 * _DEFAULT_VERTEBRA_FRACTION * below
                hi = tips[k] + 0.5 * _DEFAULT_VERTEBRA_FRACTION * above
            extents.append((max(lo, lo_gap) if k > 0 else -np.inf, min(hi, hi_gap)))
        return cls(
            tips_m=tips, extents_m=tuple(extents), gap_mid_m=gap_mid,
            spinous_x_m=tuple(x_by.get(lv, 0.0) for lv in VERTEBRAE),
            spinous_depth_m=tuple(depth_by.get(lv, float("nan")) for lv in VERTEBRAE),
            exact=halves is not None,
        )

    def level_segment_m(self, level: str) -> tuple[float, float]:
        """Where ``level`` is counted: between the midpoints of the gaps below and above it."""
        k = VERTEBRAE.index(level)
        return (self.gap_mid_m[k - 1] if k > 0 else -np.inf), self.gap_mid_m[k]


def class_labels(truth: TruthLevels, positions_m: ArrayLike) -> IntArray:
    """The true class (index into ``CLASSES``) at each position along the spine (patient y, m)."""
    y = np.asarray(positions_m, dtype=np.float64)
    if not np.all(np.isfinite(y)):
        raise LevelLabelError("positions must be finite")
    labels = np.full(y.shape, 0, dtype=np.int64)
    for k in range(len(VERTEBRAE)):
        lo, hi = truth.extents_m[k]
        labels[y > lo] = 2 * k  # inside or above vertebra k
        labels[y > hi] = 2 * k + 1  # in the gap above it (or beyond, for L1)
    return labels


@dataclass(frozen=True)
class LevelSegment:
    """One counted level along the spine: where it is counted and where its vertebra is."""

    level: str
    start_m: float
    end_m: float
    position_m: float
    """The vertebra's estimated position along the spine (patient y, m)."""

    @property
    def length_m(self) -> float:
        return self.end_m - self.start_m


def runs(values: ArrayLike) -> list[tuple[int, int, int]]:
    """Maximal runs of equal values as (value, first index, last index + 1)."""
    v = np.asarray(values)
    if v.size == 0:
        return []
    change = np.flatnonzero(np.diff(v)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [v.size]])
    return [(int(v[s]), int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


def level_index_sequence(classes: ArrayLike) -> IntArray:
    """Per position, the vertebra (index into ``VERTEBRAE``) whose level segment it lies in.

    Vertebra classes map to themselves; a run of the gap above vertebra ``k`` is split at its
    middle between ``k`` and ``k + 1`` (the gap midpoint, as in the truth); ``T12-L1`` stays L1's
    up to its middle and is above the counted levels (index ``len(VERTEBRAE)``) after it. A gap
    run cut off by the end (or start) of the sweep has no middle of its own: it is split half the
    median length of the whole gap runs from its known end (its own middle when there are none).
    """
    c = np.asarray(classes, dtype=np.int64)
    if c.size and (c.min() < 0 or c.max() >= NUM_CLASSES):
        raise LevelLabelError(f"class indices must be in 0..{NUM_CLASSES - 1}, got {c.min()}..{c.max()}")
    out = c // 2
    all_runs = runs(c)
    whole = [e - s for v, s, e in all_runs if v % 2 == 1 and s > 0 and e < c.size]
    half_gap = int(np.median(whole)) // 2 if whole else None
    for value, start, end in all_runs:
        if value % 2 == 0:
            continue
        length = end - start
        if end == c.size and start > 0 and half_gap is not None:
            mid = start + min(half_gap, length)
        elif start == 0 and end < c.size and half_gap is not None:
            mid = max(end - half_gap, start)
        else:
            mid = start + (length + 1) // 2
        out[mid:end] = value // 2 + 1
    return out


def segments_from_classes(classes: ArrayLike, positions_m: ArrayLike) -> list[LevelSegment]:
    """Level segments of a per-position class sequence (equally spaced positions, increasing).

    Each maximal run of one level is a segment (a level may appear in several when the sequence
    is not monotone). Its vertebra position is the middle of the longest vertebra-class run inside
    it, or the segment's middle when the vertebra class never appears there. Segment ends are
    half a sample beyond the outer samples, so adjacent segments meet.
    """
    c = np.asarray(classes, dtype=np.int64)
    y = _check_positions(positions_m, c.size)
    if c.size == 0:
        return []
    half = 0.5 * (float(y[1] - y[0]) if y.size > 1 else 0.0)
    level_idx = level_index_sequence(c)
    out: list[LevelSegment] = []
    for k, start, end in runs(level_idx):
        if k >= len(VERTEBRAE):
            continue
        inside = [(e - s, s, e) for v, s, e in runs(c[start:end]) if v == 2 * k]
        if inside:
            _, s, e = max(inside)
            pos = 0.5 * (float(y[start + s]) + float(y[start + e - 1]))
        else:
            pos = 0.5 * (float(y[start]) + float(y[end - 1]))
        out.append(LevelSegment(VERTEBRAE[k], float(y[start]) - half, float(y[end - 1]) + half, pos))
    return out


def truth_segments(truth: TruthLevels, levels: Sequence[str] = SCORED_LEVELS) -> list[LevelSegment]:
    """The true level segments (between gap midpoints) with the spinous tips as positions."""
    out = []
    for level in levels:
        lo, hi = truth.level_segment_m(level)
        out.append(LevelSegment(level, lo, hi, truth.tips_m[VERTEBRAE.index(level)]))
    return out


def _check_positions(positions_m: ArrayLike, n: int) -> FloatArray:
    y = np.asarray(positions_m, dtype=np.float64)
    if y.shape != (n,):
        raise LevelLabelError(f"positions have shape {y.shape}, the classes {n} samples")
    if n > 1 and not np.all(np.diff(y) > 0):
        raise LevelLabelError("positions must increase strictly along the spine")
    return y
