"""Labelled solid primitives and their culled, vectorised inside-tests.

Every solid (a bone part, the canal, the dural sac, a disc) is one *rounded box*: the set of
points whose distance beyond an inner box, measured per axis in units of that axis' rounding
radius, is below 1.  Limits 0 make it an ellipsoid, equal radii the usual rounded box, and in
between it is a box with elliptical edges; so bones are smooth everywhere and one test serves
all of them, which keeps the lookup a handful of numpy calls per primitive.

The lookup views the points as a 2-D grid (an image's lines x samples) cut into tiles and tests
each primitive only on the rectangle of tiles that may meet it: a frame of 150k samples meets a
few dozen primitives, each on a small part of it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from types import ModuleType

import numpy as np
from numpy.typing import NDArray

from simrig.kernels import switched_on

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]
LabelArray = NDArray[np.int8]
BoolArray = NDArray[np.bool_]

_TILE = (16, 32)
#: Edge of the cells of :class:`CellGrid`: 1 mm leaves about a tenth of a frame's points in
#: cells a surface crosses, at 4-5 MB of int8 per subject.
CELL_M = 1e-3
#: Slack of the cell decisions: the cube is widened by this (metres) and a decision needs the
#: scaled distance this far from the surface level, far beyond float32 rounding of the tests.
_CELL_SLACK_M = 2e-6
_CELL_SLACK_LEVEL = 1e-3
_MIRROR = np.diag([-1.0, 1.0, 1.0])


@dataclass(frozen=True)
class Primitive:
    """One solid, patient frame (metres): centre, rotation (columns: its axes), inner half
    extents and per-axis rounding radii; ``label`` a tissue id; ``priority`` orders overlaps
    (higher wins); ``name`` says what it is ("L3 lamina"), for tests and debugging."""

    name: str
    label: int
    priority: int
    centre_m: FloatArray
    axes: FloatArray
    limits_m: FloatArray
    radii_m: FloatArray
    #: An optional core with its own label (the CSF inside the dura): the points whose scaled
    #: distance sum is below ``inner_level`` (< 1); painted at ``inner_priority``, so one test
    #: gives a membrane and its contents.
    inner_label: int = 0
    inner_level: float = 0.0
    inner_priority: int = 0
    inner_name: str = ""

    def mirrored(self) -> Primitive:
        """The same solid on the other side of the patient's mid-sagittal plane (x -> -x)."""
        return replace(self, centre_m=_MIRROR @ self.centre_m, axes=_MIRROR @ self.axes @ _MIRROR)

    def with_core(self, label: int, thickness_m: float, priority: int, name: str) -> Primitive:
        """This solid as a shell about ``thickness_m`` thick (at its tightest rounding) around a core of ``label``."""
        level = (1.0 - thickness_m / float(np.min(self.radii_m))) ** 2
        return replace(self, inner_label=label, inner_level=max(level, 0.0), inner_priority=priority, inner_name=name)


def rounded(name: str, label: int, priority: int, centre_m: FloatArray, axes: FloatArray,
            half_m: tuple[float, float, float] | FloatArray,
            radii_m: tuple[float, float, float] | FloatArray) -> Primitive:
    """A primitive from its outer half extents and rounding radii (each radius at most its half extent)."""
    half = np.asarray(half_m, dtype=np.float64)
    radii = np.minimum(np.asarray(radii_m, dtype=np.float64), half)
    return Primitive(name, label, priority, np.asarray(centre_m, dtype=np.float64), np.asarray(axes, dtype=np.float64),
                     half - radii, np.maximum(radii, 1e-6))


def set_where(labels: LabelArray, value: LabelArray | np.int8, where: BoolArray) -> None:
    """``labels[where] = value`` in place, as int8 arithmetic (a few times faster than a masked copy)."""
    step = np.subtract(value, labels, dtype=np.int8)
    step *= where
    labels += step


def lookup_kernels_enabled() -> bool:
    """Whether :meth:`PrimitiveSet.labels_all` runs its compiled kernel: the emulator's switch
    (``SIMRIG_US_KERNELS=numpy`` keeps the numpy path), since the lookup is part of its frame."""
    return switched_on("SIMRIG_US_KERNELS")


@functools.cache
def lookup_kernel() -> ModuleType:
    from simrig.anatomy import _lookup_numba

    return _lookup_numba


