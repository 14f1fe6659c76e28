"""The ultrasound emulator as an operator: a B-mode frame per frame tick from the latest probe pose.

Frames are rendered at the tick's stamp from the newest pose and force stamped at or before it
(the stamp merge guarantees that), so the images are a function of the flow and seed, like a
frame grabber sampling the scanner at a fixed rate.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from simrig.ops.common import PROBE_FRAME, SubjectConfig, pose_from_msg
from simrig.ultrasound import ProbeGeometry, render_frame
from sonoflow.messages import (
    Image,
    PoseStamped,
    Tick,
    UsImageInfo,
    VertebraLabel,
    WrenchStamped,
    header,
    image_from_array,
    stamp_ns_of,
)
from sonoflow.operator import Context, Operator, Yields


class UsEmulator(Operator):
    """B-mode frames with their geometry and ground truth (bone mask, vertebra under the probe)."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        subject: SubjectConfig = SubjectConfig()
        probe: Literal["linear", "trapezoidal"] = "linear"
        n_lines: int = Field(256, ge=16, le=1024)
        n_samples: int = Field(512, ge=64, le=4096)
        depth_mm: float = Field(70.0, gt=10, le=200)
        receiver_noise: bool = True

    inputs = {"probe_pose": PoseStamped, "wrench": WrenchStamped, "frame_tick": Tick}
    outputs = {"image": Image, "image_info": UsImageInfo, "bone_mask": Image, "label": VertebraLabel}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.patient = cfg.subject.build(ctx.seed)
        make = ProbeGeometry.linear if cfg.probe == "linear" else ProbeGeometry.trapezoidal
        self.probe = make(n_lines=cfg.n_lines, n_samples=cfg.n_samples, depth_m=cfg.depth_mm / 1000)
        self._world_from_probe: np.ndarray | None = None
        self._force_n = 0.0

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        if port == "probe_pose":
            pose = pose_from_msg(msg.pose)
            self._world_from_probe = pose.matrix if np.all(np.isfinite(pose.position_m)) else None
            return
        if port == "wrench":
            self._force_n = max(0.0, float(msg.wrench.force.z))
            return
        if self._world_from_probe is None:
            return
        stamp_ns = stamp_ns_of(msg) or 0
        frame = render_frame(self.patient, self._world_from_probe, self.probe, force_n=self._force_n,
                             noise_rng=ctx.rng if ctx.config.receiver_noise else None)
        yield "image", image_from_array(frame.bmode, stamp_ns=stamp_ns, frame_id=PROBE_FRAME)
        axial_m, lateral_m = frame.pixel_spacing_m
        yield "image_info", UsImageInfo(
            header=header(stamp_ns, PROBE_FRAME), geometry=self.probe.kind,
            axial_spacing_m=float(axial_m), lateral_spacing_m=float(lateral_m), depth_m=self.probe.depth_m,
            aperture_m=self.probe.aperture_m, centre_frequency_hz=self.probe.center_frequency_hz,
            steer_half_angle_deg=0.0 if math.isinf(self.probe.apex_distance_m) else math.degrees(
                math.atan(self.probe.aperture_m / 2 / self.probe.apex_distance_m)),
        )
        mask = frame.bone_mask.astype(np.uint8) * np.uint8(255)
        yield "bone_mask", image_from_array(mask, stamp_ns=stamp_ns, frame_id=PROBE_FRAME)
        yield "label", VertebraLabel(header=header(stamp_ns, PROBE_FRAME), present=bool(frame.vertebra_present),
                                     level=frame.level or "")
