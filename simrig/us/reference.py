"""The per-scanline reference renderer: the same model written independently, for tests and benchmarks."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from simrig.patient import SUPPORT_DEPTH_M, TissueId
from simrig.us._util import Float32Array, FloatArray, LabelArray
from simrig.us.beam import _psf
from simrig.us.display import NOISE_LEVEL, _electronic_noise, log_compress, time_gain
from simrig.us.echo import _REVERB_MIN_DEPTH_M, _REVERB_WINDOW_M, SCATTER_AMPLITUDE
from simrig.us.elevation import mix_side_slices, side_slices, side_terms
from simrig.us.geometry import ProbeGeometry, _physical_samples, _points, _undeformed_samples, _world_lines
from simrig.us.phantoms import Medium
from simrig.us.properties import (
    ScanlineProperties,
    _no_contact,
    extra_push_m,
    line_coupling,
    support_envelope_m,
    undeformed_labels,
)
from simrig.us.render import Frame, _assemble
from simrig.us.speckle import speckle_field


def render_frame_reference(
    medium: Medium,
    world_from_probe: object,
    probe: ProbeGeometry,
    *,
    force_n: float,
    noise_rng: np.random.Generator | None = None,
) -> Frame:
    """The same model as :func:`render_frame`, one scanline at a time in plain numpy.

    Written separately on purpose (products instead of log-sums, searchsorted instead of
    counting, direct convolution instead of FFT, loops for the neighbours) so that agreement
    checks both.  Shares only the geometry, the tissue lookup (:func:`grid_labels`), the scatterer
    hash, and the per-line helpers of the new stages (support envelope, elevation side slices,
    coupling), whose own tests check them.
    """
    origins, dirs, cosz = _world_lines(world_from_probe, probe)
    n_lines, n_samples = probe.n_lines, probe.n_samples
    du = probe.sample_spacing_m
    c0 = probe.assumed_sound_speed_m_s
    f_mhz = probe.center_frequency_hz / 1e6
    tissues = medium.tissues
    z_tab = [t.impedance_mrayl for t in tissues]
    c_tab = [t.sound_speed_m_s for t in tissues]
    bone_tab = [t.is_bone for t in tissues]
    n_phys = _physical_samples(probe)
    n_support = round(SUPPORT_DEPTH_M / du)

    gaps = np.zeros(n_lines)
    for j in range(n_lines):
        gaps[j] = (origins[j, 2] - float(medium.skin_z_m(origins[j, 0], origins[j, 1]))) / cosz[j]
    if force_n < probe.contact_force_n:
        props = _no_contact(probe, gaps)
        return _assemble(medium, world_from_probe, probe, props, np.zeros((n_lines, n_samples), np.uint8))

    def labels_along(j: int, dist: FloatArray) -> LabelArray:
        return medium.tissue_labels_xyz(*_points(origins[j], dirs[j], dist))

    # Pass 1: undeformed tissue and the support under each line.
    # (the medium's lookup, shared with the fast path: grid_labels is exact to a corner sample)
    centres = np.asarray((np.arange(_undeformed_samples(probe)) + 0.5) * du, dtype=np.float64)
    grid, side_depth = undeformed_labels(medium, world_from_probe, origins, dirs, gaps, centres, probe)
    undeformed, support = [], np.zeros(n_lines)
    for j in range(n_lines):
        lab = grid[j]
        undeformed.append(lab)
        support[j] = SUPPORT_DEPTH_M
        for k in range(n_support):
            if bone_tab[lab[k]]:
                support[j] = k * du
                break
        support[j] = max(support[j], du)
    raw_support = support.copy()
    support = support_envelope_m(support, probe)
    tol = probe.coupling_gap_m + probe.coupling_gap_per_n_m * force_n
    push = extra_push_m(force_n, gaps, support, probe, medium) if gaps.min() <= tol else 0.0

    # Pass 2: per line, compression, time of flight, scatter and echoes.
    labels = np.zeros((n_lines, n_samples), dtype=np.int8)
    echoes = np.zeros((n_lines, n_samples), dtype=np.complex64)
    specular = np.zeros((n_lines, n_samples), dtype=np.float32)
    speckles = np.zeros((n_lines, n_samples), dtype=np.complex64)
    losses = np.zeros((n_lines, n_samples), dtype=np.float32)
    scales = np.zeros((n_lines, n_samples), dtype=np.float32)
    coupled = np.zeros(n_lines, dtype=bool)
    indent = np.zeros(n_lines)
    gel = np.zeros(n_lines)
    _, _, _, diffuse_norm = _psf(probe)
    for j in range(n_lines):
        indent[j] = min(max(push - gaps[j], 0.0), probe.max_strain * support[j])
        gel[j] = max(gaps[j] - push, 0.0)
        coupled[j] = gel[j] <= tol
        if not coupled[j]:
            labels[j] = TissueId.AIR
            continue
        sup, ind, gel_j = np.float32(support[j]), np.float32(indent[j]), np.float32(gel[j])

        def undeformed_depth(t: Float32Array, sup: np.float32 = sup, ind: np.float32 = ind) -> Float32Array:
            return np.where(t < sup - ind, t * (sup / (sup - ind)), t + ind)

        s = undeformed_depth((np.arange(n_phys) * du).astype(np.float32) - gel_j)
        k_near = np.floor(s * np.float32(1.0 / du)).astype(np.intp)
        lab_s = undeformed[j]
        if k_near.max() >= lab_s.size:
            extra = labels_along(j, gaps[j] + (np.arange(lab_s.size, k_near.max() + 1) + 0.5) * du)
            lab_s = np.concatenate([lab_s, extra])
        lab_r = lab_s[np.maximum(k_near, 0)]
        lab_r[s < 0.0] = TissueId.GEL

        slowness = np.array([c0 / c_tab[q] for q in lab_r])
        v = np.concatenate([[0.0], np.cumsum(slowness)[:-1]])
        b = np.ceil(v - 1e-9).astype(np.int64)
        idx = np.searchsorted(b, np.arange(n_samples), side="right") - 1
        lab = lab_r[idx]
        labels[j] = lab
        ratio = np.array([c_tab[q] / c0 for q in lab])
        t_phys = ((idx + (np.arange(n_samples) - v[idx]) * ratio) * du).astype(np.float32) - gel_j
        scat = speckle_field(
            *_points(origins[j], dirs[j], gaps[j] + undeformed_depth(t_phys)),
            lab,
            tissues,
            medium.speckle_seed,
            probe,
        )
        scat[t_phys < 0.0] = 0.0
        speckles[j] = scat

        z = np.array([z_tab[q] for q in lab])
        z_prev = np.concatenate([[z_tab[TissueId.GEL]], z[:-1]])
        rho = (z - z_prev) / (z + z_prev)
        refl = np.minimum(rho * rho, 0.999999)
        path_cm = np.array([du * c_tab[q] / c0 * 100.0 for q in lab])
        atten_db = 2.0 * np.array([tissues[q].attenuation_db_cm_mhz for q in lab]) * f_mhz * path_cm
        above_db = np.concatenate([[0.0], np.cumsum(atten_db)[:-1]])
        above_t = np.concatenate([[1.0], np.cumprod(1.0 - refl)[:-1]])
        loss = above_t * 10.0 ** (-above_db / 20.0)
        specular[j] = rho * loss
        losses[j] = loss
        scales[j] = loss * (1.0 - refl) * SCATTER_AMPLITUDE * diffuse_norm
        echoes[j] = scat * scales[j]

    # Incidence weighting of each line's first bone surface, then reverberation.
    first = np.full(n_lines, -1, dtype=np.intp)
    for j in range(n_lines):
        for i in range(n_samples):
            if bone_tab[labels[j, i]]:
                first[j] = i
                break
    weights = _incidence_weights_reference(first, probe)
    for j in range(n_lines):
        if first[j] >= 0:
            specular[j, first[j]] *= weights[j]
        echoes[j] += specular[j]
    # Elevation side slices: the same functions as the fast path (elevation.py).
    rows = side_slices(side_depth, raw_support, support, indent, gel, first, coupled, probe)
    if rows is not None:
        terms = side_terms(losses, scales, labels, first, rows, tissues, probe)
        mix_side_slices(
            echoes, specular, labels, speckles, first, weights.astype(np.float32), rows, terms, tissues,
            (SCATTER_AMPLITUDE * diffuse_norm).astype(np.float32),
        )
    coupling = line_coupling(medium, origins, dirs, gel, force_n, probe)
    k_min = math.ceil(_REVERB_MIN_DEPTH_M / du)
    for j in range(n_lines):
        strongest = k_min + int(np.argmax(np.abs(specular[j, k_min:])))
        a_b = specular[j, strongest]
        k_win = math.ceil(_REVERB_WINDOW_M / du)
        patch = np.zeros(n_samples, dtype=np.float32)
        lo, hi = max(strongest - k_win, 0), min(strongest + k_win + 1, n_samples)
        patch[lo:hi] = specular[j, lo:hi]
        for order in range(1, probe.reverberation_orders + 1):
            shift = order * strongest
            if shift < n_samples:
                echoes[j, shift:] += (probe.transducer_reflection * a_b) ** order * patch[: n_samples - shift]
        echoes[j] *= coupling[j]
        if not coupled[j]:
            echoes[j] = 0.0

    # Receiver noise before the PSF (see render_frame), on the coupled lines.
    axial, lateral, _, diffuse = _psf(probe)
    noise = _electronic_noise(noise_rng, (n_lines, n_samples), (NOISE_LEVEL * diffuse).astype(np.float32))
    if noise is not None:
        echoes[coupled] += noise[coupled]
    # Point-spread function: axial per line, lateral as a direct sum over neighbours.
    kl = lateral.shape[1] // 2
    axial_out = np.array([np.convolve(echoes[j], axial, mode="same") for j in range(n_lines)])
    iq = np.zeros_like(axial_out)
    for j in range(n_lines):
        for k in range(-kl, kl + 1):
            if 0 <= j + k < n_lines:
                iq[j] += lateral[:, k + kl] * axial_out[j + k]
    gain = time_gain(probe)
    bmode = np.zeros((n_lines, n_samples), dtype=np.uint8)
    for j in range(n_lines):
        bmode[j] = log_compress(np.abs(iq[j]).astype(np.float32) * gain, probe)
    props = ScanlineProperties(
        labels, np.zeros((n_lines, n_samples), np.complex64), coupled, gaps, support, indent, gel, first, True
    )
    return _assemble(medium, world_from_probe, probe, props, bmode)



def _incidence_weights_reference(first: NDArray[np.intp], probe: ProbeGeometry) -> FloatArray:
    """:func:`incidence_weights`, line by line."""
    n = first.size
    du, pitch = probe.sample_spacing_m, probe.line_pitch_m
    d = probe.bone_diffuse_fraction
    out = np.zeros(n)

    def depth(j: int) -> float | None:
        j = min(max(j, 0), n - 1)
        return None if first[j] < 0 else float(first[j]) * du

    for j in range(n):
        if first[j] < 0:
            out[j] = d
            continue
        slope: float | None = None
        for k in (3, 1):
            lo, hi = max(j - k, 0), min(j + k, n - 1)
            a, b = depth(lo), depth(hi)
            if a is not None and b is not None and hi > lo:
                slope = (b - a) / ((hi - lo) * pitch)
                break
        if slope is None:
            here = float(first[j]) * du
            right, left = depth(j + 1), depth(j - 1)
            if right is not None and j + 1 < n:
                slope = (right - here) / pitch
            elif left is not None and j - 1 >= 0:
                slope = (here - left) / pitch
            else:
                slope = 1e6
        cos = 1.0 / math.sqrt(1.0 + slope * slope)
        out[j] = d + (1.0 - d) * cos**probe.bone_specular_exponent
    return out
