"""Where the planner works (seed ch. 8.2.1, 8.3): the voxel grid over the volume of interest, the
candidate probe poses (x, y and tilt; z is the force controller's) and the voxel coverage d(t, v)
of eq. 8.1 for every pose and voxel.

Frames: the patient/phantom frame (metres, y along the sweep, z out of the surface). A pose puts
the face centre on the surface at (x, y) with the array across the sweep (transverse, as the rig
sweeps: probe x = -patient x) or along it (sagittal), tilted by ``tilt_deg`` about the array axis,
the sonographer's tilt (fan): the image plane swings through elevation, the face keeps its line of
contact.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
Floats = Sequence[float] | NDArray[np.float64]
Orientation = Literal["transverse", "sagittal"]


class PlanningError(ValueError):
    """A volume of interest, pose set or plan the planner cannot work with (says which and why)."""


@dataclass(frozen=True)
class Voi:
    """A box of ``shape`` voxels from ``lo_m`` to ``hi_m`` (the seed: 8 x 10 x 6).

    Refused at construction when degenerate: an axis under 1 voxel, a non-positive or non-finite
    extent, so a flow fails at start instead of planning over nothing."""

    lo_m: tuple[float, float, float] = (-0.016, -0.020, -0.060)
    hi_m: tuple[float, float, float] = (0.016, 0.020, 0.0)
    shape: tuple[int, int, int] = (8, 10, 6)

    def __post_init__(self) -> None:
        if len(self.lo_m) != 3 or len(self.hi_m) != 3 or len(self.shape) != 3:
            raise PlanningError("volume of interest: lo_m, hi_m and shape need 3 values each")
        for axis, (lo, hi, n) in enumerate(zip(self.lo_m, self.hi_m, self.shape, strict=True)):
            if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
                raise PlanningError(f"volume of interest: axis {'xyz'[axis]} from {lo} to {hi} m is empty")
            if int(n) < 1:
                raise PlanningError(f"volume of interest: axis {'xyz'[axis]} has {n} voxels (need at least 1)")
        if int(np.prod(self.shape)) > 200_000:
            raise PlanningError(f"volume of interest: {self.shape} is {int(np.prod(self.shape))} voxels "
                                "(the planner's dense coverage matrix allows 200000)")

    @property
    def size_m(self) -> F64:
        return (np.asarray(self.hi_m) - np.asarray(self.lo_m)) / np.asarray(self.shape)

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    def centres_m(self) -> F64:
        """Voxel centres, ``(n_voxels, 3)``, x slowest (C order of ``shape``)."""
        axes = [lo + (np.arange(n) + 0.5) * s for lo, n, s in zip(self.lo_m, self.shape, self.size_m, strict=True)]
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        return np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)

    def index_of(self, points_m: F64) -> NDArray[np.int64]:
        """Flat voxel index of each point, -1 outside the box."""
        rel = (np.asarray(points_m, dtype=np.float64) - np.asarray(self.lo_m)) / self.size_m
        ijk = np.floor(rel).astype(np.int64)
        shape = np.asarray(self.shape)
        inside = np.all((ijk >= 0) & (ijk < shape), axis=-1)
        flat = np.ravel_multi_index(tuple(np.clip(ijk, 0, shape - 1).T), self.shape)
        return np.where(inside, flat, -1)


@dataclass(frozen=True)
class ProbeModel:
    """What the coverage model needs of the probe: the seed's linear probe (32.5 mm, 10 cm deep,
    focus 2.5 cm)."""

    aperture_m: float = 0.0325
    depth_m: float = 0.100
    focal_depth_m: float = 0.025

    def __post_init__(self) -> None:
        if not (self.aperture_m > 0 and self.depth_m > 0 and 0 <= self.focal_depth_m <= self.depth_m):
            raise PlanningError("probe: aperture and depth must be positive, the focus within the depth")


@dataclass(frozen=True)
class Poses:
    """Candidate poses as arrays: face centre x, y (m) and tilt (degrees), one row per pose."""

    x_m: F64
    y_m: F64
    tilt_deg: F64

    def __post_init__(self) -> None:
        n = len(self.x_m)
        if len(self.y_m) != n or len(self.tilt_deg) != n:
            raise PlanningError("poses: x_m, y_m and tilt_deg differ in length")
        if not all(np.all(np.isfinite(a)) for a in (self.x_m, self.y_m, self.tilt_deg)):
            raise PlanningError("poses: non-finite coordinate")
        if n and np.abs(self.tilt_deg).max() >= 89.0:
            raise PlanningError("poses: a tilt of 89 degrees or more leaves the surface")

    def __len__(self) -> int:
        return len(self.x_m)

    @classmethod
    def grid(cls, x_m: Floats, y_m: Floats, tilt_deg: Floats) -> Poses:
        """Every combination, x slowest, then tilt, then y (so one tilt's poses form a sweep)."""
        gx, gt, gy = np.meshgrid(np.asarray(x_m, float), np.asarray(tilt_deg, float), np.asarray(y_m, float),
                                 indexing="ij")
        return cls(gx.ravel(), gy.ravel(), gt.ravel())

    def take(self, index: Sequence[int] | NDArray[np.integer]) -> Poses:
        idx = np.asarray(index, dtype=np.int64)
        return Poses(self.x_m[idx], self.y_m[idx], self.tilt_deg[idx])

    def concat(self, other: Poses) -> Poses:
        return Poses(np.concatenate([self.x_m, other.x_m]), np.concatenate([self.y_m, other.y_m]),
                     np.concatenate([self.tilt_deg, other.tilt_deg]))

    def as_array(self) -> F64:
        return np.stack([self.x_m, self.y_m, self.tilt_deg], axis=1)


def tilt_grid(step_deg: float = 5.0, max_deg: float = 35.0) -> F64:
    """The seed's tilts: -35..35 degrees in steps of 5."""
    n = math.floor(max_deg / step_deg + 1e-9)
    return np.asarray(np.arange(-n, n + 1) * step_deg, dtype=np.float64)


def default_candidates(voi: Voi, probe: ProbeModel, *, y_step_m: float = 0.004, x_m: Floats = (0.0,),
                       tilt_deg: Floats | None = None) -> Poses:
    """Candidate poses over the volume of interest: y across the box and, tilted, beyond it by as
    far as the steepest tilt reaches at the box's depth (a tilted plane from outside the box sees
    under a structure at its edge)."""
    tilts = tilt_grid() if tilt_deg is None else np.asarray(tilt_deg, float)
    reach = abs(voi.lo_m[2]) * math.tan(math.radians(float(np.abs(tilts).max()))) if tilts.size else 0.0
    margin = math.floor(min(reach, probe.depth_m) / y_step_m) * y_step_m
    y0, y1 = voi.lo_m[1] + 0.5 * y_step_m - margin, voi.hi_m[1] - 0.5 * y_step_m + margin
    ys = np.arange(y0, y1 + 1e-9, y_step_m)
    return Poses.grid(x_m, ys, tilts)


_TRANSVERSE = np.diag([-1.0, 1.0, -1.0])  # probe x = -patient x, y along the sweep, beam into the surface
_SAGITTAL = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # array along the sweep


def rotation(tilt_deg: float, orientation: Orientation = "transverse") -> F64:
    """patient_from_probe rotation: the base orientation tilted about the probe's array axis (x).

    Positive tilt leans the beam towards +y (transverse) or +x (sagittal)."""
    base = _TRANSVERSE if orientation == "transverse" else _SAGITTAL
    a = -math.radians(tilt_deg)
    c, s = math.cos(a), math.sin(a)
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return np.asarray(base @ rot_x, dtype=np.float64)


def world_from_probe(x_m: float, y_m: float, tilt_deg: float, orientation: Orientation = "transverse",
                     surface_z: Callable[[float, float], float] | None = None) -> F64:
    """4x4 pose with the face centre on the surface at (x, y) (z = 0 for a flat phantom)."""
    m = np.eye(4)
    m[:3, :3] = rotation(tilt_deg, orientation)
    m[:3, 3] = (x_m, y_m, 0.0 if surface_z is None else surface_z(x_m, y_m))
    return m


def _frames(poses: Poses, orientation: Orientation) -> tuple[F64, F64, F64, F64]:
    """Origins, array axes, beam directions and plane normals of every pose, each ``(n, 3)``."""
    rots = np.stack([rotation(float(t), orientation) for t in poses.tilt_deg]) if len(poses) else np.zeros((0, 3, 3))
    origins = np.stack([poses.x_m, poses.y_m, np.zeros(len(poses))], axis=1)
    return origins, rots[:, :, 0], rots[:, :, 2], rots[:, :, 1]


def coverage_matrix(poses: Poses, voi: Voi, probe: ProbeModel, orientation: Orientation = "transverse") -> F64:
    """d(t, v) of eq. 8.1, ``(n_poses, n_voxels)``: f(t, v) where pose t's image plane intersects
    voxel v, else 0.

    Intersection: the plane passes through the voxel box (its distance from the centre is within the
    box's half-extent along the normal) and the centre's in-plane position, widened by the same
    half-extent, lies in the image (across the aperture, between the face and the depth).
    f falls linearly with the distance along the beam from the focus, from 1 at the focus to 0 one
    image depth away (the seed's "linearly decreasing with distance from the focal point")."""
    centres, half = voi.centres_m(), voi.size_m / 2.0
    o, ex, beam, normal = _frames(poses, orientation)
    rel = centres[None, :, :] - o[:, None, :]
    h = np.einsum("pvk,pk->pv", rel, normal)
    u = np.einsum("pvk,pk->pv", rel, ex)
    s = np.einsum("pvk,pk->pv", rel, beam)
    reach_n = np.abs(normal) @ half
    reach_u = np.abs(ex) @ half
    reach_s = np.abs(beam) @ half
    hit = (np.abs(h) <= reach_n[:, None]) & (np.abs(u) <= probe.aperture_m / 2 + reach_u[:, None])
    hit &= (s >= -reach_s[:, None]) & (s <= probe.depth_m + reach_s[:, None])
    sc = np.clip(s, 0.0, probe.depth_m)
    f = np.clip(1.0 - np.abs(sc - probe.focal_depth_m) / probe.depth_m, 0.0, 1.0)
    return np.where(hit, f, 0.0)


def image_points_m(world_from_probe_m: F64, rows: int, cols: int, axial_m: float, lateral_m: float) -> F64:
    """Patient-frame position of every pixel (row = depth sample, column = scanline), ``(rows*cols, 3)``:
    x along the array centred on the middle column, depth row * axial spacing (as the compounding
    operator maps a linear frame)."""
    x = (np.arange(cols) - (cols - 1) / 2.0) * lateral_m
    z = np.arange(rows) * axial_m
    px, pz = np.meshgrid(x, z)  # (rows, cols)
    local = np.stack([px.ravel(), np.zeros(px.size), pz.ravel()], axis=1)
    m = np.asarray(world_from_probe_m, dtype=np.float64)
    return np.asarray(local @ m[:3, :3].T + m[:3, 3], dtype=np.float64)
