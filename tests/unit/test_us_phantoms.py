"""The planning chapter's phantoms (seed ch. 8.3.1, Fig. 8.1, Table 8.1) and rotated primitives."""

from __future__ import annotations

import math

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


def test_parallel_beams_keep_their_spacing_and_non_parallel_ones_do_not() -> None:
    assert set(CH8_PHANTOMS) == {"square", "two_plates", "parallel_beams", "non_parallel_beams"}
    near, far = _bone_columns("parallel_beams", -0.015), _bone_columns("parallel_beams", 0.015)
    assert len(near) == len(far) == 2
    assert abs((near[1] - near[0]) - (far[1] - far[0])) <= 1
    near, far = _bone_columns("non_parallel_beams", -0.015), _bone_columns("non_parallel_beams", 0.015)
    assert len(near) == len(far) == 2
    assert abs((near[1] - near[0]) - (far[1] - far[0])) * CH8.line_pitch_m > 3e-3  # converge or diverge


def test_water_is_anechoic_and_the_phantom_reflects_like_bone() -> None:
    water = render_frame(ch8_phantom("square", "water"), down(), CH8, force_n=2.0)
    soft = render_frame(ch8_phantom("square", "soft_tissue"), down(), CH8, force_n=2.0)
    du = CH8.sample_spacing_m
    above = slice(round(0.010 / du), round(0.025 / du))  # between the face and the square (top 30 mm)
    assert water.bmode[above].mean() < 0.2 * soft.bmode[above].mean()
    for frame in (water, soft):
        assert frame.bone_mask.any()
        top = int(np.flatnonzero(frame.bone_mask.any(axis=1))[0])
        assert frame.bmode[top : top + 6, 40:-40].max() > 200  # highly reflective
    z_p, _, _ = TABLE_8_1["phantom"]
    z_s, _, _ = TABLE_8_1["soft_tissue"]
    assert (z_p - z_s) / (z_p + z_s) > 0.5
