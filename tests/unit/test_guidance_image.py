"""The spinous process's lateral offset in transverse frames (operators/guidance/image.py), on rig
frames rendered by the emulator with the probe moved across the spine by a known amount."""

from __future__ import annotations

import numpy as np
import pytest

from operators.guidance.emulator import is_sagittal
from operators.guidance.image import ImageError, spinous_lateral_offset


@pytest.fixture(scope="module")
def patient():  # type: ignore[no-untyped-def]
    from simrig.patient import Patient

    return Patient.from_seed(3)


def _offset_patient_x_m(patient, y_m: float, dx_m: float) -> tuple[float | None, float]:  # type: ignore[no-untyped-def]
    """(measured offset of the process in patient x, true offset from the probe) at probe x = dx_m."""
    from simrig.ultrasound import ProbeGeometry, probe_pose, render_frame

    pose = probe_pose(patient, y_m, "transverse", lateral_offset_m=dx_m)
    frame = render_frame(patient, pose, ProbeGeometry.linear(), force_n=5.0, noise_rng=np.random.default_rng(1))
    axial_m, lateral_m = frame.pixel_spacing_m
    found = spinous_lateral_offset(frame.bmode, lateral_spacing_m=lateral_m, axial_spacing_m=axial_m)
    return (None if found is None else float(pose[0, 0] * found.offset_m)), float(
        patient.ground_truth()["spinous_x_m"]["L4"] - dx_m)


@pytest.mark.slow
def test_the_offset_follows_the_probe_across_the_spine(patient) -> None:  # type: ignore[no-untyped-def]
    y = patient.ground_truth()["spinous_y_m"]["L4"]
    centred, truth = _offset_patient_x_m(patient, y, 0.0)
    assert centred is not None and abs(centred - truth) < 0.0015
    for dx in (-0.012, 0.012):
        measured, truth = _offset_patient_x_m(patient, y, dx)
        # the probe follows the skin's slope off the midline, so the beam under the tip leans towards
        # it: the image shows less than the full offset, always on the right side (the servo iterates)
        assert measured is not None and np.sign(measured) == np.sign(truth)
        assert 0.4 * abs(truth) < abs(measured) < 1.2 * abs(truth)


@pytest.mark.slow
def test_no_process_in_a_gap(patient) -> None:  # type: ignore[no-untyped-def]
    from simrig.ultrasound import ProbeGeometry, probe_pose, render_frame

    gap = next(g["y_m"] for g in patient.ground_truth()["gaps"] if g["name"] == "L4-L5")
    frame = render_frame(patient, probe_pose(patient, gap, "transverse"), ProbeGeometry.linear(), force_n=5.0,
                         noise_rng=np.random.default_rng(2))
    axial_m, lateral_m = frame.pixel_spacing_m
    assert spinous_lateral_offset(frame.bmode, lateral_spacing_m=lateral_m, axial_spacing_m=axial_m) is None


def test_synthetic_shadow_and_bad_input() -> None:
    img = np.full((200, 100), 80, np.uint8)
    img[20:, 60:70] = 10  # a shadow 10 columns wide right of centre
    found = spinous_lateral_offset(img, lateral_spacing_m=0.0005, axial_spacing_m=0.0005)
    assert found is not None and found.offset_m == pytest.approx((64.5 - 49.5) * 0.0005, abs=0.0005)
    img[20:, 0:12] = 0  # an uncoupled edge is not a process
    assert spinous_lateral_offset(img, lateral_spacing_m=0.0005, axial_spacing_m=0.0005).column == pytest.approx(
        found.column)
    assert spinous_lateral_offset(np.zeros((200, 100), np.uint8), lateral_spacing_m=0.0005,
                                  axial_spacing_m=0.0005) is None
    with pytest.raises(ImageError, match="2-D"):
        spinous_lateral_offset(np.zeros((4, 4, 3), np.uint8), lateral_spacing_m=0.001, axial_spacing_m=0.001)
    with pytest.raises(ImageError, match="spacing"):
        spinous_lateral_offset(img, lateral_spacing_m=0.0, axial_spacing_m=0.001)


def test_geometry_follows_the_orientation() -> None:
    from simrig.controller import quat_to_matrix
    from simrig.ops.sweep_planner import SAGITTAL_ROTATION
    from simrig.tissue_contact import TRANSVERSE_QUAT_XYZW

    transverse = np.eye(4)
    transverse[:3, :3] = quat_to_matrix(np.asarray(TRANSVERSE_QUAT_XYZW))
    sagittal = np.eye(4)
    sagittal[:3, :3] = SAGITTAL_ROTATION
    assert not is_sagittal(transverse) and is_sagittal(sagittal)
