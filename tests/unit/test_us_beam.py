"""Beam physics of the emulator: speckle grain from the PSF, side lobes in shadows, elevation blur."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from simrig.patient import TissueId
from simrig.ultrasound import (
    Phantom,
    PhantomBox,
    PhantomPrimitive,
    ProbeGeometry,
    apply_psf,
    axial_sigma_m,
    echo_amplitudes,
    elevation_sigma_m,
    envelope,
    homogeneous_tissue,
    lateral_beam_sigma_m,
    scanline_properties,
)

LINEAR = ProbeGeometry.linear()
NO_SIDE_LOBES = replace(LINEAR, side_lobe_energy_db=-300.0)
FLAT = replace(LINEAR, elevation_aperture_m=0.0)
DEEP = -1.0
FWHM = 2.0 * math.sqrt(2.0 * math.log(2.0))


def down(x_m: float = 0.0, y_m: float = 0.0) -> np.ndarray:
    pose = np.diag([-1.0, 1.0, -1.0, 1.0])
    pose[:3, 3] = (x_m, y_m, 0.0)
    return pose


def env_of(phantom: Phantom, probe: ProbeGeometry = LINEAR, pose: np.ndarray | None = None) -> np.ndarray:
    props = scanline_properties(phantom, down() if pose is None else pose, probe, force_n=2.0)
    return envelope(apply_psf(echo_amplitudes(props, phantom.tissues, probe), probe))


def acf_fwhm(intensity: np.ndarray, axis: int) -> float:
    """Half-maximum width (samples) of the mean autocorrelation along ``axis`` of an intensity patch."""
    x = intensity - intensity.mean(axis=axis, keepdims=True)
    n = x.shape[axis]
    f = np.fft.rfft(x, n=2 * n, axis=axis)
    acf = np.fft.irfft(np.abs(f) ** 2, n=2 * n, axis=axis)
    prof = acf.mean(axis=1 - axis)[: n // 2]
    prof = prof / prof[0]
    k = int(np.flatnonzero(prof < 0.5)[0])
    return 2.0 * (k - 1 + (prof[k - 1] - 0.5) / (prof[k - 1] - prof[k]))


def test_speckle_grain_has_the_width_of_the_point_spread_function() -> None:
    phantom = Phantom(tissues=homogeneous_tissue(attenuation_db_cm_mhz=0.0), speckle_seed=11)
    env = env_of(phantom, NO_SIDE_LOBES).astype(np.float64)
    du, pitch = LINEAR.sample_spacing_m, LINEAR.line_pitch_m
    focus = round(LINEAR.focal_depth_m / du)
    patch = env[40:-40, focus - 40 : focus + 40] ** 2  # intensity, lines x samples, around the focus
    # Gaussian amplitude PSF of sigma s: intensity autocorrelation exp(-x^2 / (2 s^2)), FWHM 2.355 s.
    axial = acf_fwhm(patch, axis=1) * du
    lateral = acf_fwhm(patch, axis=0) * pitch
    assert axial == pytest.approx(FWHM * axial_sigma_m(LINEAR), rel=0.25)
    assert lateral == pytest.approx(FWHM * float(lateral_beam_sigma_m(np.array([LINEAR.focal_depth_m]), LINEAR)[0]),
                                    rel=0.3)
    assert axial > 2 * du and lateral > 2 * pitch  # grains span several pixels, not one


def test_side_lobes_put_tissue_echo_into_a_bone_shadow() -> None:
    bone = PhantomBox(int(TissueId.BONE), (-0.005, -1.0, DEEP), (0.005, 1.0, -0.012))  # 10 mm wide
    phantom = Phantom(boxes=(bone,), tissues=homogeneous_tissue(attenuation_db_cm_mhz=0.3), speckle_seed=2)
    du = LINEAR.sample_spacing_m
    rows = slice(round(0.015 / du), round(0.020 / du))  # below the bone, clear of its reverberation at 22-26 mm

    def shadow_db(probe: ProbeGeometry) -> float:
        env = env_of(phantom, probe).astype(np.float64) ** 2
        centre = env[128 - 8 : 128 + 8, rows].mean()  # the shadow's middle (bone spans lines 60-196)
        beside = np.r_[env[:30, rows].ravel(), env[-30:, rows].ravel()].mean()
        return 10.0 * math.log10(centre / beside)

    with_lobes, without = shadow_db(LINEAR), shadow_db(NO_SIDE_LOBES)
    assert without < -50.0  # an ideal beam leaves the shadow black ...
    assert -45.0 < with_lobes < -20.0  # ... the clutter fills it (-25 dB of the energy is off axis)
    assert with_lobes > without + 15.0


def test_a_bone_edge_oblique_to_the_slice_blurs_with_elevation_thickness() -> None:
    # A bone plate whose edge crosses the image plane at 45 degrees (in x-y): each elevation
    # sub-slice sees the edge at another lateral position.
    # 45 mm deep, where the slice is thick (the lens focuses at 20 mm).
    plate = PhantomPrimitive(int(TissueId.BONE), (0.02, 0.0, -0.055), (0.02, 0.05, 0.01), (45.0, 0.0, 0.0))
    phantom = Phantom(boxes=(plate,), tissues=homogeneous_tissue(attenuation_db_cm_mhz=0.3), speckle_seed=4)
    du = LINEAR.sample_spacing_m
    band = slice(round(0.041 / du), round(0.049 / du))

    def edge_width_lines(probe: ProbeGeometry) -> int:
        echo = env_of(phantom, probe)[:, band].max(axis=1).astype(np.float64)
        lo, hi = np.percentile(echo, 5), np.percentile(echo, 95)
        level = (echo - lo) / (hi - lo)
        return int(np.count_nonzero((level > 0.1) & (level < 0.9)))

    thin = edge_width_lines(replace(NO_SIDE_LOBES, elevation_aperture_m=0.0))
    thick = edge_width_lines(replace(NO_SIDE_LOBES, elevation_aperture_m=0.004))
    sigma = float(elevation_sigma_m(np.array([0.045]), LINEAR)[0])
    assert sigma > 0.5e-3
    # The side slices see the edge +-sqrt(3) sigma (at 45 degrees: as far laterally) away.
    assert (thick - thin) * LINEAR.line_pitch_m > 1.5 * sigma


def test_a_bone_surface_sloping_across_the_slice_gives_a_thicker_echo() -> None:
    # The plate's top (45 mm deep, where the slice is thick) tilts 30 degrees about x (across the
    # slice, in y): the side slices meet it shallower and deeper than the centre.
    plate = PhantomPrimitive(int(TissueId.BONE), (0.0, 0.0, -0.055), (0.03, 0.05, 0.01), (0.0, 0.0, 30.0))
    phantom = Phantom(boxes=(plate,), tissues=homogeneous_tissue(attenuation_db_cm_mhz=0.3), speckle_seed=4)

    def echo_rows_above_half(probe: ProbeGeometry) -> float:
        env = env_of(phantom, probe)[40:-40].astype(np.float64)
        peak = env.max(axis=1, keepdims=True)
        du = probe.sample_spacing_m
        near = env[:, round(0.036 / du) : round(0.052 / du)] > 0.1 * peak
        return float(near.sum(axis=1).mean())

    flat = echo_rows_above_half(replace(NO_SIDE_LOBES, elevation_aperture_m=0.0))
    thick = echo_rows_above_half(NO_SIDE_LOBES)
    assert thick > flat + 1.0
