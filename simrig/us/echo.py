"""Stage 2: the complex echo before the point-spread function (reflection, transmission, attenuation,
reverberation)."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from simrig.patient import Tissue, TissueId
from simrig.us import kernels
from simrig.us._util import (
    ComplexArray,
    Float32Array,
    FloatArray,
    LabelArray,
    _checked_labels,
    _line_blocks,
    _lookup,
    _read_only,
)
from simrig.us.beam import _psf
from simrig.us.elevation import mix_side_slices, side_terms
from simrig.us.geometry import ProbeGeometry
from simrig.us.properties import ScanlineProperties
from simrig.us.tables import _LOSS_BITS, _tables

#: Echo amplitude of a unit-strength tissue voxel field relative to a perfect reflector.
SCATTER_AMPLITUDE = 0.02



#: Reflectors shallower than this do not reverberate (the face itself rings down instead).
_REVERB_MIN_DEPTH_M = 1e-3



#: Half width of the reflector patch that reverberates.
_REVERB_WINDOW_M = 2e-3



def incidence_weights(first_bone: NDArray[np.intp], probe: ProbeGeometry) -> Float32Array:
    """Specular weight of each line's first bone surface from its slope across the lines.

    A surface square to the beam returns everything, a steep one mostly scatters away:
    ``d + (1 - d) cos(theta)^p``.  The slope is taken over +-3 lines (sub-sample steps of the
    surface would otherwise stripe it), falling back to +-1 and one-sided at the bone's ends.
    """
    du = probe.sample_spacing_m
    pitch = probe.line_pitch_m
    depth = np.where(first_bone >= 0, first_bone * du, np.nan)
    n = depth.size
    (lo3, hi3, span3), (lo1, hi1, span1), left, right = _neighbour_lines(n, pitch)
    slope = (depth[hi3] - depth[lo3]) / span3
    slope = np.where(np.isnan(slope), (depth[hi1] - depth[lo1]) / span1, slope)
    one_sided = np.where(np.isnan(depth[right]), (depth - depth[left]) / pitch, (depth[right] - depth) / pitch)
    slope = np.where(np.isnan(slope), one_sided, slope)
    cos = 1.0 / np.sqrt(1.0 + np.nan_to_num(slope, nan=1e6) ** 2)
    d = probe.bone_diffuse_fraction
    return np.asarray(d + (1.0 - d) * cos**probe.bone_specular_exponent, dtype=np.float32)



#: Lines ``k`` to either side (clipped to the array) and the distance between them, in metres.
_Span = tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]



@lru_cache(maxsize=16)
def _neighbour_lines(n: int, pitch_m: float) -> tuple[_Span, _Span, NDArray[np.intp], NDArray[np.intp]]:
    """Line indices for :func:`incidence_weights` (the same every frame): +-3 and +-1 lines,
    then the left and right neighbours."""
    line = np.arange(n)
    spans = []
    for k in (3, 1):
        lo, hi = np.clip(line - k, 0, n - 1), np.clip(line + k, 0, n - 1)
        spans.append((_read_only(lo), _read_only(hi), _read_only(np.asarray((hi - lo) * pitch_m, dtype=np.float64))))
    return spans[0], spans[1], _read_only(np.clip(line - 1, 0, n - 1)), _read_only(np.clip(line + 1, 0, n - 1))



def echo_amplitudes(props: ScanlineProperties, tissues: tuple[Tissue, ...], probe: ProbeGeometry) -> ComplexArray:
    """Stage 2: complex echo per display sample before the point-spread function."""
    _checked_labels(props.labels, tissues, "props.labels")
    weights = incidence_weights(props.first_bone, probe)
    echo = np.empty(props.labels.shape, dtype=np.complex64)
    spec = np.empty(props.labels.shape, dtype=np.float32)
    rows = props.side_rows
    n_lines = props.labels.shape[0]
    terms = (np.empty((2, n_lines), np.float32), np.empty(n_lines, np.float32), np.empty(n_lines, np.float32))
    if kernels.enabled():
        _echo_frame(props, weights, tissues, probe, echo, spec, rows, terms)
    else:
        for sl in _line_blocks(n_lines):
            _echo_block(
                props.labels[sl], props.speckle[sl], props.first_bone[sl], weights[sl], tissues, probe, echo[sl],
                spec[sl], None if rows is None else rows[:, sl], (terms[0][:, sl], terms[1][sl], terms[2][sl]),
            )
    mix_side_slices(
        echo, spec, props.labels, props.speckle, props.first_bone, weights, rows, terms, tissues, _scatter_scale(probe)
    )
    _add_reverberation(echo, spec, probe)
    if props.coupling is not None:
        echo *= props.coupling[:, None]
    echo[~props.coupled] = 0.0
    return echo



def _echo_frame(
    props: ScanlineProperties,
    weights: Float32Array,
    tissues: tuple[Tissue, ...],
    probe: ProbeGeometry,
    echo: ComplexArray,
    spec: Float32Array,
    rows: NDArray[np.intp] | None,
    terms: tuple[Float32Array, Float32Array, Float32Array],
) -> None:
    """:func:`_echo_block` for all lines in one compiled pass (:func:`simrig.us.kernels.echo_frame`)."""
    tab = _tables(tissues, probe)
    labels = np.ascontiguousarray(props.labels)
    spec_loss = np.empty(spec.shape, dtype=np.float32)
    scale = np.empty(spec.shape, dtype=np.float32)
    kernels.impl().echo_loss_exponent(labels, len(tissues), int(TissueId.GEL), tab.pair_step_fixed,
                               np.float32(2.0**-_LOSS_BITS), spec_loss)
    np.exp(spec_loss, out=spec_loss)
    kernels.impl().echo_frame(
        labels, np.ascontiguousarray(props.speckle), props.first_bone.astype(np.int64), weights, len(tissues),
        int(TissueId.GEL), tab.pair_rho_t, spec_loss, _scatter_scale(probe), echo, spec, scale,
    )
    if rows is not None:
        for t, part in zip(terms, side_terms(spec_loss, scale, props.labels, props.first_bone, rows, tissues, probe),
                           strict=True):
            t[...] = part


def _echo_block(
    labels_i8: LabelArray,
    speckle: ComplexArray,
    first: NDArray[np.intp],
    weights: Float32Array,
    tissues: tuple[Tissue, ...],
    probe: ProbeGeometry,
    echo: ComplexArray,
    spec: Float32Array,
    rows: NDArray[np.intp] | None = None,
    terms: tuple[Float32Array, Float32Array, Float32Array] | None = None,
) -> None:
    """:func:`echo_amplitudes` for a block of lines, before reverberation: the echo and its
    specular part, written into ``echo`` and ``spec``; with the side slices' ``rows``, their
    :func:`simrig.us.elevation.side_terms` into ``terms``."""
    tab = _tables(tissues, probe)
    labels = labels_i8.astype(np.intp)
    # Interfaces from (label above, label) pairs; the face is coupled through gel.
    pair = np.empty_like(labels)
    pair[:, 0] = TissueId.GEL
    pair[:, 1:] = labels[:, :-1]
    pair *= len(tissues)
    pair += labels
    # What a sample needs of its pair in one lookup: reflection and transmission.
    rho_t = _lookup(tab.pair_rho_t, pair)  # labels checked by the caller
    rho, transmission = rho_t.real, rho_t.imag
    # Loss to reach sample i: attenuation of the samples above, transmission of the
    # interfaces above (the interface at i itself only for what lies behind it).  Summed
    # exactly in fixed point: an integer prefix sum is several times faster than a float
    # one, and more accurate than float32 running sums.
    step_fixed = _lookup(tab.pair_step_fixed, pair)
    above = np.cumsum(step_fixed, axis=1)
    above -= step_fixed
    spec_loss = above.astype(np.float32)
    spec_loss *= np.float32(2.0**-_LOSS_BITS)
    np.exp(spec_loss, out=spec_loss)

    np.multiply(rho, spec_loss, out=spec)
    hit = np.flatnonzero(first >= 0)
    spec[hit, first[hit]] *= weights[hit]
    scale = np.multiply(transmission, spec_loss)
    scale *= _scatter_scale(probe)[None, :]
    if rows is not None and terms is not None:
        for t, part in zip(terms, side_terms(spec_loss, scale, labels_i8, first, rows, tissues, probe), strict=True):
            t[...] = part
    # Real factors and terms act on the (re, im) parts directly: no complex temporaries.
    echo_parts, speckle_parts = echo.view(np.float32), speckle.view(np.float32)
    echo_real = echo_parts[:, 0::2]
    np.multiply(speckle_parts[:, 0::2], scale, out=echo_real)
    np.multiply(speckle_parts[:, 1::2], scale, out=echo_parts[:, 1::2])
    echo_real += spec



def _add_reverberation(echo: ComplexArray, spec: Float32Array, probe: ProbeGeometry) -> None:
    """Extra round trips between the face and the strongest reflector, added to ``echo``.

    What reverberates is the echo of the strong reflector itself (seed 7.2.2: the bone patch
    shows again at twice its depth), so only specular echoes within a window of it are
    replicated, at (order + 1) times its depth.  Everything goes through flat indices of the
    few samples involved (about 60 a line): the rest of the frame is not touched.
    """
    n_lines, n_samples = spec.shape
    k_min = math.ceil(_REVERB_MIN_DEPTH_M / probe.sample_spacing_m)
    if kernels.enabled() and probe.reverberation_orders >= 1:
        k = kernels.impl()
        at = np.empty(n_lines, dtype=np.int64)
        k.strongest_reflector(spec, k_min, at)
        a_b = spec[np.arange(n_lines), at]
        gains = np.stack([(np.float32(probe.transducer_reflection) * a_b) ** order
                          for order in range(1, probe.reverberation_orders + 1)])
        k.add_reverberation(echo, spec, at, np.ascontiguousarray(gains, dtype=np.float32),
                            math.ceil(_REVERB_WINDOW_M / probe.sample_spacing_m))
        return
    strongest = np.argmax(np.abs(spec[:, k_min:]), axis=1) + k_min
    spec_flat = spec.reshape(-1)
    line_start = (np.arange(n_lines) * n_samples)[:, None]
    a_b = spec_flat[line_start[:, 0] + strongest]
    k_win = math.ceil(_REVERB_WINDOW_M / probe.sample_spacing_m)
    src = strongest[:, None] + np.arange(-k_win, k_win + 1)[None, :]
    inside = (src >= 0) & (src < n_samples)
    patch = np.take(spec_flat, line_start + np.clip(src, 0, n_samples - 1))
    patch[~inside] = 0.0
    # Orders can land on the same samples (shallow reflectors): sum them first, as one term.
    reverb = np.zeros((n_lines, n_samples + 1), dtype=np.float32)  # last column collects overflow
    reverb_flat = reverb.reshape(-1)
    rows = (np.arange(n_lines) * (n_samples + 1))[:, None]
    landed = []
    for order in range(1, probe.reverberation_orders + 1):
        gain = (np.float32(probe.transducer_reflection) * a_b) ** order
        dst = src + order * strongest[:, None]
        valid = inside & (dst < n_samples)
        dst = np.where(valid, dst, n_samples)
        # Distinct targets within a line (only the discarded overflow column repeats).
        target = rows + dst
        total = np.take(reverb_flat, target)
        total += patch * gain[:, None]
        np.put(reverb_flat, target, total)
        landed.append((line_start + dst)[valid])
    if not landed:
        return
    # echo += reverb on the samples it reaches (elsewhere it adds 0); repeats write the same sum.
    at = np.concatenate(landed)
    real = echo.reshape(-1).view(np.float32)
    summed = np.take(real, 2 * at)
    summed += np.take(reverb_flat, at + at // n_samples)  # the overflow column shifts each row by one
    np.put(real, 2 * at, summed)



@lru_cache(maxsize=16)
def _scatter_scale(probe: ProbeGeometry) -> Float32Array:
    """Diffuse-scatter amplitude per display sample: ``SCATTER_AMPLITUDE`` over the PSF's diffuse norm."""
    return _read_only(np.float32(SCATTER_AMPLITUDE) * _psf(probe)[3])
