"""Anatomy and population: the interlaminar view, the paramedian saw-tooth, independent draws."""

from __future__ import annotations

import numpy as np
import pytest

from simrig.anatomy.population import (
    BMI_LIMITS,
    SWEEP_START_SPREAD_M,
    draw_subject,
    fat_thickness_m,
    population_markdown,
)
from simrig.anatomy.primitives import lookup_kernels_enabled
from simrig.anatomy.tissues import ACOUSTIC_RANGES
from simrig.anatomy.vertebra import draw_spine
from simrig.patient import LUMBAR_LEVELS, Patient, TissueId
from simrig.sweep import SweepConfig, subject_sweep_span_m

T = TissueId


def midline_column(p: Patient, y_m: float, depth_m: float = 0.095, step_m: float = 1e-4) -> np.ndarray:
    """Labels straight down from the skin at the midline (x of the spine there)."""
    x = float(np.interp(y_m, [v.spinous_y_m for v in p.vertebrae], [v.spinous_x_m for v in p.vertebrae]))
    z0 = float(p.skin_z_m(x, y_m))
    zs = z0 - np.arange(0.0, depth_m, step_m)
    return p.tissue_labels_xyz(np.full_like(zs, x), np.full_like(zs, y_m), zs)


def inside_part(p: Patient, name: str, points_m: np.ndarray) -> bool:
    """Whether any point lies inside a solid of that name (whatever overlaps it)."""
    pts = np.asarray(points_m, dtype=np.float32).T.copy()
    prims = [k for k, n in enumerate(p.solids.names) if n == name]
    assert prims, name
    return any(bool(p.solids.inside(k, pts).any()) for k in prims)


def runs(labels: np.ndarray) -> list[int]:
    """The sequence of distinct tissues met along a line (consecutive repeats collapsed)."""
    keep = np.concatenate([[True], labels[1:] != labels[:-1]])
    return [int(v) for v in labels[keep]]


def test_two_seeds_give_different_fat_for_the_same_bmi() -> None:
    fats = {round(Patient.from_seed(s, bmi=30.0).fat_thickness_m, 6) for s in range(4)}
    assert len(fats) == 4
    assert max(fats) - min(fats) > 0.003  # millimetres apart, not rounding
    # Yet the population median follows BMI.
    assert fat_thickness_m(36.0) > fat_thickness_m(30.0) > fat_thickness_m(22.0)


def test_fat_follows_bmi_with_scatter_over_a_population() -> None:
    draws = [draw_subject(s) for s in range(300)]
    bmi = np.array([d.params.bmi for d in draws])
    fat = np.array([d.fat_thickness_m for d in draws])
    r = float(np.corrcoef(bmi, fat)[0, 1])
    assert 0.5 < r < 0.93, r
    assert BMI_LIMITS[0] <= bmi.min() and bmi.max() <= BMI_LIMITS[1]
    assert (bmi > 35.0).any() and (bmi < 20.0).any()  # the ends of the range are populated
    # Height and the knobs are independent draws: none is a function of another.
    height = np.array([d.params.height_m for d in draws])
    lordosis = np.array([d.params.lordosis_deg for d in draws])
    assert abs(np.corrcoef(height, bmi)[0, 1]) < 0.2 and abs(np.corrcoef(lordosis, bmi)[0, 1]) < 0.2


def test_spacing_follows_height_with_scatter() -> None:
    draws = [draw_subject(s) for s in range(200)]
    height = np.array([d.params.height_m for d in draws])
    spacing = np.array([np.mean(draw_spine(d).spacings_m[1:5]) for d in draws])
    r = float(np.corrcoef(height, spacing)[0, 1])
    assert 0.5 < r < 0.95, r
    assert spacing.min() > 0.030 and spacing.max() < 0.050


