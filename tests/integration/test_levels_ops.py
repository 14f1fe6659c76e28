"""The level-counting operators through the harness, on scripted sweeps with a known answer."""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from operators.levels.force import RunningMinMax, process_force
from operators.levels.labels import CLASSES, LevelSegment, TruthLevels, class_labels
from operators.levels.metrics import score_levels
from operators.levels.ops import ForceProcessor, LevelFusion, ProbabilityProcessor
from operators.levels.signals import force_along_spine, probability_along_spine
from operators.levels.spatial import resample_along_spine
from operators.levels.synthetic import SyntheticSweep, jittered_tips, synthetic_sweep, synthetic_truth
from sonoflow.harness import run_operator
from sonoflow.messages import (
    Point,
    Pose,
    PoseStamped,
    Quaternion,
    Sample,
    Vector3,
    Wrench,
    WrenchStamped,
    decode,
    encode,
    header,
    msgtype_of,
)

pytestmark = pytest.mark.slow  # a few thousand messages per sweep, a small network trained once

TRANSVERSE = Quaternion(x=0.0, y=1.0, z=0.0, w=0.0)  # probe y along patient y
# At 20 mm/s the vertebrae come at ~0.5 Hz, which the seed's 0.3 Hz low-pass attenuates to 0.3
# (0.09 forward and backward): the fusion tests smooth at 1 Hz so that the peaks they count stand out.
SMOOTH = {"smooth_cutoff_hz": 1.0}


def pose_msg(stamp_ns: int, p: np.ndarray) -> Any:
    return PoseStamped(header=header(int(stamp_ns), "patient"),
                       pose=Pose(position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=TRANSVERSE))


def wrench_msg(stamp_ns: int, fy: float) -> Any:
    return WrenchStamped(header=header(int(stamp_ns), "probe"),
                         wrench=Wrench(force=Vector3(x=0.1, y=float(fy), z=10.0), torque=Vector3(x=0.0, y=0.0, z=0.0)))


def force_inputs(sweep: SyntheticSweep) -> list[tuple[str, Any]]:
    out = []
    for t, p, f in zip(sweep.pose_stamps_ns, sweep.positions_m, sweep.force_n, strict=True):
        out += [("probe_pose", pose_msg(t, p)), ("wrench", wrench_msg(t, f))]
    return out


def probability_inputs(sweep: SyntheticSweep) -> list[tuple[str, Any]]:
    poses = [("probe_pose", pose_msg(t, p)) for t, p in zip(sweep.pose_stamps_ns, sweep.positions_m, strict=True)]
    probs = [("probability", Sample(header=header(int(t), "patient"), value=float(v)))
             for t, v in zip(sweep.frame_stamps_ns, sweep.probability, strict=True)]
    return poses + probs


def on(port: str, outputs: list[tuple[str, Any]]) -> list[Any]:
    return [m for p, m in outputs if p == port]


@pytest.fixture(scope="module")
def spine() -> tuple[dict[str, Any], SyntheticSweep]:
    truth = synthetic_truth(jittered_tips(3))
    return truth, synthetic_sweep(truth, seed=1)  # from the S1 tip, where the seed places the probe


def test_force_processor_streams_what_the_batch_computes() -> None:
    # started caudal of the S1 tip: grid indices below 0
    sweep = synthetic_sweep(synthetic_truth(jittered_tips(3)), seed=1, start_m=-0.008)
    out = run_operator(ForceProcessor, force_inputs(sweep))
    filtered = process_force(sweep.force_n, 100.0, zero_phase=False)
    running = RunningMinMax()
    np.testing.assert_allclose([m.value for m in on("signal", out)], [running.step(v) for v in filtered], atol=1e-12)
    spatial = on("spatial", out)
    idx, raw = resample_along_spine(sweep.positions_m[:, 1], filtered, 0.001)
    assert [m.index for m in spatial] == idx.tolist() and idx[0] == -7
    np.testing.assert_allclose([m.raw for m in spatial], raw, atol=1e-12)
    np.testing.assert_allclose([m.position_m for m in spatial], idx * 0.001)
    assert all(0.0 <= m.value <= 1.0 for m in spatial)
    (final,) = on("final", out)
    f_idx, f_vals, f_pts = force_along_spine(sweep.force_n, sweep.positions_m, 100.0, zero_phase=True)
    assert final.phase == "zero_phase" and final.start_index == f_idx[0] and len(final.values) == f_idx.size
    np.testing.assert_allclose(final.values, f_vals, atol=1e-12)
    np.testing.assert_allclose(final.z_m, f_pts[:, 2], atol=1e-12)
    assert not on("status", out)
    # what the recorder writes decodes to the same
    again = decode(encode(final), msgtype_of(final))
    np.testing.assert_array_equal(again.values, final.values)


