"""Level counting on held-out subjects, seed Tables 6.2-6.4 and Figs. 6.9/6.11 (``sonoflow evaluate spine``).

The test split of a cohort (no subject of it seen by the classifier or the TCN), the sweep the
seed tested on (``protocol``: 10 N below BMI 23 else 15 N, 20 mm/s; a subject without one falls
back to its other sweeps), subjects grouped by height (< 163, 163-183, > 183 cm, ch. 6.3.2).

Rows of the level table, every one scored by ``metrics.score_levels`` (IoU > 0.5, distance to the
true spinous tip) over L5..L1:

- CPD (the seed's peak detector) on image, force and fusion, the seed's 0.3 Hz low-pass;
- CPD at 1 Hz (ablation: at 20 mm/s the ~0.5 Hz vertebra rhythm is attenuated by 0.3 Hz);
- TCN on each mode a ``--tcn`` weights file was trained for;
- trivial baselines: the band-pass force peak counter (0.2-1.2 Hz, peaks >= 0.5 at least 15 mm
  apart, each peak from the start one level; ``benchmarks/bench_rig_baselines.py`` (b)) and the blind
  shadow-box rule (fraction of black pixels in a 3 x 7 mm box at the image centre at one depth,
  depth and threshold fitted on training subjects' frames), its 0/1 per frame taken as the image
  signal through the same filter and CPD;
- position baselines that read no signal (``evaluate_prior``): the training population's mean
  layout from the sweep start, the same stretched between start and end, and a TCN trained on a
  zero channel (``--tcn`` weights of mode blank);
- the TCNs, CPD 1 Hz and the position baselines again on the sweeps cut to start (end) a seeded
  random 0-40 mm later (earlier), and cut at both ends at once: a second table, whether a method
  depends on the sweep's ends.

Plus the classifier on the test frames (accuracy, confusion) beside the box rule and the majority
class, the 5-fold CV report when one is given, and the scans that fail with why (BMI, force swing,
coupling, frame accuracy; seed Fig. 6.9).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from operators.levels.cpd import cpd_levels
from operators.levels.dataset import WRENCH_HZ, DatasetError, SweepData, load_manifest, load_subject
from operators.levels.evaluate_prior import (
    BLANK_TCN,
    CROP_MAX_M,
    NO_SIGNAL,
    PRIOR_START,
    PRIOR_STRETCHED,
    PositionPrior,
    PriorError,
    crop,
    crop_offsets_m,
    fit_position_prior,
)
from operators.levels.force import normalise, process_force
from operators.levels.labels import (
    SCORED_LEVELS,
    SIGNAL_CHANNELS,
    VERTEBRAE,
    LevelSegment,
    TruthLevels,
    class_labels,
    segments_from_classes,
    truth_segments,
)
from operators.levels.metrics import LevelScore, score_levels
from operators.levels.signals import DEFAULT_SPACING_M, SpatialSignals, estimate_levels
from operators.levels.spatial import resample_along_spine
from operators.levels.train_tcn import BLANK

FloatArray = NDArray[np.float64]

HEIGHT_GROUPS: tuple[str, ...] = ("<163", "163-183", ">183")
OVERALL = "overall"
ABLATION_CUTOFF_HZ = 1.0
CROP_TAGS: tuple[str, ...] = tuple(f", {where} cut 0-{CROP_MAX_M * 1e3:.0f} mm"
                                   for where in ("start", "end", "both ends"))
"""Suffixes of the rows scored on the sweeps cut short (the second level table)."""
BAND_HZ = (0.2, 1.2)
PEAK_MIN_DISTANCE_M = 0.015
BLACK_LEVEL = 8
BOX_WIDTH_M = 0.003
BOX_DEPTH_M = 0.007
BLIND_DEPTHS_M: tuple[float, ...] = tuple(0.001 * d for d in range(4, 41))
SEED_ROWS = {  # seed Table 6.4, overall column: fraction of levels, distance mm
    ("CPD", "image"): (0.72, 9.74), ("CPD", "force"): (0.04, 32.09), ("CPD", "fusion"): (0.96, 2.39),
    ("TCN", "image"): (0.832, 6.05), ("TCN", "force"): (0.784, 8.43), ("TCN", "fusion"): (0.808, 6.52),
}


class EvaluationError(ValueError):
    """Inputs the evaluation cannot use (cohort, weights, options); says which and why."""


# --------------------------------------------------------------------------- grouping and tables


def height_group(height_m: float) -> str:
    """The seed's height group of a subject (< 163, 163-183, > 183 cm)."""
    if not math.isfinite(height_m) or height_m <= 0:
        raise EvaluationError(f"height {height_m} m is not a height")
    cm = height_m * 100.0
    return "<163" if cm < 163.0 else (">183" if cm > 183.0 else "163-183")


