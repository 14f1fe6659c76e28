"""Facet plane identification on hand-made probability sequences, and the evaluation's arithmetic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operators.facets.evaluate import JointResult, bmi_group, summarise
from operators.facets.plane import FacetPlaneError, NoFacetPlane, facet_runs, identify_plane


def straight_sweep(n: int, step_m: float = 0.001) -> np.ndarray:
    """Poses along +y, probe x along the spine, 1 mm apart."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    poses[:, 1, 3] = np.arange(n) * step_m
    poses[:, 0, 3] = 0.015
    return poses


def test_runs_are_consecutive_frames_at_or_above_threshold() -> None:
    p = np.array([0.1, 0.6, 0.7, 0.2, 0.5, 0.5, 0.5, 0.9, 0.0, 0.8])
    assert facet_runs(p, 0.5, 1) == [(1, 3), (4, 8), (9, 10)]
    assert facet_runs(p, 0.5, 3) == [(4, 8)]


def test_plane_is_the_weighted_centre_of_the_most_confident_run() -> None:
    poses = straight_sweep(30)
    p = np.zeros(30)
    p[3:6] = 0.95  # short and sure: sum 2.85
    p[14:22] = [0.6, 0.7, 0.8, 0.9, 0.9, 0.8, 0.7, 0.6]  # long: sum 6.0, symmetric about 17.5
    plane = identify_plane(p, poses)
    assert (plane.start, plane.stop) == (14, 22)
    assert plane.pose[1, 3] == pytest.approx(0.0175)
    assert plane.score == pytest.approx(6.0)
    assert plane.centre_index in (17, 18)
    np.testing.assert_allclose(plane.pose[:3, :3], poses[17, :3, :3])


def test_skewed_run_moves_the_plane_towards_the_confident_end() -> None:
    poses = straight_sweep(20)
    p = np.zeros(20)
    p[5:10] = [0.5, 0.5, 0.5, 0.5, 1.0]
    plane = identify_plane(p, poses)
    expected = float(np.dot(p[5:10], np.arange(5, 10)) / p[5:10].sum()) * 0.001
    assert plane.pose[1, 3] == pytest.approx(expected)
    assert plane.pose[1, 3] > 0.007  # the unweighted centre


def test_blips_shorter_than_min_run_are_ignored() -> None:
    poses = straight_sweep(20)
    p = np.zeros(20)
    p[2] = 0.99
    p[10:14] = 0.6
    assert identify_plane(p, poses, min_run_frames=3).start == 10
    assert identify_plane(p, poses, min_run_frames=1).start == 10  # 2.4 > 0.99


def test_no_facet_frames_is_a_clear_reason() -> None:
    poses = straight_sweep(12)
    p = np.full(12, 0.2)
    p[7] = 0.45
    with pytest.raises(NoFacetPlane, match=r"highest 0\.45 at frame 7"):
        identify_plane(p, poses)
    p[7:9] = 0.8
    with pytest.raises(NoFacetPlane, match="longest run 2"):
        identify_plane(p, poses, min_run_frames=3)
    with pytest.raises(NoFacetPlane, match="no frames"):
        identify_plane(np.zeros(0), np.zeros((0, 4, 4)))


@pytest.mark.parametrize(("p", "poses", "match"), [
    (np.full((3, 2), 0.5), straight_sweep(3), "one value per frame"),
    (np.full(3, 0.5), straight_sweep(4), r"expected \(3, 4, 4\)"),
    (np.array([0.5, 1.2, 0.1]), straight_sweep(3), r"probability\[1\] = 1.2"),
    (np.array([0.5, np.nan, 0.1]), straight_sweep(3), r"probability\[1\]"),
])
def test_bad_input_says_what_and_where(p: np.ndarray, poses: np.ndarray, match: str) -> None:
    with pytest.raises(FacetPlaneError, match=match):
        identify_plane(p, poses)


def test_non_finite_pose_is_refused() -> None:
    poses = straight_sweep(5)
    poses[3, 0, 3] = np.inf
    with pytest.raises(FacetPlaneError, match=r"poses\[3\]"):
        identify_plane(np.full(5, 0.9), poses)


def _result(error_mm: float) -> JointResult:
    return JointResult(1, 22.0, "L4-L5", "left", "classifier", error_mm, error_mm, 0.0, "" if error_mm == error_mm
                       else "no run")


def test_summary_counts_within_5_mm_and_misses() -> None:
    s = summarise([_result(1.0), _result(3.0), _result(5.0), _result(9.0), _result(math.nan)])
    assert (s["joints"], s["within"], s["no_plane"]) == (5, 3, 1)
    assert s["within_mean_mm"] == pytest.approx(3.0)
    assert s["rest_mean_mm"] == pytest.approx(9.0)
    assert s["mean_mm"] == pytest.approx(4.5)


def test_bmi_groups() -> None:
    assert [bmi_group(b) for b in (18.0, 24.99, 25.0, 29.9, 30.0, 41.0)] == ["<25", "<25", "25-30", "25-30", ">=30",
                                                                             ">=30"]
    with pytest.raises(ValueError, match="not a BMI"):
        bmi_group(float("nan"))


def test_roc_auc_against_pairs() -> None:
    from operators.facets.evaluate import roc_auc

    rng = np.random.default_rng(0)
    labels = rng.integers(0, 2, 40)
    score = np.round(rng.random(40) + 0.3 * labels, 1)  # ties on purpose
    pos, neg = score[labels == 1], score[labels == 0]
    pairs = np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg])
    assert roc_auc(labels, score) == pytest.approx(pairs)
    assert roc_auc(np.array([1, 1, 0]), np.array([0.9, 0.8, 0.1])) == 1.0
    assert math.isnan(roc_auc(np.zeros(3), np.ones(3)))


def test_gate_drops_a_neighbouring_joints_run() -> None:
    poses = straight_sweep(50)  # 0..49 mm
    p = np.zeros(50)
    p[20:26] = 0.8  # the target, centre 22.5 mm: sum 4.8
    p[40:50] = 0.9  # the neighbour at the sweep's end, centre 44.5 mm: sum 9.0
    assert identify_plane(p, poses).start == 40
    expected = poses[25, :3, 3]  # the robot expected the joint at 25 mm
    plane = identify_plane(p, poses, expected_position_m=expected)
    assert plane.start == 20 and plane.pose[1, 3] == pytest.approx(0.0225)
    with pytest.raises(NoFacetPlane, match=r"all farther than 17\.5 mm .*\(\+19\.5 mm\)"):
        identify_plane(np.where(np.arange(50) >= 40, 0.9, 0.0), poses, expected_position_m=expected)
    with pytest.raises(FacetPlaneError, match="expected_position_m"):
        identify_plane(p, poses, expected_position_m=np.array([0.0, np.nan, 0.0]))
