"""The planner's pure cores (seed ch. 8, eq. 8.1-8.6): coverage, energies, optimisers, occlusion."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import logit

from operators.planning.geometry import (
    PlanningError,
    Poses,
    ProbeModel,
    Voi,
    coverage_matrix,
    default_candidates,
    image_points_m,
    tilt_grid,
    world_from_probe,
)
from operators.planning.objectives import (
    Coefficients,
    occlusion_penalty,
    rescan_cost,
    shadow_reduction_energy,
    volume_coverage_energy,
)
from operators.planning.occlusion import VoxelConfidence, frame_voxel_means
from operators.planning.optimise import (
    order_path,
    perpendicular_plan,
    random_plan,
    scan_time_s,
    select_until_covered,
    shadow_reduction_plan,
    volume_coverage_plan,
)

VOI = Voi()
PROBE = ProbeModel()


def one(x: float, y: float, tilt: float) -> Poses:
    return Poses(np.array([x]), np.array([y]), np.array([tilt]))


def test_the_seed_grid_and_tilts() -> None:
    assert VOI.shape == (8, 10, 6) and VOI.n_voxels == 480
    np.testing.assert_allclose(tilt_grid(), np.arange(-35, 40, 5))
    assert tilt_grid(10.0, 35.0).max() == 30.0  # never beyond the seed's 35 degrees
    assert VOI.size_m[2] == pytest.approx(0.010)  # 6 layers of 1 cm: the focus (2.5 cm) at 2.5 layers


@pytest.mark.parametrize(("lo", "hi", "shape", "what"), [
    ((0.0, 0.0, 0.0), (0.0, 0.01, 0.01), (2, 2, 2), "axis x"),
    ((0.0, 0.0, 0.0), (0.01, 0.01, 0.01), (2, 0, 2), "axis y has 0 voxels"),
    ((0.0, 0.0, math.nan), (0.01, 0.01, 0.01), (2, 2, 2), "axis z"),
])
def test_a_degenerate_volume_of_interest_is_refused(lo: tuple[float, float, float], hi: tuple[float, float, float],
                                                    shape: tuple[int, int, int], what: str) -> None:
    with pytest.raises(PlanningError, match=what):
        Voi(lo, hi, shape)


def test_the_pose_puts_the_face_on_the_surface_and_tilts_the_beam_towards_plus_y() -> None:
    m = world_from_probe(0.01, 0.02, 30.0)
    np.testing.assert_allclose(m[:3, 3], (0.01, 0.02, 0.0))
    np.testing.assert_allclose(m[:3, 2], (0.0, math.sin(math.radians(30)), -math.cos(math.radians(30))), atol=1e-12)
    np.testing.assert_allclose(m[:3, 0], (-1.0, 0.0, 0.0), atol=1e-12)  # the array stays across the sweep
    assert np.linalg.det(m[:3, :3]) == pytest.approx(1.0)


def test_a_perpendicular_pose_covers_its_row_of_voxels_best_at_the_focus() -> None:
    d = coverage_matrix(one(0.0, 0.002, 0.0), VOI, PROBE).reshape(VOI.shape)
    row = d[:, 5, :]  # y voxel 5 spans 0..4 mm
    assert (row > 0).all() and (np.delete(d, 5, axis=1) == 0).all()
    layer_value = row[0, ::-1]  # from the surface down: depth centres 5, 15, ... 55 mm
    expected = 1 - np.abs(np.array([5, 15, 25, 35, 45, 55]) - 25) / 100
    np.testing.assert_allclose(layer_value, expected)
    assert layer_value.argmax() == 2  # the focal layer


def test_a_tilted_pose_reaches_under_a_structure_from_the_side() -> None:
    """Voxels under a block at y in -4..4 mm, 30..50 mm deep: a perpendicular pose beside the block
    never meets them; tilted from y = 22 mm towards -y it does, passing beside the block's top."""
    centres = VOI.centres_m()
    under = (np.abs(centres[:, 1]) < 0.004) & (centres[:, 2] < -0.050)
    beside = coverage_matrix(one(0.0, 0.022, 0.0), VOI, PROBE)[0]
    tilted = coverage_matrix(one(0.0, 0.022, -25.0), VOI, PROBE)[0]
    assert beside[under].sum() == 0
    assert tilted[under].sum() > 0
    # and the tilted plane passes above the block's top corner only beside it: at 30 mm depth it is at
    # y = 22 - 30 tan 25 = 8 mm, clear of the block
    assert 0.022 - 0.030 * math.tan(math.radians(25)) > 0.004