@dataclass(frozen=True)
class ScanScore:
    """One method on one scan."""

    subject: int
    sweep: str
    height_m: float
    bmi: float
    method: str
    mode: str
    score: LevelScore

    @property
    def group(self) -> str:
        return height_group(self.height_m)


def _summary(scans: Sequence[ScanScore]) -> dict[str, float]:
    levels = [r for s in scans for r in s.score.results]
    distances = [r.distance_mm for r in levels if not math.isnan(r.distance_mm)]
    return {
        "scans": len(scans), "levels": len(levels),
        "fraction_correct": sum(r.correct for r in levels) / len(levels) if levels else math.nan,
        "distance_mm": float(np.mean(distances)) if distances else math.nan,
        "distance_std_mm": float(np.std(distances)) if distances else math.nan,
        "missing": sum(math.isnan(r.distance_mm) for r in levels),
        "all_correct": sum(s.score.all_correct for s in scans) / len(scans) if scans else math.nan,
    }


def summary_rows(scans: Iterable[ScanScore]) -> list[dict[str, Any]]:
    """Per (method, mode), in first-seen order: the group and overall numbers of seed Table 6.4
    (fraction of levels right, mean distance of the levels predicted at all) and the fraction of
    scans with every level right."""
    items = list(scans)
    keys: list[tuple[str, str]] = []
    for s in items:
        if (s.method, s.mode) not in keys:
            keys.append((s.method, s.mode))
    rows = []
    for method, mode in keys:
        mine = [s for s in items if (s.method, s.mode) == (method, mode)]
        row: dict[str, Any] = {"method": method, "mode": mode}
        for group in (*HEIGHT_GROUPS, OVERALL):
            part = mine if group == OVERALL else [s for s in mine if s.group == group]
            row[group] = _summary(part)
        rows.append(row)
    return rows


def confusion_matrix(labels: NDArray[Any], predicted: NDArray[Any]) -> list[list[int]]:
    """[[TN, FP], [FN, TP]]: rows actual gap/vertebra, columns predicted."""
    y, p = np.asarray(labels).astype(np.int64), np.asarray(predicted).astype(np.int64)
    return [[int(np.sum((y == a) & (p == b))) for b in (0, 1)] for a in (0, 1)]


def frame_scores(labels: NDArray[Any], predicted: NDArray[Any]) -> dict[str, Any]:
    y, p = np.asarray(labels).astype(np.int64), np.asarray(predicted).astype(np.int64)
    if y.shape != p.shape:
        raise EvaluationError(f"{y.size} labels for {p.size} predictions")
    return {"frames": int(y.size), "accuracy": float(np.mean(y == p)) if y.size else math.nan,
            "confusion": confusion_matrix(y, p)}


# --------------------------------------------------------------------------- trivial baselines


def peak_counter_signals(sweep: SweepData, spacing_m: float = DEFAULT_SPACING_M) -> SpatialSignals:
    """Baseline (b)'s force: Fy band-passed 0.2-1.2 Hz (2nd order, zero phase), normalised, along the spine."""
    from scipy.signal import butter, sosfiltfilt

    fy = np.asarray(sweep.wrench_force_n[:, 1], dtype=np.float64)
    sos = butter(2, BAND_HZ, btype="bandpass", fs=float(WRENCH_HZ), output="sos")
    values = normalise(sosfiltfilt(sos, fy - fy.mean()))
    points = np.asarray(sweep.wrench_position_m, dtype=np.float64)
    idx, vals = resample_along_spine(points[:, 1], np.column_stack([values, points]), spacing_m)
    start = int(idx[0]) if idx.size else 0
    return SpatialSignals(spacing_m, start, {"force": vals[:, 0]}, vals[:, 1:])


def peak_counter_levels(signals: SpatialSignals) -> list[LevelSegment]:
    """Every peak >= 0.5 at least 15 mm apart, from the start, advances one level (no edge rule)."""
    distance = max(1, round(PEAK_MIN_DISTANCE_M / signals.spacing_m))
    _, segments = cpd_levels(signals.channels["force"], signals.positions_m, min_distance=distance, edge_samples=0)
    return segments


def blind_box_fractions(frames: NDArray[np.uint8], *, depth_m: float, aperture_m: float,
                        depths_m: Sequence[float] = BLIND_DEPTHS_M) -> FloatArray:
    """(frames, depths) black fraction in a 3 mm x 7 mm box at the centre column, per top depth."""
    if frames.ndim != 3:
        raise EvaluationError(f"frames must be (n, rows, cols), got {frames.shape}")
    _, rows, cols = frames.shape
    dz, dx = depth_m / rows, aperture_m / cols
    centre, half = cols // 2, max(1, round(0.5 * BOX_WIDTH_M / dx))
    strip = frames[:, :, max(centre - half, 0):min(centre + half + 1, cols)] <= BLACK_LEVEL
    out = np.zeros((frames.shape[0], len(depths_m)))
    for j, top in enumerate(depths_m):
        r0, r1 = max(round(top / dz), 0), min(round((top + BOX_DEPTH_M) / dz), rows)
        if r1 > r0:
            out[:, j] = strip[:, r0:r1].mean(axis=(1, 2))
    return out