def test_wrench_waits_for_its_pose_and_a_nan_is_reported_without_touching_the_filters(
        spine: tuple[dict[str, Any], SyntheticSweep]) -> None:
    _, sweep = spine
    clean = force_inputs(sweep)
    swapped = list(clean)
    for k in range(0, len(swapped), 2):  # the wrench of a tick before its pose
        swapped[k], swapped[k + 1] = swapped[k + 1], swapped[k]
    bad = wrench_msg(int(sweep.pose_stamps_ns[300]) + 1, math.nan)
    swapped.insert(601, ("wrench", bad))
    reference = run_operator(ForceProcessor, clean)
    out = run_operator(ForceProcessor, swapped)
    assert [m.raw for m in on("spatial", out)] == [m.raw for m in on("spatial", reference)]
    (status,) = on("status", out)
    assert status.code == "nan_input" and "non-finite" in status.detail


def test_samples_without_any_pose_are_reported_live_and_at_the_end(
        spine: tuple[dict[str, Any], SyntheticSweep]) -> None:
    _, sweep = spine
    wrenches = [(p, m) for p, m in force_inputs(sweep) if p == "wrench"][:300]
    out = run_operator(ForceProcessor, wrenches)
    assert not on("spatial", out) and not on("final", out)
    assert [(m.severity, m.code) for m in on("status", out)] == [
        ("warning", "no_pose"), ("error", "no_pose"), ("error", "too_short")]
    assert "no probe pose yet" in on("status", out)[0].detail


def test_probability_frames_are_placed_between_poses(spine: tuple[dict[str, Any], SyntheticSweep]) -> None:
    _, sweep = spine
    out = run_operator(ProbabilityProcessor, probability_inputs(sweep))
    idx, vals, _ = probability_along_spine(sweep.probability, sweep.frame_positions_m, 30.0, zero_phase=False)
    spatial = on("spatial", out)
    assert [m.index for m in spatial] == idx.tolist()
    np.testing.assert_allclose([m.value for m in spatial], vals, atol=1e-9)
    (final,) = on("final", out)
    _, zvals, _ = probability_along_spine(sweep.probability, sweep.frame_positions_m, 30.0, zero_phase=True)
    np.testing.assert_allclose(final.values, zvals, atol=1e-9)


def processed(sweep: SyntheticSweep) -> tuple[list[Any], list[Any]]:
    force = run_operator(ForceProcessor, force_inputs(sweep), config=SMOOTH)
    prob = run_operator(ProbabilityProcessor, probability_inputs(sweep), config=SMOOTH)
    return force, prob


def fusion_inputs(force: list[Any], prob: list[Any], *, finals: bool = True,
                  signals: str = "fusion") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    if signals != "image":
        out += [("force", m) for m in on("spatial", force)]
        out += [("force_final", m) for m in on("final", force)] if finals else []
    if signals != "force":
        out += [("probability", m) for m in on("spatial", prob)]
        out += [("probability_final", m) for m in on("final", prob)] if finals else []
    return out


def segments_of(msg: Any) -> list[LevelSegment]:
    return [LevelSegment(lv, s, e, p) for lv, s, e, p in
            zip(msg.levels, msg.start_m, msg.end_m, msg.position_m, strict=True)]


@pytest.fixture(scope="module")
def signals_of_spine(spine: tuple[dict[str, Any], SyntheticSweep]) -> tuple[list[Any], list[Any]]:
    return processed(spine[1])


