"""The default scan: from the sacrum up the spine at constant speed and force (seed 6.2.3), transverse
or paramedian sagittal.  Without a length the sweep follows the subject: it starts at the subject's
drawn offset (within 15 mm of the S1 tubercle, as a hand placing the probe would) and ends past L1."""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from simrig.controller import Pose, matrix_to_quat, quat_to_matrix
from simrig.ops.common import SubjectConfig, pose_msg
from simrig.safety import SafetyConfig
from simrig.sweep import SweepConfig, default_force_n, planned_span_m, sweep_setpoint
from simrig.tissue_contact import TRANSVERSE_QUAT_XYZW
from sonoflow.messages import ProbeCommand, Tick, stamp_ns_of
from sonoflow.operator import Context, Operator, Yields

SAGITTAL_ROTATION = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""patient_from_probe for a paramedian-sagittal view on level skin: array along the spine, beam into
the back. The sweep pitches it onto the skin chord under the array (SweepConfig.skin_chord_m)."""
ARRAY_LENGTH_M = 0.038  # the L8-3's aperture
SAGITTAL_SETTLE_S = SweepConfig.settle_s + (math.pi / 2) / SafetyConfig.max_angular_speed_rad_s
"""The rig rests transverse and its safety layer turns the probe at most 0.5 rad/s: a sagittal sweep
holds its start until the quarter turn (3.1 s) is done and the usual settle (0.5 s) more, or its first frames are taken
with the array still turning (measured before: 90 degrees off at the start, 25 degrees off 13 mm
into the sweep)."""


class SweepPlanner(Operator):
    """Publishes one probe command per tick until the sweep is done, then ends its stream."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        subject: SubjectConfig = SubjectConfig()
        speed_mm_s: float = Field(20.0, gt=0, le=50, description="the seed swept at 12, 20 and 40 mm/s")
        length_mm: float | None = Field(
            None, gt=0, description="None: from the start to past L1 and the gap above it, for this subject")
        start_offset_mm: float | None = Field(
            None, ge=-15, le=15, description="start along the spine from the S1 tubercle; None: the subject's "
                                              "drawn offset (within 15 mm) when the length follows the subject, else 0")
        force_n: float | None = Field(default=None, gt=0, description="None: 10 N below BMI 23, 15 N above")
        hold_s: float = Field(0.5, ge=0, description="keep commanding the end pose this long")
        settle_s: float | None = Field(
            None, ge=0, le=30, description="hold the start pose this long after the force ramp before moving; "
                                           "None: SweepConfig's 0.5 s transverse, SAGITTAL_SETTLE_S sagittal")
        orientation: Literal["transverse", "paramedian_sagittal"] = "transverse"
        lateral_offset_mm: float = Field(15.0, ge=0, le=40, description="paramedian: off the midline")
        follow_skin: bool | None = Field(
            None, description="pitch the array onto the skin under it; None: in sagittal sweeps only (the "
                              "seed's transverse sweeps hold the orientation)")

    inputs = {"tick": Tick}
    outputs = {"command": ProbeCommand}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.patient = cfg.subject.build(ctx.seed)
        force_n = cfg.force_n if cfg.force_n is not None else default_force_n(self.patient.params.bmi)
        sagittal = cfg.orientation == "paramedian_sagittal"
        default_settle_s = SAGITTAL_SETTLE_S if sagittal else SweepConfig.settle_s
        start_m, length_m = planned_span_m(self.patient, cfg.start_offset_mm, cfg.length_mm)
        self.sweep = SweepConfig(
            speed_mps=cfg.speed_mm_s / 1000,
            length_m=length_m,
            force_n=force_n,
            start_patient_xy_m=(cfg.lateral_offset_mm / 1000 if sagittal else 0.0, start_m),
            quat_patient_xyzw=tuple(matrix_to_quat(SAGITTAL_ROTATION)) if sagittal else TRANSVERSE_QUAT_XYZW,
            skin_chord_m=ARRAY_LENGTH_M if (sagittal if cfg.follow_skin is None else cfg.follow_skin) else None,
            settle_s=cfg.settle_s if cfg.settle_s is not None else default_settle_s,
        )
        self._done_ns: int | None = None
        self._t0_ns: int | None = None

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if self._t0_ns is None:  # the sweep starts at the first tick (0 in sim time, now in wall time)
            self._t0_ns = stamp_ns
        point = sweep_setpoint(stamp_ns - self._t0_ns, self.sweep, self.patient)
        if point.phase == "done":
            self._done_ns = stamp_ns if self._done_ns is None else self._done_ns
            if stamp_ns - self._done_ns >= ctx.config.hold_s * 1e9:
                ctx.finish()
                return
        target = Pose(point.position_patient_m, quat_to_matrix(point.quat_patient_xyzw))
        yield "command", ProbeCommand(header=pose_msg(target, stamp_ns=stamp_ns).header,
                                      target=pose_msg(target, stamp_ns=stamp_ns).pose, force_n=point.force_n)