@dataclass(frozen=True)
class BlindBox:
    depth_index: int
    threshold: float
    train_accuracy: float

    @property
    def depth_m(self) -> float:
        return BLIND_DEPTHS_M[self.depth_index]

    def classify(self, fractions: FloatArray) -> NDArray[np.int64]:
        return (fractions[:, self.depth_index] > self.threshold).astype(np.int64)


def fit_blind_box(fractions: FloatArray, labels: NDArray[Any]) -> BlindBox:
    """The top depth and threshold (vertebra when above) with the best training accuracy."""
    from operators.levels.train import best_threshold

    y = np.asarray(labels).astype(np.int64)
    if fractions.ndim != 2 or fractions.shape[0] != y.size or y.size == 0:
        raise EvaluationError(f"box fractions {fractions.shape} do not match {y.size} labels")
    fits = [best_threshold(fractions[:, j], y) for j in range(fractions.shape[1])]
    j = int(np.argmax([acc for _, acc in fits]))
    return BlindBox(j, fits[j][0], fits[j][1])


# --------------------------------------------------------------------------- one scan


@dataclass
class ScanInputs:
    """What the methods read of one test sweep."""

    subject: int
    sweep: str
    height_m: float
    bmi: float
    female: bool
    truth: TruthLevels
    data: SweepData
    probability: FloatArray
    box_labels: NDArray[np.int64]
    extras: dict[str, Any] = field(default_factory=dict)


def sweep_span_m(signals: SpatialSignals) -> tuple[float, float]:
    y = signals.positions_m
    return (float(y[0]), float(y[-1])) if y.size else (0.0, 0.0)


def swept_levels(truth: TruthLevels, span_m: tuple[float, float]) -> tuple[str, ...]:
    """The scored levels whose spinous tip the sweep passed (all of L5..L1 for a sweep past L1; the
    quick cohort's 80 mm sweeps end near L4, and a level never swept is not scored)."""
    return tuple(lv for lv in SCORED_LEVELS if span_m[0] <= truth.tips_m[VERTEBRAE.index(lv)] <= span_m[1])


def blank_tcn_segments(model: Any, signals: SpatialSignals) -> list[LevelSegment]:
    """The position-only TCN's levels: its input is a zero channel as long as ``signals``."""
    from operators.levels.tcn import tcn_classes
    from operators.levels.train_tcn import mode_input

    return segments_from_classes(tcn_classes(model, mode_input(signals, BLANK)), signals.positions_m)


