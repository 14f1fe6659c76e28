"""Position-prior trivial baselines of the level evaluation, and sweeps cut short (``sonoflow evaluate spine``).

On the rig's protocol sweeps the levels sit at nearly the same places relative to the sweep: it
starts within 15 mm of S1 (``simrig.sweep.SweepConfig.for_patient``), ends 0.3-0.95 spacings past
the middle of the T12-L1 gap (``simrig.sweep.subject_sweep_span_m``; a fixed 10 mm before revision
38e4ad3), and the spacing of the vertebrae follows the subject's height. A method can then score
by knowing where along the sweep it is, not by reading the signals. Baselines that read nothing
but the sweep's span, fitted on the training subjects:

- :meth:`PositionPrior.from_start`: each level at the training population's mean offset from the
  sweep start (the mean S1 offset plus the mean vertebra spacings), no learning;
- :meth:`PositionPrior.stretched`: the population's mean layout as fractions of the sweep's length,
  stretched between its start and its end;
- (in ``evaluate``) an MS-TCN trained on a zero channel of the sweep's length
  (``sonoflow train tcn --modes blank``): what a network gets from the position alone.

:func:`crop` cuts a sweep's signals to start (or end, or both) a seeded random 0-40 mm later
(earlier), so a reader sees whether a method depends on where the sweep starts and ends.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from operators.levels.force import normalise
from operators.levels.labels import VERTEBRAE, LevelSegment, TruthLevels
from operators.levels.signals import SpatialSignals

CROP_MAX_M = 0.040
CROP_SEED = 6310
"""Seeds the crop of every scan with its subject and sweep name (same scan, same crop)."""
PRIOR_START = "Position prior: start + mean spacing"
PRIOR_STRETCHED = "Position prior: start and end"
BLANK_TCN = "TCN position only (zero input)"
NO_SIGNAL = "none"
"""The signals column of the rows that read no signal."""


class PriorError(ValueError):
    """Training spans or a crop the position baselines cannot use; says which and why."""


def layout_segments(tips_m: Sequence[float], gaps_m: Sequence[float],
                    span_m: tuple[float, float]) -> list[LevelSegment]:
    """Level segments of a layout (tips and gap midpoints above each vertebra, ``VERTEBRAE`` order)
    clipped to the sweep: S1 from the start, each level between the gap midpoints around it."""
    if len(tips_m) != len(VERTEBRAE) or len(gaps_m) != len(VERTEBRAE):
        raise PriorError(f"a layout needs {len(VERTEBRAE)} tips and gaps, got {len(tips_m)} and {len(gaps_m)}")
    out = []
    for k, level in enumerate(VERTEBRAE):
        lo = span_m[0] if k == 0 else max(float(gaps_m[k - 1]), span_m[0])
        hi = min(float(gaps_m[k]), span_m[1])
        if hi > lo:
            out.append(LevelSegment(level, lo, hi, float(tips_m[k])))
    return out


@dataclass(frozen=True)
class PositionPrior:
    """The training population's level layout relative to its sweeps (``VERTEBRAE`` order, m)."""

    tip_offset_m: tuple[float, ...]
    """Mean (spinous tip - sweep start)."""
    gap_offset_m: tuple[float, ...]
    """Mean (middle of the gap above the vertebra - sweep start); the last is T12-L1."""
    tip_fraction: tuple[float, ...]
    """Mean (tip - start) / (end - start)."""
    gap_fraction: tuple[float, ...]
    sweeps: int
    start_from_s1_m: tuple[float, float]
    """Mean and std of (sweep start - S1 tip)."""
    end_from_top_gap_m: tuple[float, float]
    """Mean and std of (sweep end - middle of the T12-L1 gap)."""

    @property
    def spacing_m(self) -> tuple[float, ...]:
        """Mean tip-to-tip spacing, S1-L5 .. L2-L1."""
        return tuple(float(b - a) for a, b in zip(self.tip_offset_m[:-1], self.tip_offset_m[1:], strict=True))

    def from_start(self, span_m: tuple[float, float]) -> list[LevelSegment]:
        """Rule (b): every level at its mean offset from the sweep's start."""
        y0 = span_m[0]
        return layout_segments([y0 + t for t in self.tip_offset_m], [y0 + g for g in self.gap_offset_m], span_m)

    def stretched(self, span_m: tuple[float, float]) -> list[LevelSegment]:
        """The mean layout as fractions of the sweep, stretched between its start and end."""
        y0, length = span_m[0], span_m[1] - span_m[0]
        return layout_segments([y0 + f * length for f in self.tip_fraction],
                               [y0 + f * length for f in self.gap_fraction], span_m)

    def to_dict(self) -> dict[str, object]:
        mm = lambda v: [round(1e3 * x, 2) for x in v]  # noqa: E731
        return {"sweeps": self.sweeps, "tip_offset_mm": mm(self.tip_offset_m), "gap_offset_mm": mm(self.gap_offset_m),
                "spacing_mm": mm(self.spacing_m), "tip_fraction": [round(x, 4) for x in self.tip_fraction],
                "start_from_s1_mm": mm(self.start_from_s1_m), "end_from_top_gap_mm": mm(self.end_from_top_gap_m)}


