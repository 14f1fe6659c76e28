"""The position baselines of the level evaluation: the rule that places levels from the sweep's
start with the population's mean spacing, the rule stretched between start and end, the crops,
and a TCN on a zero input agreeing with the rule where the signal carries nothing."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from operators.levels.evaluate_prior import (
    CROP_MAX_M,
    PriorError,
    crop,
    crop_offsets_m,
    fit_position_prior,
    layout_segments,
)
from operators.levels.labels import SCORED_LEVELS, VERTEBRAE, TruthLevels, class_labels, segments_from_classes
from operators.levels.metrics import interval_iou, score_levels
from operators.levels.signals import SpatialSignals
from operators.levels.synthetic import jittered_tips, synthetic_truth
from operators.levels.tcn import BLANK, TcnArchitecture, load_tcn, save_tcn, tcn_classes, train_tcn
from operators.levels.train_tcn import mode_input


def spine(tips_m: list[float]) -> TruthLevels:
    return TruthLevels.from_ground_truth(synthetic_truth(tips_m))


def sweep_span(t: TruthLevels, start_from_s1_m: float) -> tuple[float, float]:
    """A rig-like sweep: from S1 + offset to 10 mm past the T12-L1 gap's middle."""
    return t.tips_m[0] + start_from_s1_m, t.gap_mid_m[-1] + 0.010


def test_rule_places_levels_from_the_start_with_the_mean_spacing() -> None:
    spines = [spine(jittered_tips(seed)) for seed in range(6)]
    offsets = [-0.010, 0.005, 0.0, 0.012, -0.004, 0.003]
    prior = fit_position_prior([(t, sweep_span(t, o)) for t, o in zip(spines, offsets, strict=True)])
    tips = np.array([t.tips_m for t in spines])
    assert prior.sweeps == 6
    np.testing.assert_allclose(prior.spacing_m, np.diff(tips, axis=1).mean(axis=0), atol=1e-12)
    assert prior.start_from_s1_m[0] == pytest.approx(np.mean(offsets))
    assert prior.end_from_top_gap_m == pytest.approx((0.010, 0.0), abs=1e-12)  # every sweep ends the same past the gap
    y0 = 0.250  # anywhere: only the distance from the start counts
    segs = prior.from_start((y0, y0 + 0.300))
    assert [s.level for s in segs] == list(VERTEBRAE)
    assert segs[0].start_m == y0
    expected = y0 - np.mean(offsets) + np.concatenate([[0.0], np.cumsum(prior.spacing_m)])
    np.testing.assert_allclose([s.position_m for s in segs], expected, atol=1e-12)
    assert all(a.end_m == b.start_m for a, b in itertools.pairwise(segs))  # levels meet


def test_rule_is_right_for_the_mean_spine_and_wrong_for_a_long_one() -> None:
    mean_tips = [0.0, 0.040, 0.080, 0.120, 0.160, 0.200, 0.240]
    train = [spine([y * f for y in mean_tips]) for f in (0.95, 1.0, 1.05)]
    prior = fit_position_prior([(t, sweep_span(t, 0.0)) for t in train])
    same = spine(mean_tips)
    span = sweep_span(same, 0.0)
    score = score_levels(prior.from_start(span), same, sweep_m=span)
    assert score.all_correct and score.mean_distance_mm < 0.5
    # a spine 30 % longer: the fixed spacing runs out of step by L3, but the sweep's end still knows
    # where L1 is, so the layout stretched between the two ends is right again
    tall = spine([1.3 * y for y in mean_tips])
    span = sweep_span(tall, 0.0)
    from_start = score_levels(prior.from_start(span), tall, sweep_m=span)
    stretched = score_levels(prior.stretched(span), tall, sweep_m=span)
    assert from_start.fraction_correct <= 0.4
    assert stretched.all_correct


def test_layout_is_clipped_to_the_sweep_and_bad_inputs_are_refused() -> None:
    tips = [0.0, 0.04, 0.08, 0.12, 0.16, 0.20]
    gaps = [0.02, 0.06, 0.10, 0.14, 0.18, 0.22]
    segs = layout_segments(tips, gaps, (0.05, 0.15))
    assert [s.level for s in segs] == ["L5", "L4", "L3", "L2"]  # S1 ends at 0.02, L2 begins at 0.14
    assert (segs[0].start_m, segs[-1].end_m) == (0.05, 0.15)
    with pytest.raises(PriorError, match="needs 6 tips"):
        layout_segments(tips[:5], gaps, (0.0, 0.3))
    with pytest.raises(PriorError, match="no training sweeps"):
        fit_position_prior([])
    with pytest.raises(PriorError, match="must have a length"):
        fit_position_prior([(spine(jittered_tips(0)), (0.1, 0.1))])


