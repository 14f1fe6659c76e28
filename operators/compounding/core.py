"""3D compounding of tracked frames into a voxel grid (seed ch. 5.1), as pure functions.

Two ways of the seed's chapter: *pixel-based* (every pixel goes to its nearest voxel, or is split
over the 8 around it with trilinear weights, PLUS's ``LINEAR``; holes are filled afterwards) and
*voxel-based* (every voxel within ``radius_mm`` of a frame's plane takes the bilinearly sampled
pixel under it, weighted by ``1 - distance / radius``). Modes: mean, max, latest, and
confidence-weighted (weights, e.g. a confidence map, scale each pixel's vote).

Speed: a frame is a plane, so along the grid axis closest to its normal it spans only a few voxels
per column; every mode reduces a frame's votes in that small local grid (a ``bincount`` that fits in
cache for sums, ``maximum.at`` or assignment for max and latest) and touches only the voxels it hit.
Trilinear sums keep each frame's votes and add ~64 frames at once with one ``bincount`` over the
grid (the 8 corners are shifted copies of one index array). Both avoid ``np.add.at`` and a
grid-sized ``bincount`` per frame, the slow parts of a plain numpy scatter; a grid-sized
``bincount`` over many frames, which the nearest sums used before, is 2.3x slower than the local
grid for 256x256 frames into 200^3 (benchmarks/bench_compounding.py).

Coordinates: ``world_from_image`` maps a pixel ``[col, row, 0, 1]`` to mm in the reference frame
(PLUS's ImageToReference); voxel ``(i, j, k)`` has its centre at ``origin_mm + (i, j, k) * spacing_mm``
in that frame, axis-aligned, as PLUS's reconstructor lays out its output.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
Mode = Literal["mean", "max", "latest", "confidence"]
Method = Literal["pixel", "voxel"]
Interpolation = Literal["nearest", "linear"]
MAX_VOXELS = 512**3
PENDING_VOTES = 1 << 22
"""Votes kept before one bincount over the grid adds them (4M: ~48 MB, ~64 frames of 256x256)."""


class VolumeError(ValueError):
    """A volume of interest that cannot be reconstructed into (empty, flat, absurdly large, NaN)."""


@dataclass(frozen=True)
class VolumeGrid:
    """An axis-aligned voxel grid in the reference frame: centre of voxel 0, spacing, voxels per axis."""

    origin_mm: tuple[float, float, float]
    spacing_mm: tuple[float, float, float]
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        if len(self.shape) != 3 or len(self.spacing_mm) != 3 or len(self.origin_mm) != 3:
            raise VolumeError(f"a volume needs 3 axes: shape {self.shape}, spacing {self.spacing_mm}")
        if not all(np.isfinite(v) for v in (*self.origin_mm, *self.spacing_mm)):
            raise VolumeError(f"volume origin {self.origin_mm} / spacing {self.spacing_mm} mm are not finite")
        if min(self.spacing_mm) <= 0:
            raise VolumeError(f"voxel spacing must be positive, got {self.spacing_mm} mm")
        if min(self.shape) < 2:
            raise VolumeError(f"volume of interest is degenerate: {self.shape} voxels (each axis needs 2 or more)")
        if int(np.prod(self.shape, dtype=np.int64)) > MAX_VOXELS:
            raise VolumeError(f"volume of {self.shape} voxels is over the limit of {MAX_VOXELS} (coarser spacing?)")

    @classmethod
    def bounding(cls, points_mm: F64, spacing_mm: tuple[float, float, float], margin_mm: float = 0.0) -> VolumeGrid:
        """The grid that holds ``points_mm`` (n, 3), e.g. every frame's corners, plus a margin."""
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if pts.size == 0 or not np.isfinite(pts).all():
            raise VolumeError("no finite points to bound a volume of interest (no frame with a pose?)")
        lo, hi = pts.min(axis=0) - margin_mm, pts.max(axis=0) + margin_mm
        sp = np.asarray(spacing_mm, dtype=np.float64)
        shape = np.floor((hi - lo) / sp).astype(np.int64) + 1
        return cls(tuple(float(v) for v in lo), tuple(float(v) for v in sp),  # type: ignore[arg-type]
                   tuple(int(v) for v in shape))  # type: ignore[arg-type]

    @property
    def world_from_voxel(self) -> F64:
        m = np.diag([*self.spacing_mm, 1.0])
        m[:3, 3] = self.origin_mm
        return m


