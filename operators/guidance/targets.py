"""The guidance target: a vertebra (``L3``) or the gap between two (``L3-L4``), checked and found in the count.

The count (the fusion's final level estimate) gives each vertebra's position along the spine and
the probe tip's point in the patient frame above it.  A vertebra's target is its spinous process; a
gap's the midpoint of its two vertebrae's.  The facet joint swept afterwards is the gap's joint, or
for a vertebra the joint below it (``L3`` -> ``L3-L4``; ``S1`` -> ``L5-S1``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

VERTEBRAE: tuple[str, ...] = ("S1", "L5", "L4", "L3", "L2", "L1")
"""Caudal to cranial: the levels the guidance can go to (seed: the lumbar spine from the sacrum)."""
JOINTS: tuple[str, ...] = ("L5-S1", "L4-L5", "L3-L4", "L2-L3", "L1-L2")
_NAME = re.compile(r"^(?:[CTLS]\d{1,2})(?:-(?:[CTLS]\d{1,2}))?$")


class TargetError(ValueError):
    """A target that cannot be guided to: its reason goes on the status key and into the summary."""


@dataclass(frozen=True)
class Target:
    name: str  # normalised: "L3" or "L3-L4" (cranial first)
    kind: str  # "vertebra" or "gap"
    vertebrae: tuple[str, ...]  # the one vertebra, or (cranial, caudal)
    joint: str  # the facet joint swept afterwards

    @property
    def upper(self) -> str:
        """The cranial vertebra of the joint (whose spinous tip the joint's reference offset is from)."""
        return self.joint.split("-")[0]


def parse_target(text: str) -> Target:
    """``L3``, ``l3``, ``L3-L4`` or ``L4-L3`` as a Target; TargetError naming what is wrong."""
    name = str(text).strip().upper().replace(" ", "")
    if not _NAME.match(name):
        raise TargetError(f"target {text!r}: not a vertebra (e.g. L3) or a gap between two (e.g. L3-L4)")
    parts = name.split("-")
    outside = [p for p in parts if p not in VERTEBRAE]
    if outside:
        raise TargetError(f"target {text!r}: {', '.join(outside)} is outside L1-S1 (the levels this guidance counts: "
                          f"{', '.join(VERTEBRAE)})")
    if len(parts) == 1:
        v = parts[0]
        below = "L5-S1" if v in ("S1", "L5") else f"{v}-{VERTEBRAE[VERTEBRAE.index(v) - 1]}"
        return Target(v, "vertebra", (v,), below)
    a, b = sorted(parts, key=VERTEBRAE.index, reverse=True)  # cranial first
    if VERTEBRAE.index(a) - VERTEBRAE.index(b) != 1:
        raise TargetError(f"target {text!r}: {a} and {b} are not neighbours, so there is no gap between them")
    return Target(f"{a}-{b}", "gap", (a, b), f"{a}-{b}")


@dataclass(frozen=True)
class CountedLevels:
    """What the guidance needs of the fusion's final level estimate (a ``LevelEstimate`` or its dict)."""

    levels: tuple[str, ...]
    position_m: tuple[float, ...]
    points_m: tuple[tuple[float, float, float], ...]

    @staticmethod
    def from_estimate(est: Any) -> CountedLevels:
        pts = tuple((float(p.x), float(p.y), float(p.z)) for p in est.points)
        return CountedLevels(tuple(str(v) for v in est.levels), tuple(float(v) for v in est.position_m), pts)

    def point_of(self, level: str) -> np.ndarray:
        return np.asarray(self.points_m[self.levels.index(level)], dtype=np.float64)


def locate(target: Target, count: CountedLevels) -> np.ndarray:
    """The target's point in the patient frame (x across, y along the spine, z the skin) from the count;
    TargetError when the count did not find a vertebra it needs."""
    missing = [v for v in target.vertebrae if v not in count.levels]
    if missing:
        found = ", ".join(count.levels) if count.levels else "no level at all"
        raise TargetError(f"target {target.name}: the count did not find {', '.join(missing)} (it found {found})")
    points = [count.point_of(v) for v in target.vertebrae]
    return np.asarray(np.mean(points, axis=0), dtype=np.float64)
