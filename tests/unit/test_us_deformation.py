"""The tissue deformation under the probe: continuous across lines, bones rigid, nothing crosses."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from simrig.patient import TissueId
from simrig.ultrasound import (
    Phantom,
    PhantomBox,
    ProbeGeometry,
    displacement_m,
    homogeneous_tissue,
    scanline_properties,
    support_envelope_m,
)

LINEAR = ProbeGeometry.linear()
DEEP = -1.0


def _tip_phantom() -> Phantom:
    """Fat over muscle with a 6 mm wide bone 'spinous tip' 12 mm deep, soft as tissue (120 kPa)."""
    fat = PhantomBox(int(TissueId.FAT), (-1.0, -1.0, -0.006), (1.0, 1.0, 0.0))
    tip = PhantomBox(int(TissueId.BONE), (-0.003, -1.0, DEEP), (0.003, 1.0, -0.012))
    return Phantom(boxes=(fat, tip), tissues=homogeneous_tissue(), soft_tissue_modulus_pa=120e3)


def _pose() -> np.ndarray:
    pose = np.diag([-1.0, 1.0, -1.0, 1.0])
    return pose


def _boundary_rows(labels: np.ndarray) -> np.ndarray:
    """First display sample below the fat on each line."""
    fat = labels == TissueId.FAT
    return np.asarray(fat.shape[1] - np.argmax(fat[:, ::-1], axis=1), dtype=float)


def test_the_field_is_continuous_the_bone_rigid_and_nothing_crosses() -> None:
    phantom = _tip_phantom()
    smooth = scanline_properties(phantom, _pose(), LINEAR, force_n=15.0)
    steps = scanline_properties(phantom, _pose(), replace(LINEAR, support_spread=0.0), force_n=15.0)
    du = LINEAR.sample_spacing_m
    bone_lines = np.flatnonzero(smooth.first_bone >= 0)
    assert 30 < bone_lines.size < 50
    # Rigid: every bone line shows the tip at its depth less the probe's push (one value).
    push = smooth.indentation_m[bone_lines]
    assert np.ptp(push) < 1e-9 and push[0] > 0.002
    tip_rows = smooth.first_bone[bone_lines]
    assert np.ptp(tip_rows) <= 1
    # (shown at the echo time: the squeezed column is half fat, slower than c0)
    shown = (0.012 - push[0]) * (0.5 * 1540.0 / 1450.0 + 0.5)
    assert abs(tip_rows.mean() * du - shown) < 2 * du
    # Continuous: the fat/muscle boundary moves by at most a sample from line to line ...
    rows = _boundary_rows(smooth.labels)
    assert np.max(np.abs(np.diff(rows))) <= 2
    # ... where the per-line model (the seed's eq. 7.1 without smoothing) steps by millimetres.
    assert np.max(np.abs(np.diff(_boundary_rows(steps.labels)))) * du > 1e-3
    # Nothing crosses: the fat stays above the tip on every line, and the map is monotone.
    assert (rows[bone_lines] <= tip_rows).all()
    u = displacement_m(smooth, LINEAR)
    s = np.arange(LINEAR.n_samples) * du
    assert (np.diff(s[None, :] - u, axis=1) > 0).all()
    # Smooth in depth too: zero at and below the support, the full push at the skin.
    np.testing.assert_allclose(u[:, 0], smooth.indentation_m)
    assert (u[bone_lines, tip_rows.max() + 90 :] == 0.0).all()


def test_support_envelope_is_never_deeper_than_the_bone_and_has_bounded_slope() -> None:
    rng = np.random.default_rng(0)
    support = np.where(rng.random(256) < 0.3, rng.uniform(0.005, 0.02, 256), 0.05)
    env = support_envelope_m(support, LINEAR)
    assert (env <= support + 1e-15).all()
    assert np.max(np.abs(np.diff(env))) <= LINEAR.line_pitch_m * LINEAR.support_spread + 1e-12
    np.testing.assert_array_equal(support_envelope_m(support, replace(LINEAR, support_spread=0.0)), support)