def image_corners_mm(world_from_image: F64, rows: int, cols: int) -> F64:
    """The four corner pixels of a frame in mm (4, 3)."""
    px = np.array([[0, 0, 0, 1], [cols - 1, 0, 0, 1], [0, rows - 1, 0, 1], [cols - 1, rows - 1, 0, 1]], float)
    return (px @ np.asarray(world_from_image, float).T)[:, :3]


class Compounder:
    """Accumulates tracked frames into a grid; ``volume()`` reads the compounded result out."""

    def __init__(self, grid: VolumeGrid, mode: Mode = "mean", method: Method = "pixel",
                 interpolation: Interpolation = "nearest", radius_mm: float | None = None) -> None:
        if mode not in ("mean", "max", "latest", "confidence"):
            raise ValueError(f"mode must be mean, max, latest or confidence, got {mode!r}")
        if method not in ("pixel", "voxel"):
            raise ValueError(f"method must be pixel or voxel, got {method!r}")
        self.grid, self.mode, self.method, self.interpolation = grid, mode, method, interpolation
        self.radius_mm = float(radius_mm if radius_mm is not None else max(grid.spacing_mm))
        n = int(np.prod(grid.shape))
        self._value = np.zeros(n, np.float32)  # sum of weighted votes, or the max / latest value
        self._weight = np.zeros(n, np.float32)  # sum of weights; > 0 where a voxel has data
        self._strides = np.array([grid.shape[1] * grid.shape[2], grid.shape[2], 1], np.int64)
        self.frames = 0
        self._pending: list[tuple[NDArray[np.int32], F32, F32 | None]] = []
        self._pending_size = 0

    # -- adding a frame ------------------------------------------------------------------------------

    def add(self, image: NDArray[np.generic], world_from_image: F64, weights: NDArray[np.generic] | None = None) -> int:
        """Compound one frame (rows, cols); ``weights`` (same shape, >= 0) scale its votes, e.g. a
        confidence map (they are the votes' weights in mode ``confidence``, ignored otherwise).
        Returns how many voxels it touched."""
        img = np.asarray(image)
        if img.ndim != 2:
            raise ValueError(f"a frame is 2-D (rows, cols), got {img.shape}")
        m = np.asarray(world_from_image, np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise ValueError("world_from_image must be a finite 4x4 matrix")
        if self.mode == "confidence" and weights is None:
            raise ValueError("mode 'confidence' needs the frame's confidence map as weights")
        w = None if weights is None or self.mode != "confidence" else np.asarray(weights, np.float32)
        if w is not None and w.shape != img.shape:
            raise ValueError(f"weights {w.shape} do not match the frame {img.shape}")
        voxel_from_image = np.linalg.inv(self.grid.world_from_voxel) @ m
        self.frames += 1
        if self.method == "voxel":
            return self._add_voxel(img.astype(np.float32), voxel_from_image, w)
        return self._add_pixel(img.astype(np.float32), voxel_from_image, w)

    def _plane_axis(self, voxel_from_image: F64) -> tuple[int, int, int, F64]:
        """The grid axis closest to the frame's normal (k) and the other two (i, j); the normal."""
        normal = np.cross(voxel_from_image[:3, 0], voxel_from_image[:3, 1])
        k = int(np.argmax(np.abs(normal)))
        i, j = (a for a in range(3) if a != k)
        return i, j, k, normal

    def _add_pixel(self, img: F32, vfi: F64, w: F32 | None) -> int:
        rows, cols = img.shape
        c = np.arange(cols, dtype=np.float32)
        r = np.arange(rows, dtype=np.float32)[:, None]
        pos = [(np.float32(vfi[a, 3]) + np.float32(vfi[a, 1]) * r) + np.float32(vfi[a, 0]) * c for a in range(3)]
        vals = img.ravel()
        wts = None if w is None else w.ravel()
        if self.interpolation == "nearest":
            return self._splat([np.rint(p).astype(np.int32).ravel() for p in pos], vals, wts, vfi)
        # Trilinear splat: each pixel votes for the 8 voxels around it, weight = product of (1 - distance).
        base = [np.floor(p).astype(np.int32).ravel() for p in pos]
        frac = [p.ravel() - b for p, b in zip(pos, base, strict=True)]
        if self.mode in ("mean", "confidence"):
            # Summed votes: the 8 corners are 8 shifted copies of one index array, no 8x concatenation.
            inside = np.ones(vals.size, bool)
            for a in range(3):
                inside &= (base[a] >= 0) & (base[a] < self.grid.shape[a] - 1)
            if not inside.all():
                base, frac = [b[inside] for b in base], [f[inside] for f in frac]
                vals = vals[inside]
                wts = None if wts is None else wts[inside]
            lin0 = base[0] * np.int32(self._strides[0]) + base[1] * np.int32(self._strides[1]) + base[2]
            one = [1 - f for f in frac]
            for o in itertools.product((0, 1), repeat=3):
                tw = (frac[0] if o[0] else one[0]) * (frac[1] if o[1] else one[1]) * (frac[2] if o[2] else one[2])
                shift = np.int32(o[0] * self._strides[0] + o[1] * self._strides[1] + o[2])
                self._defer(lin0 + shift, vals, (tw if wts is None else tw * wts).astype(np.float32))
            return int(vals.size) * 8
        offsets = list(itertools.product((0, 1), repeat=3))
        idx = [np.concatenate([base[axis] + np.int32(o[axis]) for o in offsets]) for axis in range(3)]
        tw = np.concatenate([(frac[0] if o[0] else 1 - frac[0]) * (frac[1] if o[1] else 1 - frac[1])
                             * (frac[2] if o[2] else 1 - frac[2]) for o in offsets]).astype(np.float32)
        tw8 = (tw if wts is None else tw * np.tile(wts, 8)).astype(np.float32)
        return self._splat(idx, np.tile(vals, 8), tw8, vfi)

    def _splat(self, ijk: list[NDArray[np.int32]], vals: F32, wts: F32 | None, vfi: F64) -> int:
        """Sum votes at integer voxels ``ijk`` through a small local grid (see the module docstring)."""
        shape = self.grid.shape
        lo = [int(a.min()) for a in ijk]
        hi = [int(a.max()) for a in ijk]
        if any(h < 0 for h in hi) or any(low >= n for low, n in zip(lo, shape, strict=True)):
            return 0
        if any(low < 0 for low in lo) or any(h >= n for h, n in zip(hi, shape, strict=True)):
            inside = ((ijk[0] >= 0) & (ijk[0] < shape[0]) & (ijk[1] >= 0) & (ijk[1] < shape[1])
                      & (ijk[2] >= 0) & (ijk[2] < shape[2]))
            ijk = [a[inside] for a in ijk]
            vals = vals[inside]
            wts = None if wts is None else wts[inside]
            if vals.size == 0:
                return 0
            lo = [int(a.min()) for a in ijk]
            hi = [int(a.max()) for a in ijk]
        ai, aj, ak, normal = self._plane_axis(vfi)
        gi, gj, gk = ijk[ai], ijk[aj], ijk[ak]
        i0, j0 = lo[ai], lo[aj]
        nj = hi[aj] - j0 + 1
        # Layer of the frame's plane above voxel column (i, j): a function of (i, j) only, so one voxel
        # always lands in one local bin, and a frame spans only a few layers around it.
        origin = vfi[:3, 3]
        slope_i, slope_j = -normal[ai] / normal[ak], -normal[aj] / normal[ak]
        k0 = origin[ak] - slope_i * origin[ai] - slope_j * origin[aj]
        base = np.floor(np.float32(k0) + np.float32(slope_i) * gi + np.float32(slope_j) * gj).astype(np.int32)
        dk = gk - base
        dk_lo = int(dk.min())
        depth = int(dk.max()) - dk_lo + 1
        local = ((gi - i0) * nj + (gj - j0)) * depth + (dk - dk_lo)
        nbins = (hi[ai] - i0 + 1) * nj * depth
        if self.mode in ("mean", "confidence"):
            weight = np.bincount(local, wts, nbins).astype(np.float32)
            total = np.bincount(local, vals if wts is None else vals * wts, nbins).astype(np.float32)
            hit = np.flatnonzero(weight > 0)
            reduced_v, reduced_w = total[hit], weight[hit]
        elif self.mode == "max":
            best = np.full(nbins, -np.inf, np.float32)
            np.maximum.at(best, local, vals)
            hit = np.flatnonzero(best > -np.inf)
            reduced_v, reduced_w = best[hit], np.ones(hit.size, np.float32)
        else:  # latest: assignment keeps the last of duplicates within the frame
            last = np.zeros(nbins, np.float32)
            seen = np.zeros(nbins, bool)
            last[local] = vals
            seen[local] = True
            hit = np.flatnonzero(seen)
            reduced_v, reduced_w = last[hit], np.ones(hit.size, np.float32)
        hit = hit.astype(np.int64)
        li, rem = np.divmod(hit, nj * depth)
        lj, lk = np.divmod(rem, depth)
        vi, vj = li + i0, lj + j0
        vk = lk + dk_lo + np.floor(np.float32(k0) + np.float32(slope_i) * vi.astype(np.int32)
                                   + np.float32(slope_j) * vj.astype(np.int32)).astype(np.int64)
        axes = [vi, vj, vk]
        by_axis = {ai: 0, aj: 1, ak: 2}
        lin = (axes[by_axis[0]] * self._strides[0] + axes[by_axis[1]] * self._strides[1] + axes[by_axis[2]])
        return self._apply_unique(lin, reduced_v.astype(np.float32), reduced_w.astype(np.float32))

    def _defer(self, lin: NDArray[np.int32], vals: F32, wts: F32 | None) -> int:
        """Sums are order-free: keep a frame's votes and add many frames with one ``bincount``."""
        self._pending.append((lin, vals.astype(np.float32, copy=False), wts))
        self._pending_size += lin.size
        if self._pending_size >= PENDING_VOTES:
            self._flush()
        return int(lin.size)

    def _flush(self) -> None:
        if not self._pending:
            return
        lin = np.concatenate([p[0] for p in self._pending])
        vals = np.concatenate([p[1] if p[2] is None else p[1] * p[2] for p in self._pending])
        n = self._value.size
        self._value += np.bincount(lin, vals, n).astype(np.float32)
        if all(p[2] is None for p in self._pending):
            self._weight += np.bincount(lin, None, n).astype(np.float32)
        else:
            w = np.concatenate([np.ones(p[0].size, np.float32) if p[2] is None else p[2] for p in self._pending])
            self._weight += np.bincount(lin, w, n).astype(np.float32)
        self._pending, self._pending_size = [], 0

    def _apply_unique(self, lin: NDArray[np.int64], v: F32, w: F32) -> int:
        """Merge one frame's per-voxel result (unique voxels) into the volume."""
        if self.mode in ("mean", "confidence"):
            self._value[lin] += v
            self._weight[lin] += w
        elif self.mode == "max":
            had = self._weight[lin] > 0
            self._value[lin] = np.where(had, np.maximum(self._value[lin], v), v)
            self._weight[lin] = 1.0
        else:
            self._value[lin] = v
            self._weight[lin] = 1.0
        return int(lin.size)

    def _add_voxel(self, img: F32, vfi: F64, w: F32 | None) -> int:
        """Voxel-based: voxels within ``radius_mm`` of the plane sample the frame bilinearly."""
        rows, cols = img.shape
        ai, aj, ak, normal = self._plane_axis(vfi)
        corners = (np.array([[0, 0, 0, 1], [cols - 1, 0, 0, 1], [0, rows - 1, 0, 1], [cols - 1, rows - 1, 0, 1]],
                            float) @ vfi.T)[:, :3]
        spacing = np.asarray(self.grid.spacing_mm)
        reach = self.radius_mm / spacing
        shape = self.grid.shape
        lo = np.maximum(np.floor(corners.min(axis=0) - reach), 0).astype(int)
        hi = np.minimum(np.ceil(corners.max(axis=0) + reach), np.array(shape) - 1).astype(int)
        if (hi < lo).any():
            return 0
        vi, vj = np.meshgrid(np.arange(lo[ai], hi[ai] + 1), np.arange(lo[aj], hi[aj] + 1), indexing="ij")
        origin = vfi[:3, 3]
        slope_i, slope_j = -normal[ai] / normal[ak], -normal[aj] / normal[ak]
        k_plane = origin[ak] + slope_i * (vi - origin[ai]) + slope_j * (vj - origin[aj])
        span = int(np.ceil(reach[ak] * np.linalg.norm(normal) / abs(normal[ak]))) + 1
        ks = np.rint(k_plane)[..., None] + np.arange(-span, span + 1)
        vox = np.empty((3, *ks.shape))
        vox[ai], vox[aj], vox[ak] = vi[..., None], vj[..., None], ks
        ok = (vox[ak] >= 0) & (vox[ak] < shape[ak])
        vox = vox[:, ok]
        # Pixel coordinates and distance (mm) from the plane of every candidate voxel.
        world_from_voxel = self.grid.world_from_voxel
        image_from_world = np.linalg.inv(world_from_voxel @ vfi)
        wfi = world_from_voxel @ vfi
        n_mm = np.cross(wfi[:3, 0], wfi[:3, 1])
        n_mm /= np.linalg.norm(n_mm)
        pts = world_from_voxel[:3, :3] @ vox + world_from_voxel[:3, 3:4]
        cr = image_from_world[:3, :3] @ pts + image_from_world[:3, 3:4]
        dist = np.abs(n_mm @ (pts - wfi[:3, 3:4]))
        col, row = cr[0], cr[1]
        ok = (dist <= self.radius_mm) & (col >= 0) & (col <= cols - 1) & (row >= 0) & (row <= rows - 1)
        vox, col, row, dist = vox[:, ok], col[ok], row[ok], dist[ok]
        if col.size == 0:
            return 0
        c0 = np.minimum(np.floor(col).astype(np.int64), cols - 2 if cols > 1 else 0)
        r0 = np.minimum(np.floor(row).astype(np.int64), rows - 2 if rows > 1 else 0)
        fc, fr = (col - c0).astype(np.float32), (row - r0).astype(np.float32)
        c1, r1 = np.minimum(c0 + 1, cols - 1), np.minimum(r0 + 1, rows - 1)

        def sample(a: F32) -> F32:
            return ((a[r0, c0] * (1 - fc) + a[r0, c1] * fc) * (1 - fr) + (a[r1, c0] * (1 - fc) + a[r1, c1] * fc) * fr)

        vals = sample(img)
        weight = (1.0 - dist / self.radius_mm).astype(np.float32) + np.float32(1e-3)
        if w is not None:
            weight = weight * sample(w)
        lin = (vox[0] * self._strides[0] + vox[1] * self._strides[1] + vox[2]).astype(np.int64)
        if self.mode in ("mean", "confidence"):  # one candidate per voxel: its sums need no reduction
            return self._apply_unique(lin, (vals * weight).astype(np.float32), weight.astype(np.float32))
        return self._apply_unique(lin, vals.astype(np.float32), np.ones_like(vals))

    # -- reading out ----------------------------------------------------------------------------------

    def volume(self) -> tuple[F32, NDArray[np.bool_]]:
        """The compounded volume (shape ``grid.shape``) and where it has data (before hole filling)."""
        self._flush()
        filled = self._weight > 0
        if self.mode in ("mean", "confidence"):
            out = np.zeros_like(self._value)
            np.divide(self._value, self._weight, out=out, where=filled)
        else:
            out = np.where(filled, self._value, 0).astype(np.float32)
        return out.reshape(self.grid.shape), filled.reshape(self.grid.shape)


def fill_holes(volume: F32, filled: NDArray[np.bool_], max_length_vox: int = 9) -> tuple[F32, NDArray[np.bool_]]:
    """PLUS's stick hole filling along the grid axes: an empty voxel between two filled ones at most
    ``max_length_vox`` apart on some axis takes the linear interpolation along the shortest such
    stick. Only voxels enclosed that way are filled, so the outside of the sweep stays empty."""
    vol = np.asarray(volume, np.float32)
    best_len = np.full(vol.shape, np.inf, np.float32)
    best_val = np.zeros(vol.shape, np.float32)
    for axis in range(3):
        v = np.moveaxis(vol, axis, -1)
        f = np.moveaxis(filled, axis, -1)
        n = v.shape[-1]
        idx = np.broadcast_to(np.arange(n), v.shape)
        prev = np.maximum.accumulate(np.where(f, idx, -1), axis=-1)
        nxt = np.flip(np.minimum.accumulate(np.flip(np.where(f, idx, n), -1), axis=-1), -1)
        ok = (~f) & (prev >= 0) & (nxt < n)
        length = np.where(ok, nxt - prev, np.inf).astype(np.float32)
        ok &= length <= max_length_vox
        pv = np.take_along_axis(v, np.clip(prev, 0, n - 1), -1)
        nv = np.take_along_axis(v, np.clip(nxt, 0, n - 1), -1)
        t = np.where(ok, (idx - prev) / np.where(ok, length, 1), 0)
        val = (pv * (1 - t) + nv * t).astype(np.float32)
        length = np.moveaxis(np.where(ok, length, np.inf), -1, axis)
        val = np.moveaxis(val, -1, axis)
        better = length < best_len
        best_len[better] = length[better]
        best_val[better] = val[better]
    holes = np.isfinite(best_len)
    out = vol.copy()
    out[holes] = best_val[holes]
    return out, filled | holes
