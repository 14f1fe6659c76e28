"""Stage 1: where each scanline goes and what tissue it meets (compression, sound speed, scatter)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from simrig.patient import SUPPORT_DEPTH_M, Tissue, TissueId
from simrig.us import kernels
from simrig.us._util import (
    BoolArray,
    ComplexArray,
    Float32Array,
    FloatArray,
    LabelArray,
    _checked_labels,
    _line_blocks,
    _lookup,
)
from simrig.us.coupling import coupling_amplitude
from simrig.us.elevation import side_slice_bone_depths_m, side_slice_points, side_slices
from simrig.us.geometry import ProbeGeometry, _points, _sample_grid, _undeformed_samples, _world_lines
from simrig.us.phantoms import Medium
from simrig.us.speckle import _amplitude_table, _speckle, _speckle_table
from simrig.us.tables import _tables


def _layer_force_n(
    push_m: FloatArray, gap_m: FloatArray, support_m: FloatArray, probe: ProbeGeometry, medium: Medium
) -> FloatArray:
    """Force of the tissue columns under the face for each candidate push past the pose."""
    strain = push_m[:, None] - gap_m[None, :]
    strain += np.abs(strain)  # 2 max(strain, 0), exactly (a scalar maximum is numpy's slow path)
    strain *= 0.5
    strain /= support_m[None, :]
    g = medium.soft_tissue_stiffening
    pressure = medium.soft_tissue_modulus_pa * np.expm1(g * strain) / g
    return np.asarray(pressure.sum(axis=1) * (probe.line_pitch_m * probe.elevation_m), dtype=np.float64)



def extra_push_m(
    force_n: float, gap_m: FloatArray, support_m: FloatArray, probe: ProbeGeometry, medium: Medium
) -> float:
    """Push beyond the pose that makes the tissue layer carry ``force_n`` (0 if it already does).

    ``gap_m`` is the signed distance from the face to the undeformed skin along each line
    (negative where the pose already presses in), ``support_m`` the tissue over bone.  The
    force grows monotonically with the push: a grid search, then two refinements (to 0.3 um).
    """
    if _layer_force_n(np.zeros(1), gap_m, support_m, probe, medium)[0] >= force_n:
        return 0.0
    lo, hi = 0.0, float(np.max(support_m) + np.max(gap_m))
    for _ in range(3):
        grid = np.linspace(lo, hi, 65)
        force = _layer_force_n(grid, gap_m, support_m, probe, medium)
        k = int(np.searchsorted(force, force_n))
        if k >= grid.size:
            return hi
        lo, hi = float(grid[max(k - 1, 0)]), float(grid[k])
    return hi



def support_envelope_m(support_m: FloatArray, probe: ProbeGeometry) -> FloatArray:
    """Depth at which each line's tissue is held still: the bone under it, or a neighbour's bone
    reached along a cone of slope ``probe.support_spread`` (depth per lateral distance).

    Why: with the per-line support of the seed's eq. 7.1 the displacement jumps where a line
    leaves the bone (vertical steps at bone edges, and at 15 N a spinous tip drawn above its
    neighbours' fat).  The seed's own augmentation (ch. 7.2.1) smooths that step with a
    half-Gaussian; a lower envelope ``min_k (S_k + |x_j - x_k| * spread)`` does the same with
    the guarantee that matters: it is never deeper than the line's own bone, so every bone
    sample keeps the full displacement of the probe (rigid), and it is continuous (Lipschitz
    with slope ``spread``), so the field has no steps.  Within a line the map stays monotone
    (see :func:`_compress`): nothing crosses.  ``spread`` 1.0 (a 45 degree cone) is the load
    spread of an elastic layer on a rigid punch (Boussinesq: stress spreads at about 45 degrees);
    0 gives back the per-line model.
    """
    s = np.asarray(support_m, dtype=np.float64)
    if probe.support_spread <= 0.0 or s.size < 2:
        return s.copy()
    x = np.arange(s.size) * probe.line_pitch_m * probe.support_spread
    return np.asarray(np.min(s[None, :] + np.abs(x[:, None] - x[None, :]), axis=1), dtype=np.float64)


def displacement_m(props: ScanlineProperties, probe: ProbeGeometry) -> FloatArray:
    """Downward displacement (world) of the tissue at each undeformed depth below the skin,
    ``(n_lines, n_depths)`` on the display sample grid: ``w (1 - s / S)`` above the support,
    0 at and below it (the bone does not move; the probe comes to it)."""
    s = np.arange(probe.n_samples) * probe.sample_spacing_m
    w = props.indentation_m[:, None]
    sup = props.support_m[:, None]
    return np.asarray(np.where(s[None, :] < sup, w * (1.0 - s[None, :] / sup), 0.0), dtype=np.float64)


def _compress(t_m: Float32Array, support_m: Float32Array, indent_m: Float32Array) -> Float32Array:
    """Undeformed depth below the skin of the point now ``t_m`` below the face (eq. 7.1).

    Tissue between skin and support is squeezed uniformly (displacement zero at the bone,
    the full indentation at the skin); the bone and what lies below move rigidly.  (A masked
    multiply over the rigid part: a few times faster than ``np.where`` of two full arrays.)
    """
    knee = support_m - indent_m
    out = t_m + indent_m
    np.multiply(t_m, support_m / knee, out=out, where=t_m < knee)
    return out



@dataclass(frozen=True, eq=False)
class ScanlineProperties:
    """Tissue along every scanline on the display grid, shape ``(n_lines, n_samples)``.

    ``gap_m``: signed face-to-skin distance per line before pressing (negative: pressed in);
    ``support_m``: undeformed soft tissue from the skin to the first bone (capped);
    ``indentation_m``: how far the skin is pushed in on each line; ``gel_m``: gel left between
    face and skin; ``first_bone``: display sample where each line enters bone (-1: never).
    """

    labels: LabelArray
    speckle: ComplexArray
    coupled: BoolArray
    gap_m: FloatArray
    support_m: FloatArray
    indentation_m: FloatArray
    gel_m: FloatArray
    first_bone: NDArray[np.intp]
    in_contact: bool
    side_rows: NDArray[np.intp] | None = None  # elevation side slices' first bone rows (elevation.py)
    coupling: Float32Array | None = None  # two-way amplitude factor per line (coupling.py)


def line_coupling(
    medium: Medium, origins: FloatArray, dirs: FloatArray, gel_m: FloatArray, force_n: float, probe: ProbeGeometry
) -> Float32Array:
    """:func:`simrig.us.coupling.coupling_amplitude` with the skin normal under each line."""
    x, y = origins[:, 0], origins[:, 1]
    h = 1e-3
    dzdx = (medium.skin_z_m(x + h, y) - medium.skin_z_m(x - h, y)) / (2.0 * h)
    dzdy = (medium.skin_z_m(x, y + h) - medium.skin_z_m(x, y - h)) / (2.0 * h)
    normal = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return coupling_amplitude(origins, dirs, normal, gel_m, force_n, probe)



def _no_contact(probe: ProbeGeometry, gap_m: FloatArray) -> ScanlineProperties:
    shape = (probe.n_lines, probe.n_samples)
    zeros = np.zeros(probe.n_lines)
    return ScanlineProperties(
        labels=np.full(shape, TissueId.AIR, dtype=np.int8),
        speckle=np.zeros(shape, dtype=np.complex64),
        coupled=np.zeros(probe.n_lines, dtype=bool),
        gap_m=gap_m,
        support_m=np.full(probe.n_lines, SUPPORT_DEPTH_M),
        indentation_m=zeros,
        gel_m=zeros.copy(),
        first_bone=np.full(probe.n_lines, -1, dtype=np.intp),
        in_contact=False,
    )



def grid_labels(
    medium: Medium,
    origins: FloatArray,
    dirs: FloatArray,
    gap_m: FloatArray,
    centres_m: FloatArray,
    extra: Callable[[LabelArray], tuple[Float32Array, Float32Array, Float32Array] | None] | None = None,
) -> tuple[LabelArray, LabelArray | None]:
    """Tissue at ``origin + (gap + centre) * dir`` for every line and depth, ``(lines, depths)``.

    Why: the medium's lookup is the largest single cost of a frame, and each call has a fixed
    cost of its own (several ms for the patient).  Looked up first on every second line and
    depth; a 2 x 2 cell whose four corners agree is filled with that tissue, the rest (cells on
    a boundary, the last odd line or depth) is looked up point by point, in the same call as
    the points ``extra`` asks for given the coarse labels (the elevation side slices), whose
    labels come back second.  Exact for any structure at least two samples thick and two
    lines wide (0.27 mm and 0.3 mm with the default probe), so but for a corner sample now and
    then; about 40 % of the lookups.
    """
    n_lines, n_depths = origins.shape[0], centres_m.size
    if kernels.enabled():
        return _grid_labels_compiled(medium, origins, dirs, gap_m, centres_m, extra)
    ml, md = (n_lines + 1) // 2, (n_depths + 1) // 2
    li, di = np.arange(ml) * 2, np.arange(md) * 2
    coarse = medium.tissue_labels_xyz(*_points(origins[li], dirs[li], gap_m[li, None] + centres_m[None, di]))
    coarse = _checked_labels(np.asarray(coarse, dtype=np.int8), medium.tissues, "medium.tissue_labels_xyz")
    # Cells (i, j) span lines 2i..2i+1 and depths 2j..2j+1, with corners at coarse i..i+1, j..j+1.
    c00 = coarse[:-1, :-1]
    uniform = (c00 == coarse[1:, :-1]) & (c00 == coarse[:-1, 1:]) & (c00 == coarse[1:, 1:])
    out = np.repeat(np.repeat(coarse, 2, axis=0), 2, axis=1)[:n_lines, :n_depths].copy()
    todo = np.ones((ml, md), dtype=bool)
    todo[:-1, :-1] = ~uniform
    cell_l, cell_d = np.nonzero(todo)
    fl = (cell_l[:, None] * 2 + np.array([0, 0, 1, 1])[None, :]).ravel()
    fd = (cell_d[:, None] * 2 + np.array([0, 1, 0, 1])[None, :]).ravel()
    keep = (fl < n_lines) & (fd < n_depths) & ~((fl % 2 == 0) & (fd % 2 == 0))
    fl, fd = fl[keep], fd[keep]
    dist = gap_m[fl] + centres_m[fd]
    x, y, z = (v[:, 0] for v in _points(origins[fl], dirs[fl], dist[:, None]))
    more = None if extra is None else extra(coarse)
    if more is not None:
        x, y, z = (np.concatenate([a, b]) for a, b in zip((x, y, z), more, strict=True))
    found = np.asarray(medium.tissue_labels_xyz(x, y, z), dtype=np.int8) if x.size else np.zeros(0, np.int8)
    out[fl, fd] = found[: fl.size]
    return out, (found[fl.size :] if more is not None else None)


def _grid_labels_compiled(
    medium: Medium,
    origins: FloatArray,
    dirs: FloatArray,
    gap_m: FloatArray,
    centres_m: FloatArray,
    extra: Callable[[LabelArray], tuple[Float32Array, Float32Array, Float32Array] | None] | None,
) -> tuple[LabelArray, LabelArray | None]:
    """:func:`grid_labels` with the point lists built by :mod:`simrig.us.kernels` (the same points
    in the same order)."""
    k = kernels.impl()
    n_lines, n_depths = origins.shape[0], centres_m.size
    ml, md = (n_lines + 1) // 2, (n_depths + 1) // 2
    o32, u32 = np.ascontiguousarray(origins, dtype=np.float32), np.ascontiguousarray(dirs, dtype=np.float32)
    gap = np.ascontiguousarray(gap_m, dtype=np.float64)
    centres = np.ascontiguousarray(centres_m, dtype=np.float64)
    cx, cy, cz = (np.empty((ml, md), dtype=np.float32) for _ in range(3))
    k.line_points(np.arange(ml) * 2, np.arange(md) * 2, gap, centres, o32, u32, cx, cy, cz)
    coarse = medium.tissue_labels_xyz(cx, cy, cz)
    coarse = _checked_labels(np.asarray(coarse, dtype=np.int8), medium.tissues, "medium.tissue_labels_xyz")
    coarse = np.ascontiguousarray(coarse)
    out = np.empty((n_lines, n_depths), dtype=np.int8)
    capacity = 3 * ml * md
    fl, fd = np.empty(capacity, dtype=np.int64), np.empty(capacity, dtype=np.int64)
    fx, fy, fz = (np.empty(capacity, dtype=np.float32) for _ in range(3))
    count = k.refine_cells(coarse, gap, centres, o32, u32, out, fl, fd, fx, fy, fz)
    fl, fd = fl[:count], fd[:count]
    x, y, z = fx[:count], fy[:count], fz[:count]
    more = None if extra is None else extra(coarse)
    if more is not None:
        x, y, z = (np.concatenate([a, b]) for a, b in zip((x, y, z), more, strict=True))
    found = np.asarray(medium.tissue_labels_xyz(x, y, z), dtype=np.int8) if x.size else np.zeros(0, np.int8)
    out[fl, fd] = found[:count]
    return out, (found[count:] if more is not None else None)


def coarse_support_m(coarse: LabelArray, tissues: tuple[Tissue, ...], n_lines: int, du: float) -> FloatArray:
    """Per line, the depth of the first bone in a coarse grid (every 2nd line and depth), or the
    support depth: what the side slices' thickness is taken at."""
    bone = _is_bone(coarse[:, : round(SUPPORT_DEPTH_M / du) // 2], tissues)
    depth = np.where(bone.any(axis=1), np.argmax(bone, axis=1) * 2 * du, SUPPORT_DEPTH_M)
    return np.asarray(np.repeat(depth, 2)[:n_lines], dtype=np.float64)


def undeformed_labels(
    medium: Medium, world_from_probe: object, origins: FloatArray, dirs: FloatArray, gap_m: FloatArray,
    centres_m: FloatArray, probe: ProbeGeometry,
) -> tuple[LabelArray, FloatArray | None]:
    """:func:`grid_labels` with the elevation side slices' points: the undeformed tissue grid and
    the side slices' first bone depths (None without elevation thickness)."""
    du = probe.sample_spacing_m
    n_lines = origins.shape[0]

    def side(coarse: LabelArray) -> tuple[Float32Array, Float32Array, Float32Array] | None:
        if probe.elevation_aperture_m <= 0.0:
            return None
        support = coarse_support_m(coarse, medium.tissues, n_lines, du)
        return side_slice_points(world_from_probe, origins, dirs, gap_m, support, probe)

    support: list[FloatArray] = []

    def side_and_keep(coarse: LabelArray) -> tuple[Float32Array, Float32Array, Float32Array] | None:
        support.append(coarse_support_m(coarse, medium.tissues, n_lines, du))
        return side(coarse)

    grid, side_labels = grid_labels(medium, origins, dirs, gap_m, centres_m, side_and_keep)
    if side_labels is None:
        return grid, None
    return grid, side_slice_bone_depths_m(side_labels, support[0], medium.tissues, probe)


def scanline_properties(
    medium: Medium, world_from_probe: object, probe: ProbeGeometry, *, force_n: float
) -> ScanlineProperties:
    """Stage 1, vectorised over scanlines: compression, sound-speed map, tissue-fixed scatter."""
    origins, dirs, cosz = _world_lines(world_from_probe, probe)
    gap = (origins[:, 2] - medium.skin_z_m(origins[:, 0], origins[:, 1])) / cosz
    if force_n < probe.contact_force_n:
        return _no_contact(probe, gap)
    du = probe.sample_spacing_m
    n_lines, n_samples = probe.n_lines, probe.n_samples

    # Undeformed tissue along each line from the skin down (sample k covers [k, k+1) du):
    # gives the support, the first bone within SUPPORT_DEPTH_M.
    centres = np.asarray((np.arange(_undeformed_samples(probe)) + 0.5) * du, dtype=np.float64)
    n_support = round(SUPPORT_DEPTH_M / du)
    blocks = _line_blocks(n_lines)
    grid, side_depth = undeformed_labels(medium, world_from_probe, origins, dirs, gap, centres, probe)
    grid = _checked_labels(grid, medium.tissues, "medium.tissue_labels_xyz")
    undeformed = [grid[sl] for sl in blocks]
    support = np.empty(n_lines)
    for sl, lab_s in zip(blocks, undeformed, strict=True):
        bone = _is_bone(lab_s[:, :n_support], medium.tissues)
        support[sl] = np.where(bone.any(axis=1), np.argmax(bone, axis=1) * du, SUPPORT_DEPTH_M)
    raw_support = np.maximum(support, du)
    support = support_envelope_m(raw_support, probe)

    tol = probe.coupling_gap_m + probe.coupling_gap_per_n_m * force_n
    # Only a face on (or bridged by gel to) the skin can carry the force: a lifted probe with a
    # force reading (sensor drift) stays lifted.
    push = extra_push_m(force_n, gap, support, probe, medium) if gap.min() <= tol else 0.0
    indent = np.minimum(np.maximum(push - gap, 0.0), probe.max_strain * support)
    gel = np.maximum(gap - push, 0.0)
    coupled = gel <= tol
    if not coupled.any():
        return _no_contact(probe, gap)

    # A push deeper than the grid allows for reads tissue below it: label that depth for all
    # lines in one call (the blocks would each make one; they still check, see _display_block).
    deepest = _compress(
        _sample_grid(probe)[0][-1:][None, :] - gel.astype(np.float32)[:, None],
        support.astype(np.float32)[:, None],
        indent.astype(np.float32)[:, None],
    )
    need = int(np.floor(deepest.max() * np.float32(1.0 / du))) + 2  # one to spare for rounding
    if need > centres.size:
        extra = (np.arange(centres.size, need) + 0.5) * du
        deeper = medium.tissue_labels_xyz(*_points(origins, dirs, gap[:, None] + extra[None, :]))
        deeper = _checked_labels(deeper, medium.tissues, "medium.tissue_labels_xyz")
        undeformed = [np.concatenate([lab_s, deeper[sl]], axis=1) for sl, lab_s in zip(blocks, undeformed, strict=True)]

    labels = np.empty((n_lines, n_samples), dtype=np.int8)
    speckle = np.empty((n_lines, n_samples), dtype=np.complex64)
    if kernels.enabled():
        _display_frame(medium, probe, origins, dirs, gap, support, indent, gel, undeformed, labels, speckle)
    else:
        for sl, lab_s in zip(blocks, undeformed, strict=True):
            _display_block(
                medium, probe, origins[sl], dirs[sl], gap[sl], support[sl], indent[sl], gel[sl], lab_s,
                labels[sl], speckle[sl],
            )
    labels[~coupled] = TissueId.AIR
    speckle[~coupled] = 0.0
    first = first_bone_index(labels, medium.tissues)
    rows = side_slices(side_depth, raw_support, support, indent, gel, first, coupled, probe)
    coupling = line_coupling(medium, origins, dirs, gel, force_n, probe)
    return ScanlineProperties(labels, speckle, coupled, gap, support, indent, gel, first, True, rows, coupling)



def _seed32(seed: int) -> np.uint64:
    """The 32 bits of a seed that :func:`simrig.us.speckle._hash32` mixes in."""
    return np.uint64((seed ^ (seed >> 32)) & 0xFFFFFFFF)


def _display_frame(
    medium: Medium,
    probe: ProbeGeometry,
    origins: FloatArray,
    dirs: FloatArray,
    gap: FloatArray,
    support: FloatArray,
    indent: FloatArray,
    gel: FloatArray,
    undeformed: list[LabelArray],
    labels: LabelArray,
    speckle: ComplexArray,
) -> None:
    """:func:`_display_block` for all lines in one compiled pass (:func:`simrig.us.kernels.display_frame`)."""
    du = probe.sample_spacing_m
    tab = _tables(medium.tissues, probe)
    steps = _sample_grid(probe)[0]
    sup32, ind32, gel32 = (np.ascontiguousarray(v, dtype=np.float32) for v in (support, indent, gel))
    lab_s = np.ascontiguousarray(np.concatenate(undeformed, axis=0))
    # The deepest undeformed sample read is the last physical one's (the map is monotone).
    deepest = _compress(steps[-1:][None, :] - gel32[:, None], sup32[:, None], ind32[:, None])
    need = int(np.floor(deepest * np.float32(1.0 / du)).max()) + 2  # one to spare for rounding
    if need > lab_s.shape[1]:
        extra = (np.arange(lab_s.shape[1], need) + 0.5) * du
        deeper = medium.tissue_labels_xyz(*_points(origins, dirs, gap[:, None] + extra[None, :]))
        deeper = _checked_labels(np.asarray(deeper, dtype=np.int8), medium.tissues, "medium.tissue_labels_xyz")
        lab_s = np.ascontiguousarray(np.concatenate([lab_s, deeper], axis=1))
    one = 1 << tab.tof_bits
    seed = medium.speckle_seed
    fascicle = bool(tab.fascicle_sigma.any())
    n_labels = len(medium.tissues)
    striated = (np.full(n_labels, tab.striated_inv_cell, dtype=np.float32) if tab.striated_inv_cell is not None
                else np.ascontiguousarray(tab.inv_fascicle))
    amp = (_amplitude_table(medium.tissues, probe, seed) if fascicle else tab.strength[:, None])
    o32, u32 = np.ascontiguousarray(origins, dtype=np.float32), np.ascontiguousarray(dirs, dtype=np.float32)
    shape = labels.shape
    x, y, z = (np.empty(shape, dtype=np.float32) for _ in range(3))
    keep = np.empty(shape, dtype=bool)
    wave = np.empty(shape, dtype=np.float32)
    kernels.impl().display_points(
        steps, gel32, sup32, ind32, lab_s, int(TissueId.GEL), np.float32(1.0 / du), du, tab.slowness_fixed,
        tab.tof_bits, one - 1 - round(1e-9 * one), 2.0**-tab.tof_bits, tab.speed_ratio, gap, o32, u32,
        labels, x, y, z, keep, wave,
    )
    if fascicle:  # the fibres' waviness: numpy's float32 sin, as in speckle._fascicle_bucket
        np.sin(wave, out=wave)
    kernels.impl().speckle_points(
        x, y, z, labels, keep, tab.occupancy_u16, np.ascontiguousarray(tab.inv_cell), _speckle_table(seed),
        _seed32(seed), fascicle, wave, striated, np.ascontiguousarray(amp, dtype=np.float32),
        _seed32(seed ^ 0x5A5A5A5A), speckle,
    )


def _display_block(
    medium: Medium,
    probe: ProbeGeometry,
    origins: FloatArray,
    dirs: FloatArray,
    gap: FloatArray,
    support: FloatArray,
    indent: FloatArray,
    gel: FloatArray,
    lab_s: LabelArray,
    labels: LabelArray,
    speckle: ComplexArray,
) -> None:
    """Tissue (``labels``) and scatter (``speckle``) on the display grid for a block of lines,
    written into those rows of the frame (see :func:`scanline_properties`).

    Gathers go through flat indices into the block (one ``take`` each, no per-call offsets),
    and the time of flight is an integer prefix sum (see :class:`_Tables`).
    """
    du = probe.sample_spacing_m
    n_lines, n_samples = origins.shape[0], probe.n_samples
    tab = _tables(medium.tissues, probe)
    steps, display_index = _sample_grid(probe)
    n_phys = steps.size
    sup32 = support.astype(np.float32)[:, None]
    ind32 = indent.astype(np.float32)[:, None]
    gel32 = gel.astype(np.float32)[:, None]

    # Physical path below the face -> undeformed depth -> the undeformed sample holding it.
    s_phys = _compress(steps[None, :] - gel32, sup32, ind32)
    k_near = np.multiply(s_phys, np.float32(1.0 / du))
    np.floor(k_near, out=k_near)
    need = int(k_near.max()) + 1
    if need > lab_s.shape[1]:
        extra = (np.arange(lab_s.shape[1], need) + 0.5) * du
        deeper = medium.tissue_labels_xyz(*_points(origins, dirs, gap[:, None] + extra[None, :]))
        lab_s = np.concatenate([lab_s, _checked_labels(deeper, medium.tissues, "medium.tissue_labels_xyz")], axis=1)
    # Flat sample numbers stay below 2**24, so they are exact in float32.  Gel above the skin
    # (s < 0) reads some other sample (a wrapped lookup) and is relabelled right after.
    k_near += (np.arange(n_lines, dtype=np.float32) * np.float32(lab_s.shape[1]))[:, None]
    lab_r = _lookup(lab_s.reshape(-1), k_near.astype(np.int32))
    lab_r[s_phys < 0.0] = TissueId.GEL

    # Time of flight: display position (in samples) of each physical sample; display sample
    # i shows the last physical sample that arrives no later than i (arrival rounded up,
    # less 1e-9 samples).  ``flat`` counts, for each display sample, the physical samples of
    # the block that arrive by then (all of the earlier lines': they spill into one extra bin
    # per line), which is the flat index of the one it shows.
    one = 1 << tab.tof_bits
    slow = _lookup(tab.slowness_fixed, lab_r)
    arrival = np.cumsum(slow, axis=1)
    arrival -= slow
    bins = arrival + np.int64(one - 1 - round(1e-9 * one))
    bins >>= tab.tof_bits
    np.minimum(bins, n_samples, out=bins)
    bins += (np.arange(n_lines, dtype=np.int64) * (n_samples + 1))[:, None]
    counts = np.bincount(bins.reshape(-1), minlength=n_lines * (n_samples + 1))
    counts[0] -= 1  # so that the running count is the index (sample 0 always arrives in bin 0)
    flat = np.cumsum(counts).reshape(n_lines, n_samples + 1)[:, :n_samples]
    _lookup(lab_r.reshape(-1), flat, out=labels)

    # Exact physical depth of each display sample, back to undeformed tissue coordinates.
    labels_i = labels.astype(np.intp)
    frac = _lookup(arrival.reshape(-1), flat).astype(np.float64)
    frac *= 2.0**-tab.tof_bits
    np.subtract(display_index, frac, out=frac)
    frac *= _lookup(tab.speed_ratio, labels_i)
    flat -= (np.arange(n_lines, dtype=np.int64) * n_phys)[:, None]  # now the sample within its line
    frac += flat
    frac *= du
    t_phys = frac.astype(np.float32)
    t_phys -= gel32
    s = _compress(t_phys, sup32, ind32)
    x, y, z = _points(origins, dirs, gap[:, None] + s)
    # Nothing scatters in front of the skin (gel has no scatterers; this makes it exact).
    _speckle(x, y, z, labels_i, medium.tissues, probe, medium.speckle_seed, keep=t_phys >= 0.0, out=speckle)



def first_bone_index(labels: LabelArray, tissues: tuple[Tissue, ...]) -> NDArray[np.intp]:
    """Display sample where each line first enters bone, -1 where it never does."""
    bone = _is_bone(labels, tissues)
    return np.asarray(np.where(bone.any(axis=-1), np.argmax(bone, axis=-1), -1), dtype=np.intp)



def _is_bone(labels: LabelArray, tissues: tuple[Tissue, ...]) -> BoolArray:
    """Whether each label is a bone tissue: one comparison when a single tissue is bone."""
    bones = [k for k, t in enumerate(tissues) if t.is_bone]
    if len(bones) == 1:
        return np.equal(labels, bones[0])
    return np.take(np.array([t.is_bone for t in tissues]), labels)
