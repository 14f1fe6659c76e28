"""Compounding tracked frames into a volume (seed ch. 5.1) as a streaming operator; maths in ``core``."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from operators.compounding.core import Compounder, VolumeError, VolumeGrid, fill_holes
from operators.compounding.nrrd import write_nrrd
from sonoflow.messages import Image, PoseStamped, UsImageInfo, array_from_image, image_from_array, stamp_ns_of
from sonoflow.operator import Context, Operator, Yields

__all__ = ["Compounder", "CompoundingOperator", "VolumeError", "VolumeGrid", "fill_holes", "probe_from_image_linear",
           "world_from_pose"]


def world_from_pose(pose: Any) -> np.ndarray:
    """4x4 (mm) of a ``geometry_msgs/Pose`` (position in m, quaternion xyzw)."""
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w], float)
    scale = float(np.abs(q).max()) if np.isfinite(q).all() else 0.0
    # Scaled before the norm: a huge but finite quaternion (1e200) is a rotation, not an overflow.
    norm = float(np.linalg.norm(q / scale)) * scale if scale > 0 else 0.0
    if not norm >= 1e-9:
        raise ValueError("pose has a zero or non-finite quaternion")
    x, y, z, w = (q / scale) / (norm / scale)
    m = np.eye(4)
    m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    m[:3, 3] = np.array([pose.position.x, pose.position.y, pose.position.z]) * 1e3
    return m


def probe_from_image_linear(rows: int, cols: int, axial_spacing_mm: float, lateral_spacing_mm: float) -> np.ndarray:
    """Pixel ``[col, row, 0, 1]`` to the probe frame (mm) of a linear probe: x along the array centred
    on the middle column, z (depth) from the face; the image's third axis is the probe's y, 1 mm."""
    m = np.zeros((4, 4))
    m[0, 0], m[0, 3] = lateral_spacing_mm, -lateral_spacing_mm * (cols - 1) / 2
    m[2, 1] = axial_spacing_mm
    m[1, 2] = 1.0
    m[3, 3] = 1.0
    return m


class CompoundingOperator(Operator):
    """``image`` + ``probe_pose`` + ``image_info`` (and ``confidence`` for mode ``confidence``) into a
    volume; publishes a slice every ``slice_every`` frames and at the end, and writes the NRRD.

    A frame is compounded with the latest pose at most ``max_pose_age_s`` older; frames without one
    (or without image_info, or of a geometry other than linear) are skipped and counted, since a
    frame at a guessed pose smears the volume. The volume of interest is checked at start.
    """

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        origin_mm: tuple[float, float, float] = (-50.0, -50.0, 0.0)
        spacing_mm: float = Field(0.5, gt=0)
        shape: tuple[int, int, int] = (200, 200, 200)
        mode: Literal["mean", "max", "latest", "confidence"] = "mean"
        method: Literal["pixel", "voxel"] = "pixel"
        interpolation: Literal["nearest", "linear"] = "nearest"
        fill_holes: bool = True
        stick_length_vox: int = Field(9, ge=1)
        max_pose_age_s: float = Field(0.05, ge=0)
        slice_axis: int = Field(1, ge=0, le=2)
        slice_every: int = Field(0, ge=0, description="publish a slice every N frames; 0: only at the end")
        nrrd_path: str | None = None

    inputs = {"probe_pose": PoseStamped, "image_info": UsImageInfo, "confidence": Image, "image": Image}
    outputs = {"slice": Image}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.grid = VolumeGrid(cfg.origin_mm, (cfg.spacing_mm,) * 3, cfg.shape)  # VolumeError: refused at start
        self.compounder = Compounder(self.grid, cfg.mode, cfg.method, cfg.interpolation)
        self._pose: tuple[int, np.ndarray, str] | None = None
        self._info: Any = None
        self._confidence: dict[int, np.ndarray] = {}
        self.skipped: dict[str, int] = {}
        self._last_stamp_ns = 0
        self._frame_id = ""

    def _skip(self, ctx: Context, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1
        if self.skipped[reason] == 1:
            ctx.log.warning("frame not compounded: %s (counted in skipped)", reason)

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if port == "probe_pose":
            try:
                self._pose = (stamp_ns, world_from_pose(msg.pose), msg.header.frame_id)
            except ValueError as exc:
                self._pose = None
                self._skip(ctx, f"invalid pose ({exc})")
            return
        if port == "image_info":
            self._info = msg
            return
        if port == "confidence":
            self._confidence = {stamp_ns: np.array(array_from_image(msg), np.float32)}
            return
        cfg = ctx.config
        if self._pose is None or stamp_ns - self._pose[0] > cfg.max_pose_age_s * 1e9 or self._pose[0] > stamp_ns:
            self._skip(ctx, "no pose")
            return
        if self._info is None:
            self._skip(ctx, "no image_info")
            return
        if self._info.geometry != "linear":
            self._skip(ctx, f"geometry {self._info.geometry!r} (only linear frames are compounded)")
            return
        pixels = array_from_image(msg)
        pixels = pixels if pixels.ndim == 2 else pixels[..., :3].mean(axis=2)
        weights = self._confidence.get(stamp_ns)
        if cfg.mode == "confidence" and weights is None:
            self._skip(ctx, "no confidence map with the frame's stamp")
            return
        rows, cols = pixels.shape
        m = self._pose[1] @ probe_from_image_linear(rows, cols, self._info.axial_spacing_m * 1e3,
                                                    self._info.lateral_spacing_m * 1e3)
        self.compounder.add(pixels, m, weights)
        self._last_stamp_ns, self._frame_id = stamp_ns, self._pose[2]
        if cfg.slice_every and self.compounder.frames % cfg.slice_every == 0:
            yield "slice", self._slice(self.compounder.volume()[0], ctx)

    def _slice(self, volume: np.ndarray, ctx: Context) -> Any:
        axis = ctx.config.slice_axis
        sl = np.ascontiguousarray(np.take(volume, volume.shape[axis] // 2, axis=axis).T, dtype=np.float32)
        return image_from_array(sl, stamp_ns=self._last_stamp_ns, frame_id=self._frame_id)

    def on_stop(self, ctx: Context) -> Yields:
        cfg = ctx.config
        volume, observed = self.compounder.volume()
        if cfg.fill_holes:
            volume, observed = fill_holes(volume, observed, cfg.stick_length_vox)
        ctx.log.info("compounded %d frames, %.1f%% of the volume has data; skipped: %s",
                     self.compounder.frames, 100 * observed.mean(), self.skipped or "none")
        if cfg.nrrd_path:
            write_nrrd(cfg.nrrd_path, volume, self.grid,
                       content=f"sonoflow compounding, {self.compounder.frames} frames")
        yield "slice", self._slice(volume, ctx)
