"""The ultrasound emulator against the physics it claims (seed ch. 5, eq. 7.1, Fig. 5.16)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from simrig.patient import TISSUES, Patient, Tissue, TissueId
from simrig.ultrasound import (
    Phantom,
    PhantomBox,
    ProbeGeometry,
    apply_psf,
    axial_sigma_m,
    echo_amplitudes,
    envelope,
    envelope_from_rf,
    extra_push_m,
    homogeneous_tissue,
    lateral_beam_sigma_m,
    probe_pose,
    render_frame,
    render_frame_reference,
    scan_convert,
    scanline_properties,
    time_gain,
)

LINEAR = ProbeGeometry.linear()
DEEP = -1.0  # a box bottom far below any image


def straight_down(x_m: float = 0.0, y_m: float = 0.0, z_m: float = 0.0) -> np.ndarray:
    """Transverse probe on a flat phantom: probe x = -patient x, beam -z."""
    pose = np.diag([-1.0, 1.0, -1.0, 1.0])
    pose[:3, 3] = (x_m, y_m, z_m)
    return pose


def envelope_of(
    medium: Phantom | Patient, pose: np.ndarray, probe: ProbeGeometry = LINEAR, force_n: float = 2.0
) -> np.ndarray:
    """Envelope (lines, samples) before TGC and log compression."""
    props = scanline_properties(medium, pose, probe, force_n=force_n)
    return envelope(apply_psf(echo_amplitudes(props, medium.tissues, probe), probe))


def resolution_cell_m(probe: ProbeGeometry) -> float:
    return max(probe.sample_spacing_m, 2.0 * math.sqrt(2.0 * math.log(2.0)) * axial_sigma_m(probe))


def peak_depth_m(env: np.ndarray, lines: slice, lo_m: float, hi_m: float, probe: ProbeGeometry = LINEAR) -> float:
    du = probe.sample_spacing_m
    a, b = int(lo_m / du), int(hi_m / du)
    return float(np.median(a + np.argmax(env[lines, a:b], axis=1)) * du)


# --------------------------------------------------------------------------- speckle


def test_fully_developed_speckle_has_rayleigh_snr() -> None:
    phantom = Phantom(tissues=homogeneous_tissue(attenuation_db_cm_mhz=0.0), speckle_seed=3)
    env = envelope_of(phantom, straight_down())[16:-16, 40:-20].astype(np.float64)
    snr = env.mean() / env.std()
    assert snr == pytest.approx(math.sqrt(math.pi / (4.0 - math.pi)), rel=0.10)  # 1.91


def test_sparse_scatterers_give_partially_developed_speckle() -> None:
    sparse = Phantom(tissues=homogeneous_tissue(attenuation_db_cm_mhz=0.0, density_mm3=5.0), speckle_seed=3)
    env = envelope_of(sparse, straight_down())[16:-16, 40:-20].astype(np.float64)
    assert env.mean() / env.std() < 1.6


def test_same_pose_same_speckle_and_motion_decorrelates_it() -> None:
    phantom = Phantom(tissues=homogeneous_tissue(attenuation_db_cm_mhz=0.3), speckle_seed=5)
    shift = 20  # scanlines, about 3 mm
    a = envelope_of(phantom, straight_down())
    np.testing.assert_array_equal(a, envelope_of(phantom, straight_down()))
    b = envelope_of(phantom, straight_down(x_m=-shift * LINEAR.line_pitch_m))  # probe x = -patient x
    c = envelope_of(phantom, straight_down(y_m=0.001))  # 1 mm out of plane

    def corr(p: np.ndarray, q: np.ndarray) -> float:
        # Speckle only: each depth divided by its mean (attenuation is common to both).
        p, q = p[:, 20:-20] / p[:, 20:-20].mean(axis=0), q[:, 20:-20] / q[:, 20:-20].mean(axis=0)
        return float(np.corrcoef(p.ravel(), q.ravel())[0, 1])

    assert abs(corr(a, b)) < 0.1  # the same pixels now show other tissue ...
    assert corr(a[shift + 10 : -10], b[10 : -shift - 10]) > 0.95  # ... because the speckle moved with it
    assert abs(corr(a, c)) < 0.1  # out of plane it is simply new speckle


def test_same_seed_same_bytes_other_seed_other_frame() -> None:
    y = Patient.from_seed(21).ground_truth()["spinous_y_m"]["L3"]
    first = render_frame(Patient.from_seed(21), probe_pose(Patient.from_seed(21), y), LINEAR, force_n=2.0)
    again = render_frame(Patient.from_seed(21), probe_pose(Patient.from_seed(21), y), LINEAR, force_n=2.0)
    assert first.bmode.tobytes() == again.bmode.tobytes()
    assert first.bmode.dtype == np.uint8 and first.bmode.shape == (LINEAR.n_samples, LINEAR.n_lines)
    other_patient = Patient.from_seed(22)
    other = render_frame(other_patient, probe_pose(other_patient, y), LINEAR, force_n=2.0)
    assert np.mean(first.bmode != other.bmode) > 0.5
    # The noise option is seeded too.
    same = Patient.from_seed(21)
    n1 = render_frame(same, probe_pose(same, y), LINEAR, force_n=2.0, noise_rng=np.random.default_rng(1))
    n2 = render_frame(same, probe_pose(same, y), LINEAR, force_n=2.0, noise_rng=np.random.default_rng(1))
    assert n1.bmode.tobytes() == n2.bmode.tobytes() != first.bmode.tobytes()


# --------------------------------------------------------------------------- geometry of echoes


def test_interface_appears_at_its_depth() -> None:
    bone = PhantomBox(int(TissueId.BONE), (-1.0, -1.0, DEEP), (1.0, 1.0, -0.030))
    phantom = Phantom(boxes=(bone,), tissues=homogeneous_tissue())
    env = envelope_of(phantom, straight_down())
    assert peak_depth_m(env, slice(20, -20), 0.02, 0.04) == pytest.approx(0.030, abs=resolution_cell_m(LINEAR))


def test_faster_tissue_pulls_deeper_structures_up_by_the_predicted_amount() -> None:
    fast = Tissue("fast", 1.60, 1800.0, 0.5, 5000.0, 1.0)  # same impedance: no echo of its own
    tissues = (*homogeneous_tissue(), fast)
    boxes = (
        PhantomBox(len(tissues) - 1, (0.0, -1.0, -0.020), (1.0, 1.0, -0.010)),  # patient x > 0 only
        PhantomBox(int(TissueId.BONE), (-1.0, -1.0, DEEP), (1.0, 1.0, -0.030)),
    )
    env = envelope_of(Phantom(boxes=boxes, tissues=tissues), straight_down())
    # Probe x = -patient x: lines 0..127 look through the fast block.
    through = peak_depth_m(env, slice(10, 110), 0.02, 0.04)
    beside = peak_depth_m(env, slice(146, 246), 0.02, 0.04)
    predicted = 0.010 * (1.0 - 1540.0 / 1800.0)  # 1.44 mm
    assert beside == pytest.approx(0.030, abs=resolution_cell_m(LINEAR))
    assert beside - through == pytest.approx(predicted, abs=resolution_cell_m(LINEAR))


def test_tissue_compression_follows_eq_7_1() -> None:
    stiffness = 120e3
    fascia = PhantomBox(int(TissueId.LIGAMENT), (-1.0, -1.0, DEEP), (1.0, 1.0, -0.010))
    bone = PhantomBox(int(TissueId.BONE), (-1.0, -1.0, DEEP), (1.0, 1.0, -0.030))
    tissues = tuple(
        replace(t, sound_speed_m_s=1540.0, impedance_mrayl=2.2) if i == TissueId.LIGAMENT else t
        for i, t in enumerate(homogeneous_tissue())
    )
    phantom = Phantom(boxes=(fascia, bone), tissues=tissues, soft_tissue_modulus_pa=stiffness)
    force = 10.0
    props = scanline_properties(phantom, straight_down(), LINEAR, force_n=force)
    support = float(props.support_m[0])
    assert support == pytest.approx(0.030, abs=LINEAR.sample_spacing_m)
    # Every column rests on the bone: F = A E (exp(g d / D) - 1) / g  =>  d = D / g ln(1 + g F / (A E)).
    area = LINEAR.aperture_m * LINEAR.elevation_m
    g = phantom.soft_tissue_stiffening
    indent = support / g * math.log(1.0 + g * force / (area * stiffness))
    assert 0.003 < indent < 0.012
    np.testing.assert_allclose(props.indentation_m, indent, rtol=1e-4)
    env = envelope_of(phantom, straight_down(), force_n=force)
    cell = resolution_cell_m(LINEAR)
    # The bone does not move; the probe comes closer by the indentation ...
    assert peak_depth_m(env, slice(20, -20), 0.015, 0.035) == pytest.approx(0.030 - indent, abs=cell)
    # ... and the tissue above it is squeezed uniformly: zero displacement at the bone.
    assert peak_depth_m(env, slice(20, -20), 0.003, 0.012) == pytest.approx(0.010 * (0.030 - indent) / 0.030, abs=cell)


def test_force_inversion_matches_the_layer_law() -> None:
    phantom = Phantom(soft_tissue_modulus_pa=50e3)
    gap = np.zeros(LINEAR.n_lines)
    support = np.full(LINEAR.n_lines, 0.02)
    push = extra_push_m(5.0, gap, support, LINEAR, phantom)
    pressure = 50e3 * np.expm1(3.0 * push / 0.02) / 3.0
    assert pressure * LINEAR.aperture_m * LINEAR.elevation_m == pytest.approx(5.0, rel=1e-4)
    # A pose already pressed in deep enough needs no extra push.
    assert extra_push_m(5.0, gap - 2 * push, support, LINEAR, phantom) == 0.0


# --------------------------------------------------------------------------- amplitudes


def test_bone_reflects_with_the_impedance_coefficient_and_shadows() -> None:
    bone = PhantomBox(int(TissueId.BONE), (-1.0, -1.0, DEEP), (1.0, 1.0, -0.015))
    # No scatter from the bone itself, so that the echo at its surface is the specular one.
    tissues = tuple(
        replace(t, scatterer_strength=0.0) if t.is_bone else t for t in homogeneous_tissue(attenuation_db_cm_mhz=0.0)
    )
    phantom = Phantom(boxes=(bone,), tissues=tissues)
    probe = replace(LINEAR, transducer_reflection=0.0)
    props = scanline_properties(phantom, straight_down(), probe, force_n=2.0)
    echo = echo_amplitudes(props, phantom.tissues, probe)
    z1, z2 = tissues[TissueId.MUSCLE].impedance_mrayl, tissues[TissueId.BONE].impedance_mrayl
    z0 = tissues[TissueId.GEL].impedance_mrayl
    # Amplitude (Z2-Z1)/(Z2+Z1), after passing the gel-phantom interface both ways (1 - R0).
    expected = (z2 - z1) / (z2 + z1) * (1.0 - ((z1 - z0) / (z1 + z0)) ** 2)
    first = props.first_bone[128]
    assert first == pytest.approx(0.015 / probe.sample_spacing_m, abs=1)
    assert float(echo[128, first].real) == pytest.approx(expected, rel=1e-4)
    env = envelope(apply_psf(echo, probe)) * time_gain(probe)[None, :]
    du = probe.sample_spacing_m
    above = env[20:-20, int(0.003 / du) : int(0.014 / du)] ** 2
    below = env[20:-20, int(0.017 / du) : int(0.029 / du)] ** 2
    assert below.mean() < 1e-6 * above.mean()


def test_shadow_under_a_spinous_process_is_ten_times_darker() -> None:
    patient = Patient.from_seed(31, bmi=24.0)
    y = patient.ground_truth()["spinous_y_m"]["L4"]
    frame = render_frame(patient, probe_pose(patient, y), LINEAR, force_n=2.0, noise_rng=np.random.default_rng(0))
    # Lines whose first bone is the tip of the spinous process.
    first = np.array([np.flatnonzero(col)[0] if col.any() else -1 for col in frame.bone_mask.T])
    tip = int(np.min(first[first >= 0]))
    lines = np.flatnonzero((first >= 0) & (first < tip + 8))
    assert lines.size > 10
    img = frame.bmode.astype(np.float64)
    above = img[8 : tip - 4, lines]
    below = img[tip + 12 : 2 * tip - 12, lines]  # clear of the reverberation at twice the depth

    def intensity(grey: np.ndarray) -> np.ndarray:
        return np.asarray(10.0 ** ((grey / 255.0 - 1.0) * LINEAR.dynamic_range_db / 10.0))

    assert intensity(below).mean() < 0.1 * intensity(above).mean()
    assert below.mean() < 0.3 * above.mean()


def test_reverberation_appears_at_twice_the_reflector_depth() -> None:
    bone = PhantomBox(int(TissueId.BONE), (-1.0, -1.0, DEEP), (1.0, 1.0, -0.015))
    phantom = Phantom(boxes=(bone,), tissues=homogeneous_tissue(attenuation_db_cm_mhz=0.3))
    env = envelope_of(phantom, straight_down())
    du = LINEAR.sample_spacing_m
    primary = peak_depth_m(env, slice(20, -20), 0.010, 0.020)
    ghost = peak_depth_m(env, slice(20, -20), 0.025, 0.040)
    assert ghost == pytest.approx(2.0 * primary, abs=resolution_cell_m(LINEAR))
    k = round(ghost / du)
    background = env[20:-20, int(0.020 / du) : int(0.027 / du)].mean()
    assert env[20:-20, k].mean() > 10.0 * background
    # The ghost is the primary echo after one more round trip: times r_face * a_bone.
    a_bone = env[20:-20, round(primary / du)].mean()
    assert env[20:-20, k].mean() == pytest.approx(LINEAR.transducer_reflection * a_bone * a_bone, rel=0.05)
    without = envelope_of(phantom, straight_down(), replace(LINEAR, transducer_reflection=0.0))
    assert without[20:-20, k].mean() < 1e-3 * env[20:-20, k].mean()


def test_attenuation_slope_before_tgc_matches_the_tissue() -> None:
    alpha = 0.5
    phantom = Phantom(tissues=homogeneous_tissue(attenuation_db_cm_mhz=alpha), speckle_seed=8)
    env = envelope_of(phantom, straight_down())
    du = LINEAR.sample_spacing_m
    rows = np.arange(int(0.005 / du), int(0.060 / du))
    level_db = np.mean(20.0 * np.log10(env[16:-16, rows]), axis=0)
    slope_db_cm = np.polyfit(rows * du * 100.0, level_db, 1)[0]
    expected = -2.0 * alpha * LINEAR.center_frequency_hz / 1e6
    assert slope_db_cm == pytest.approx(expected, rel=0.10)
    # TGC set to the tissue's attenuation flattens it.
    probe = replace(LINEAR, tgc_db_cm_mhz=alpha, tgc_max_db=200.0)
    flat = np.mean(20.0 * np.log10(env[16:-16, rows] * time_gain(probe)[rows]), axis=0)
    assert abs(np.polyfit(rows * du * 100.0, flat, 1)[0]) < 0.5


def test_lateral_beam_is_narrowest_near_the_focus() -> None:
    depth = np.linspace(0.002, 0.07, 400)
    sigma = lateral_beam_sigma_m(depth, LINEAR)
    assert abs(depth[np.argmin(sigma)] - LINEAR.focal_depth_m) < 0.006
    assert sigma[-1] > 1.5 * sigma.min()
    pulse_only = replace(LINEAR, display_filter_samples=0.0)
    slower = replace(pulse_only, center_frequency_hz=5e6)
    assert axial_sigma_m(slower) > 1.4 * axial_sigma_m(pulse_only)
    assert axial_sigma_m(LINEAR) > 1.5 * axial_sigma_m(pulse_only)  # the display filter: not one pixel


def test_baseband_envelope_equals_hilbert_envelope_of_rf() -> None:
    probe = replace(LINEAR, center_frequency_hz=5e6, n_samples=256)
    rng = np.random.default_rng(4)
    echo = ((rng.standard_normal(256) + 1j * rng.standard_normal(256)) * (rng.random(256) < 0.3)).astype(np.complex64)
    echo[100] = 3.0
    du, over = probe.sample_spacing_m, 16
    sigma = axial_sigma_m(probe)
    fine = np.arange(256 * over) * du / over
    k = 4.0 * math.pi * probe.center_frequency_hz / probe.assumed_sound_speed_m_s
    centres = np.arange(256) * du
    pulses = np.exp(-0.5 * ((fine[:, None] - centres[None, :]) / sigma) ** 2)
    analytic = pulses @ echo.astype(np.complex128)
    rf = np.real(analytic * np.exp(1j * k * fine))
    hilbert = envelope_from_rf(rf)[::over]
    baseband = envelope(apply_psf(np.tile(echo, (probe.n_lines, 1)), replace(probe, rx_f_number=1e-3)))[128]
    inner = slice(20, 236)
    assert np.corrcoef(hilbert[inner], baseband[inner])[0, 1] > 0.99
    np.testing.assert_allclose(hilbert[inner].mean(), baseband[inner].mean(), rtol=0.03)


# --------------------------------------------------------------------------- contact


def test_no_contact_gives_a_black_image() -> None:
    patient = Patient.from_seed(2)
    pose = probe_pose(patient, patient.ground_truth()["spinous_y_m"]["L2"])
    idle = render_frame(patient, pose, LINEAR, force_n=0.0)
    assert not idle.bmode.any() and not idle.bone_mask.any() and not idle.in_contact
    lifted = pose.copy()
    lifted[2, 3] += 0.005
    floating = render_frame(patient, lifted, LINEAR, force_n=2.0)
    assert not floating.bmode.any() and not floating.coupled.any()
    touching = render_frame(patient, pose, LINEAR, force_n=2.0)
    assert touching.in_contact and touching.bmode.mean() > 20


def test_prominent_spinous_processes_of_thin_subjects_couple_poorly() -> None:
    thin = Patient.from_seed(5, bmi=18.0)
    pose = probe_pose(thin, thin.ground_truth()["spinous_y_m"]["L3"])
    light = scanline_properties(thin, pose, LINEAR, force_n=1.0)
    centre, edge = LINEAR.n_lines // 2, 0
    assert light.coupled[centre] and not light.coupled[edge]  # the face rests on the bump
    # Lines in between are bridged by gel, which is anechoic.
    bridged = np.flatnonzero(light.coupled & (light.gel_m > 0.0002))
    assert bridged.size > 0
    for j in bridged[:5]:
        rows = int(light.gel_m[j] / LINEAR.sample_spacing_m)
        assert (light.labels[j, : rows - 1] == TissueId.GEL).all()
    firm = scanline_properties(thin, pose, LINEAR, force_n=10.0)
    assert firm.coupled.sum() > light.coupled.sum()
    # A flat phantom: a thin gel film is bridged, 3 mm of air is not, whatever the force reads.
    phantom = Phantom(tissues=homogeneous_tissue())
    assert scanline_properties(phantom, straight_down(z_m=0.0003), LINEAR, force_n=1.0).coupled.all()
    assert not scanline_properties(phantom, straight_down(z_m=0.003), LINEAR, force_n=1.0).coupled.any()


# --------------------------------------------------------------------------- fast path and frames


@pytest.mark.parametrize("orientation", ["transverse", "paramedian_sagittal"])
def test_fast_path_equals_the_per_scanline_reference(orientation: str) -> None:
    patient = Patient.from_seed(17)
    probe = LINEAR if orientation == "transverse" else ProbeGeometry.trapezoidal()
    truth = patient.ground_truth()
    y = truth["spinous_y_m"]["L4"] if orientation == "transverse" else truth["facet_joints"][2]["y_m"]
    pose = probe_pose(patient, y, orientation)
    fast = render_frame(patient, pose, probe, force_n=5.0, noise_rng=np.random.default_rng(3))
    ref = render_frame_reference(patient, pose, probe, force_n=5.0, noise_rng=np.random.default_rng(3))
    diff = np.abs(fast.bmode.astype(int) - ref.bmode.astype(int))
    assert diff.mean() < 0.05 and np.mean(diff > 2) < 1e-3
    np.testing.assert_array_equal(fast.labels, ref.labels)
    np.testing.assert_array_equal(fast.bone_mask, ref.bone_mask)
    np.testing.assert_allclose(fast.indentation_m, ref.indentation_m, rtol=1e-6)
    assert fast.bone_mask.any() and fast.bmode.mean() > 20


def test_frame_ground_truth_and_bone_mask() -> None:
    patient = Patient.from_seed(6, bmi=23.0)
    truth = patient.ground_truth()
    over = render_frame(patient, probe_pose(patient, truth["spinous_y_m"]["L3"]), LINEAR, force_n=2.0)
    between = render_frame(patient, probe_pose(patient, truth["gaps"][3]["y_m"]), LINEAR, force_n=2.0)
    assert (over.vertebra_present, over.level) == (True, "L3")
    assert not between.vertebra_present
    assert over.pixel_spacing_m == (LINEAR.sample_spacing_m, LINEAR.line_pitch_m)
    # The mask marks the bright bone surface.
    assert over.bmode[over.bone_mask].mean() > 2.0 * over.bmode[~over.bone_mask].mean()
    # Over the spinous process the midline bone is its tip: skin, fat and supraspinous ligament
    # above it, squeezed by the indentation and shown at the time-of-flight depth.
    centre = LINEAR.n_lines // 2
    top = np.flatnonzero(over.bone_mask[:, centre])[0] * LINEAR.sample_spacing_m
    v = next(v for v in patient.vertebrae if v.level == "L3")
    layers = {
        TissueId.SKIN: patient.skin_thickness_m,
        TissueId.FAT: patient.fat_thickness_m,
        TissueId.LIGAMENT: v.spinous_depth_m - patient.skin_thickness_m - patient.fat_thickness_m,
    }
    squeeze = 1.0 - over.indentation_m[centre] / v.spinous_depth_m
    shown = sum(d * 1540.0 / patient.tissues[k].sound_speed_m_s for k, d in layers.items()) * squeeze
    assert top == pytest.approx(shown, abs=2 * LINEAR.sample_spacing_m)


def test_poses_and_scan_conversion() -> None:
    phantom = Phantom()
    transverse = probe_pose(phantom, 0.05, "transverse")
    np.testing.assert_allclose(transverse[:3, :3], np.diag([-1.0, 1.0, -1.0]), atol=1e-12)
    sagittal = probe_pose(phantom, 0.05, "paramedian_sagittal")
    np.testing.assert_allclose(sagittal[:3, 0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(sagittal[:3, 3], [0.015, 0.05, 0.0], atol=1e-12)
    assert np.linalg.det(sagittal[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        probe_pose(phantom, 0.0, "coronal")
    trapezoid = ProbeGeometry.trapezoidal()
    image = scan_convert(np.full((trapezoid.n_samples, trapezoid.n_lines), 200, np.uint8), trapezoid)
    pixel = trapezoid.sample_spacing_m
    width_5mm = np.count_nonzero(image[int(0.005 / pixel)]) * pixel
    width_50mm = np.count_nonzero(image[int(0.050 / pixel)]) * pixel
    spread = 2.0 * math.tan(math.radians(20.0))  # the trapezoid fans out by +-20 degrees
    assert width_5mm == pytest.approx(trapezoid.aperture_m + 0.005 * spread, abs=3 * pixel)
    assert width_50mm == pytest.approx(trapezoid.aperture_m + 0.050 * spread, abs=3 * pixel)
    assert TISSUES[TissueId.GEL].scatterer_strength == 0.0


def test_render_to_png_writes_the_frame_and_its_bone_mask(tmp_path: Path) -> None:
    import cv2

    from simrig.render_cli import render_to_png

    image, mask = tmp_path / "frame.png", tmp_path / "mask.png"
    render_to_png(4, 90.0, "transverse", 2.0, image, mask)
    grey = np.asarray(cv2.imread(str(image), cv2.IMREAD_UNCHANGED))
    bone = np.asarray(cv2.imread(str(mask), cv2.IMREAD_UNCHANGED))
    assert grey.dtype == np.uint8 and grey.ndim == 2 and grey.shape == bone.shape
    assert set(np.unique(bone).tolist()) == {0, 255}
    render_to_png(4, 90.0, "paramedian_sagittal", 2.0, tmp_path / "sagittal.png", None)
    sagittal = np.asarray(cv2.imread(str(tmp_path / "sagittal.png"), cv2.IMREAD_UNCHANGED))
    assert sagittal.shape[1] > 2 * grey.shape[1]  # the trapezoid is wider than the linear image
    with pytest.raises(ValueError):
        render_to_png(4, 90.0, "coronal", 2.0, tmp_path / "x.png", None)
