"""Soft tissue between the skin and the bones: layers and paraspinal compartments.

From the skin down (Karmakar & Chin, *Spinal Sonography*, 2017; Willard et al., J Anat 221
(2012) for the thoracolumbar fascia):

* skin (dermis 1.5-2.5 mm), subcutaneous fat with one or two fibrous septa roughly parallel to
  the skin (the superficial fascia and a deeper retinaculum; drawn at 30-50 % and 60-80 % of
  the fat depth, 0.3-0.6 mm thick, undulating +-1 mm along the spine);
* the posterior layer of the thoracolumbar fascia, 0.8-1.5 mm, hyperechoic;
* the paraspinal muscles in their compartments: multifidus medially on the laminae, erector
  spinae (longissimus, iliocostalis) laterally, separated by a fascial septum that runs from
  the fascia down and medially to the facet line.  Multifidus is widest at L5-S1 and narrows
  cranially (its cross-section doubles from L1 to L5; Hides et al. 1995); the boundary at the
  fascia is drawn per subject at 22-38 mm from the midline at L4 and the septum's medial slope
  at 0.25-0.45 mm per mm of depth; erector spinae ends laterally at 60-80 mm.  Below the
  compartments (deeper than the transverse processes) and lateral to them: generic muscle.
* on the midline, the supraspinous and interspinous ligaments from the fascia down to the
  ligamentum flavum.

Everything here is a function of the depth below the skin, the distance from the (slightly
wandering) midline and tables along the spine, so the lookup is a few vectorised operations
per sample.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from simrig.anatomy.primitives import lookup_kernel, lookup_kernels_enabled
from simrig.anatomy.tissues import TissueId

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]
LabelArray = NDArray[np.int8]

#: Columns of the curve table, one row per 0.05 mm along the spine.
COLUMNS = ("skin_base_z", "bump", "midline_x", "ligament_floor_z", "septum1_depth", "multifidus_x", "deep_depth")
_C = {name: k for k, name in enumerate(COLUMNS)}



@dataclass(frozen=True)
class LayerParams:
    """Per-subject scalars of the soft tissue (metres)."""

    skin_m: float
    fat_m: float
    fascia_m: float
    septum_half_m: float
    multifidus_slope: float
    ligament_half_width_m: float
    bump_sigma_x_m: float
    back_radius_m: float
    erector_x_m: float
    septum2_below_m: float  # inf: a single septum


def bump_profile(dx_m: Float32Array, sigma_m: float) -> Float32Array:
    """Lateral profile of the skin bump over a spinous process: ``(1 - (dx / w)^2)^3`` inside
    ``w = 2.5 sigma`` (within 0.03 of a Gaussian of that sigma, and several times cheaper than
    an exponential per sample); ``Patient.skin_z_m`` evaluates the same in float64."""
    u = dx_m * dx_m
    u *= np.float32(-1.0 / (2.5 * sigma_m) ** 2)
    u += np.float32(1.0)
    np.maximum(u, np.float32(0.0), out=u)
    cube = u * u
    cube *= u
    return cube


class SoftTissue:
    """Labels of the soft tissue at points, from per-y tables (:data:`COLUMNS`)."""

    def __init__(self, params: LayerParams, table_y0_m: float, step_m: float, table: Float32Array) -> None:
        self.params = params
        self._y0 = np.float32(table_y0_m)
        self._inv_step = np.float32(1.0 / step_m)
        self._cols = [np.ascontiguousarray(row, dtype=np.float32) for row in table]  # one 1-D table per column
        self._n_rows = table.shape[1]
        self._has_bump = bool(np.any(table[_C["bump"]] > 0.0))
        self._has_septa = bool(np.isfinite(table[_C["septum1_depth"]]).any())

    def rows(self, y: Float32Array) -> NDArray[np.int32]:
        t = (y - self._y0) * self._inv_step + np.float32(0.5)
        np.clip(t, 0.0, np.float32(self._n_rows - 1), out=t)
        return t.astype(np.int32)

    def curve(self, name: str, y: Float32Array) -> Float32Array:
        return np.asarray(self._cols[_C[name]][self.rows(y)], dtype=np.float32)

    def _gather(self, name: str, rows: NDArray[np.int32]) -> Float32Array:
        # np.take on a contiguous 1-D table; 'wrap' never wraps (rows are clipped) and skips the bounds check.
        found: Float32Array = np.take(self._cols[_C[name]], rows, mode="wrap")
        return found

    def labels(self, x: Float32Array, y: Float32Array, z: Float32Array) -> tuple[LabelArray, Float32Array]:
        """Soft-tissue label and depth below the skin at each point (same shape as ``x``).

        The per-y curves are gathered (a gather costs ten multiplies) on a single row or
        column of a 2-D grid whose ``y`` is exactly constant along the other axis (a transverse
        frame); the broadcast values are the same bits as a gather per point.
        """
        if lookup_kernels_enabled():
            return self._labels_compiled(x, y, z)
        p = self.params
        rows = self.rows(_reduced(y))
        dx = np.subtract(x, self._gather("midline_x", rows))
        depth = np.broadcast_to(self._gather("skin_base_z", rows), x.shape).copy()
        if self._has_bump:
            bump = bump_profile(dx, p.bump_sigma_x_m)
            bump *= self._gather("bump", rows)
            depth += bump
        back = x * x
        back *= np.float32(0.5 / p.back_radius_m)
        depth -= back
        depth -= z
        fat_bottom = np.float32(p.skin_m + p.fat_m)
        fascia_bottom = np.float32(p.skin_m + p.fat_m + p.fascia_m)
        # Labels by int8 arithmetic: each boundary the point lies below adds the step to the next
        # tissue (AIR 1 -> SKIN 2 -> FAT 3 -> FASCIA 11 -> MULTIFIDUS 12 -> ERECTOR_SPINAE 13;
        # MUSCLE 4 outside the compartments; septa read FASCIA, fat septa FAT_SEPTUM).
        labels = np.greater_equal(depth, 0.0).view(np.int8).copy()
        labels += np.int8(TissueId.AIR)
        labels += np.greater_equal(depth, np.float32(p.skin_m)).view(np.int8)
        below_fat = np.greater_equal(depth, fat_bottom)
        _add(labels, below_fat, TissueId.FASCIA - TissueId.FAT)
        muscle = np.greater_equal(depth, fascia_bottom)
        _add(labels, muscle, TissueId.MULTIFIDUS - TissueId.FASCIA)
        adx = np.abs(dx)
        # Compartments, as a step from multifidus computed everywhere and applied in the muscle.
        # Multifidus / erector spinae boundary: at the fascia at multifidus_x, sloping medially with depth.
        boundary = depth - fascia_bottom
        boundary *= np.float32(-p.multifidus_slope)
        boundary += self._gather("multifidus_x", rows)
        offset = np.subtract(adx, boundary, out=boundary)
        lateral = np.greater(offset, 0.0)
        outside = np.greater(adx, np.float32(p.erector_x_m))
        outside |= np.greater(depth, self._gather("deep_depth", rows))
        lateral |= outside
        step = lateral.view(np.int8) * np.int8(TissueId.ERECTOR_SPINAE - TissueId.MULTIFIDUS)
        _add(step, outside, TissueId.MUSCLE - TissueId.ERECTOR_SPINAE)
        np.abs(offset, out=offset)
        septum = np.less(offset, np.float32(p.septum_half_m))
        septum &= ~outside
        # Both sides of the septum read fascia: from multifidus (12) or erector spinae (13) to 11.
        _add(step, septum, TissueId.FASCIA - TissueId.MULTIFIDUS)
        septum &= lateral
        _add(step, septum, TissueId.MULTIFIDUS - TissueId.ERECTOR_SPINAE)
        step *= muscle.view(np.int8)
        labels += step
        if self._has_septa:
            # Only the samples (columns of a 2-D grid) that can be in the fat are looked at.
            cols = _fat_columns(depth, np.float32(p.skin_m), fat_bottom)
            d, lab = depth[..., cols], labels[..., cols]
            septum1 = self._gather("septum1_depth", rows if rows.shape[-1] == 1 else rows[..., cols])
            in_fat = np.less(d, fat_bottom)
            in_fat &= np.greater_equal(d, np.float32(p.skin_m))
            to_septum = d - septum1
            near = np.abs(to_septum) < np.float32(p.septum_half_m)
            to_septum -= np.float32(p.septum2_below_m)  # the deeper septum runs parallel to the first
            near |= np.abs(to_septum) < np.float32(p.septum_half_m)
            near &= in_fat
            _add(lab, near, TissueId.FAT_SEPTUM - TissueId.FAT)
        # Supraspinous and interspinous ligaments: the midline strip below the fat, down to the flavum.
        near_mid = np.flatnonzero((adx < np.float32(p.ligament_half_width_m)).ravel())
        if near_mid.size:
            floor_rows = np.broadcast_to(rows, x.shape).reshape(-1)[near_mid]
            floor = self._cols[_C["ligament_floor_z"]][floor_rows]
            lig = (z.reshape(-1)[near_mid] > floor) & (depth.reshape(-1)[near_mid] >= fat_bottom)
            labels.reshape(-1)[near_mid[lig]] = TissueId.LIGAMENT
        return labels, depth

    def _labels_compiled(self, x: Float32Array, y: Float32Array, z: Float32Array) -> tuple[LabelArray, Float32Array]:
        """:meth:`labels` by the compiled kernel (:mod:`simrig.anatomy._lookup_numba`), same bits."""
        shape = x.shape
        flat = [np.ascontiguousarray(a, dtype=np.float32).reshape(-1) for a in np.broadcast_arrays(x, y, z)]
        labels = np.empty(flat[0].size, dtype=np.int8)
        depth = np.empty(flat[0].size, dtype=np.float32)
        lookup_kernel().soft_labels(*flat, self._y0, self._inv_step, self._table, self._has_bump, self._has_septa,
                                    self._consts, _KERNEL_IDS, labels, depth)
        return labels.reshape(shape), depth.reshape(shape)

    @functools.cached_property
    def _table(self) -> Float32Array:
        return np.ascontiguousarray(np.stack(self._cols))

    @functools.cached_property
    def _consts(self) -> Float32Array:
        """The scalars of :meth:`labels`, rounded to float32 as it rounds them, in the kernel's order."""
        p = self.params
        return np.array([
            -1.0 / (2.5 * p.bump_sigma_x_m) ** 2, 0.5 / p.back_radius_m, p.skin_m, p.skin_m + p.fat_m,
            p.skin_m + p.fat_m + p.fascia_m, -p.multifidus_slope, p.erector_x_m, p.septum_half_m,
            p.septum2_below_m, p.ligament_half_width_m,
        ], dtype=np.float32)


