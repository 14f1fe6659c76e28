"""Which voxels a sweep saw, from its confidence maps (seed ch. 8.2.2).

A frame's confidence map is averaged over the pixels that fall into each voxel of the volume of
interest; a voxel is *covered* (not occluded) when that mean reaches the threshold (0.4, the
authors' value) in at least one frame, *occluded* when frames reached it but none that well, and
*unseen* when no frame reached it.  The poses whose frames met an occluded voxel are the ones
eq. 8.6 steers away from.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from operators.planning.geometry import F64, PlanningError, Poses, Voi, image_points_m

OCCLUSION_THRESHOLD = 0.4


def frame_voxel_means(values: NDArray[np.generic], world_from_probe_m: F64, axial_m: float, lateral_m: float,
                      voi: Voi) -> F64:
    """Mean of ``values`` (a frame-sized map: confidence or intensity) over the pixels inside each
    voxel, NaN where none falls, ``(n_voxels,)``."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise PlanningError(f"a frame map is 2-D (rows, cols), got shape {v.shape}")
    if not np.isfinite(v).all():
        raise PlanningError("frame map has NaN or infinite values")
    idx = voi.index_of(image_points_m(world_from_probe_m, v.shape[0], v.shape[1], axial_m, lateral_m))
    inside = idx >= 0
    counts = np.bincount(idx[inside], minlength=voi.n_voxels).astype(np.float64)
    sums = np.bincount(idx[inside], weights=v.ravel()[inside], minlength=voi.n_voxels)
    out = np.full(voi.n_voxels, np.nan)
    np.divide(sums, counts, out=out, where=counts > 0)
    return out


@dataclass
class VoxelConfidence:
    """Per-frame voxel confidence of a sweep, accumulated frame by frame (streaming-friendly)."""

    voi: Voi
    threshold: float = OCCLUSION_THRESHOLD
    poses: list[tuple[float, float, float]] = field(default_factory=list)
    _frames: list[F64] = field(default_factory=list)

    def add(self, confidence: NDArray[np.generic], world_from_probe_m: F64, axial_m: float, lateral_m: float,
            pose: tuple[float, float, float]) -> F64:
        """Add one frame (its confidence map and pose); returns its voxel means."""
        means = frame_voxel_means(confidence, world_from_probe_m, axial_m, lateral_m, self.voi)
        self._frames.append(means)
        self.poses.append(pose)
        return means

    def extend(self, other: VoxelConfidence) -> None:
        self._frames.extend(other._frames)
        self.poses.extend(other.poses)

    @property
    def n_frames(self) -> int:
        return len(self._frames)

    def best(self) -> F64:
        """Highest per-frame mean confidence of each voxel; 0 where unseen."""
        if not self._frames:
            return np.zeros(self.voi.n_voxels)
        stack = np.stack(self._frames)
        seen = ~np.isnan(stack)
        return np.asarray(np.where(seen.any(axis=0), np.nanmax(np.where(seen, stack, -1.0), axis=0), 0.0))

    def seen(self) -> NDArray[np.bool_]:
        if not self._frames:
            return np.zeros(self.voi.n_voxels, dtype=bool)
        return np.asarray(~np.isnan(np.stack(self._frames)).all(axis=0))

    def covered(self) -> NDArray[np.bool_]:
        return np.asarray(self.best() >= self.threshold)

    def occluded(self) -> NDArray[np.bool_]:
        return np.asarray(self.seen() & ~self.covered())

    def occluding_poses(self) -> Poses:
        """Poses whose frame reached an occluded voxel below the threshold (eq. 8.6's O)."""
        occ = self.occluded()
        keep = [i for i, f in enumerate(self._frames) if np.any(occ & ~np.isnan(f) & (np.nan_to_num(f, nan=1.0)
                                                                                      < self.threshold))]
        a = np.asarray([self.poses[i] for i in keep], dtype=np.float64).reshape(-1, 3)
        return Poses(a[:, 0], a[:, 1], a[:, 2])