def score_scan(scan: ScanInputs, tcn_models: Sequence[tuple[Any, str]],
               prior: PositionPrior | None = None) -> tuple[list[ScanScore], dict[str, Any]]:
    """Every method on one scan; the scores and the signals/estimates for the figure."""
    from operators.levels.train_tcn import sweep_signals_of

    scores: list[ScanScore] = []
    plot: dict[str, Any] = {"truth": scan.truth, "estimates": {}}

    seed_signals = sweep_signals_of(scan.data, scan.probability)
    levels = swept_levels(scan.truth, sweep_span_m(seed_signals))

    def add(method: str, mode: str, segments: list[LevelSegment], signals: SpatialSignals,
            scored: tuple[str, ...] = levels) -> None:
        score = score_levels(segments, scan.truth, levels=scored, sweep_m=sweep_span_m(signals))
        scores.append(ScanScore(scan.subject, scan.sweep, scan.height_m, scan.bmi, method, mode, score))
        plot["estimates"][(method, mode)] = segments

    def signal_free(suffix: str, signals: SpatialSignals, scored: tuple[str, ...]) -> None:
        """The rows that read no signal: the blank TCN and the position priors."""
        for model, mode in tcn_models:
            if mode == BLANK:
                add(BLANK_TCN + suffix, NO_SIGNAL, blank_tcn_segments(model, signals), signals, scored)
        if prior is not None:
            span = sweep_span_m(signals)
            add(PRIOR_START + suffix, NO_SIGNAL, prior.from_start(span), signals, scored)
            add(PRIOR_STRETCHED + suffix, NO_SIGNAL, prior.stretched(span), signals, scored)

    plot["signals"] = seed_signals
    for mode in ("image", "force", "fusion"):
        add("CPD", mode, estimate_levels(seed_signals, method="cpd", mode=mode).segments, seed_signals)
    fast = sweep_signals_of(scan.data, scan.probability, smooth_cutoff_hz=ABLATION_CUTOFF_HZ)
    for mode in ("image", "force", "fusion"):
        add(f"CPD {ABLATION_CUTOFF_HZ:g} Hz", mode, estimate_levels(fast, method="cpd", mode=mode).segments, fast)
    for model, mode in tcn_models:
        if mode != BLANK:
            add("TCN", mode, estimate_levels(seed_signals, method="tcn", mode=mode, model=model).segments,
                seed_signals)
    band = peak_counter_signals(scan.data)
    add("Band-pass peak counter", "force", peak_counter_levels(band), band)
    box = sweep_signals_of(scan.data, scan.box_labels.astype(np.float64))
    add("Blind box rule", "image", estimate_levels(box, method="cpd", mode="image").segments, box)
    add("Blind box rule + force", "fusion", estimate_levels(box, method="cpd", mode="fusion").segments, box)
    box_fast = sweep_signals_of(scan.data, scan.box_labels.astype(np.float64), smooth_cutoff_hz=ABLATION_CUTOFF_HZ)
    for mode in ("image", "fusion"):
        add(f"Blind box rule {ABLATION_CUTOFF_HZ:g} Hz" + (" + force" if mode == "fusion" else ""), mode,
            estimate_levels(box_fast, method="cpd", mode=mode).segments, box_fast)
    signal_free("", seed_signals, levels)
    cut_start, cut_end = crop_offsets_m(scan.subject, scan.sweep)
    plot["crop_m"] = (cut_start, cut_end)
    for suffix, (a, b) in zip(CROP_TAGS, ((cut_start, 0.0), (0.0, cut_end), (cut_start, cut_end)), strict=True):
        cut, cut_fast = crop(seed_signals, start_m=a, end_m=b), crop(fast, start_m=a, end_m=b)
        scored = swept_levels(scan.truth, sweep_span_m(cut))
        for mode in ("image", "force", "fusion"):
            add(f"CPD {ABLATION_CUTOFF_HZ:g} Hz{suffix}", mode,
                estimate_levels(cut_fast, method="cpd", mode=mode).segments, cut_fast, scored)
        for model, mode in tcn_models:
            if mode != BLANK:
                add(f"TCN{suffix}", mode, estimate_levels(cut, method="tcn", mode=mode, model=model).segments,
                    cut, scored)
        signal_free(suffix, cut, scored)
    plot["classes_true"] = class_labels(scan.truth, seed_signals.positions_m)
    return scores, plot


def scan_conditions(scan: ScanInputs) -> dict[str, Any]:
    """What may explain a failure (seed Fig. 6.9): BMI, force swing, coupling, frame accuracy."""
    d = scan.data
    moving = (d.wrench_stamp_ns >= int(d.info.get("move_start_ns", 0)))
    fy = process_force(d.wrench_force_n[:, 1], float(WRENCH_HZ), zero_phase=True)
    fy_fast = process_force(d.wrench_force_n[:, 1], float(WRENCH_HZ), zero_phase=True,
                            smooth_cutoff_hz=ABLATION_CUTOFF_HZ)
    pred = (scan.probability >= 0.5).astype(np.int64)
    coupled = np.asarray(d.frame_coupled, dtype=np.float64)
    return {
        "subject": scan.subject, "sweep": scan.sweep, "height_cm": round(scan.height_m * 100, 1),
        "bmi": round(scan.bmi, 1), "female": scan.female, "force_n": d.info.get("force_n"),
        "force_swing_n": float(np.ptp(fy[moving])) if moving.any() else math.nan,
        "force_swing_1hz_n": float(np.ptp(fy_fast[moving])) if moving.any() else math.nan,
        "coupled_mean": float(coupled.mean()) if coupled.size else math.nan,
        "poorly_coupled_frames": float(np.mean(coupled < 0.8)) if coupled.size else math.nan,
        "frame_accuracy": float(np.mean(pred == d.frame_label)) if pred.size else math.nan,
    }


def failure_reasons(cond: dict[str, Any], swing_median_n: float) -> list[str]:
    """Plain words for what is unusual about a scan (thresholds relative to the test set)."""
    reasons = []
    if cond["bmi"] >= 30:
        reasons.append(f"high BMI {cond['bmi']:.1f}")
    if math.isfinite(swing_median_n) and cond["force_swing_n"] < 0.5 * swing_median_n:
        reasons.append(f"weak force peaks (swing {cond['force_swing_n']:.2f} N, half the median "
                       f"{swing_median_n:.2f} N)")
    if cond["poorly_coupled_frames"] > 0.1:
        reasons.append(f"poor coupling ({cond['poorly_coupled_frames']:.0%} of frames under 80 % contact)")
    if cond["frame_accuracy"] < 0.8:
        reasons.append(f"classifier frame accuracy {cond['frame_accuracy']:.2f}")
    return reasons or ["none of BMI, force swing, coupling, frame accuracy stands out"]


