"""The ultrasound emulator as an operator: a B-mode frame per frame tick from the latest probe pose.

Frames are rendered at the tick's stamp from the newest pose and force stamped at or before it
(the stamp merge guarantees that), so the images are a function of the flow and seed, like a
frame grabber sampling the scanner at a fixed rate.

The scanner's settings (gain, TGC, dynamic range) and the gel's state vary per subject and
session (:func:`simrig.us.display.draw_session_settings`), drawn from the subject's seed and
``session``: the same subject scanned in two sessions gets two sets of settings.  The gel dries
during a session at ``gel_drying_per_min`` (of the coupling model's full dryness) of simulation
time from the first frame.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from simrig.ops.common import PROBE_FRAME, SubjectConfig, pose_from_msg
from simrig.ultrasound import ProbeGeometry, draw_session_settings, probe_pose, render_frame
from simrig.us import kernels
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
        session: int = Field(0, ge=0, description="session number: scanner settings and gel are drawn per session")
        vary_settings: bool = Field(True, description="draw gain/TGC/dynamic range/gel per session (else fixed)")
        gel_drying_per_min: float = Field(0.05, ge=0.0, le=1.0)

    inputs = {"probe_pose": PoseStamped, "wrench": WrenchStamped, "frame_tick": Tick}
    outputs = {"image": Image, "image_info": UsImageInfo, "bone_mask": Image, "label": VertebraLabel}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.patient = cfg.subject.build(ctx.seed)
        make = ProbeGeometry.linear if cfg.probe == "linear" else ProbeGeometry.trapezoidal
        probe = make(n_lines=cfg.n_lines, n_samples=cfg.n_samples, depth_m=cfg.depth_mm / 1000)
        if cfg.vary_settings:
            subject_seed = cfg.subject.seed if cfg.subject.seed is not None else ctx.seed
            rng = np.random.default_rng(np.random.SeedSequence([int(subject_seed) % 2**63, cfg.session, 0x5E55]))
            probe = draw_session_settings(probe, rng)
        self.probe = probe
        if kernels.enabled():
            # Load the compiled kernels (simrig/us/kernels.py) now rather than on the first frame:
            # numba's import and cache load take about a second, a late first frame in a live flow.
            # No noise draw: ctx.rng is untouched, so the frames are the same as without it.
            y_m = self.patient.ground_truth()["spinous_y_m"]["L3"]
            render_frame(self.patient, probe_pose(self.patient, y_m), probe, force_n=5.0)
        self._first_stamp_ns: int | None = None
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
        if self._first_stamp_ns is None:
            self._first_stamp_ns = stamp_ns
        probe = self.probe
        if ctx.config.gel_drying_per_min > 0.0 and ctx.config.vary_settings:
            minutes = (stamp_ns - self._first_stamp_ns) / 60e9
            dryness = min(1.0, probe.gel_dryness + ctx.config.gel_drying_per_min * minutes)
            probe = replace(probe, gel_dryness=round(dryness, 2))  # rounded: few distinct probes (cached tables)
        frame = render_frame(self.patient, self._world_from_probe, probe, force_n=self._force_n,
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