def test_coverage_energy_gradient_matches_finite_differences() -> None:
    cand = default_candidates(VOI, PROBE, y_step_m=0.008, tilt_deg=(-20.0, 0.0, 20.0))
    d = coverage_matrix(cand, VOI, PROBE)
    rng = np.random.default_rng(1)
    a = rng.normal(-3.0, 1.0, len(cand))
    e, g = volume_coverage_energy(a, d)
    for i in rng.choice(len(cand), 5, replace=False):
        h = np.zeros_like(a)
        h[i] = 1e-6
        fd = (volume_coverage_energy(a + h, d)[0] - volume_coverage_energy(a - h, d)[0]) / 2e-6
        assert g[i] == pytest.approx(fd, rel=1e-4, abs=1e-7)
    occ = np.zeros(VOI.n_voxels, bool)
    occ[:50] = True
    pen = occlusion_penalty(cand.as_array(), cand.as_array()[:3], (0.004, 0.004, 10.0))
    res = rescan_cost(d, ~occ)
    e2, g2 = shadow_reduction_energy(a, d, occ, pen, res)
    i = int(np.argmax(np.abs(g2)))
    h = np.zeros_like(a)
    h[i] = 1e-6
    up, down = shadow_reduction_energy(a + h, d, occ, pen, res)[0], shadow_reduction_energy(a - h, d, occ, pen, res)[0]
    fd = (up - down) / 2e-6
    assert g2[i] == pytest.approx(fd, rel=1e-4)
    assert e > 0 and e2 > 0


def test_evenness_term_prefers_even_coverage() -> None:
    """Two plans of equal total coverage: the even one has the lower E_VC (eq. 8.3's regulariser)."""
    d = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    even = logit(np.array([0.5, 0.5, 1e-9]))
    lopsided = logit(np.array([0.5, 1e-9, 0.5]))
    c = Coefficients(c1=1.0, c2=1.0, c3=0.0)
    assert volume_coverage_energy(even, d, c)[0] < volume_coverage_energy(lopsided, d, c)[0]


def test_occlusion_penalty_is_one_at_an_occluding_pose_and_falls_away() -> None:
    occ = np.array([[0.0, 0.0, 0.0]])
    cand = np.array([[0.0, 0.0, 0.0], [0.0, 0.004, 0.0], [0.0, 0.0, 20.0], [0.0, 0.02, 0.0]])
    g = occlusion_penalty(cand, occ, (0.004, 0.004, 10.0))
    assert g[0] == pytest.approx(1.0) and g[1] == pytest.approx(math.exp(-0.5))
    assert g[2] == pytest.approx(math.exp(-2.0)) and g[3] < 1e-5
    seed_form = occlusion_penalty(cand, occ, (0.004, 0.004, math.inf))  # eq. 8.6 over (x, y) only
    assert seed_form[2] == pytest.approx(1.0)


def test_the_volume_coverage_optimiser_improves_its_energy_and_covers_the_box() -> None:
    cand = default_candidates(VOI, PROBE, y_step_m=0.004, tilt_deg=tilt_grid(10.0))
    d = coverage_matrix(cand, VOI, PROBE)
    plan = volume_coverage_plan(cand, d, max_iter=100)
    assert plan.optimised is not None and plan.optimised.energy_end < plan.optimised.energy_start
    got = coverage_matrix(plan.poses, VOI, PROBE).sum(axis=0)
    reachable = d.sum(axis=0) >= 0.3
    assert (got[reachable] >= 0.3).all()  # the stopping rule: every reachable voxel at 0.3
    assert len(plan) < len(cand) // 4  # and it did not take everything
    again = volume_coverage_plan(cand, d, max_iter=100)
    np.testing.assert_array_equal(plan.poses.as_array(), again.poses.as_array())  # deterministic


def test_select_until_covered_stops_as_soon_as_every_voxel_is_covered() -> None:
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.5]])
    assert select_until_covered(d, np.array([2, 3, 0, 1])).tolist() == [2, 3]
    assert select_until_covered(d, np.array([0, 1, 3, 2])).tolist() == [0, 1, 3]