# --------------------------------------------------------------------------- writing


def _fmt(x: float, digits: int = 2) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def level_table_markdown(rows: Sequence[dict[str, Any]]) -> list[str]:
    groups = (*HEIGHT_GROUPS, OVERALL)
    head = ("| method | signals | " + " | ".join(f"levels {g}" for g in groups) + " | "
            + " | ".join(f"mm {g}" for g in groups) + " | scans all right | scans | seed overall |")
    lines = [head, "|" + "---|" * (2 + 2 * len(groups) + 3)]
    for r in rows:
        seed = SEED_ROWS.get((r["method"], r["mode"]))
        seed_text = f"{seed[0]:.2f}, {seed[1]:.1f} mm" if seed else ""
        cells = [f"{_fmt(r[g]['fraction_correct'])} ({r[g]['scans']})" for g in groups]
        dist = [f"{_fmt(r[g]['distance_mm'], 1)} ({_fmt(r[g]['distance_std_mm'], 1)})" for g in groups]
        o = r[OVERALL]
        lines.append(f"| {r['method']} | {r['mode']} | " + " | ".join(cells) + " | " + " | ".join(dist)
                     + f" | {_fmt(o['all_correct'])} | {o['scans']} | {seed_text} |")
    return lines


def write_csvs(out: Path, rows: Sequence[dict[str, Any]], scans: Sequence[ScanScore]) -> None:
    with (out / "levels_table.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "mode", "group", "scans", "levels", "fraction_correct", "distance_mm",
                    "distance_std_mm", "missing", "all_correct"])
        for r in rows:
            for g in (*HEIGHT_GROUPS, OVERALL):
                s = r[g]
                w.writerow([r["method"], r["mode"], g, s["scans"], s["levels"], s["fraction_correct"],
                            s["distance_mm"], s["distance_std_mm"], s["missing"], s["all_correct"]])
    with (out / "levels_per_scan.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["subject", "sweep", "height_cm", "bmi", "group", "method", "mode", "level", "iou",
                    "distance_mm", "correct"])
        for s in scans:
            for lr in s.score.results:
                w.writerow([s.subject, s.sweep, round(s.height_m * 100, 1), round(s.bmi, 2), s.group, s.method,
                            s.mode, lr.level, round(lr.iou, 4), lr.distance_mm, int(lr.correct)])


def _segments_steps(segments: Sequence[LevelSegment], y_m: FloatArray) -> FloatArray:
    out = np.full(y_m.shape, np.nan)
    for seg in segments:
        out[(y_m >= seg.start_m) & (y_m < seg.end_m)] = VERTEBRAE.index(seg.level)
    return out


def write_figure(path: Path, title: str, plot: dict[str, Any]) -> None:
    """Seed Fig. 6.11 for one scan: per mode the signal, CPD and TCN levels (red) and the truth (black)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    signals: SpatialSignals = plot["signals"]
    y = signals.positions_m
    y_mm = y * 1e3
    truth = _segments_steps(truth_segments(plot["truth"], VERTEBRAE), y)
    methods = [m for m in ("CPD", "TCN") if any(k[0] == m for k in plot["estimates"])]
    fig, axes = plt.subplots(3, len(methods), figsize=(5.5 * len(methods), 7), sharex=True, squeeze=False)
    for i, mode in enumerate(("force", "image", "fusion")):
        channel = normalise(np.sum([signals.channels[c] for c in SIGNAL_CHANNELS[mode]], axis=0))
        for j, method in enumerate(methods):
            ax = axes[i, j]
            ax.plot(y_mm, channel * 5.0, color="0.6", lw=1, label=f"{mode} signal (x5)")
            ax.plot(y_mm, truth, color="k", lw=1.5, label="true level")
            segs = plot["estimates"].get((method, mode))
            if segs is not None:
                ax.plot(y_mm, _segments_steps(segs, y), color="r", lw=1.5, label="predicted")
            ax.set_yticks(range(len(VERTEBRAE)), VERTEBRAE)
            ax.set_title(f"{method} {mode}", fontsize=9)
            if i == 2:
                ax.set_xlabel("position along the spine (mm)")
            if i == 0 and j == 0:
                ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_degraded_frames(path: Path, picks: Sequence[tuple[str, NDArray[np.uint8]]]) -> None:
    """A strip of the test frames worst for coupling / shadowing, captioned (seed Fig. 6.9)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not picks:
        return
    fig, axes = plt.subplots(1, len(picks), figsize=(2.6 * len(picks), 3.0), squeeze=False)
    for ax, (caption, frame) in zip(axes[0], picks, strict=True):
        ax.imshow(frame, cmap="gray", vmin=0, vmax=255)
        ax.set_title(caption, fontsize=7)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# --------------------------------------------------------------------------- the command


