"""The enhanced facet image and the facet target per sagittal frame, for the clinician and 3D Slicer.

Per frame of the trapezoidal (paramedian-sagittal) probe: the frame at the localiser's resolution,
its input channels (``operators.facets.heatmap.input_channels``: the bone probability map is one),
the shipped heat-map U-Net (``operators/facets/weights/facets-heatmap.pt``) when the facet
classifier rates the frame a facet frame, and :func:`operators.facets.enhanced.enhanced_facet_frame`.

Outputs, all stamped with the frame:

- ``image``: the enhanced image, scan-converted to a Cartesian grid of the image plane (mono8);
- ``image_info``: that grid's spacing (``geometry`` ``cartesian``; rows along the beam, columns
  along the array, centred), so ``operators.bridges.igtl_out.IgtlOut`` places it exactly;
- ``frame_pose``: the probe pose the frame was rendered at (the newest at or before its stamp, as
  the emulator takes it), re-stamped with the frame, for IgtlOut's ``probe_pose``;
- ``target``: on facet frames only, the localiser's joint in the patient frame (orientation: the
  probe's), for a TRANSFORM to Slicer.

Frames of the other probe mode give nothing. With ``use_facet: false`` (no facet classifier in the
flow) every frame of the mode counts as a facet frame.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from simrig.controller import Pose
from simrig.ops.common import PATIENT_FRAME, PROBE_FRAME, pose_from_msg, pose_msg
from sonoflow.errors import MessageError
from sonoflow.messages import (
    Image,
    PoseStamped,
    Sample,
    UsImageInfo,
    array_from_image,
    header,
    image_from_array,
    stamp_ns_of,
)
from sonoflow.operator import Context, Operator, Yields

DEFAULT_HEATMAP = str(Path(__file__).resolve().parent / "weights" / "facets-heatmap.pt")
CARTESIAN = "cartesian"


class FacetEnhancer(Operator):
    """``image`` + ``image_info`` + ``probe_pose`` (+ ``facet``) in; enhanced ``image``, its
    ``image_info`` and ``frame_pose``, and the facet ``target`` out."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        heatmap_weights: str = Field(DEFAULT_HEATMAP, description="`sonoflow train facets --task heatmap` output")
        threads: int = Field(1, ge=1)
        geometry: str = Field("trapezoidal", description="enhance the frames of this probe mode only")
        min_facet_probability: float = Field(0.5, ge=0, le=1, description="a facet frame: localise and enhance")
        spacing_mm: float = Field(0.3, gt=0.05, le=5, description="pixel of the scan-converted image")
        region_sigma_mm: float = Field(4.0, ge=0, description="the localiser's error on classifier planes")
        region_cutoff: float = Field(0.05, ge=0, lt=1)
        lift: float = Field(0.3, ge=0, le=1)
        boost: float = Field(0.7, ge=0, le=1)
        marker_radius_mm: float = Field(3.0, gt=0)
        use_facet: bool = Field(True, description="False: no facet classifier; every frame of the mode is localised")

    inputs = {"probe_pose": PoseStamped, "image_info": UsImageInfo, "facet": Sample, "image": Image}
    outputs = {"image": Image, "image_info": UsImageInfo, "frame_pose": PoseStamped, "target": PoseStamped}

    def setup(self, ctx: Context) -> None:
        import torch

        from operators.facets.bone import params_from_dict
        from operators.facets.heatmap import load_heatmap_model

        cfg = ctx.config
        if cfg.lift + cfg.boost > 1:
            raise ValueError(f"lift + boost must be at most 1, got {cfg.lift} + {cfg.boost}")
        torch.set_num_threads(cfg.threads)
        self.model, meta = load_heatmap_model(cfg.heatmap_weights)
        self.size = int(meta["input_size"])
        self.bone_params = params_from_dict(meta["bone_map"])
        self._infos: dict[int, Any] = {}
        self._facet: dict[int, float] = {}
        self._pose: np.ndarray | None = None
        self._pose_msg: Any = None
        self.enhanced = 0
        self.targets = 0

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if port == "probe_pose":
            pose = pose_from_msg(msg.pose)
            self._pose = pose.matrix if np.all(np.isfinite(pose.position_m)) else None
            self._pose_msg = msg if self._pose is not None else None
            return
        if port == "image_info":
            self._infos[stamp_ns] = msg
            return
        if port == "facet":
            self._facet[stamp_ns] = float(msg.value)
            return
        info = self._infos.pop(stamp_ns, None)
        probability = self._facet.pop(stamp_ns, math.nan if ctx.config.use_facet else 1.0)
        for book in (self._infos, self._facet):
            for old in [s for s in book if s < stamp_ns]:
                del book[old]
        if info is None or str(info.geometry) != ctx.config.geometry:
            return
        yield from self._frame(msg, info, probability, stamp_ns, ctx)

    def _frame(self, image: Any, info: Any, probability: float, stamp_ns: int, ctx: Context) -> Yields:
        from operators.facets.enhanced import Fan, enhanced_facet_frame
        from operators.facets.heatmap import FrameGeometry, input_channels, pixel_to_probe_m
        from operators.levels.dataset import resize_frame

        cfg = ctx.config
        try:
            frame = array_from_image(image)
            small = resize_frame(frame, self.size)
        except (MessageError, ValueError) as exc:
            ctx.log.warning("frame at %d ns not enhanced: %s", stamp_ns, exc)
            return
        rows = int(frame.shape[0])
        fan = Fan.from_half_angle(float(info.aperture_m), float(info.steer_half_angle_deg), float(info.depth_m), rows)
        heat = joint_xz = bone = None
        if probability >= cfg.min_facet_probability:  # the localiser's input (the bone map is one channel)
            channels = input_channels(small, fan.depth_m / self.size, self.bone_params)
            bone = channels[1].astype(np.float64)
            heat, px = self._localise(channels)
            g = FrameGeometry(fan.aperture_m, fan.apex_distance_m, fan.depth_m, rows, self.size)
            x_m, z_m = pixel_to_probe_m(px[0], px[1], g)
            joint_xz = (float(x_m), float(z_m))
        out = enhanced_facet_frame(frame, bone, heat, joint_xz, fan,
                                   spacing_m=cfg.spacing_mm / 1000, region_sigma_m=cfg.region_sigma_mm / 1000,
                                   region_cutoff=cfg.region_cutoff, lift=cfg.lift, boost=cfg.boost,
                                   marker_radius_m=cfg.marker_radius_mm / 1000)
        self.enhanced += 1
        spacing_m = out.grid.spacing_m
        yield "image_info", UsImageInfo(
            header=header(stamp_ns, PROBE_FRAME), geometry=CARTESIAN, axial_spacing_m=spacing_m,
            lateral_spacing_m=spacing_m, depth_m=out.grid.rows * spacing_m, aperture_m=out.grid.cols * spacing_m,
            centre_frequency_hz=float(info.centre_frequency_hz), steer_half_angle_deg=0.0)
        if self._pose_msg is not None:  # the pose as it came (bit for bit), stamped with the frame
            yield "frame_pose", PoseStamped(header=header(stamp_ns, self._pose_msg.header.frame_id),
                                            pose=self._pose_msg.pose)
        yield "image", image_from_array(out.pixels, stamp_ns=stamp_ns, frame_id=PROBE_FRAME)
        if joint_xz is not None and self._pose is not None:
            target = self._pose.copy()
            target[:3, 3] = self._pose[:3, :3] @ np.array([joint_xz[0], 0.0, joint_xz[1]]) + self._pose[:3, 3]
            self.targets += 1
            yield "target", _pose_stamped(target, stamp_ns)

    def _localise(self, channels: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
        """The heat map (spatial softmax, beam space at the localiser's size) and the joint's (row, col)."""
        import torch

        from operators.facets.heatmap import decode

        with torch.no_grad():
            logits = self.model(torch.from_numpy(np.ascontiguousarray(channels[None]))).numpy()
        z = logits[0].astype(np.float64)
        heat = np.exp(z - z.max())
        heat /= heat.sum()
        row, col = decode(logits)[0]
        return heat, (float(row), float(col))

    def status_fields(self) -> dict[str, Any]:
        return {"enhanced": self.enhanced, "targets": self.targets}


def _pose_stamped(matrix: np.ndarray, stamp_ns: int) -> Any:
    return pose_msg(Pose(matrix[:3, 3].copy(), matrix[:3, :3].copy()), stamp_ns=stamp_ns, frame_id=PATIENT_FRAME)