def test_l1_is_inside_every_sweep_and_the_start_and_the_end_vary() -> None:
    starts, end_past_l1 = [], []
    for seed in range(200):
        d = draw_subject(seed)
        spine = draw_spine(d)
        start, length = subject_sweep_span_m(d.sweep_start_offset_m, spine.tip_y_m, spine.spacings_m,
                                             end_past_gap=d.sweep_end_past_gap)
        l1, half_gap = spine.tip_y_m[5], 0.5 * spine.spacings_m[5]
        assert start <= spine.tip_y_m[0] + SWEEP_START_SPREAD_M and start >= -SWEEP_START_SPREAD_M
        assert start + length >= l1 + half_gap, seed  # L1 and the gap above it are swept
        assert start + length < spine.tip_y_m[6] + half_gap, seed  # short of T11, which is not modelled
        starts.append(start)
        end_past_l1.append(start + length - l1)
    assert np.ptp(starts) > 0.02  # spread over most of the +-15 mm
    assert np.ptp(end_past_l1) > 0.02  # the end does not say where L1 is
    # The planner's sweep for a built subject agrees with the light-weight draw.
    p = Patient.from_seed(3)
    cfg = SweepConfig.for_patient(p)
    assert cfg.start_patient_xy_m[1] == pytest.approx(p.draw.sweep_start_offset_m)
    assert cfg.start_patient_xy_m[1] + cfg.length_m > p.ground_truth()["spinous_y_m"]["L1"]


@pytest.mark.parametrize(("seed", "bmi"), [(3, None), (8, 35.0), (21, 19.0)])
def test_the_midline_at_a_gap_shows_the_interlaminar_view(seed: int, bmi: float | None) -> None:
    p = Patient.from_seed(seed, bmi=bmi)
    gap = next(g["y_m"] for g in p.ground_truth()["gaps"] if g["name"] == "L3-L4")
    seq = runs(midline_column(p, gap))
    # Skin, fat, ligament, then the flavum, the dural sac with its CSF, and the front of the
    # canal: the disc or the posterior wall of a vertebral body.
    order = [T.LIGAMENT, T.LIGAMENTUM_FLAVUM, T.DURA, T.CSF, T.DURA]
    pos = [seq.index(int(t), seq.index(int(order[i - 1])) + 1 if i else 0) for i, t in enumerate(order)]
    assert pos == sorted(pos), seq
    after = seq[pos[-1] + 1 :]
    assert after and after[0] in (int(T.FAT), int(T.DISC), int(T.BONE)), seq
    assert int(T.DISC) in after or int(T.BONE) in after, seq
    # No muscle between the ligament and the front of the canal.
    between = seq[seq.index(int(T.LIGAMENT)) : pos[-1]]
    assert not {int(T.MUSCLE), int(T.MULTIFIDUS), int(T.ERECTOR_SPINAE)} & set(between), seq


def test_the_midline_over_a_spinous_process_hits_bone_under_the_ligament() -> None:
    p = Patient.from_seed(5)
    for level in LUMBAR_LEVELS:
        v = next(v for v in p.vertebrae if v.level == level)
        seq = runs(midline_column(p, v.spinous_y_m, depth_m=v.spinous_depth_m + 0.003))
        assert seq[-1] == int(T.BONE) and int(T.CSF) not in seq, (level, seq)


def test_a_paramedian_sagittal_line_crosses_the_laminae_at_each_level() -> None:
    for seed in (2, 11):
        p = Patient.from_seed(seed)
        for side in (1.0, -1.0):
            x = side * 0.015
            for v in p.vertebrae[1:6]:
                ys = v.spinous_y_m + np.linspace(-0.015, 0.015, 31)
                zs = v.tip_z_m - np.linspace(0.0, 0.045, 91)
                yy, zz = np.meshgrid(ys, zs, indexing="ij")
                pts = np.stack([np.full(yy.size, x + v.spinous_x_m), yy.ravel(), zz.ravel()], axis=1)
                assert inside_part(p, f"{v.level} lamina", pts), (seed, side, v.level)
        # The articular processes (the facet joints) lie on the same line, between the levels.
        joint = p.ground_truth()["facet_joints"][2]
        ys = joint["y_m"] + np.linspace(-0.01, 0.01, 21)
        zs = float(p.skin_z_m(0.015, joint["y_m"])) - np.linspace(0.0, 0.07, 141)
        yy, zz = np.meshgrid(ys, zs, indexing="ij")
        pts = np.stack([np.full(yy.size, joint["x_m"][0]), yy.ravel(), zz.ravel()], axis=1)
        lower, upper = joint["name"].split("-")[1], joint["name"].split("-")[0]
        assert inside_part(p, f"{lower} superior articular", pts) and inside_part(p, f"{upper} inferior articular", pts)


