"""The level-counting evaluation: tables on hand-made estimates, height groups, baselines, and the
quick evaluation end to end on a tiny cohort (slow)."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from operators.levels.evaluate import (
    CROP_TAGS,
    HEIGHT_GROUPS,
    OVERALL,
    EvaluationError,
    ScanScore,
    blind_box_fractions,
    confusion_matrix,
    fit_blind_box,
    height_group,
    level_table_markdown,
    peak_counter_levels,
    peak_counter_signals,
    run_evaluation,
    summary_rows,
)
from operators.levels.labels import SCORED_LEVELS, LevelSegment, TruthLevels, truth_segments
from operators.levels.metrics import score_levels
from operators.levels.synthetic import jittered_tips, synthetic_truth

sys.path.insert(0, str(Path(__file__).resolve().parent))
from levels_cohort_helper import subject_arrays

torch.set_num_threads(1)


def truth(seed: int = 0) -> TruthLevels:
    return TruthLevels.from_ground_truth(synthetic_truth(jittered_tips(seed)))


def perfect(t: TruthLevels) -> list[LevelSegment]:
    return truth_segments(t)


def shifted(t: TruthLevels) -> list[LevelSegment]:
    """Every true segment labelled with the level above it: the count is one off."""
    segs = truth_segments(t)
    return [LevelSegment(SCORED_LEVELS[k + 1], s.start_m, s.end_m, s.position_m) for k, s in enumerate(segs[:-1])]


def scan(method: str, segments: list[LevelSegment], t: TruthLevels, height_m: float, subject: int = 1) -> ScanScore:
    return ScanScore(subject, "protocol", height_m, 25.0, method, "fusion", score_levels(segments, t))


def test_height_groups_follow_the_seed() -> None:
    assert [height_group(h) for h in (1.50, 1.629, 1.63, 1.75, 1.83, 1.831, 2.0)] == \
        ["<163", "<163", "163-183", "163-183", "163-183", ">183", ">183"]
    with pytest.raises(EvaluationError, match="not a height"):
        height_group(float("nan"))


def test_perfect_estimate_scores_one_and_a_count_off_by_one_scores_zero() -> None:
    t = truth()
    scans = [scan("good", perfect(t), t, h, k) for k, h in enumerate((1.55, 1.75, 1.90))]
    scans += [scan("off", shifted(t), t, h, k) for k, h in enumerate((1.55, 1.75, 1.90))]
    rows = {r["method"]: r for r in summary_rows(scans)}
    for group in (*HEIGHT_GROUPS, OVERALL):
        assert rows["good"][group]["fraction_correct"] == 1.0
        assert rows["good"][group]["distance_mm"] == pytest.approx(0.0)
        assert rows["off"][group]["fraction_correct"] == 0.0
    assert rows["good"][OVERALL]["all_correct"] == 1.0 and rows["off"][OVERALL]["all_correct"] == 0.0
    assert rows["good"][OVERALL]["scans"] == 3 and rows["good"]["<163"]["scans"] == 1
    # the shifted estimate puts L4 where L5 is: distances are one spacing (~38 mm), L5 is never predicted
    assert rows["off"][OVERALL]["distance_mm"] == pytest.approx(38.0, abs=5.0)
    assert rows["off"][OVERALL]["missing"] == 3
    lines = level_table_markdown(summary_rows(scans))
    assert len(lines) == 4 and "1.00 (3)" in lines[2] and "0.00 (3)" in lines[3]


def test_groups_are_scored_apart() -> None:
    t = truth()
    rows = summary_rows([scan("m", perfect(t), t, 1.55), scan("m", shifted(t), t, 1.90, 2)])
    assert rows[0]["<163"]["fraction_correct"] == 1.0
    assert rows[0][">183"]["fraction_correct"] == 0.0
    assert rows[0]["163-183"]["scans"] == 0
    assert rows[0][OVERALL]["fraction_correct"] == 0.5 and rows[0][OVERALL]["all_correct"] == 0.5


def test_confusion_matrix_rows_are_actual() -> None:
    assert confusion_matrix(np.array([0, 0, 1, 1, 1]), np.array([0, 1, 0, 1, 1])) == [[1, 1], [1, 2]]


def test_blind_box_finds_the_shadow_depth_and_threshold() -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(40, 120, size=(40, 64, 64)).astype(np.uint8)
    labels = np.arange(40) % 2
    frames[labels == 1, 20:30, 28:36] = 0  # a shadow 22-33 mm deep at the centre (70 mm over 64 rows)
    fractions = blind_box_fractions(frames, depth_m=0.070, aperture_m=0.038)
    box = fit_blind_box(fractions, labels)
    assert box.train_accuracy == 1.0
    assert box.depth_m < 0.0328 and box.depth_m + 0.007 > 0.0219  # the chosen box overlaps the shadow
    assert np.array_equal(box.classify(fractions), labels)
    with pytest.raises(EvaluationError, match="do not match"):
        fit_blind_box(fractions, labels[:3])


def test_peak_counter_counts_every_peak_from_the_start() -> None:
    from operators.levels.dataset import SweepData

    arrays = subject_arrays(1000, 1.7, 22.0)
    name = str(arrays["sweeps"][0])
    fields = {k.split("/", 1)[1]: v for k, v in arrays.items()
              if k.startswith(name + "/") and not k.endswith("info_json")}
    sweep = SweepData(name=name, info=json.loads(str(arrays[f"{name}/info_json"])), **fields)
    signals = peak_counter_signals(sweep)
    segments = peak_counter_levels(signals)
    t = TruthLevels.from_ground_truth(json.loads(str(arrays["ground_truth_json"])))
    # the sweep starts 10 mm before S1: S1's bump is the first peak and is counted as L5
    assert segments and abs(segments[0].position_m - t.tips_m[0]) < 0.006
    assert segments[0].level == "L5"


@pytest.fixture(scope="module")
def tiny(tiny_levels_cohort: tuple[Path, Path]) -> tuple[Path, Path]:
    return tiny_levels_cohort  # tests/unit/conftest.py: the cohort and classifier test_levels_train_tcn.py reads


@pytest.fixture(scope="module")
def tiny_tcn(tiny: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    from operators.levels.train_tcn import train_from_cohort

    out = tmp_path_factory.mktemp("tcn")
    train_from_cohort(tiny[0], tiny[1], out, modes=("fusion",), epochs=3)
    return out / "tcn-fusion.pt"


@pytest.mark.slow
def test_quick_evaluation_writes_every_row_and_file(tiny: tuple[Path, Path], tiny_tcn: Path, tmp_path: Path) -> None:
    root, weights = tiny
    args = argparse.Namespace(data=str(root), classifier=str(weights), tcn=[str(tiny_tcn)], out=str(tmp_path / "eval"),
                              quick=True, sweeps="protocol", max_subjects=None, figures=3, cv=[], threads=1)
    assert run_evaluation(args) == 0
    out = tmp_path / "eval"
    md = (out / "evaluation.md").read_text()
    for row in ("| CPD | image", "| CPD | force", "| CPD | fusion", "| CPD 1 Hz | force", "| TCN | fusion",
                "| Band-pass peak counter | force", "| Blind box rule | image",
                "| Blind box rule 1 Hz | image", "| majority class", "| Position prior: start + mean spacing | none",
                "| Position prior: start and end | none", "| TCN, start cut 0-40 mm | fusion",
                "| CPD 1 Hz, end cut 0-40 mm | fusion",
                "| Position prior: start + mean spacing, end cut 0-40 mm | none",
                "| TCN, both ends cut 0-40 mm | fusion"):
        assert row in md
    assert "not run" in md  # no cross-validation report given
    with (out / "levels_table.csv").open() as f:
        table = list(csv.DictReader(f))
    # 14 method rows on the whole sweeps (12 + the 2 position priors), 3 x 6 on the cut ones (start, end,
    # both; CPD 1 Hz x 3, TCN fusion, the 2 priors), each x (3 groups + overall)
    assert len(table) == (14 + 3 * 6) * 4
    with (out / "levels_per_scan.csv").open() as f:
        per_scan = list(csv.DictReader(f))
    whole = [r for r in per_scan if not r["method"].endswith(CROP_TAGS)]
    assert len(whole) == 14 * 2 * len(SCORED_LEVELS)  # --quick: 2 test subjects
    assert len(per_scan) > len(whole)
    assert (out / "degraded_frames.png").stat().st_size > 1000
    assert len(list(out.glob("levels_*_*.png"))) == 1
    result = json.loads((out / "evaluation.json").read_text())
    assert result["classifier"]["accuracy"] > 0.9  # the tiny cohort's frames are easy; the network learnt them


@pytest.mark.slow
def test_a_test_subject_seen_in_training_is_refused(tiny: tuple[Path, Path], tmp_path: Path) -> None:
    root, weights = tiny
    meta_path = weights.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    leaky = tmp_path / "leaky.pt"
    leaky.write_bytes(weights.read_bytes())
    meta["data"]["train_subjects"] = [2000]
    leaky.with_suffix(".json").write_text(json.dumps(meta))
    args = argparse.Namespace(data=str(root), classifier=str(leaky), tcn=[], out=str(tmp_path / "e"), quick=True,
                              sweeps="", max_subjects=None, figures=1, cv=[], threads=1)
    assert run_evaluation(args) == 2


def test_only_levels_the_sweep_passed_are_scored() -> None:
    from operators.levels.evaluate import swept_levels

    t = truth()
    assert swept_levels(t, (t.tips_m[0] - 0.01, t.tips_m[-1] + 0.01)) == SCORED_LEVELS
    assert swept_levels(t, (t.tips_m[0] - 0.01, t.tips_m[3] + 0.001)) == ("L5", "L4", "L3")
