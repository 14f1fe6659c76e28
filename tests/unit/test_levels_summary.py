"""The main job's summary: levels against the ground truth, as a table, JSON and PNG."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from operators.levels.labels import SCORED_LEVELS
from operators.levels.summary import LevelEstimate, LevelReport, LevelSummary, SpatialSignal, report_of
from simrig.patient import Patient
from sonoflow.harness import run_operator
from sonoflow.messages import GroundTruth, header


def estimate_at(positions_m: dict[str, float], spacing_m: float = 0.001, final: bool = True) -> Any:
    levels = list(positions_m)
    ys = [positions_m[lv] for lv in levels]
    bounds = [ys[0] - 0.018] + [0.5 * (a + b) for a, b in itertools.pairwise(ys)] + [ys[-1] + 0.018]
    return LevelEstimate(
        header=header(10**9, "patient"), final=final, method="cpd", signals="fusion", source="zero_phase",
        current_level=levels[-1], probe_position_m=bounds[-1], start_index=0, spacing_m=spacing_m,
        class_names=[], classes=np.zeros(round(bounds[-1] / spacing_m) + 1, np.uint8),
        levels=levels, position_m=np.array(ys), position_std_m=np.full(len(ys), np.nan),
        start_m=np.array(bounds[:-1]), end_m=np.array(bounds[1:]), points=[])


def truth_of(patient: Patient) -> str:
    return json.dumps(patient.ground_truth())


def test_levels_at_the_true_tips_are_all_correct_and_a_shifted_count_is_not() -> None:
    patient = Patient.from_seed(3)
    tips = {v.level: v.spinous_y_m for v in patient.vertebrae if v.level in SCORED_LEVELS}
    good = report_of(estimate_at(tips), truth_of(patient), {})
    assert good["answered"] and good["fraction_correct"] == 1.0 and good["all_correct"]
    assert all(row["error_mm"] < 1e-6 for row in good["levels"])
    # the count one level off (L5 missed: every later peak named one level too low)
    shifted = {lv: tips[nxt] for lv, nxt in itertools.pairwise(SCORED_LEVELS)}
    bad = report_of(estimate_at(shifted), truth_of(patient), {})
    assert bad["fraction_correct"] == 0.0
    assert next(r for r in bad["levels"] if r["level"] == "L1")["position_mm"] is None


def test_no_estimate_says_why_there_is_no_answer() -> None:
    report = report_of(None, None, {})
    assert not report["answered"]
    assert "did the sweep reach the spine" in report["reason"]


def test_the_operator_writes_json_and_a_plot_and_publishes_the_report(tmp_path: Path) -> None:
    patient = Patient.from_seed(5)
    tips = {v.level: v.spinous_y_m for v in patient.vertebrae if v.level in SCORED_LEVELS}
    signal = SpatialSignal(header=header(10**9, "patient"), signal="force", phase="zero_phase", start_index=0,
                           spacing_m=0.001, values=np.linspace(0, 1, 200), raw=np.zeros(200), x_m=np.zeros(200),
                           z_m=np.zeros(200))
    out = run_operator(LevelSummary, [
        ("ground_truth", GroundTruth(header=header(0, "patient"), json=truth_of(patient))),
        ("levels", estimate_at(tips, final=False)),
        ("force_final", signal),
        ("levels", estimate_at(tips)),
    ], config={"path": str(tmp_path / "s.json"), "plot": str(tmp_path / "s.png")})
    reports = [msg for port, msg in out if port == "report"]
    assert len(reports) == 1 and isinstance(reports[0], LevelReport)
    assert reports[0].answered and reports[0].fraction_correct == 1.0
    written = json.loads((tmp_path / "s.json").read_text())
    assert written == json.loads(reports[0].json)
    assert [row["level"] for row in written["levels"]] == list(SCORED_LEVELS)
    image = cv2.imread(str(tmp_path / "s.png"))
    assert image is not None and image.shape[1] == 1000
    assert (image[:, :, 2] > 200).any() and (image[:, :, 0] < 50).any()  # red predicted lines drawn