def test_the_paramedian_bone_line_is_a_saw_tooth() -> None:
    """Along x = 15 mm the bone surface rises and falls once per level (laminae, facet humps)."""
    p = Patient.from_seed(4)
    truth = p.ground_truth()
    ys = np.arange(truth["spinous_y_m"]["L5"], truth["spinous_y_m"]["L1"], 0.0005)
    depth = p.bone_depth_m(np.full(ys.size, 0.015), ys, max_depth_m=0.09)
    assert np.isfinite(depth).mean() > 0.6
    filled = np.where(np.isfinite(depth), depth, np.nanmax(np.where(np.isfinite(depth), depth, np.nan)))
    swing = []
    for lower, upper in zip(p.vertebrae[1:5], p.vertebrae[2:6], strict=True):
        seg = filled[(ys >= lower.spinous_y_m) & (ys < upper.spinous_y_m)]
        swing.append(float(seg.max() - seg.min()))
    assert min(swing) > 0.003, swing  # at least 3 mm of relief per segment


def test_labels_are_deterministic_per_seed() -> None:
    xs = np.linspace(-0.04, 0.04, 81)
    zs = np.linspace(0.0, -0.08, 161)

    def frame(p: Patient) -> np.ndarray:
        y = p.ground_truth()["gaps"][3]["y_m"]
        xx, zz = np.meshgrid(xs, zs + float(p.skin_z_m(0.0, y)), indexing="ij")
        return p.tissue_labels_xyz(xx, np.full_like(xx, y), zz)

    a, b, c = frame(Patient.from_seed(13)), frame(Patient.from_seed(13)), frame(Patient.from_seed(14))
    np.testing.assert_array_equal(a, b)
    assert (a != c).mean() > 0.01
    assert {int(T.LIGAMENTUM_FLAVUM), int(T.CSF), int(T.MULTIFIDUS), int(T.FASCIA)} <= set(np.unique(a).tolist())


def test_shapes_vary_per_vertebra_not_one_template_scaled() -> None:
    a, b = draw_spine(draw_subject(1)), draw_spine(draw_subject(2))

    def proportions(spine_shapes: tuple) -> np.ndarray:  # type: ignore[type-arg]
        return np.array([[s.canal_width_mm / s.body_width_mm, s.spinous_length_mm / s.body_depth_mm,
                          s.lamina_height_mm / s.body_height_mm] for s in spine_shapes[1:6]])

    pa, pb = proportions(a.shapes), proportions(b.shapes)
    assert np.abs(pa - pb).max() > 0.03  # subjects differ in proportions, not only in size
    l3, l4 = a.shapes[3], a.shapes[2]
    assert l3.spinous_height_mm / l3.body_height_mm != pytest.approx(l4.spinous_height_mm / l4.body_height_mm, rel=1e-3)


def test_tissue_acoustics_are_drawn_per_subject_within_their_ranges() -> None:
    speeds = []
    for seed in range(30):
        p = Patient.from_seed(seed) if seed < 2 else None
        d = draw_subject(seed)
        for name, (lo, hi) in ACOUSTIC_RANGES.items():
            assert lo <= getattr(d.acoustics, name) <= hi
        speeds.append(d.acoustics.fat_sound_speed_m_s)
        if p is not None:
            assert p.tissues[T.FAT].sound_speed_m_s == d.acoustics.fat_sound_speed_m_s
            assert p.tissues[T.FAT].impedance_mrayl == pytest.approx(0.935 * d.acoustics.fat_sound_speed_m_s / 1000)
    assert np.std(speeds) > 5.0


def test_population_table_is_generated() -> None:
    text = population_markdown(12)
    assert "| fat_mm |" in text and "correlation fat vs BMI" in text
    assert "subjects with L1 beyond the sweep end | 0.000 |" in text


