"""Elevation partial volume: the slice has a thickness, so a bone that covers only part of it
echoes partly and shadows partly, and its edges are soft.

Model (an argued approximation, cheaper than rendering several slices): the two-way elevation
profile (:func:`simrig.us.beam.elevation_sigma_m`, 0.5-3 mm FWHM for an L8-3-like lens) is
sampled at three sub-slices, ``y = 0, +-sqrt(3) sigma`` with weights 2/3, 1/6, 1/6 (Gauss-Hermite
quadrature of the Gaussian profile).  The centre slice is the full render.  For each side slice
only the first bone along each line is looked up (every ``_LINE_STRIDE``-th line and
``_DEPTH_STRIDE``-th sample, interpolated across lines: bone surfaces are smooth on that
scale); where a side slice meets bone at another depth
than the centre slice, its echo is the centre slice's soft tissue continued down to its own
bone, that bone's specular echo, and shadow below.  Soft tissue above the bone is taken from
the centre slice (its speckle decorrelates over a slice thickness in reality; sharing it keeps
the speckle statistics of the centre slice, which is what the tests of ch. 5 check).

What it gives: a bone surface sloping in elevation echoes at several depths (a thicker, softer
bone echo), a bone edge oblique to the slice blurs laterally by about the slice thickness, and
tissue shows faintly beside a bone that only part of the slice meets.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from simrig.patient import SUPPORT_DEPTH_M, Tissue
from simrig.us import kernels
from simrig.us._util import BoolArray, ComplexArray, Float32Array, FloatArray, _as_matrix, _checked_labels
from simrig.us.beam import elevation_sigma_m
from simrig.us.geometry import ProbeGeometry, _points
from simrig.us.tables import _tables

#: Gauss-Hermite nodes (in sigmas) and weights of the side slices; the centre has the rest.
SIDE_NODES = (-math.sqrt(3.0), math.sqrt(3.0))
SIDE_WEIGHT = 1.0 / 6.0
CENTRE_WEIGHT = 1.0 - 2.0 * SIDE_WEIGHT
#: Side slices are looked up on every this many lines (the bone surface is interpolated between).
_LINE_STRIDE = 4
#: ... and every this many samples in depth: a side slice's bone within this of the centre's
#: counts as the same (below the axial resolution), so only real differences mix.
_DEPTH_STRIDE = 2
#: How far below the centre slice's deepest bone the side slices are searched.
_SIDE_REACH_M = 0.010
#: Display depth per physical depth for lines whose centre slice meets no bone (c0 / soft tissue).
_SOFT_DISPLAY_RATIO = 1540.0 / 1560.0


def _side_layout(
    line_support_m: FloatArray, n_lines: int, probe: ProbeGeometry
) -> tuple[NDArray[np.intp], FloatArray, NDArray[np.bool_]]:
    """Side-slice lookup layout: the coarse lines, the depths (every ``_DEPTH_STRIDE``-th
    undeformed sample centre) and which (line, depth) are looked up: to ``_SIDE_REACH_M``
    below the line's own first bone (all of the support without one), since a side slice a
    millimetre or two away meets the same bone, not one far deeper."""
    du = probe.sample_spacing_m
    coarse = np.unique(np.r_[np.arange(0, n_lines, _LINE_STRIDE), n_lines - 1])
    centres = (np.arange(0, round(SUPPORT_DEPTH_M / du), _DEPTH_STRIDE) + 0.5) * du  # a subset of the centre's
    own = line_support_m[coarse]
    reach = np.where(own < SUPPORT_DEPTH_M, np.minimum(own + _SIDE_REACH_M, SUPPORT_DEPTH_M), SUPPORT_DEPTH_M)
    return (np.asarray(coarse, dtype=np.intp), np.asarray(centres, dtype=np.float64),
            np.asarray(centres[None, :] < reach[:, None]))


def side_slice_points(
    world_from_probe: object,
    origins: FloatArray,
    dirs: FloatArray,
    gap_m: FloatArray,
    line_support_m: FloatArray,
    probe: ProbeGeometry,
) -> tuple[Float32Array, Float32Array, Float32Array]:
    """Where the side slices are looked up (:func:`_side_layout`), offset ``+-sqrt(3) sigma``
    across the slice; flat ``(x, y, z)`` in the order :func:`side_slice_bone_depths_m` reads
    them.  ``line_support_m`` (per line: the depth of its first bone, or the support depth)
    sets ``sigma`` and the reach."""
    coarse, centres, mask = _side_layout(line_support_m, origins.shape[0], probe)
    y_axis = _as_matrix(world_from_probe)[:3, 1]
    sigma = elevation_sigma_m(np.minimum(line_support_m[coarse], SUPPORT_DEPTH_M), probe)
    parts: list[list[Float32Array]] = [[], [], []]
    for node in SIDE_NODES:
        shifted = origins[coarse] + (node * sigma)[:, None] * y_axis[None, :]
        for c, v in enumerate(_points(shifted, dirs[coarse], gap_m[coarse, None] + centres[None, :])):
            parts[c].append(v[mask])
    x, y, z = (np.concatenate(p) for p in parts)
    return x, y, z


def side_slice_bone_depths_m(
    labels: NDArray[np.int8], line_support_m: FloatArray, tissues: tuple[Tissue, ...], probe: ProbeGeometry
) -> FloatArray:
    """Undeformed depth below the skin of the first bone in each side slice, ``(2, n_lines)``
    (inf: none within reach), from the labels at :func:`side_slice_points` (same arguments)."""
    du = probe.sample_spacing_m
    n_lines = line_support_m.size
    coarse, _, mask = _side_layout(line_support_m, n_lines, probe)
    bones = np.array([t.is_bone for t in tissues])
    found = bones[_checked_labels(np.asarray(labels), tissues, "medium.tissue_labels_xyz")]
    bone_grid = np.zeros((2, *mask.shape), dtype=bool)
    bone_grid[0][mask] = found[: found.size // 2]
    bone_grid[1][mask] = found[found.size // 2 :]
    out = np.empty((2, n_lines))
    x_coarse = coarse.astype(np.float64)
    x_all = np.arange(n_lines, dtype=np.float64)
    for j in range(2):
        bone = bone_grid[j]
        depth = np.where(bone.any(axis=1), np.argmax(bone, axis=1) * (_DEPTH_STRIDE * du), np.inf)
        depth = np.maximum(depth, du)
        # Between two coarse lines with bone: linear; else the nearer coarse line's value.
        finite = np.isfinite(depth)
        lin = np.interp(x_all, x_coarse, np.where(finite, depth, 0.0))
        both = np.interp(x_all, x_coarse, finite.astype(np.float64)) > 0.999
        nearest = depth[np.clip(np.searchsorted(x_coarse, x_all - _LINE_STRIDE / 2.0), 0, coarse.size - 1)]
        out[j] = np.where(both, lin, nearest)
    return out


def side_slices(
    side_depth_m: FloatArray | None,
    raw_support_m: FloatArray,
    support_m: FloatArray,
    indent_m: FloatArray,
    gel_m: FloatArray,
    first_bone: NDArray[np.intp],
    coupled: BoolArray,
    probe: ProbeGeometry,
) -> NDArray[np.intp] | None:
    """Rows of the side slices' first bone (:func:`side_slice_rows`); None when the probe has
    no elevation thickness (``elevation_aperture_m`` 0: a plane, as before)."""
    if probe.elevation_aperture_m <= 0.0 or side_depth_m is None:
        return None
    bone_raw = np.where(raw_support_m < SUPPORT_DEPTH_M, raw_support_m, np.inf)
    return side_slice_rows(side_depth_m, first_bone, bone_raw, support_m, indent_m, gel_m, coupled, probe)


def side_slice_rows(
    side_depth_m: FloatArray,
    first_bone: NDArray[np.intp],
    raw_support_m: FloatArray,
    support_m: FloatArray,
    indent_m: FloatArray,
    gel_m: FloatArray,
    coupled: BoolArray,
    probe: ProbeGeometry,
) -> NDArray[np.intp]:
    """Display sample of each side slice's first bone, ``(2, n_lines)``; ``n_samples`` for none.

    The undeformed depth goes through the line's compression (:func:`simrig.us.properties._compress`
    inverted); the echo time per physical depth is the centre slice's own at its bone (the same
    tissue above), else that of soft tissue.  Where the side slice meets the bone where the
    centre slice does (to the lookup's depth step), the row is the centre's exactly."""
    n = probe.n_samples
    du = probe.sample_spacing_m

    def physical(s: FloatArray) -> FloatArray:
        knee = support_m - indent_m
        squeezed = s * knee / np.maximum(support_m, 1e-12)
        return np.asarray(np.where(s < support_m, squeezed, s - indent_m) + gel_m, dtype=np.float64)

    has_bone = (first_bone >= 0) & np.isfinite(raw_support_m)
    t0 = physical(np.where(has_bone, raw_support_m, 0.0))
    ratio = np.where(has_bone & (t0 > 0.0), first_bone * du / np.maximum(t0, 1e-12), np.nan)
    known = np.flatnonzero(np.isfinite(ratio))
    # Lines without bone in the centre slice take the echo time of the nearest line with bone
    # (the same tissue above, usually), else that of soft tissue.
    if known.size:
        ratio = ratio[nearest_bone_line(np.where(np.isfinite(ratio), 0, -1).astype(np.intp))]
    else:
        ratio = np.full(ratio.size, _SOFT_DISPLAY_RATIO)
    rows = np.full((2, first_bone.size), n, dtype=np.intp)
    for j in range(2):
        s = side_depth_m[j]
        found = np.isfinite(s) & coupled
        t = physical(np.where(found, s, 0.0))
        r = np.rint(t * ratio / du).astype(np.intp)
        both = found & has_bone
        gap = np.where(both, s, 0.0) - np.where(both, raw_support_m, 0.0)
        same = both & (gap > -1e-12) & (gap < _DEPTH_STRIDE * du - 1e-12)
        r = np.where(same, first_bone, r)
        rows[j] = np.where(found & (r < n), np.maximum(r, 0), n)
    return rows


def side_terms(
    loss: Float32Array,
    scale: Float32Array,
    labels: NDArray[np.int8],
    first_bone: NDArray[np.intp],
    rows: NDArray[np.intp],
    tissues: tuple[Tissue, ...],
    probe: ProbeGeometry,
) -> tuple[Float32Array, Float32Array, Float32Array]:
    """What :func:`mix_side_slices` needs of each line's echo chain, gathered where it is at hand
    (the fast path's blocks, the reference's lines): the specular loss at each side slice's
    bone row (``(2, n)``; continued through the tissue above the centre slice's bone when
    deeper), the diffuse-scatter factor just above the bone, and that
    tissue's attenuation per sample (nepers, two-way)."""
    n_lines, n = labels.shape
    line = np.arange(n_lines)
    r0 = np.where(first_bone >= 0, first_bone, n)
    ref = np.clip(r0 - 1, 0, n - 1)
    atten = _tables(tissues, probe).atten_np[labels[line, ref].astype(np.intp)]
    loss_ref = loss[line, ref]
    deeper = np.maximum(rows - r0[None, :] + 1, 0)
    loss_at = np.where(rows < r0[None, :], loss[line[None, :], np.clip(rows, 0, n - 1)],
                       loss_ref[None, :] * np.exp(-atten[None, :] * deeper))
    return np.asarray(loss_at, np.float32), np.asarray(scale[line, ref], np.float32), np.asarray(atten, np.float32)


def mix_side_slices(
    echo: ComplexArray,
    spec: Float32Array,
    labels: NDArray[np.int8],
    speckle: ComplexArray,
    first_bone: NDArray[np.intp],
    weights: Float32Array,
    rows: NDArray[np.intp] | None,
    terms: tuple[Float32Array, Float32Array, Float32Array],
    tissues: tuple[Tissue, ...],
    scatter_scale: Float32Array,
) -> None:
    """Replace ``echo`` and ``spec`` (in place) by the elevation-weighted sum of the centre and
    side slices, on the lines where a side slice meets bone elsewhere (see the module).

    With ``T`` the centre slice's echo above its bone and the tissue above continued below it
    (its speckle, the scatter factor just above the bone, attenuated on), a side slice is
    ``T`` above its own bone row, a specular spike there, and shadow below; the sum is
    ``c E0 + m(i) T + spikes`` with ``c`` the weight of the slices that agree with the centre
    and ``m(i)`` the weight of the others still above their bone at sample ``i``."""
    if rows is None:
        return
    n = labels.shape[1]
    r0 = np.where(first_bone >= 0, first_bone, n)
    differ = rows != r0[None, :]
    lines = np.flatnonzero(differ.any(axis=0))
    if lines.size == 0:
        return
    loss_at, scale_ref, atten = (t[..., lines] for t in terms)
    if kernels.enabled():
        _mix_compiled(echo, spec, labels, speckle, first_bone, weights, rows, lines, r0, differ,
                      (loss_at, scale_ref, atten), tissues, scatter_scale)
        return
    k = lines.size
    i = np.arange(n, dtype=np.float32)[None, :]
    r0k = r0[lines]
    rk = rows[:, lines]
    dk = differ[:, lines]
    # T below the centre's bone: speckle x scale just above it, attenuated on.
    below = np.maximum(i - (r0k[:, None] - 1).astype(np.float32), 0.0)
    factor = np.exp(-atten[:, None] * below)
    factor *= scale_ref[:, None] / scatter_scale[np.clip(r0k - 1, 0, n - 1)][:, None]
    factor *= scatter_scale[None, :]
    base = echo[lines]
    tissue = speckle[lines] * factor
    above0 = i < r0k[:, None]
    tissue[above0] = base[above0]
    # Weights: c for slices agreeing with the centre, m(i) for the others above their bone.
    c = CENTRE_WEIGHT + SIDE_WEIGHT * np.sum(~dk, axis=0).astype(np.float32)
    m = np.zeros((k, n), dtype=np.float32)
    for j in range(2):
        m += np.where(dk[j][:, None] & (i < rk[j][:, None]), np.float32(SIDE_WEIGHT), np.float32(0.0))
    new_echo = base * c[:, None]
    new_echo += tissue * m
    new_spec = spec[lines] * c[:, None]
    tab_bone = next(q for q, t in enumerate(tissues) if t.is_bone)
    z = np.array([t.impedance_mrayl for t in tissues], dtype=np.float64)
    rho_to_bone = ((z[tab_bone] - z) / (z[tab_bone] + z)).astype(np.float32)
    nearest = nearest_bone_line(first_bone)[lines]
    for j in range(2):
        hit = np.flatnonzero(dk[j] & (rk[j] < n))
        if hit.size == 0:
            continue
        rr = rk[j, hit]
        above_label = labels[lines[hit], np.clip(np.minimum(rr, r0k[hit]) - 1, 0, n - 1)].astype(np.intp)
        # Incidence weight of the line's own bone surface, or of the nearest line whose centre
        # slice meets bone (the same surface, seen from the side slice).
        spike = SIDE_WEIGHT * rho_to_bone[above_label] * loss_at[j, hit] * weights[nearest[hit]]
        new_echo[hit, rr] += spike
        new_spec[hit, rr] += spike
    echo[lines] = new_echo
    spec[lines] = new_spec


def _rho_to_bone(tissues: tuple[Tissue, ...]) -> Float32Array:
    """Amplitude reflection from each tissue into bone."""
    tab_bone = next(q for q, t in enumerate(tissues) if t.is_bone)
    z = np.array([t.impedance_mrayl for t in tissues], dtype=np.float64)
    return np.asarray(((z[tab_bone] - z) / (z[tab_bone] + z)).astype(np.float32), dtype=np.float32)


def _mix_compiled(
    echo: ComplexArray,
    spec: Float32Array,
    labels: NDArray[np.int8],
    speckle: ComplexArray,
    first_bone: NDArray[np.intp],
    weights: Float32Array,
    rows: NDArray[np.intp],
    lines: NDArray[np.intp],
    r0: NDArray[np.intp],
    differ: NDArray[np.bool_],
    terms: tuple[Float32Array, Float32Array, Float32Array],
    tissues: tuple[Tissue, ...],
    scatter_scale: Float32Array,
) -> None:
    """:func:`mix_side_slices` on ``lines`` by :func:`simrig.us._kernels_numba.mix_side_slices`
    (the decay's ``exp`` by numpy, as on the numpy path)."""
    k = kernels.impl()
    n = labels.shape[1]
    loss_at, scale_ref, atten = terms
    r0k = np.ascontiguousarray(r0[lines], dtype=np.int64)
    decay = np.empty((lines.size, n), dtype=np.float32)
    k.side_exponent(r0k, np.ascontiguousarray(atten, dtype=np.float32), decay)
    np.exp(decay, out=decay)
    ratio = np.ascontiguousarray(scale_ref / scatter_scale[np.clip(r0k - 1, 0, n - 1)], dtype=np.float32)
    w_near = np.ascontiguousarray(weights[nearest_bone_line(first_bone)[lines]], dtype=np.float32)
    k.mix_side_slices(
        echo, spec, speckle, labels, np.ascontiguousarray(lines, dtype=np.int64), r0k,
        np.ascontiguousarray(rows[:, lines], dtype=np.int64), np.ascontiguousarray(differ[:, lines]), decay, ratio,
        np.ascontiguousarray(scatter_scale), np.ascontiguousarray(loss_at, dtype=np.float32), _rho_to_bone(tissues),
        w_near, np.float32(CENTRE_WEIGHT), np.float32(SIDE_WEIGHT),
    )


def nearest_bone_line(first_bone: NDArray[np.intp]) -> NDArray[np.intp]:
    """For each line, the nearest line (itself if it qualifies) whose centre slice meets bone."""
    idx = np.arange(first_bone.size)
    known = np.flatnonzero(first_bone >= 0)
    if known.size == 0:
        return idx
    after = known[np.clip(np.searchsorted(known, idx), 0, known.size - 1)]
    before = known[np.clip(np.searchsorted(known, idx) - 1, 0, known.size - 1)]
    return np.where(np.abs(before - idx) < np.abs(after - idx), before, after)