def synthetic_sweep(plan_poses: Poses, shadow: tuple[float, float] = (-0.006, 0.006)) -> VoxelConfidence:
    """Confidence maps of a sweep over a block whose shadow spans y in ``shadow`` below 30 mm: 1 above
    and beside, 0.1 in the shadow (geometric, per pixel)."""
    vc = VoxelConfidence(VOI)
    rows, cols, ax, lat = 100, 32, 0.001, 0.001
    for x, y, t in plan_poses.as_array():
        m = world_from_probe(float(x), float(y), float(t))
        pts = image_points_m(m, rows, cols, ax, lat)
        shadowed = (pts[:, 1] > shadow[0]) & (pts[:, 1] < shadow[1]) & (pts[:, 2] < -0.030)
        # a pixel is in the shadow when its line passed through the block: here, when the line entered
        # the shadow region from above its top (30 mm) within the block's y span
        top_y = y + 0.030 * math.tan(math.radians(t))
        blocked = shadowed & (shadow[0] < top_y < shadow[1])
        conf = np.where(blocked, 0.1, 1.0).reshape(rows, cols)
        vc.add(conf, m, ax, lat, (float(x), float(y), float(t)))
    return vc


def test_occlusion_from_confidence_maps_and_the_shadow_pass_looks_from_the_side() -> None:
    first = perpendicular_plan(VOI, 20)
    vc = synthetic_sweep(first.poses)
    occ = vc.occluded()
    assert occ.any() and not (occ & vc.covered()).any()
    centres = VOI.centres_m()
    assert (np.abs(centres[occ, 1]) < 0.006).all() and (centres[occ, 2] < -0.030).all()
    assert len(vc.occluding_poses()) > 0
    assert (np.abs(vc.occluding_poses().y_m) < 0.006).all()
    cand = default_candidates(VOI, PROBE, y_step_m=0.004, tilt_deg=tilt_grid(10.0))
    d = coverage_matrix(cand, VOI, PROBE)
    second = shadow_reduction_plan(cand, d, ~vc.covered(), vc.covered(), vc.occluding_poses(), max_iter=100)
    assert second.optimised is not None and second.optimised.energy_end < second.optimised.energy_start
    assert len(second) > 0 and (second.poses.tilt_deg != 0).all()  # no perpendicular re-look
    both = synthetic_sweep(first.poses.concat(second.poses))
    assert both.covered().sum() > vc.covered().sum()  # the shadow pass uncovers occluded voxels
    again = shadow_reduction_plan(cand, d, ~vc.covered(), vc.covered(), vc.occluding_poses(), max_iter=100)
    np.testing.assert_array_equal(second.poses.as_array(), again.poses.as_array())


def test_frame_voxel_means_bins_a_frame_into_its_voxels() -> None:
    m = world_from_probe(0.0, 0.002, 0.0)
    means = frame_voxel_means(np.full((100, 32), 0.7), m, 0.001, 0.001, VOI).reshape(VOI.shape)
    assert np.nanmax(np.abs(means[:, 5, :] - 0.7)) < 1e-12
    assert np.isnan(np.delete(means, 5, axis=1)).all()
    with pytest.raises(PlanningError, match="NaN"):
        frame_voxel_means(np.full((10, 10), np.nan), m, 0.001, 0.001, VOI)


def test_baselines_order_and_scan_time() -> None:
    perp = perpendicular_plan(VOI, 80)
    assert len(perp) == 80 and (perp.poses.tilt_deg == 0).all()
    assert np.all(np.diff(perp.poses.y_m) > 0)
    cand = default_candidates(VOI, PROBE)
    r1 = random_plan(cand, 30, np.random.default_rng(5))
    r2 = random_plan(cand, 30, np.random.default_rng(5))
    np.testing.assert_array_equal(r1.poses.as_array(), r2.poses.as_array())
    # 80 poses 0.5 mm apart at 20 mm/s plus 0.2 s each
    assert scan_time_s(perp.poses) == pytest.approx(79 * 0.0005 / 0.02 + 80 * 0.2)
    scrambled = cand.take(np.random.default_rng(0).permutation(len(cand))[:40])
    assert scan_time_s(order_path(scrambled)) < scan_time_s(scrambled)
    with pytest.raises(PlanningError):
        random_plan(cand, len(cand) + 1, np.random.default_rng(0))
