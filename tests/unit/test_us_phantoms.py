"""The planning chapter's phantoms (seed ch. 8.3.1, Fig. 8.1, Table 8.1) and rotated primitives."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from simrig.ultrasound import (
    CH8_PHANTOMS,
    TABLE_8_1,
    PhantomPrimitive,
    ProbeGeometry,
    ch8_phantom,
    render_frame,
)
from simrig.us.phantoms import CH8_PHANTOM, shadow_loss_db

CH8 = ProbeGeometry.ch8_linear()


def down(y_m: float = 0.0) -> np.ndarray:
    pose = np.diag([-1.0, 1.0, -1.0, 1.0])
    pose[1, 3] = y_m
    return pose


def test_the_ch8_probe_is_the_papers() -> None:
    assert CH8.center_frequency_hz == 2e6 and CH8.aperture_m == pytest.approx(0.0325)
    assert CH8.depth_m == pytest.approx(0.100) and CH8.focal_depth_m == pytest.approx(0.025)


def test_a_rotated_primitive_holds_the_points_of_its_rotated_box() -> None:
    beam = PhantomPrimitive(9, (0.0, 0.0, 0.0), (0.001, 0.02, 0.001), (30.0, 0.0, 0.0))  # along y, turned 30 deg
    t = np.linspace(-0.019, 0.019, 50)
    along = np.stack([-np.sin(math.radians(30.0)) * t, np.cos(math.radians(30.0)) * t, np.zeros_like(t)])
    assert beam.inside(*along).all()
    assert not beam.inside(np.zeros(50), t, np.zeros(50))[np.abs(t) > 0.004].any()


def _bone_columns(phantom_name: str, y_m: float, medium: str = "soft_tissue") -> list[int]:
    """Scanlines (probe x) where the frame's first bone lies, grouped into runs; the runs' centres."""
    frame = render_frame(ch8_phantom(phantom_name, medium), down(y_m), CH8, force_n=2.0)
    cols = np.flatnonzero(frame.bone_mask.any(axis=0))
    runs = np.split(cols, np.flatnonzero(np.diff(cols) > 1) + 1)
    return [int(r.mean()) for r in runs if r.size]


def _axis(beam: PhantomPrimitive) -> np.ndarray:
    """Direction of a beam's long (box x) axis in the patient frame."""
    rz, ry, _ = (math.radians(a) for a in beam.rotation_deg)
    return np.array([math.cos(rz) * math.cos(ry), math.sin(rz) * math.cos(ry), -math.sin(ry)])


def test_beams_run_along_the_array_parallel_or_not() -> None:
    assert set(CH8_PHANTOMS) == {"square", "two_plates", "parallel_beams", "non_parallel_beams"}
    a, b = CH8_PHANTOMS["parallel_beams"]
    assert abs(float(_axis(a) @ _axis(b))) == pytest.approx(1.0)
    a, b = CH8_PHANTOMS["non_parallel_beams"]
    assert math.degrees(math.acos(abs(float(_axis(a) @ _axis(b))))) > 20.0
    for beam in (*CH8_PHANTOMS["parallel_beams"], *CH8_PHANTOMS["non_parallel_beams"]):
        assert abs(_axis(beam)[0]) > 0.9  # along the array (x): a tilt about it passes under the beam
    # A transverse frame through a parallel beam meets it in every scanline of the array.
    cols = _bone_columns("parallel_beams", CH8_PHANTOMS["parallel_beams"][0].centre_m[1])
    assert len(cols) == 1


def test_a_layer_darkens_what_lies_below_by_the_loss_of_table_8_1() -> None:
    """The emulator applies Table 8.1: the grey below a 1.5 mm layer drops by its two-way loss."""
    probe = ProbeGeometry.ch8_linear(n_lines=64, n_samples=256, reverberation_orders=0)
    layer = PhantomPrimitive(CH8_PHANTOM, (0.0, 0.0, -0.030), (0.05, 0.05, 0.00075))
    soft = ch8_phantom("square", "soft_tissue")
    frames = [render_frame(replace(soft, boxes=boxes), down(0.0), probe, force_n=5.0).bmode.astype(float)
              for boxes in ((layer,), ())]
    du = probe.sample_spacing_m
    rows = slice(round(0.036 / du), round(0.052 / du))
    drop_grey = frames[1][rows].mean() - frames[0][rows].mean()
    expected = shadow_loss_db(0.0015) * 255.0 / probe.dynamic_range_db
    assert drop_grey == pytest.approx(expected, rel=0.2)
    assert shadow_loss_db(0.003) == pytest.approx(16.6, abs=0.1) and shadow_loss_db(0.006) > 25.0


def test_the_water_like_medium_scatters_weakly_and_the_phantom_reflects_like_bone() -> None:
    water = render_frame(ch8_phantom("square", "water"), down(), CH8, force_n=2.0)
    tank = render_frame(ch8_phantom("square", "water", water_scatter=0.0), down(), CH8, force_n=2.0)
    soft = render_frame(ch8_phantom("square", "soft_tissue"), down(), CH8, force_n=2.0)
    du = CH8.sample_spacing_m
    above = slice(round(0.010 / du), round(0.025 / du))  # between the face and the square (top 30 mm)
    assert 0.1 * soft.bmode[above].mean() < water.bmode[above].mean() < 0.6 * soft.bmode[above].mean()
    assert tank.bmode[above].mean() < 0.2 * soft.bmode[above].mean()  # a real tank: anechoic
    for frame in (water, soft):
        assert frame.bone_mask.any()
        top = int(np.flatnonzero(frame.bone_mask.any(axis=1))[0])
        assert frame.bmode[top : top + 6, 40:-40].max() > 200  # highly reflective
    z_p, _, _ = TABLE_8_1["phantom"]
    z_s, _, _ = TABLE_8_1["soft_tissue"]
    assert (z_p - z_s) / (z_p + z_s) > 0.5
    with pytest.raises(ValueError, match="water_scatter"):
        ch8_phantom("square", "water", water_scatter=2.0)