class PrimitiveSet:
    """Primitives sorted by priority, as float32 arrays for the per-tile tests."""

    def __init__(self, primitives: list[Primitive]) -> None:
        order = sorted(range(len(primitives)), key=lambda i: primitives[i].priority)
        prims = [primitives[i] for i in order]
        self.names: tuple[str, ...] = tuple(p.name for p in prims)
        self.labels = np.array([p.label for p in prims], dtype=np.int8)
        self._priority = [p.priority for p in prims]
        self._inner = [(p.inner_label, np.float32(p.inner_level), p.inner_priority, p.inner_name) for p in prims]
        centres = np.array([p.centre_m for p in prims])
        axes = np.array([p.axes for p in prims])
        limits = np.array([p.limits_m for p in prims])
        radii = np.array([p.radii_m for p in prims])
        half = limits + radii
        self._centres = centres.astype(np.float32)
        self._axes = axes.astype(np.float32)
        self._limits = limits.astype(np.float32)
        # Doubled distances (v + |v| = 2 max(v, 0)) are scaled by 1 / (2 r): one multiply per axis.
        self._half_inv_r = (0.5 / radii).astype(np.float32)
        extent = np.einsum("pij,pj->pi", np.abs(axes), half)
        self._lo = (centres - extent - 1e-5).astype(np.float32)
        self._hi = (centres + extent + 1e-5).astype(np.float32)
        self._cull = (centres, axes, half)
        self.all = np.arange(len(prims))

    def where(self, label: int) -> NDArray[np.intp]:
        return np.flatnonzero(self.labels == label)

    # ------------------------------------------------------------------------- lookups

    def labels_at(self, x: Float32Array, y: Float32Array, z: Float32Array, prims: NDArray[np.intp]) -> LabelArray:
        """Label of the highest-priority primitive of ``prims`` holding each point (0: none)."""
        shape = x.shape
        n_b = shape[-1] if len(shape) >= 1 else 1
        n_a = x.size // max(n_b, 1)
        ta, tb = min(n_a, _TILE[0]), min(n_b, _TILE[1])
        pad_a, pad_b = (-n_a) % ta, (-n_b) % tb
        ga, gb = (n_a + pad_a) // ta, (n_b + pad_b) // tb
        pts = np.empty((3, ga * ta, gb * tb), dtype=np.float32)
        for c, arr in enumerate((x, y, z)):
            g = arr.reshape(n_a, n_b)
            if pad_a or pad_b:
                g = np.pad(g, ((0, pad_a), (0, pad_b)), mode="edge")
            pts[c] = g
        across = pts.reshape(3, ga, ta, gb * tb)
        lo = across.min(axis=2).reshape(3, ga, gb, tb).min(axis=3)
        hi = across.max(axis=2).reshape(3, ga, gb, tb).max(axis=3)
        out = np.zeros((ga * ta, gb * tb), dtype=np.int8)
        hit = self._tiles_meeting(prims, lo, hi)
        rows_hit, cols_hit = np.asarray(hit.any(axis=2)), np.asarray(hit.any(axis=1))
        r0, r1 = rows_hit.argmax(axis=1), ga - rows_hit[:, ::-1].argmax(axis=1)
        c0, c1 = cols_hit.argmax(axis=1), gb - cols_hit[:, ::-1].argmax(axis=1)
        deferred: list[tuple[int, slice, slice, BoolArray, int]] = []  # cores, painted at their priority
        for k in np.flatnonzero(rows_hit.any(axis=1)):
            p = int(prims[k])
            while deferred and deferred[0][0] < self._priority[p]:
                _, a0, b0, core, label = deferred.pop(0)
                set_where(out[a0, b0], np.int8(label), core)
            a = slice(int(r0[k]) * ta, int(r1[k]) * ta)
            b = slice(int(c0[k]) * tb, int(c1[k]) * tb)
            total = self.scaled_distance(p, pts[:, a, b])
            set_where(out[a, b], self.labels[p], np.less(total, np.float32(1.0)))
            inner_label, inner_level, inner_priority, _ = self._inner[p]
            if inner_label:
                deferred.append((inner_priority, a, b, np.less(total, inner_level), inner_label))
                deferred.sort(key=lambda item: item[0])
        for _, a0, b0, core, label in deferred:
            set_where(out[a0, b0], np.int8(label), core)
        return np.ascontiguousarray(out[:n_a, :n_b]).reshape(shape)

    def labels_all(self, x: Float32Array, y: Float32Array, z: Float32Array) -> LabelArray:
        """:meth:`labels_at` of every primitive, the same labels, through :attr:`cells`.

        Why: most points of a frame lie in a cell that no surface crosses, whose label is known
        beforehand; the others are tested only against the surfaces that cross their cell.
        """
        cells = self.cells
        shape = x.shape
        xf, yf, zf = (a.reshape(-1) for a in (x, y, z))
        if lookup_kernels_enabled():
            out = np.empty(xf.size, dtype=np.int8)
            lookup_kernel().cell_labels(
                *(np.ascontiguousarray(a, dtype=np.float32) for a in (xf, yf, zf)),
                cells.origin_m, cells.inv_cell, *cells.shape, cells.labels, cells.mixed_cells,
                cells.base_labels, cells.test_start, cells.test_prim, cells.test_level, cells.test_label,
                self._centres, self._axes, self._limits, self._half_inv_r, out,
            )
            return out.reshape(shape)
        flat = cells.index(xf, yf, zf)
        out = np.take(cells.labels, flat, mode="wrap")
        mixed = np.flatnonzero(out < 0)
        if mixed.size == 0:
            return out.reshape(shape)
        rec = np.searchsorted(cells.mixed_cells, flat[mixed])
        start = cells.test_start[rec]
        count = cells.test_start[rec + 1] - start
        # One (point, test) pair per test of the point's cell, in painting order.
        first = np.cumsum(count) - count
        point = np.repeat(np.arange(mixed.size), count)
        test = np.arange(point.size) - np.repeat(first - start, count)
        p = cells.test_prim[test].astype(np.intp)
        at = mixed[point]
        total = self._scaled_distance_each(p, xf[at], yf[at], zf[at])
        holds = np.less(total, cells.test_level[test])
        # The last test that holds paints the point; none: the cell's base label.
        last = np.maximum.reduceat(np.where(holds, np.arange(point.size), -1), first)
        out[mixed] = np.where(last >= 0, cells.test_label[test[np.maximum(last, 0)]], cells.base_labels[rec])
        return out.reshape(shape)

    def _scaled_distance_each(self, p: NDArray[np.intp], x: Float32Array, y: Float32Array,
                              z: Float32Array) -> Float32Array:
        """:meth:`scaled_distance` of each point to its own primitive ``p[i]``: the same float32
        operations in the same order, so the same bits."""
        rot = self._axes[p]  # (n, 3, 3)
        d = [np.subtract(c, self._centres[p, a]) for a, c in enumerate((x, y, z))]
        total: Float32Array | None = None
        for a in range(3):
            local = d[0] * rot[:, 0, a]
            local += d[1] * rot[:, 1, a]
            local += d[2] * rot[:, 2, a]
            np.abs(local, out=local)
            local -= self._limits[p, a]
            local += np.abs(local)
            local *= self._half_inv_r[p, a]
            local *= local
            if total is None:
                total = local
            else:
                total += local
        assert total is not None
        return total

    @functools.cached_property
    def cells(self) -> CellGrid:
        """Labels on :data:`CELL_M` cubes (:class:`CellGrid`); built on first use (a few hundred
        ms), then shared by every lookup."""
        return CellGrid.build(self, CELL_M)

    def names_at(self, points_m: FloatArray) -> list[str]:
        """Name of the highest-priority primitive holding each ``(n, 3)`` point ("" for none); slow, for tests."""
        pts = np.asarray(points_m, dtype=np.float32).reshape(-1, 3).T.copy()
        names = [""] * pts.shape[1]
        painted = [-1] * pts.shape[1]
        for p in range(len(self.names)):
            total = self.scaled_distance(p, pts)
            layers = [(self._priority[p], total < 1.0, self.names[p])]
            if self._inner[p][0]:
                layers.append((self._inner[p][2], total < self._inner[p][1], self._inner[p][3]))
            for priority, mask, name in layers:
                for i in np.flatnonzero(mask):
                    if priority >= painted[int(i)]:
                        names[int(i)], painted[int(i)] = name, priority
        return names

    def inside(self, p: int, pts: Float32Array) -> BoolArray:
        """Whether points stacked as ``(3, ...)`` lie inside primitive ``p``."""
        return np.less(self.scaled_distance(p, pts), np.float32(1.0))

    def scaled_distance(self, p: int, pts: Float32Array) -> Float32Array:
        """Sum over the axes of the squared distance beyond the inner box in rounding radii
        (below 1: inside primitive ``p``), for points stacked as ``(3, ...)``.

        Local coordinate ``a`` is ``dx r[0, a] + dy r[1, a] + dz r[2, a]`` (in that order, so
        any layout of the points gives the same bits); the distance beyond the inner box,
        doubled as ``v + |v|`` (exact; cheaper than a maximum), is scaled per axis by
        ``1 / (2 r)`` and the squares summed in axis order.
        """
        lead = (slice(None),) + (None,) * (pts.ndim - 1)
        d = pts - self._centres[p][lead]
        rot = self._axes[p]
        local = d[0] * rot[0][lead]
        part = d[1] * rot[1][lead]
        local += part
        np.multiply(d[2], rot[2][lead], out=part)
        local += part
        np.abs(local, out=local)
        local -= self._limits[p][lead]
        local += np.abs(local, out=part)
        local *= self._half_inv_r[p][lead]
        local *= local
        total: Float32Array = np.add(local[0], local[1], out=part[0])
        total += local[2]
        return total

    def _tiles_meeting(self, prims: NDArray[np.intp], lo: Float32Array, hi: Float32Array) -> BoolArray:
        """``(prims, tiles_a, tiles_b)``: whether a tile with corners ``lo``, ``hi`` (``(3, a, b)``)
        may meet each primitive.

        Conservative (a tile that meets is never culled): bounding boxes, then the tile's
        bounding sphere against the primitive's outer box in the primitive's frame, with 10 um
        to spare for float32 rounding.  Primitives away from the whole grid are dropped first.
        """
        ga, gb = lo.shape[1:]
        hit = np.zeros((prims.size, ga, gb), dtype=bool)
        t_lo, t_hi = lo.reshape(3, -1).T, hi.reshape(3, -1).T  # (tiles, 3)
        p_lo, p_hi = self._lo[prims], self._hi[prims]
        meets = (p_lo <= t_hi.max(axis=0)) & (p_hi >= t_lo.min(axis=0))
        near = np.flatnonzero(meets[:, 0] & meets[:, 1] & meets[:, 2])
        if near.size == 0:
            return hit
        p = prims[near]
        ok = (t_lo <= p_hi[near, None, :]) & (t_hi >= p_lo[near, None, :])  # (near, tiles, 3)
        centre = 0.5 * (t_lo.astype(np.float64) + t_hi)
        radius = 0.5 * np.sqrt(np.square(t_hi.astype(np.float64) - t_lo).sum(axis=1)) + 1e-5
        centres, axes, half = self._cull
        local = np.abs(np.matmul(centre[None] - centres[p, None, :], axes[p]))
        local -= half[p, None, :]
        ok &= local <= radius[None, :, None]
        hit[near] = (ok[..., 0] & ok[..., 1] & ok[..., 2]).reshape(near.size, ga, gb)
        return hit

    @functools.cached_property
    def size(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class CellGrid:
    """Labels of a :class:`PrimitiveSet` on a grid of cubes, for :meth:`PrimitiveSet.labels_all`.

    ``labels`` is the label where every point of the cube gets it (no surface of a primitive or
    of its core crosses the cube), -1 where it may vary.  For those mixed cubes (``mixed_cells``,
    sorted flat indices) the label is ``base_labels`` unless one of the cube's tests holds
    (``test_start`` indexes them, in painting order: a point is inside primitive
    ``test_prim`` when its scaled distance is below ``test_level``, 1 for the solid and the core
    level for its core), the last that holds giving ``test_label``.

    Exact: a cube is decided for a primitive only if bounds of its scaled distance over the
    whole cube (from the cube's extent along each of the primitive's axes) keep clear of the
    surface levels by :data:`_CELL_SLACK_LEVEL`, and overlaps are painted as
    :meth:`PrimitiveSet.labels_at` paints them (priority order, cores deferred), so every
    point gets the label the tests give.  The grid covers every primitive's bounding box, so
    a point outside it is in none (the last entry of ``labels``).
    """

    origin_m: Float32Array  # (3,) corner of cell (0, 0, 0)
    inv_cell: np.float32
    shape: tuple[int, int, int]
    labels: LabelArray  # flat, C order over (x, y, z), and one more entry: the outside (0)
    mixed_cells: NDArray[np.int64]
    base_labels: LabelArray
    test_start: NDArray[np.int64]  # (mixed + 1,)
    test_prim: NDArray[np.int16]
    test_level: Float32Array
    test_label: LabelArray

    def index(self, x: Float32Array, y: Float32Array, z: Float32Array) -> NDArray[np.intp]:
        """Flat cell of each point (1-D arrays); points outside the grid get the outside entry."""
        out: NDArray[np.intp] | None = None
        inside: BoolArray | None = None
        for axis, coord in enumerate((x, y, z)):
            t = coord - self.origin_m[axis]
            t *= self.inv_cell
            np.floor(t, out=t)
            n = self.shape[axis]
            ok = np.greater_equal(t, np.float32(0.0))
            ok &= np.less(t, np.float32(n))
            inside = ok if inside is None else np.logical_and(inside, ok, out=inside)
            i = t.astype(np.intp)
            if out is None:
                out = i
            else:
                out *= n
                out += i
        assert out is not None and inside is not None
        np.logical_not(inside, out=inside)
        out[inside] = self.labels.size - 1
        return out

    @staticmethod
    def build(prims: PrimitiveSet, cell_m: float) -> CellGrid:
        lo = prims._lo.astype(np.float64).min(axis=0) - 2.0 * cell_m
        hi = prims._hi.astype(np.float64).max(axis=0) + 2.0 * cell_m
        shape = tuple(int(v) for v in np.ceil((hi - lo) / cell_m))
        origin = lo.astype(np.float32).astype(np.float64)  # the float32 corner the lookup uses
        strides = np.array([shape[1] * shape[2], shape[2], 1])
        base = np.zeros(shape, dtype=np.int8)  # label of the last test that holds on the whole cube
        last_in = np.full(shape, -1, dtype=np.int32)  # its number
        tests: list[tuple[int, float, int]] = []  # (primitive, level, label), in painting order
        unsure_cells: list[NDArray[np.int64]] = []
        centres, axes, _ = prims._cull
        limits = prims._limits.astype(np.float64)
        radii = 0.5 / prims._half_inv_r.astype(np.float64)
        half_cell = 0.5 * cell_m + _CELL_SLACK_M
        deferred: list[tuple[int, tuple[slice, ...], FloatArray, FloatArray, float, int, int]] = []

        def paint(box: tuple[slice, ...], low: FloatArray, high: FloatArray, level: float, label: int, p: int) -> None:
            t = len(tests)
            tests.append((p, level, label))
            inside = high < level - _CELL_SLACK_LEVEL
            base[box][inside] = label
            last_in[box][inside] = t
            unsure = np.argwhere(~inside & (low <= level + _CELL_SLACK_LEVEL))
            if unsure.size:
                corner = np.array([s.start for s in box])
                unsure_cells.append(((unsure + corner) @ strides) * 65536 + t)

        for p in range(prims.size):
            while deferred and deferred[0][0] < prims._priority[p]:
                paint(*deferred.pop(0)[1:])
            i0 = np.maximum(np.floor((prims._lo[p] - origin) / cell_m).astype(int), 0)
            i1 = np.minimum(np.floor((prims._hi[p] - origin) / cell_m).astype(int) + 1, shape)
            box = tuple(slice(int(a), int(b)) for a, b in zip(i0, i1, strict=True))
            # |local coordinate| of each cube centre (separable: one term per patient axis).
            coords = [origin[a] + (np.arange(i0[a], i1[a]) + 0.5) * cell_m - centres[p, a] for a in range(3)]
            reach = np.abs(axes[p]).sum(axis=0) * half_cell  # the cube's half extent along each local axis
            low: FloatArray = np.zeros(1)
            high: FloatArray = np.zeros(1)
            for a in range(3):
                local = np.abs(coords[0][:, None, None] * axes[p][0, a] + coords[1][None, :, None] * axes[p][1, a]
                               + coords[2][None, None, :] * axes[p][2, a])
                near = np.maximum(local - reach[a] - limits[p, a], 0.0) / radii[p, a]
                far = np.maximum(local + reach[a] - limits[p, a], 0.0) / radii[p, a]
                low, high = low + near * near, high + far * far
            paint(box, low, high, 1.0, int(prims.labels[p]), p)
            inner_label, inner_level, inner_priority, _ = prims._inner[p]
            if inner_label:
                deferred.append((inner_priority, box, low, high, float(inner_level), inner_label, p))
                deferred.sort(key=lambda item: item[0])
        for item in deferred:
            paint(*item[1:])
        assert len(tests) < 65536
        # Unsure tests after the cube's last sure one, sorted by cube, then painting order.
        events = np.sort(np.concatenate(unsure_cells)) if unsure_cells else np.zeros(0, np.int64)
        cell, test = events // 65536, events % 65536
        keep = test > last_in.reshape(-1)[cell]
        cell, test = cell[keep], test[keep]
        mixed, start = np.unique(cell, return_index=True)
        labels = base.reshape(-1).copy()
        base_mixed = labels[mixed]
        labels[mixed] = -1
        prim_of, level_of, label_of = (np.array(v) for v in zip(*tests, strict=True))
        return CellGrid(
            origin.astype(np.float32), np.float32(1.0 / cell_m), (shape[0], shape[1], shape[2]),
            np.concatenate([labels, np.zeros(1, np.int8)]), mixed.astype(np.int64), base_mixed,
            np.append(start, cell.size).astype(np.int64), prim_of[test].astype(np.int16),
            level_of[test].astype(np.float32), label_of[test].astype(np.int8),
        )