def test_crop_cuts_the_ends_and_renormalises_the_force() -> None:
    n = 200
    y = np.arange(n) * 0.001
    force = np.sin(y * 60.0) + 5.0 * (y < 0.01)  # a big start transient, gone after the cut
    prob = np.full(n, 0.3)
    s = SpatialSignals(0.001, 10, {"force": force, "probability": prob}, np.column_stack([0 * y, y, 0 * y]))
    cut = crop(s, start_m=0.0304, end_m=0.0196)
    assert cut.size == n - 30 - 20 and cut.start_index == 40
    np.testing.assert_allclose(cut.positions_m, s.positions_m[30:-20])
    assert cut.channels["force"].min() == 0.0 and cut.channels["force"].max() == 1.0
    np.testing.assert_array_equal(cut.channels["probability"], prob[30:-20])  # not a normalised channel
    with pytest.raises(PriorError, match="leaves fewer than 2"):
        crop(s, start_m=0.150, end_m=0.049)
    with pytest.raises(PriorError, match=">= 0"):
        crop(s, start_m=-0.001)


def test_crop_offsets_are_seeded_per_scan_and_in_range() -> None:
    offsets = [crop_offsets_m(subject, "protocol_10N_20mms") for subject in range(2000, 2040)]
    assert offsets[0] == crop_offsets_m(2000, "protocol_10N_20mms")
    assert offsets[0] != crop_offsets_m(2000, "protocol_15N_20mms")
    flat = np.ravel(offsets)
    assert flat.min() >= 0.0 and flat.max() <= CROP_MAX_M and flat.std() > 0.005


SPACING_M = 0.002


@pytest.mark.slow
def test_a_tcn_on_a_zero_input_learns_the_position_prior(tmp_path: Path) -> None:
    """Where the signal carries nothing (zero channel), a TCN trained on rig-like sweeps can only
    learn where the levels are along the sequence: on new spines its levels agree with the rule's."""
    torch.set_num_threads(1)

    def sweep(seed: int) -> tuple[TruthLevels, np.ndarray]:
        rng = np.random.default_rng(seed)
        t = spine(jittered_tips(seed, jitter_m=0.002))
        start, end = sweep_span(t, float(rng.uniform(-0.004, 0.004)))
        return t, np.arange(start, end, SPACING_M)

    train = [sweep(s) for s in range(8)]
    prior = fit_position_prior([(t, (y[0], y[-1])) for t, y in train])
    signals = [SpatialSignals(SPACING_M, 0, {}, np.zeros((y.size, 3))) for _, y in train]
    sequences = [(mode_input(s, BLANK), class_labels(t, y)) for s, (t, y) in zip(signals, train, strict=True)]
    assert all(not x.any() for x, _ in sequences)
    small = TcnArchitecture(stages=2, layers=8, channels=16, dropout=0.0)  # receptive field 511 samples: the sweep
    model, _ = train_tcn(sequences, epochs=25, seed=0, architecture=small)
    save_tcn(model, tmp_path / "tcn-blank.pt", signals=BLANK)
    model, meta = load_tcn(tmp_path / "tcn-blank.pt")
    assert meta["signals"] == BLANK and meta["channels"] == ["zeros"]
    agree = []
    for seed in range(100, 104):
        t, y = sweep(seed)
        span = (float(y[0]), float(y[-1]))
        net = segments_from_classes(tcn_classes(model, np.zeros((1, y.size), np.float32)), y)
        rule = prior.from_start(span)
        for level in SCORED_LEVELS:
            a = max((s for s in net if s.level == level), key=lambda s: s.length_m, default=None)
            b = next(s for s in rule if s.level == level)
            agree.append(a is not None and interval_iou((a.start_m, a.end_m), (b.start_m, b.end_m)) > 0.7)
        assert score_levels(rule, t, sweep_m=span).all_correct  # with little spread the rule is right
    assert np.mean(agree) >= 0.9
