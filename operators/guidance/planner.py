"""The guidance planner as an operator: commands the robot through ``operators.guidance.core``'s stages.

Inputs (all feedback, lagged in the flow so the loop stays in stamp order): the robot's probe pose
and wrench, the vertebra classifier's probability (and its status, which stands in for a skipped
frame), the emulator's image and its geometry.  Each tick: the core's command goes out as a
``ProbeCommand`` and its state as a ``GuidanceStatus`` on ``stage``; the last ``stage`` message
carries the guidance report as JSON.  The level count of the transverse sweep runs inside
(``operators.guidance.counter``: why there); its final levels and zero-phase signals are published
once, on ``levels``, ``force_final`` and ``probability_final``, when the count is in.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from operators.guidance.core import Command, GuidanceCore, GuidanceSettings
from operators.guidance.counter import LevelCounter
from operators.guidance.image import ImageError, spinous_lateral_offset
from operators.guidance.servo import ServoConfig
from operators.guidance.targets import CountedLevels
from operators.levels.ops import LevelEstimate, SpatialSignal, pose_arrays
from simrig.controller import Pose, matrix_to_quat, quat_to_matrix
from simrig.ops.common import SubjectConfig, pose_msg
from simrig.sweep import SweepConfig, default_force_n, planned_span_m
from simrig.tissue_contact import TRANSVERSE_QUAT_XYZW
from sonoflow.errors import MessageError
from sonoflow.messages import (
    Image,
    PoseStamped,
    ProbeCommand,
    RigStatus,
    Sample,
    Tick,
    UsImageInfo,
    WrenchStamped,
    array_from_image,
    header,
    message_class,
    stamp_ns_of,
)
from sonoflow.operator import Context, Operator, Yields

GuidanceStatus: Any = message_class("sonoflow_msgs/msg/GuidanceStatus")
OperatorStatus: Any = message_class("sonoflow_msgs/msg/OperatorStatus")


def _ms_ns(ms: float) -> int:
    return round(ms * 1e6)


def estimate_dict(est: Any) -> dict[str, Any]:
    """A LevelEstimate as plain JSON values (what ``operators.levels.summary.report_of`` reads)."""
    return {
        "final": bool(est.final), "method": str(est.method), "signals": str(est.signals), "source": str(est.source),
        "levels": [str(v) for v in est.levels], "position_m": [float(v) for v in est.position_m],
        "start_m": [float(v) for v in est.start_m], "end_m": [float(v) for v in est.end_m],
        "points_m": [[float(p.x), float(p.y), float(p.z)] for p in est.points],
        "classes": [int(v) for v in est.classes], "start_index": int(est.start_index),
        "spacing_m": float(est.spacing_m),
    }


class GuidancePlanner(Operator):
    """Sweep from the sacrum, count, return to the target, servo on the image, sagittal sweeps, retract."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        subject: SubjectConfig = SubjectConfig()
        target: str = Field("L3-L4", description="a vertebra (L3) or the gap between two (L3-L4), within L1-S1")
        # the transverse sweep (as simrig.ops.sweep_planner)
        speed_mm_s: float = Field(20.0, gt=0, le=50)
        length_mm: float | None = Field(None, gt=0, description="None: from the start to past L1, for this subject")
        start_offset_mm: float | None = Field(None, ge=-15, le=15)
        force_n: float | None = Field(None, gt=0, description="None: 10 N below BMI 23, 15 N above")
        hold_s: float = Field(0.5, ge=0)
        count_wait_ms: float = Field(150.0, gt=0, description="at least the longest feedback lag of the flow")
        # the servo
        servo_force_n: float = Field(5.0, gt=0, le=20)
        max_force_n: float = Field(12.0, gt=0, le=20, description="a servo period over it moves nothing")
        max_step_mm: float = Field(4.0, gt=0, le=20, description="the largest displacement of one servo update")
        gain: float = Field(0.8, gt=0, le=2)
        dither_mm: float = Field(10.0, gt=0, le=30)
        dither_speed_mm_s: float = Field(10.0, gt=0, le=40)
        along_tolerance_mm: float = Field(2.0, gt=0)
        lateral_tolerance_mm: float = Field(1.5, gt=0)
        servo_time_limit_s: float = Field(20.0, gt=0)
        # the sagittal sweeps (Dataset III: 2 N, 5 mm/s)
        sagittal_force_n: float = Field(2.0, gt=0, le=20)
        sagittal_speed_mm_s: float = Field(5.0, gt=0, le=50)
        sagittal_length_mm: float = Field(50.0, gt=0, le=150)
        move_time_limit_s: float = Field(10.0, gt=0)
        stage_every: int = Field(10, ge=1, description="publish the stage every so many ticks (and on each change): "
                                                       "often enough that a consumer's stamp merge waits little")

    inputs = {"probe_pose": PoseStamped, "wrench": WrenchStamped, "rig_status": RigStatus, "probability": Sample,
              "classifier_status": OperatorStatus, "image_info": UsImageInfo, "image": Image, "tick": Tick}
    outputs = {"command": ProbeCommand, "stage": GuidanceStatus, "levels": LevelEstimate,
               "force_final": SpatialSignal, "probability_final": SpatialSignal}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.patient = cfg.subject.build(ctx.seed)
        force_n = cfg.force_n if cfg.force_n is not None else default_force_n(self.patient.params.bmi)
        start_m, length_m = planned_span_m(self.patient, cfg.start_offset_mm, cfg.length_mm)
        sweep = SweepConfig(speed_mps=cfg.speed_mm_s / 1000, length_m=length_m, force_n=force_n,
                            start_patient_xy_m=(0.0, start_m), quat_patient_xyzw=TRANSVERSE_QUAT_XYZW)
        joint = _joint_prior(cfg.target)
        servo = ServoConfig(gain=cfg.gain, max_step_m=cfg.max_step_mm / 1000, dither_m=cfg.dither_mm / 1000,
                            dither_speed_mps=cfg.dither_speed_mm_s / 1000, along_tol_m=cfg.along_tolerance_mm / 1000,
                            lateral_tol_m=cfg.lateral_tolerance_mm / 1000,
                            time_limit_ns=round(cfg.servo_time_limit_s * 1e9), max_force_n=cfg.max_force_n)
        settings = GuidanceSettings(
            target=cfg.target, sweep=sweep, sweep_hold_ns=round(cfg.hold_s * 1e9),
            count_wait_ns=_ms_ns(cfg.count_wait_ms),
            servo=servo, servo_force_n=cfg.servo_force_n, move_time_limit_ns=round(cfg.move_time_limit_s * 1e9),
            sagittal_force_n=cfg.sagittal_force_n, sagittal_speed_mps=cfg.sagittal_speed_mm_s / 1000,
            sagittal_length_m=cfg.sagittal_length_mm / 1000)
        if joint is not None:
            settings = replace(settings, joint_offset_y_m=joint[0], joint_x_m=joint[1])
        self.core = GuidanceCore(settings, self.patient)
        self.counter = LevelCounter(ctx.seed)
        self._probability: dict[int, float] = {}
        self._spacing: dict[int, tuple[float, float]] = {}
        self._ticks = -1
        self._last_stage = ""

    # --- feedback --------------------------------------------------------------------------
    def _in_sweep(self, stamp_ns: int) -> bool:
        end = self.core.sweep_end_ns
        return not self.counter.finished and (end is None or stamp_ns <= end)

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if port == "tick":
            yield from self._tick(stamp_ns, ctx)
            return
        if port == "probe_pose":
            pose = pose_arrays(msg)
            if pose is not None:
                self.core.observe_pose(stamp_ns, *pose)
            if self._in_sweep(stamp_ns):
                self.counter.pose(msg)
        elif port == "rig_status":
            self.core.observe_rig(stamp_ns, str(msg.mode), str(msg.event), str(msg.reason))
        elif port == "wrench":
            self.core.observe_force(float(msg.wrench.force.z))
            if self._in_sweep(stamp_ns):
                self.counter.wrench(msg)
        elif port == "probability":
            if self._in_sweep(stamp_ns):
                self.counter.probability_sample(msg)
            elif self.core.stage == "servo":
                self._probability[stamp_ns] = float(msg.value)
        elif port == "image_info":
            if self.core.stage == "servo":
                self._spacing[stamp_ns] = (float(msg.axial_spacing_m), float(msg.lateral_spacing_m))
        elif port == "image":
            self._frame(stamp_ns, msg, ctx)

    def _frame(self, stamp_ns: int, msg: Any, ctx: Context) -> None:
        p = self._probability.pop(stamp_ns, None)
        spacing = self._spacing.pop(stamp_ns, None)
        if self.core.stage != "servo" or p is None or spacing is None:
            return
        try:
            offset = spinous_lateral_offset(array_from_image(msg), axial_spacing_m=spacing[0],
                                            lateral_spacing_m=spacing[1])
        except (ImageError, MessageError) as exc:
            ctx.log.warning("frame at %d ns: %s", stamp_ns, exc)
            offset = None
        lateral = offset.offset_m if offset is not None and offset.contrast < 0.9 else None
        self.core.observe_frame(stamp_ns, p, lateral)

    # --- the tick --------------------------------------------------------------------------
    def _tick(self, now_ns: int, ctx: Context) -> Yields:
        core = self.core
        ready = core.count_ready_at_ns()
        if core.needs_count and ready is not None and now_ns >= ready:
            yield from self._count(now_ns, ctx)
        command = core.step(now_ns)
        if command is not None:
            yield "command", self._command(now_ns, command)
        if core.finished:
            # The report goes out with the last command, at a tick the robot answers: a replay, which
            # fires ticks only up to its inputs' last stamp, then reaches it too.
            report = self._report()
            ctx.log.info("guidance %s%s", report["outcome"], f": {report['reason']}" if report["reason"] else "")
            yield "stage", self._status(now_ns, json.dumps(report, sort_keys=True))
            ctx.finish()
            return
        self._ticks += 1
        if self.core.stage != self._last_stage or self._ticks % ctx.config.stage_every == 0:
            self._last_stage = self.core.stage
            yield "stage", self._status(now_ns, "")

    def _count(self, now_ns: int, ctx: Context) -> Yields:
        levels = self.counter.finish()
        if levels is None or not list(levels.levels):
            problems = "; ".join(f"{s['operator']}: {s['code']}: {s['detail']}" for s in self.counter.statuses
                                 if s["severity"] == "error" or s["code"] == "no_levels")
            self.core.set_count(now_ns, None, problems or "the fusion found no level")
        else:
            self.core.set_count(now_ns, CountedLevels.from_estimate(levels))
        ctx.log.info("count: %s%s", ", ".join(levels.levels) if levels is not None else "none",
                     f"; {self.core.reason}" if self.core.reason else "")
        if levels is not None:
            yield "levels", levels
        for name in ("force", "probability"):
            if name in self.counter.finals:
                yield f"{name}_final", self.counter.finals[name]

    def _command(self, now_ns: int, command: Command) -> Any:
        pose = Pose(np.asarray(command.position_m, dtype=np.float64), quat_to_matrix(command.quat_xyzw))
        msg = pose_msg(pose, stamp_ns=now_ns)
        return ProbeCommand(header=msg.header, target=msg.pose, force_n=float(command.force_n))

    def _status(self, now_ns: int, report_json: str) -> Any:
        lateral, along = self.core.servo.last_errors if self.core.servo is not None else (None, None)
        return GuidanceStatus(header=header(now_ns, "patient"), stage=self.core.stage,
                              target=self.core.target.name if self.core.target else str(self.core.cfg.target),
                              reason=self.core.reason, lateral_error_m=math.nan if lateral is None else lateral,
                              along_error_m=math.nan if along is None else along, json=report_json)

    def _report(self) -> dict[str, Any]:
        report = self.core.report()
        levels = self.counter.levels
        report["count"] = estimate_dict(levels) if levels is not None else None
        report["count_statuses"] = self.counter.statuses
        report["sweep_force_n"] = self.core.cfg.sweep.force_n
        return report


def _joint_prior(target: str) -> tuple[float, float] | None:
    """The no-image prior of the target's joint (offset from its upper tip, distance from the midline);
    the population means of operators.facets.dataset.reference_table (None for a bad target)."""
    from operators.facets.dataset import reference_table
    from operators.guidance.targets import TargetError, parse_target

    try:
        joint = parse_target(target).joint
    except TargetError:
        return None
    row = reference_table()[joint]
    return float(row["offset_y_m"]), float(row["x_m"])


__all__ = ["GuidancePlanner", "estimate_dict", "matrix_to_quat"]