def fit_position_prior(samples: Iterable[tuple[TruthLevels, tuple[float, float]]]) -> PositionPrior:
    """The mean layout of the training sweeps, each given as (its subject's truth, its (start, end) m)."""
    tips, gaps, starts, ends = [], [], [], []
    for truth, (start, end) in samples:
        if not end > start:
            raise PriorError(f"a training sweep spans {start:.4f}..{end:.4f} m: it must have a length")
        tips.append(truth.tips_m)
        gaps.append(truth.gap_mid_m)
        starts.append(start)
        ends.append(end)
    if not tips:
        raise PriorError("no training sweeps to fit the position prior on")
    t, g = np.asarray(tips), np.asarray(gaps)
    s, e = np.asarray(starts)[:, None], np.asarray(ends)[:, None]
    ms = lambda v: (float(np.mean(v)), float(np.std(v)))  # noqa: E731
    return PositionPrior(
        tip_offset_m=tuple((t - s).mean(axis=0).tolist()), gap_offset_m=tuple((g - s).mean(axis=0).tolist()),
        tip_fraction=tuple(((t - s) / (e - s)).mean(axis=0).tolist()),
        gap_fraction=tuple(((g - s) / (e - s)).mean(axis=0).tolist()), sweeps=len(tips),
        start_from_s1_m=ms(s[:, 0] - t[:, 0]), end_from_top_gap_m=ms(e[:, 0] - g[:, -1]),
    )


def crop_offsets_m(subject: int, sweep: str, max_m: float = CROP_MAX_M) -> tuple[float, float]:
    """(start cut, end cut) for one scan, each uniform in 0..max_m, seeded by the subject and sweep."""
    rng = np.random.default_rng([CROP_SEED, int(subject), zlib.crc32(sweep.encode())])
    a, b = rng.uniform(0.0, max_m, size=2)
    return float(a), float(b)


def crop(signals: SpatialSignals, *, start_m: float = 0.0, end_m: float = 0.0,
         renormalise: Sequence[str] = ("force",)) -> SpatialSignals:
    """The signals without their first ``start_m`` and last ``end_m`` (to the grid), the channels in
    ``renormalise`` min-max normalised again over what is left (as a sweep that ran only there)."""
    if start_m < 0 or end_m < 0:
        raise PriorError(f"crop lengths must be >= 0, got start {start_m} m, end {end_m} m")
    n = signals.size
    a, b = round(start_m / signals.spacing_m), round(end_m / signals.spacing_m)
    if a + b > n - 2:
        raise PriorError(f"cutting {a} + {b} grid points leaves fewer than 2 of the sweep's {n}")
    keep = slice(a, n - b)
    channels = {k: (normalise(v[keep]) if k in renormalise else np.array(v[keep])) for k, v in signals.channels.items()}
    return SpatialSignals(signals.spacing_m, signals.start_index + a, channels, np.array(signals.points_m[keep]))