#: Tissue ids the kernel adds and sets, in its order.
_KERNEL_IDS = np.array([TissueId.AIR, TissueId.FAT, TissueId.FASCIA, TissueId.MULTIFIDUS, TissueId.ERECTOR_SPINAE,
                        TissueId.MUSCLE, TissueId.LIGAMENT, TissueId.FAT_SEPTUM], dtype=np.int8)


def _add(labels: LabelArray, where: NDArray[np.bool_], step: int) -> None:
    """``labels[where] += step`` as int8 arithmetic."""
    labels += where.view(np.int8) * np.int8(step)


def _fat_columns(depth: Float32Array, top: np.float32, bottom: np.float32) -> slice:
    """The last-axis range of samples whose depth may lie in [top, bottom) (all of them for 1-D input)."""
    if depth.ndim != 2 or depth.shape[0] < 2:
        return slice(None)
    shallow = depth.min(axis=0) < bottom
    shallow &= depth.max(axis=0) >= top
    hit = np.flatnonzero(shallow)
    return slice(int(hit[0]), int(hit[-1]) + 1) if hit.size else slice(0, 0)


def _reduced(y: Float32Array) -> Float32Array:
    """``y`` itself, or its first row / column where a 2-D ``y`` is constant along the other axis."""
    if y.ndim == 2 and y.shape[0] > 1 and y.shape[1] > 1:
        if bool((y == y[:1]).all()):
            return y[:1]
        if bool((y == y[:, :1]).all()):
            return y[:, :1]
    return y