def test_fusion_counts_every_level_live_and_at_the_end(spine: tuple[dict[str, Any], SyntheticSweep],
                                                        signals_of_spine: tuple[list[Any], list[Any]]) -> None:
    truth = TruthLevels.from_ground_truth(spine[0])
    force, prob = signals_of_spine
    out = run_operator(LevelFusion, fusion_inputs(force, prob))
    levels = on("levels", out)
    live, final = [m for m in levels if not m.final], [m for m in levels if m.final]
    assert len(final) == 1 and final[0].source == "zero_phase"
    score = score_levels(segments_of(final[0]), truth)
    assert score.all_correct, score
    assert score.mean_distance_mm < 6.0
    # the patient-frame point of each vertebra is the probe tip above it
    assert [p.y for p in final[0].points] == list(final[0].position_m)
    assert all(p.z == pytest.approx(-0.001) for p in final[0].points)
    # live: one estimate per grid point, the count of levels only grows at the probe, the Kalman
    # filter gives each level a spread, and the last one already has them all
    common = {m.index for m in on("spatial", force)} & {m.index for m in on("spatial", prob)}
    assert len(live) == len(common) > 150
    assert all(b.probe_position_m > a.probe_position_m for a, b in itertools.pairwise(live))
    assert live[-1].levels == ["L5", "L4", "L3", "L2", "L1"]
    assert all(0 < s < 0.01 for s in live[-1].position_std_m)
    live_score = score_levels(segments_of(live[-1]), truth)
    assert live_score.fraction_correct >= 0.8
    # the class at the probe as it passes L3's tip
    l3 = truth.tips_m[3]
    at_l3 = min(live, key=lambda m: abs(m.probe_position_m - l3 - 0.015))
    assert at_l3.current_level in ("L3", "L3-L4", "L2-L3")
    assert list(at_l3.class_names) == list(CLASSES)
    msg = final[0]
    assert decode(encode(msg), msgtype_of(msg)).levels == msg.levels


def test_fusion_falls_back_to_the_live_signals_when_no_final_comes(
        signals_of_spine: tuple[list[Any], list[Any]]) -> None:
    force, prob = signals_of_spine
    out = run_operator(LevelFusion, fusion_inputs(force, prob, finals=False), config={"live": False})
    (final,) = on("levels", out)
    assert final.final and final.source == "causal" and final.levels
    assert [m.code for m in on("status", out)] == ["no_final"]


def test_a_sweep_without_peaks_says_it_found_no_level() -> None:
    truth = synthetic_truth(jittered_tips(3))
    sweep = synthetic_sweep(truth, seed=2, bump_n=0.0, drift_n_per_s=0.0, force_noise_n=0.0)
    force = run_operator(ForceProcessor, force_inputs(sweep))
    out = run_operator(LevelFusion, fusion_inputs(force, [], signals="force"), config={"signals": "force"})
    final = [m for m in on("levels", out) if m.final]
    assert final and list(final[0].levels) == []
    assert "no_levels" in [m.code for m in on("status", out)]


def test_fusion_runs_a_trained_tcn_and_refuses_weights_for_other_signals(
        tmp_path: Path, signals_of_spine: tuple[list[Any], list[Any]]) -> None:
    import torch

    from operators.levels.tcn import TcnArchitecture, save_tcn, train_tcn

    torch.set_num_threads(1)
    sequences = []
    for seed in range(6):
        truth = synthetic_truth(jittered_tips(10 + seed))
        sweep = synthetic_sweep(truth, seed=seed, start_m=-0.005)
        idx, vals, _ = probability_along_spine(sweep.probability, sweep.frame_positions_m, 30.0, smooth_cutoff_hz=1.0)
        labels = class_labels(TruthLevels.from_ground_truth(truth), idx * 0.001)
        sequences.append((vals[None].astype(np.float32), labels))
    model, _ = train_tcn(sequences, epochs=6, seed=0, architecture=TcnArchitecture(dropout=0.2))
    weights = tmp_path / "image.pt"
    save_tcn(model, weights, signals="image")
    force, prob = signals_of_spine
    config = {"method": "tcn", "signals": "image", "weights": str(weights), "update_every": 25}
    out = run_operator(LevelFusion, fusion_inputs(force, prob, signals="image"), config=config)
    levels = on("levels", out)
    assert levels[-1].final and levels[-1].method == "tcn" and len(levels[-1].classes) > 150
    assert 3 < len(levels) < 20  # a live estimate every 25 grid points, then the final one
    with pytest.raises(Exception, match="reads 'image' signals"):
        run_operator(LevelFusion, [], config={**config, "signals": "fusion"})
    with pytest.raises(Exception, match="no such weights"):
        run_operator(LevelFusion, [], config={**config, "weights": str(tmp_path / "none.pt")})
