"""The seed's level-counting metrics (ch. 6.3.2, Table 6.4).

A level is *correctly classified* when a predicted segment of that level overlaps the true one
with IoU > 0.5 (the seed follows [55]); the *distance* is between the estimated and the true
vertebra position (the spinous tip), in mm, for the predicted segment that overlaps best.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from operators.levels.labels import SCORED_LEVELS, LevelSegment, TruthLevels, truth_segments

IOU_THRESHOLD = 0.5


def interval_iou(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Intersection over union of two intervals (0 when they do not touch)."""
    inter = min(a[1], b[1]) - max(a[0], b[0])
    union = max(a[1], b[1]) - min(a[0], b[0])
    if inter <= 0.0 or union <= 0.0:
        return 0.0
    return inter / union


@dataclass(frozen=True)
class LevelResult:
    level: str
    iou: float
    """Best IoU of a predicted segment of this level with the true one (0: never predicted)."""
    distance_mm: float
    """|estimated - true vertebra position| of that best segment; NaN when not predicted."""
    correct: bool


@dataclass(frozen=True)
class LevelScore:
    results: tuple[LevelResult, ...]

    @property
    def fraction_correct(self) -> float:
        return sum(r.correct for r in self.results) / len(self.results) if self.results else math.nan

    @property
    def all_correct(self) -> bool:
        return bool(self.results) and all(r.correct for r in self.results)

    @property
    def mean_distance_mm(self) -> float:
        """Mean distance over the levels that were predicted at all (NaN if none)."""
        found = [r.distance_mm for r in self.results if not math.isnan(r.distance_mm)]
        return sum(found) / len(found) if found else math.nan

    @property
    def missing(self) -> int:
        return sum(math.isnan(r.distance_mm) for r in self.results)


def score_levels(
    predicted: Sequence[LevelSegment],
    truth: TruthLevels,
    *,
    levels: Sequence[str] = SCORED_LEVELS,
    sweep_m: tuple[float, float] | None = None,
    iou_threshold: float = IOU_THRESHOLD,
) -> LevelScore:
    """Score predicted level segments against the truth, level by level.

    ``sweep_m`` clips the true segments to the swept span (a level only partly swept is scored on
    the part the probe saw).
    """
    results = []
    for true in truth_segments(truth, levels):
        lo, hi = true.start_m, true.end_m
        if sweep_m is not None:
            lo, hi = max(lo, sweep_m[0]), min(hi, sweep_m[1])
        best_iou, best_distance = 0.0, math.nan
        for seg in predicted:
            if seg.level != true.level:
                continue
            iou = interval_iou((seg.start_m, seg.end_m), (lo, hi))
            distance = abs(seg.position_m - true.position_m) * 1e3
            if iou > best_iou or (math.isnan(best_distance) and iou == best_iou):
                best_iou, best_distance = iou, distance
        results.append(LevelResult(true.level, best_iou, best_distance, best_iou > iou_threshold))
    return LevelScore(tuple(results))