def _pick_sweeps(names: Sequence[str], prefixes: Sequence[str] | None) -> list[str]:
    if not prefixes:
        return list(names)
    chosen = [n for n in names if n.startswith(tuple(prefixes))]
    return chosen or list(names)


def _training_fits(root: Path, entries: Sequence[dict[str, Any]], box_entries: int | None, depth_m: float,
                   sweep_prefixes: Sequence[str] | None) -> tuple[BlindBox, PositionPrior]:
    """The blind box rule (on every sweep of the first ``box_entries`` training subjects, all when
    None) and the position prior (on the sweeps the test scores, with their spans on the grid the
    methods read: force and frames aligned, as ``score_scan`` has them); each subject read once."""
    from operators.levels.train_tcn import sweep_signals_of

    fractions, labels = [], []
    samples = []
    for k, e in enumerate(entries):
        subject = load_subject(root / e["file"])
        if box_entries is None or k < box_entries:
            for sweep in subject.sweeps.values():
                fractions.append(blind_box_fractions(sweep.frames, depth_m=depth_m,
                                                     aperture_m=float(sweep.info["probe"]["aperture_m"])))
                labels.append(sweep.frame_label)
        truth = TruthLevels.from_ground_truth(subject.ground_truth)
        for name in _pick_sweeps(list(subject.sweeps), sweep_prefixes):
            sweep = subject.sweeps[name]
            signals = sweep_signals_of(sweep, np.zeros(len(sweep.frame_stamp_ns)))
            if signals.size > 1:
                samples.append((truth, sweep_span_m(signals)))
    return fit_blind_box(np.concatenate(fractions), np.concatenate(labels)), fit_position_prior(samples)


