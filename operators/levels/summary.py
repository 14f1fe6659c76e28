"""The main job's sink: the levels a sweep found, where, and their error against the ground truth.

It prints the table at the end of the sweep, publishes it (``report``, recorded), and writes it as
JSON (``path``, what ``sonoflow run ... --summary PATH`` sets) and as a PNG of the signals with the
predicted and true levels (``plot``). Without ground truth (a real patient) it reports the levels
alone; without a final level estimate it says why there is no answer.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from operators.levels.labels import SCORED_LEVELS, LevelLabelError, LevelSegment, TruthLevels
from operators.levels.metrics import score_levels
from sonoflow.errors import MessageError
from sonoflow.messages import GroundTruth, header, message_class, stamp_ns_of
from sonoflow.operator import Context, Operator, Yields

LevelEstimate: Any = message_class("sonoflow_msgs/msg/LevelEstimate")
LevelReport: Any = message_class("sonoflow_msgs/msg/LevelReport")
SpatialSignal: Any = message_class("sonoflow_msgs/msg/SpatialSignal")


def report_of(estimate: Any | None, truth_json: str | None, signals: dict[str, Any]) -> dict[str, Any]:
    """The summary as a plain dict: pure, so tests and ``sonoflow evaluate spine`` share it."""
    if estimate is None:
        why = "no level estimate arrived"
        if not signals:
            why += " and no signal along the spine either (did the sweep reach the spine?)"
        return {"answered": False, "reason": why, "levels": []}
    segments = [LevelSegment(str(level), float(a), float(b), float(p)) for level, a, b, p in
                zip(estimate.levels, estimate.start_m, estimate.end_m, estimate.position_m, strict=True)]
    out: dict[str, Any] = {
        "answered": True, "final": bool(estimate.final), "method": estimate.method, "signals": estimate.signals,
        "source": estimate.source, "levels": [],
    }
    truth = None
    if truth_json is not None:
        try:
            truth = TruthLevels.from_ground_truth(json.loads(truth_json))
        except (LevelLabelError, ValueError) as exc:
            out["truth_error"] = str(exc)
    positions = [s.position_m for s in segments]
    swept = (min(positions), max(positions)) if positions else None
    grid = np.asarray(estimate.classes)
    if grid.size:
        first = estimate.start_index * estimate.spacing_m
        swept = (first, first + (grid.size - 1) * estimate.spacing_m)
    score = score_levels(segments, truth, sweep_m=swept) if truth is not None else None
    by_level = {r.level: r for r in score.results} if score is not None else {}
    for level in SCORED_LEVELS:
        seg = next((s for s in segments if s.level == level), None)
        row: dict[str, Any] = {"level": level, "position_mm": None if seg is None else round(seg.position_m * 1e3, 2)}
        if truth is not None:
            k = ("S1", *SCORED_LEVELS).index(level)
            row["truth_mm"] = round(truth.tips_m[k] * 1e3, 2)
            result = by_level[level]
            row["error_mm"] = None if math.isnan(result.distance_mm) else round(result.distance_mm, 2)
            row["iou"] = round(result.iou, 3)
            row["correct"] = bool(result.correct)
        out["levels"].append(row)
    if score is not None:
        out["fraction_correct"] = score.fraction_correct
        out["all_correct"] = score.all_correct
        out["mean_error_mm"] = None if math.isnan(score.mean_distance_mm) else round(score.mean_distance_mm, 2)
    return out


def table_lines(report: dict[str, Any]) -> list[str]:
    if not report["answered"]:
        return [f"no answer: {report['reason']}"]
    lines = [f"levels ({report['method']} on {report['signals']}, {report['source']} signals):",
             f"  {'level':5s} {'found at':>9s} {'truth':>8s} {'error':>7s} {'IoU':>5s}"]
    for row in report["levels"]:
        found = "-" if row["position_mm"] is None else f"{row['position_mm']:.1f}"
        truth = f"{row['truth_mm']:.1f}" if "truth_mm" in row else "?"
        error = "-" if row.get("error_mm") is None else f"{row['error_mm']:.1f}"
        iou = f"{row['iou']:.2f}" if "iou" in row else ""
        mark = "" if "correct" not in row else ("  ok" if row["correct"] else "  WRONG")
        lines.append(f"  {row['level']:5s} {found:>9s} {truth:>8s} {error:>7s} {iou:>5s}{mark}")
    if "fraction_correct" in report:
        mean = report["mean_error_mm"]
        lines.append(f"  {report['fraction_correct']:.2f} of the levels correct (IoU > 0.5), mean error "
                     f"{'-' if mean is None else f'{mean:.1f}'} mm (positions in mm along the spine from the S1 tip)")
    return lines


def write_plot(path: Path, report: dict[str, Any], signals: dict[str, Any], truth_json: str | None) -> None:
    """Signals along the spine with the predicted (red) and true (black) vertebrae; cv2 only."""
    import cv2

    width, height, margin = 1000, 320, 50
    img = np.full((height, width, 3), 255, np.uint8)
    spans = [(s.start_index * s.spacing_m, (s.start_index + len(s.values) - 1) * s.spacing_m)
             for s in signals.values() if len(s.values)]
    truth = json.loads(truth_json) if truth_json else {}
    tips = {k: float(v) for k, v in truth.get("spinous_y_m", {}).items() if k in ("S1", *SCORED_LEVELS)}
    lo = min([a for a, _ in spans] + list(tips.values()) or [0.0])
    hi = max([b for _, b in spans] + list(tips.values()) or [0.2])
    hi = hi if hi > lo else lo + 0.2

    def px(y_m: float, value: float) -> tuple[int, int]:
        return (margin + int((y_m - lo) / (hi - lo) * (width - 2 * margin)),
                int(height - margin - value * (height - 2 * margin)))

    colours = {"force": (200, 80, 20), "probability": (20, 140, 20)}
    for row, (name, sig) in enumerate(sorted(signals.items())):
        ys = (sig.start_index + np.arange(len(sig.values))) * sig.spacing_m
        pts = np.array([px(y, v) for y, v in zip(ys, np.asarray(sig.values), strict=True)], np.int32)
        colour = colours.get(name, (120, 120, 120))
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
        cv2.putText(img, f"{name} ({sig.phase})", (margin + 10, 18 + 16 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    colour, 1, cv2.LINE_AA)
    for level, y in tips.items():
        x, _ = px(y, 0.0)
        cv2.line(img, (x, margin - 10), (x, height - margin), (0, 0, 0), 1)
        cv2.putText(img, level, (x - 8, height - margin + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for row in report.get("levels", []):
        if row["position_mm"] is not None:
            x, _ = px(row["position_mm"] / 1e3, 0.0)
            cv2.line(img, (x, margin), (x, height - margin), (0, 0, 220), 2)
            cv2.putText(img, row["level"], (x - 8, margin - 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 220), 1)
    caption = "predicted (red), true spinous tips (black); mm along the spine"
    if "fraction_correct" in report:
        caption += f"; {report['fraction_correct']:.2f} of the levels correct"
    cv2.putText(img, caption, (margin, height - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write the plot to {path}")


class LevelSummary(Operator):
    """Collects the sweep's final levels, signals and ground truth; reports them when the sweep ends."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        path: str | None = Field(None, description="write the summary as JSON here (sonoflow run --summary PATH)")
        plot: str | None = Field(None, description="write a PNG of the signals with predicted and true levels")

    inputs = {"levels": LevelEstimate, "ground_truth": GroundTruth, "force_final": SpatialSignal,
              "probability_final": SpatialSignal}
    outputs = {"report": LevelReport}

    def setup(self, ctx: Context) -> None:
        self.estimate: Any | None = None
        self.truth_json: str | None = None
        self.signals: dict[str, Any] = {}
        self.last_stamp_ns = 0

    def on_input(self, port: str, msg: Any, ctx: Context) -> None:
        self.last_stamp_ns = max(self.last_stamp_ns, msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
        if port == "levels":
            lengths = {name: len(getattr(msg, name)) for name in ("levels", "start_m", "end_m", "position_m")}
            if len(set(lengths.values())) > 1:
                raise MessageError(f"LevelEstimate stamped {stamp_ns_of(msg)} ns on {port!r}: one entry per level "
                                   "needed in each of " + ", ".join(f"{k} ({v})" for k, v in lengths.items()))
            if msg.final or self.estimate is None or not self.estimate.final:
                self.estimate = msg
        elif port == "ground_truth":
            self.truth_json = msg.json
        else:
            self.signals[msg.signal or port.removesuffix("_final")] = msg

    def on_stop(self, ctx: Context) -> Yields:
        report = report_of(self.estimate, self.truth_json, self.signals)
        for line in table_lines(report):
            ctx.log.info("%s", line)
        cfg = ctx.config
        if cfg.path:
            Path(cfg.path).parent.mkdir(parents=True, exist_ok=True)
            Path(cfg.path).write_text(json.dumps(report, indent=2, sort_keys=True) + "\n", encoding="utf-8")
            ctx.log.info("wrote %s", cfg.path)
        if cfg.plot:
            write_plot(Path(cfg.plot), report, self.signals, self.truth_json)
            ctx.log.info("wrote %s", cfg.plot)
        yield "report", LevelReport(header=header(self.last_stamp_ns, "patient"), answered=report["answered"],
                                    fraction_correct=float(report.get("fraction_correct", math.nan)),
                                    json=json.dumps(report, sort_keys=True))
