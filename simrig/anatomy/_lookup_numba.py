"""The numba kernel of :meth:`simrig.anatomy.primitives.PrimitiveSet.labels_all` (imported on
first use: numba takes a while to load).

One loop over the points instead of the numpy path's two dozen passes (cell index, gather, the
per-test point lists, ``reduceat``): the same float32 operations in the same order, compiled
without fastmath (no reassociation, no fused multiply-add), so the same labels bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def cell_labels(  # pragma: no cover - compiled; checked against the numpy path by the tests
    x: np.ndarray, y: np.ndarray, z: np.ndarray,  # float32 (n,)
    origin: np.ndarray, inv_cell: np.float32, n0: int, n1: int, n2: int,  # CellGrid geometry
    labels: np.ndarray, mixed_cells: np.ndarray, base_labels: np.ndarray,  # CellGrid tables
    test_start: np.ndarray, test_prim: np.ndarray, test_level: np.ndarray, test_label: np.ndarray,
    centres: np.ndarray, axes: np.ndarray, limits: np.ndarray, half_inv_r: np.ndarray,  # PrimitiveSet
    out: np.ndarray,  # int8 (n,)
) -> None:
    zero = np.float32(0.0)
    for i in range(x.size):
        xv, yv, zv = x[i], y[i], z[i]
        # CellGrid.index: floor((coord - origin) * inv_cell), in the grid or the outside entry.
        tx = np.floor((xv - origin[0]) * inv_cell)
        ty = np.floor((yv - origin[1]) * inv_cell)
        tz = np.floor((zv - origin[2]) * inv_cell)
        if not (zero <= tx < n0 and zero <= ty < n1 and zero <= tz < n2):
            out[i] = labels[labels.size - 1]
            continue
        flat = (int(tx) * n1 + int(ty)) * n2 + int(tz)
        label = labels[flat]
        if label >= 0:
            out[i] = label
            continue
        rec = np.searchsorted(mixed_cells, flat)
        label = base_labels[rec]
        for t in range(test_start[rec], test_start[rec + 1]):  # painting order: the last that holds
            p = test_prim[t]
            d0 = xv - centres[p, 0]
            d1 = yv - centres[p, 1]
            d2 = zv - centres[p, 2]
            total = zero
            for a in range(3):  # PrimitiveSet._scaled_distance_each
                local = d0 * axes[p, 0, a]
                local += d1 * axes[p, 1, a]
                local += d2 * axes[p, 2, a]
                local = abs(local)
                local -= limits[p, a]
                local += abs(local)
                local *= half_inv_r[p, a]
                local *= local
                total = local if a == 0 else total + local
            if total < test_level[t]:
                label = test_label[t]
        out[i] = label


@njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def soft_labels(  # pragma: no cover - compiled; checked against the numpy path by the tests
    x: np.ndarray, y: np.ndarray, z: np.ndarray,  # float32 (n,)
    y0: np.float32, inv_step: np.float32, cols: np.ndarray,  # SoftTissue's tables, (columns, rows)
    has_bump: bool, has_septa: bool, consts: np.ndarray,  # float32, see SoftTissue._kernel_consts
    ids: np.ndarray,  # int8 tissue ids, see SoftTissue._kernel_consts
    labels: np.ndarray, depth: np.ndarray,  # out int8 / float32 (n,)
) -> None:
    """:meth:`simrig.anatomy.soft_tissue.SoftTissue.labels` point by point, same bits."""
    n_rows = cols.shape[1]
    top_row = np.float32(n_rows - 1)
    half, zero = np.float32(0.5), np.float32(0.0)
    bump_k, back_k, skin, fat_bottom, fascia_bottom = consts[0], consts[1], consts[2], consts[3], consts[4]
    slope, erector_x, septum_half, septum2_below, lig_half = consts[5], consts[6], consts[7], consts[8], consts[9]
    air, fat, fascia, multifidus, erector, muscle_id, ligament, fat_septum = (
        ids[0], ids[1], ids[2], ids[3], ids[4], ids[5], ids[6], ids[7])
    for i in range(x.size):
        xv, zv = x[i], z[i]
        t = (y[i] - y0) * inv_step + half
        # NaN: numpy's cast gives INT32_MIN, which np.take(mode="wrap") wraps.
        r = -2147483648 % n_rows if t != t else int(min(max(t, zero), top_row))
        dx = xv - cols[2, r]
        d = cols[0, r]
        if has_bump:
            u = dx * dx
            u *= bump_k
            u += np.float32(1.0)
            if u < zero:
                u = zero
            cube = u * u
            cube *= u
            cube *= cols[1, r]
            d += cube
        back = xv * xv
        back *= back_k
        d -= back
        d -= zv
        depth[i] = d
        lab = air + (1 if d >= zero else 0) + (1 if d >= skin else 0)
        if d >= fat_bottom:
            lab += fascia - fat
        in_muscle = d >= fascia_bottom
        if in_muscle:
            lab += multifidus - fascia
        adx = abs(dx)
        boundary = d - fascia_bottom
        boundary *= slope
        boundary += cols[5, r]
        offset = adx - boundary
        lateral = offset > zero
        outside = adx > erector_x or d > cols[6, r]
        lateral = lateral or outside
        if in_muscle:
            step = (erector - multifidus) if lateral else 0
            if outside:
                step += muscle_id - erector
            septum = abs(offset) < septum_half and not outside
            if septum:
                step += fascia - multifidus
                if lateral:
                    step += multifidus - erector
            lab += step
        if has_septa and skin <= d < fat_bottom:
            to_septum = d - cols[4, r]
            near = abs(to_septum) < septum_half
            to_septum -= septum2_below
            if near or abs(to_septum) < septum_half:
                lab += fat_septum - fat
        if adx < lig_half and zv > cols[3, r] and d >= fat_bottom:
            lab = ligament
        labels[i] = lab