def _cv_reports(paths: Sequence[Path]) -> list[dict[str, Any]]:
    out = []
    for p in paths:
        try:
            report = json.loads(Path(p).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise EvaluationError(f"{p}: not a readable cross-validation report ({exc})") from exc
        if "folds" not in report or "accuracy_mean" not in report:
            raise EvaluationError(f"{p}: not a `sonoflow train classifier --folds` report (no folds/accuracy_mean)")
        out.append(report)
    return out


def evaluate(root: Path, classifier_path: Path, out: Path, *, tcn_paths: Sequence[Path] = (),
             sweep_prefixes: Sequence[str] | None = ("protocol",), max_subjects: int | None = None,
             box_subjects: int | None = None, figures: int = 3, cv_paths: Sequence[Path] = (),
             threads: int = 1, progress: Any = None) -> dict[str, Any]:
    """The whole evaluation: writes ``out/evaluation.md``, CSVs, JSON and PNGs; returns the JSON."""
    import torch

    from operators.levels.classifier import load_classifier, predict
    from operators.levels.tcn import load_tcn
    from sonoflow.procfs import cpu_model

    say = progress or (lambda _: None)
    start = time.perf_counter()
    torch.set_num_threads(threads)
    manifest = load_manifest(root)
    depth_m = float(manifest["settings"]["depth_m"])
    test = [e for e in manifest["subjects"] if e["split"] == "test"]
    train = [e for e in manifest["subjects"] if e["split"] == "train"]
    if not test:
        raise EvaluationError(f"{root}: the manifest has no test subjects")
    if max_subjects is not None:
        test = test[:max_subjects]
    classifier, cmeta = load_classifier(classifier_path)
    size = int(cmeta["input_size"])
    seen = set(cmeta.get("data", {}).get("train_subjects", [])) | set(cmeta.get("data", {}).get("val_subjects", []))
    tcns = []
    for tcn_path in tcn_paths:
        model, meta = load_tcn(tcn_path)
        seen |= set(meta.get("data", {}).get("train_subjects", [])) | set(meta.get("data", {}).get("val_subjects", []))
        tcns.append((model, str(meta["signals"]), str(tcn_path)))
    leaked = sorted(seen & {int(e["seed"]) for e in test})
    if leaked:
        raise EvaluationError(f"test subjects {leaked} were seen in training by the classifier or a TCN")
    box, prior = _training_fits(root, train, box_subjects or None, depth_m, sweep_prefixes)
    say(f"blind box: top {box.depth_m * 1e3:.0f} mm, threshold {box.threshold:.3f}, training accuracy "
        f"{box.train_accuracy:.3f}")
    say(f"position prior on {prior.sweeps} training sweeps: start {prior.start_from_s1_m[0] * 1e3:+.1f} "
        f"(std {prior.start_from_s1_m[1] * 1e3:.1f}) mm from S1, end {prior.end_from_top_gap_m[0] * 1e3:+.1f} "
        f"(std {prior.end_from_top_gap_m[1] * 1e3:.1f}) mm from the T12-L1 gap, spacing "
        + ", ".join(f"{d * 1e3:.1f}" for d in prior.spacing_m) + " mm")
    out.mkdir(parents=True, exist_ok=True)
    scans: list[ScanScore] = []
    conditions: list[dict[str, Any]] = []
    frame_labels, frame_pred, box_pred = [], [], []
    degraded: list[tuple[float, str, NDArray[np.uint8]]] = []
    figure_files: list[str] = []
    for k, entry in enumerate(test):
        subject = load_subject(root / entry["file"])
        truth = TruthLevels.from_ground_truth(subject.ground_truth)
        for name in _pick_sweeps(list(subject.sweeps), sweep_prefixes):
            sweep = subject.sweeps[name]
            p = predict(classifier, sweep.frames, size=size)
            fractions = blind_box_fractions(sweep.frames, depth_m=depth_m,
                                            aperture_m=float(sweep.info["probe"]["aperture_m"]))
            scan = ScanInputs(int(entry["seed"]), name, float(entry["height_m"]), float(entry["bmi"]),
                              bool(entry["female"]), truth, sweep, p, box.classify(fractions))
            frame_labels.append(sweep.frame_label)
            frame_pred.append((p >= 0.5).astype(np.int64))
            box_pred.append(scan.box_labels)
            got, plot = score_scan(scan, [(m, mode) for m, mode, _ in tcns], prior)
            scans.extend(got)
            cond = scan_conditions(scan)
            cond["crop_start_mm"], cond["crop_end_mm"] = (round(v * 1e3, 1) for v in plot["crop_m"])
            cond["results"] = {f"{s.method} {s.mode}": round(s.score.fraction_correct, 2) for s in got}
            conditions.append(cond)
            worst = int(np.argmin(sweep.frame_coupled))
            degraded.append((float(sweep.frame_coupled[worst]),
                             f"{entry['seed']} {name}\ncoupled {sweep.frame_coupled[worst]:.0%}, "
                             f"p={p[worst]:.2f}, true {'vert' if sweep.frame_label[worst] else 'gap'}",
                             sweep.frames[worst]))
            if len(figure_files) < figures:
                fig = out / f"levels_{entry['seed']}_{name}.png"
                write_figure(fig, f"subject {entry['seed']} ({'F' if entry['female'] else 'M'}, "
                             f"{entry['height_m'] * 100:.0f} cm, BMI {entry['bmi']:.1f}), {name}", plot)
                figure_files.append(fig.name)
        say(f"[{k + 1}/{len(test)}] subject {entry['seed']} scored ({time.perf_counter() - start:.0f} s)")
    rows = summary_rows(scans)
    labels = np.concatenate(frame_labels)
    classifier_result = {**frame_scores(labels, np.concatenate(frame_pred)), "arch": cmeta["arch"],
                         "weights": str(classifier_path)}
    box_result = {**frame_scores(labels, np.concatenate(box_pred)), "depth_m": box.depth_m,
                  "threshold": box.threshold, "train_accuracy": box.train_accuracy}
    majority = float(max(labels.mean(), 1 - labels.mean()))
    swing_median = float(np.median([c["force_swing_n"] for c in conditions]))
    failing = []
    for c in conditions:
        wrong = [k for k, v in c["results"].items() if k in ("CPD fusion", "TCN fusion", "CPD force") and v < 1.0]
        if wrong:
            failing.append({**c, "failed": wrong, "reasons": failure_reasons(c, swing_median)})
    degraded.sort(key=lambda t: t[0])
    write_degraded_frames(out / "degraded_frames.png", [(cap, fr) for _, cap, fr in degraded[:4]])
    write_csvs(out, rows, scans)
    result = {
        "data": {"path": str(root), "test_subjects": [int(e["seed"]) for e in test],
                 "sweeps": sorted({s.sweep for s in scans}), "scans": len(conditions)},
        "classifier": classifier_result, "blind_box": box_result, "majority_class": majority,
        "cross_validation": _cv_reports(cv_paths), "tcn": [p for _, _, p in tcns],
        "position_prior": prior.to_dict(), "crop_max_mm": CROP_MAX_M * 1e3,
        "levels": rows, "conditions": conditions, "failing": failing, "figures": figure_files,
        "cpu": cpu_model(), "threads": threads, "wall_s": round(time.perf_counter() - start, 1),
    }
    (out / "evaluation.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
    (out / "evaluation.md").write_text("\n".join(markdown(result)) + "\n")
    return result


def markdown(result: dict[str, Any]) -> list[str]:
    c, b = result["classifier"], result["blind_box"]
    d = result["data"]
    lines = [
        "# Level counting on held-out subjects (seed Tables 6.2-6.4)", "",
        f"Cohort `{d['path']}`, test subjects {d['test_subjects']} ({d['scans']} scans: {', '.join(d['sweeps'])}); "
        f"{result['cpu']}, {result['threads']} torch thread(s), {result['wall_s']:.0f} s.", "",
        "## Classifier on the test frames (Tables 6.2-6.3)", "",
        "| method | frames | accuracy | confusion [[TN, FP], [FN, TP]] |", "|---|---|---|---|",
        f"| {c['arch']} | {c['frames']} | {c['accuracy']:.3f} | {c['confusion']} |",
        f"| blind box rule (top {b['depth_m'] * 1e3:.0f} mm, > {b['threshold']:.3f}) | {b['frames']} | "
        f"{b['accuracy']:.3f} | {b['confusion']} |",
        f"| majority class | {c['frames']} | {result['majority_class']:.3f} | |", "",
    ]
    if result["cross_validation"]:
        lines += ["5-fold cross-validation by subject (`sonoflow train classifier --folds 5`):", ""]
        for r in result["cross_validation"]:
            lines.append(f"- {r['arch']}: {r['accuracy_mean']:.3f} +- {r['accuracy_std']:.3f} "
                         f"(shadow-box rule {r['baseline_mean']:.3f}), confusion {r['confusion']}")
    else:
        lines.append("5-fold cross-validation per architecture: not run for this evaluation (no `--cv` report).")
    full = [r for r in result["levels"] if not r["method"].endswith(CROP_TAGS)]
    cut = [r for r in result["levels"] if r["method"].endswith(CROP_TAGS)]
    pp = result["position_prior"]
    lines += ["", "## Levels (Table 6.4): fraction of L5..L1 right (IoU > 0.5), (scans); distance mm mean (std)",
              "", *level_table_markdown(full), "",
              "Distance: over the levels predicted at all. 'scans all right': fraction of scans with every scored "
              "level right (L5..L1 for a sweep past L1; a shorter sweep: the levels it passed).", "",
              f"Signals 'none': the position baselines read no signal, only where the sweep starts and ends. Fitted "
              f"on {pp['sweeps']} training sweeps: the sweep starts {pp['start_from_s1_mm'][0]:+.1f} (std "
              f"{pp['start_from_s1_mm'][1]:.1f}) mm from S1's tip and ends {pp['end_from_top_gap_mm'][0]:+.1f} (std "
              f"{pp['end_from_top_gap_mm'][1]:.1f}) mm past the middle of the T12-L1 gap; mean spacing S1-L5 .. L2-L1 "
              + ", ".join(f"{d:.1f}" for d in pp["spacing_mm"]) + " mm.",
              "", f"## The same on sweeps cut short (0-{result['crop_max_mm']:.0f} mm, seeded per scan)", "",
              "Each scan's signals without a seeded random 0-40 mm at the start (or at the end), the force "
              "normalised again over what is left; scored on the levels whose tip is still inside.", "",
              *level_table_markdown(cut),
              "", "## Failing scans (seed Fig. 6.9)", ""]
    if not result["failing"]:
        lines.append("No scan failed CPD force, CPD fusion or TCN fusion.")
    for f in result["failing"]:
        lines.append(f"- subject {f['subject']} {f['sweep']} ({f['height_cm']:.0f} cm, BMI {f['bmi']:.1f}, "
                     f"{f['force_n']} N): failed {', '.join(f['failed'])}; force swing {f['force_swing_n']:.2f} N "
                     f"(1 Hz {f['force_swing_1hz_n']:.2f} N), coupling {f['coupled_mean']:.2f}, frame accuracy "
                     f"{f['frame_accuracy']:.2f}: {'; '.join(f['reasons'])}")
    lines += ["", "Figures: " + ", ".join(result["figures"] + ["degraded_frames.png"])]
    return lines


def run_evaluation(args: argparse.Namespace) -> int:
    """``sonoflow evaluate spine``: the command's body (cli.py imports it lazily)."""
    from operators.levels.classifier import ClassifierError
    from operators.levels.tcn import TcnError

    quick = bool(getattr(args, "quick", False))
    prefixes = tuple(s for s in args.sweeps.split(",") if s) if args.sweeps else None
    try:
        result = evaluate(Path(args.data), Path(args.classifier), Path(args.out), tcn_paths=[Path(p) for p in
                          args.tcn or ()], sweep_prefixes=prefixes,
                          max_subjects=2 if quick and args.max_subjects is None else args.max_subjects,
                          box_subjects=2 if quick else None, figures=1 if quick else args.figures,
                          cv_paths=[Path(p) for p in args.cv or ()], threads=args.threads,
                          progress=lambda line: print(line, flush=True))
    except (DatasetError, EvaluationError, PriorError, ClassifierError, TcnError) as exc:
        print(f"error: {exc}")
        return 2
    print("\n".join(markdown(result)))
    print(f"wrote {Path(args.out) / 'evaluation.md'}")
    return 0




__all__ = ["SCORED_LEVELS", "evaluate", "height_group", "run_evaluation", "summary_rows"]
