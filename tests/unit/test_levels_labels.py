"""Level classes, ground truth labels, segments, the seed's metrics and the peak detector."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from operators.levels.cpd import cpd_levels, detect_peaks, fuse_sum
from operators.levels.labels import (
    CLASSES,
    VERTEBRAE,
    LevelLabelError,
    LevelSegment,
    TruthLevels,
    class_labels,
    level_index_sequence,
    segments_from_classes,
    truth_segments,
)
from operators.levels.metrics import interval_iou, score_levels
from operators.levels.synthetic import synthetic_truth

TIPS = [0.0, 0.040, 0.080, 0.120, 0.160, 0.200, 0.240]


def test_class_list_alternates_vertebrae_and_the_gaps_above_them() -> None:
    assert CLASSES[::2] == VERTEBRAE
    assert CLASSES[1::2] == ("L5-S1", "L4-L5", "L3-L4", "L2-L3", "L1-L2", "T12-L1")


def test_truth_labels_follow_the_spinous_extents() -> None:
    truth = TruthLevels.from_ground_truth(synthetic_truth(TIPS, 0.010))
    assert truth.exact
    y = np.array([-0.05, 0.005, 0.011, 0.029, 0.031, 0.049, 0.051, 0.195, 0.215, 0.26])
    names = [CLASSES[c] for c in class_labels(truth, y)]
    assert names == ["S1", "S1", "L5-S1", "L5-S1", "L5", "L5", "L4-L5", "L1", "T12-L1", "T12-L1"]


def test_truth_from_a_real_subject_matches_vertebra_at() -> None:
    from simrig.patient import Patient

    patient = Patient.from_seed(5)
    truth = TruthLevels.from_patient(patient)
    y = np.arange(-0.01, truth.gap_mid_m[-1], 0.0005)
    labels = class_labels(truth, y)
    for yi, c in zip(y, labels, strict=True):
        present, level = patient.vertebra_at(0.0, float(yi))
        assert (c % 2 == 0) == present, (yi, CLASSES[c])
        if present:
            assert CLASSES[c] == level
    # the recorded JSON carries the half lengths: the same truth
    assert TruthLevels.from_ground_truth(json.loads(json.dumps(patient.ground_truth()))) == truth
    # a truth without them (recordings made before they were added): same segments, assumed extents
    older = {k: v for k, v in patient.ground_truth().items() if k != "spinous_half_length_m"}
    approx = TruthLevels.from_ground_truth(older)
    assert not approx.exact and approx.gap_mid_m == truth.gap_mid_m
    assert np.mean(class_labels(approx, y) == labels) > 0.8


def test_bad_truth_is_refused_by_name() -> None:
    gt = synthetic_truth(TIPS)
    del gt["spinous_y_m"]["L3"]
    with pytest.raises(LevelLabelError, match="L3"):
        TruthLevels.from_ground_truth(gt)
    with pytest.raises(LevelLabelError, match="gaps"):
        TruthLevels.from_ground_truth({"spinous_y_m": {}})


def test_gap_runs_split_at_their_middle_between_the_levels_beside_them() -> None:
    # S1 S1 gap gap gap gap L5 L5 gap gap L4
    classes = [0, 0, 1, 1, 1, 1, 2, 2, 3, 3, 4]
    assert level_index_sequence(classes).tolist() == [0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2]
    # cut off by the ends: split half a whole gap (here 4 samples) from the end that is known
    assert level_index_sequence([1, 1, 1, 1, 1, 2, 3, 3, 3, 3, 4, 5, 5, 5, 5, 5]).tolist() == [
        0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 3, 3, 3]
    y = np.arange(len(classes)) * 0.001
    segs = segments_from_classes(classes, y)
    assert [s.level for s in segs] == ["S1", "L5", "L4"]
    l5 = segs[1]
    assert l5.start_m == pytest.approx(0.0035) and l5.end_m == pytest.approx(0.0085)
    assert l5.position_m == pytest.approx(0.0065)  # middle of its vertebra run
    with pytest.raises(LevelLabelError, match="increase"):
        segments_from_classes([0, 2], [0.002, 0.001])


def test_truth_labels_become_the_true_segments_again() -> None:
    truth = TruthLevels.from_ground_truth(synthetic_truth(TIPS, 0.010))
    y = np.arange(-0.01, 0.225, 0.001)
    segs = {s.level: s for s in segments_from_classes(class_labels(truth, y), y)}
    for true in truth_segments(truth):
        got = segs[true.level]
        assert abs(got.start_m - true.start_m) <= 0.001 and abs(got.end_m - true.end_m) <= 0.001
        assert abs(got.position_m - true.position_m) <= 0.001
    score = score_levels(list(segs.values()), truth)
    assert score.fraction_correct == 1.0 and score.all_correct and score.mean_distance_mm < 1.0


def test_iou_rule_and_distance_on_hand_made_segments() -> None:
    assert interval_iou((0, 10), (5, 15)) == pytest.approx(5 / 15)
    assert interval_iou((0, 1), (2, 3)) == 0.0
    truth = TruthLevels.from_ground_truth(synthetic_truth(TIPS, 0.010))
    # true L5 segment: gap midpoints 0.020 .. 0.060 (40 mm)
    predicted = [
        LevelSegment("L5", 0.030, 0.070, 0.045),  # IoU 30/50 = 0.6: right, 5 mm off
        LevelSegment("L4", 0.075, 0.140, 0.090),  # true 0.060..0.100: IoU 25/80: wrong, 10 mm off
        LevelSegment("L3", 0.100, 0.140, 0.121),  # exact segment: right, 1 mm
        LevelSegment("L3", 0.140, 0.150, 0.145),  # a second, worse L3 run is not the one scored
    ]
    score = score_levels(predicted, truth)
    by = {r.level: r for r in score.results}
    assert by["L5"].correct and by["L5"].iou == pytest.approx(0.6) and by["L5"].distance_mm == pytest.approx(5.0)
    assert not by["L4"].correct and by["L4"].distance_mm == pytest.approx(10.0)
    assert by["L3"].correct and by["L3"].distance_mm == pytest.approx(1.0)
    assert math.isnan(by["L2"].distance_mm) and not by["L1"].correct
    assert score.fraction_correct == pytest.approx(2 / 5) and score.missing == 2 and not score.all_correct
    assert score.mean_distance_mm == pytest.approx((5 + 10 + 1) / 3)


def test_peak_detector_counts_levels_on_a_synthetic_sum() -> None:
    y = np.arange(0.0, 0.22, 0.001)
    tips = np.array(TIPS[1:6])
    bumps = np.exp(-0.5 * ((y[:, None] - tips) / 0.008) ** 2).sum(axis=1)
    force = bumps * np.array([0.3 if t < 0.05 else 1.0 for t in y])  # weak L5 in the force (seed Fig. 6.11)
    image = np.clip(bumps + 0.2 * np.sin(y * 900), 0, None)
    fused = fuse_sum({"force": force, "image": image})
    assert fused.min() == 0.0 and fused.max() == 1.0
    peaks = detect_peaks(fused)
    np.testing.assert_allclose(y[peaks], tips, atol=0.004)  # the image's ripple shifts them
    classes, segs = cpd_levels(fused, y)
    assert [s.level for s in segs] == ["L5", "L4", "L3", "L2", "L1"]
    truth = TruthLevels.from_ground_truth(synthetic_truth(TIPS, 0.010))
    score = score_levels(segs, truth, sweep_m=(y[0], y[-1]))
    assert score.all_correct and score.mean_distance_mm < 2.0
    assert CLASSES[classes[0]] == "S1" and CLASSES[classes[-1]] == "T12-L1"
    # the minimum distance merges peaks closer than it
    assert detect_peaks(fused, min_distance=60).size < 5
    # force alone misses L5 (below the threshold), so every level after it is counted one off
    _, force_segs = cpd_levels(fuse_sum([force]), y)
    assert force_segs[0].position_m == pytest.approx(0.080, abs=0.002)
    assert score_levels(force_segs, truth, sweep_m=(y[0], y[-1])).fraction_correct == 0.0


def test_a_peak_at_the_edge_of_the_sweep_is_not_a_level() -> None:
    x = np.concatenate([[0.9, 0.95, 0.9], np.linspace(0.9, 0.0, 20), np.exp(-0.5 * ((np.arange(40) - 20) / 4) ** 2),
                        np.linspace(0.0, 0.8, 6)])
    assert detect_peaks(x, edge_samples=0).tolist() == [1, 43]
    assert detect_peaks(x).tolist() == [43]  # the start's wobble and the rising end are not counted