def test_the_planner_follows_the_subject_unless_told_a_length() -> None:
    from simrig.ops.sweep_planner import SweepPlanner
    from sonoflow.harness import run_operator

    tick_ns = 50_000_000
    own = run_operator(SweepPlanner, config={"speed_mm_s": 50}, timers={"tick": tick_ns}, seed=4)
    ys = [m.target.position.y for _, m in own]
    p = Patient.from_seed(4)
    assert ys[0] == pytest.approx(p.draw.sweep_start_offset_m, abs=1e-9) and ys[0] != 0.0
    assert max(ys) > p.ground_truth()["spinous_y_m"]["L1"] + 0.5 * p.spacings_m[5]
    fixed = run_operator(SweepPlanner, config={"speed_mm_s": 50, "length_mm": 30}, timers={"tick": tick_ns}, seed=4)
    fixed_ys = [m.target.position.y for _, m in fixed]
    assert fixed_ys[0] == 0.0 and max(fixed_ys) == pytest.approx(0.030, abs=1e-9)


@pytest.mark.parametrize("path", ["numba", "numpy"])
@pytest.mark.parametrize("seed", [3, 7])
def test_the_cell_grid_lookup_gives_the_labels_of_the_primitive_tests(
    seed: int, path: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The precomputed cells (labels_all, compiled kernel or numpy path) agree point for point with
    testing every primitive (labels_at), on random points of the whole grid and on dense lines
    through the bones."""
    if path == "numba":
        pytest.importorskip("numba")
    monkeypatch.setenv("SIMRIG_US_KERNELS", path)
    assert lookup_kernels_enabled() == (path == "numba")
    p = Patient.from_seed(seed)
    cells = p.solids.cells
    rng = np.random.default_rng(seed)
    lo = cells.origin_m.astype(np.float64)
    hi = lo + np.array(cells.shape) / cells.inv_cell
    pts = rng.uniform(lo - 0.005, hi + 0.005, (60000, 3)).astype(np.float32)
    x, y, z = (np.ascontiguousarray(pts[:, a]) for a in range(3))
    assert np.array_equal(p.solids.labels_all(x, y, z), p.solids.labels_at(x, y, z, p.solids.all))
    # A transverse grid of 0.05 mm through L3 (surfaces, shells and cores crossed everywhere).
    v = next(v for v in p.vertebrae if v.level == "L3")
    gx, gz = np.meshgrid(np.arange(-0.03, 0.03, 5e-5), v.tip_z_m - np.arange(0.0, 0.06, 5e-5), indexing="ij")
    gx, gz = gx.astype(np.float32), gz.astype(np.float32)
    gy = np.full_like(gx, np.float32(v.spinous_y_m + 0.002))
    fast = p.solids.labels_all(gx, gy, gz)
    assert np.array_equal(fast, p.solids.labels_at(gx, gy, gz, p.solids.all))
    assert len(np.unique(fast)) >= 4  # the grid does meet several solids
    assert (cells.labels < 0).mean() < 0.15  # most cells are decided


def test_the_compiled_soft_tissue_lookup_gives_the_numpy_paths_labels_and_depth(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Random points over the whole back (every layer, compartment, septum and ligament), with
    NaN and infinite coordinates: the same labels and the same depth bits by either path."""
    pytest.importorskip("numba")
    p = Patient.from_seed(11)
    rng = np.random.default_rng(11)
    n = 100_000
    x = rng.uniform(-0.09, 0.09, n).astype(np.float32)
    y = rng.uniform(-0.1, 0.35, n).astype(np.float32)
    z = rng.uniform(-0.12, 0.03, n).astype(np.float32)
    x[:3], y[3:6], z[6:9], y[9], y[10] = np.nan, np.nan, np.nan, np.inf, -np.inf
    found = {}
    for path in ("numba", "numpy"):
        monkeypatch.setenv("SIMRIG_US_KERNELS", path)
        with np.errstate(invalid="ignore"):
            labels, depth = p.soft.labels(x, y, z)
        found[path] = (labels, depth.view(np.uint32))
    assert np.array_equal(found["numba"][0], found["numpy"][0])
    assert np.array_equal(found["numba"][1], found["numpy"][1])
    assert set(np.unique(found["numpy"][0])) >= {int(t) for t in (
        TissueId.AIR, TissueId.SKIN, TissueId.FAT, TissueId.FASCIA, TissueId.MULTIFIDUS,
        TissueId.ERECTOR_SPINAE, TissueId.MUSCLE, TissueId.LIGAMENT, TissueId.FAT_SEPTUM)}
