"""The shadow-aware planner as an operator (seed ch. 8): it drives the robot through a first sweep,
reads which voxels that sweep left occluded from the confidence maps, plans the shadow reduction
pass (eq. 8.5-8.6) and drives the robot through it.

Each pose is commanded under force control (``ProbeCommand.force_n`` > 0: the probe axis presses
with that force, z is the controller's) until the measured probe pose is within the tolerances
and has stayed there ``settle_s``; frames are added to the occlusion map with the measured pose at
their stamp.  A pose not reached within ``pose_timeout_s``, or refused by the robot's safety layer,
is skipped with its reason and counted; a frame without a pose is not used and is counted.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from operators.planning.geometry import (
    F64,
    PlanningError,
    Poses,
    ProbeModel,
    Voi,
    coverage_matrix,
    default_candidates,
    tilt_grid,
    world_from_probe,
)
from operators.planning.objectives import Coefficients
from operators.planning.occlusion import VoxelConfidence
from operators.planning.optimise import Plan, perpendicular_plan, shadow_reduction_plan, volume_coverage_plan
from sonoflow.messages import (
    Image,
    PoseStamped,
    ProbeCommand,
    RigStatus,
    Tick,
    UsImageInfo,
    array_from_image,
    stamp_ns_of,
)
from sonoflow.operator import Context, Operator, Yields

REFUSALS = ("refused", "force_limit", "retract")
"""Robot safety events that abandon the pose being approached."""


def pose_of(matrix: F64) -> tuple[float, float, float]:
    """(x, y, tilt) of a transverse probe pose: tilt from the beam's lean towards +y."""
    beam = matrix[:3, 2]
    return float(matrix[0, 3]), float(matrix[1, 3]), math.degrees(math.atan2(beam[1], -beam[2]))


def _matrix_from_pose_msg(pose: Any) -> F64 | None:
    from simrig.ops.common import pose_from_msg

    p = pose_from_msg(pose)
    if not np.all(np.isfinite(p.position_m)):
        return None
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = p.rotation, p.position_m
    return m


class ShadowAwarePlanner(Operator):
    """First sweep, occlusion map from its confidence maps, shadow reduction pass; then it finishes."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        voi_lo_mm: tuple[float, float, float] = (-16.0, -20.0, -60.0)
        voi_hi_mm: tuple[float, float, float] = (16.0, 20.0, 0.0)
        voi_shape: tuple[int, int, int] = (8, 10, 6)
        first: Literal["perpendicular", "vc"] = "perpendicular"
        first_poses: int = Field(80, ge=1, description="poses of the perpendicular first sweep")
        y_step_mm: float = Field(4.0, gt=0)
        tilt_step_deg: float = Field(5.0, gt=0)
        tilt_max_deg: float = Field(35.0, ge=0, lt=80)
        max_second_poses: int | None = Field(None, ge=0, description="cap on the shadow pass (None: the optimiser's)")
        force_n: float = Field(5.0, gt=0, le=20)
        tolerance_mm: float = Field(2.0, gt=0)
        tolerance_deg: float = Field(3.0, gt=0)
        settle_s: float = Field(0.2, ge=0)
        pose_timeout_s: float = Field(4.0, gt=0)
        max_pose_age_s: float = Field(0.05, ge=0)
        threshold: float = Field(0.4, gt=0, lt=1)
        max_iter: int = Field(300, ge=1)
        c: tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 2.0, 500.0)
        hold_s: float = Field(0.3, ge=0)

    inputs = {"tick": Tick, "probe_pose": PoseStamped, "image_info": UsImageInfo, "confidence": Image,
              "status": RigStatus}
    outputs = {"command": ProbeCommand}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        lo, hi = cfg.voi_lo_mm, cfg.voi_hi_mm
        self.voi = Voi((lo[0] / 1e3, lo[1] / 1e3, lo[2] / 1e3), (hi[0] / 1e3, hi[1] / 1e3, hi[2] / 1e3),
                       tuple(cfg.voi_shape))  # PlanningError: a degenerate volume is refused at start
        self.model = ProbeModel()
        self.coef = Coefficients(*cfg.c)
        self.candidates = default_candidates(self.voi, self.model, y_step_m=cfg.y_step_mm / 1e3,
                                             tilt_deg=tilt_grid(cfg.tilt_step_deg, cfg.tilt_max_deg))
        self.coverage = coverage_matrix(self.candidates, self.voi, self.model)
        if cfg.first == "vc":
            first = volume_coverage_plan(self.candidates, self.coverage, coef=self.coef, max_iter=cfg.max_iter)
        else:
            first = perpendicular_plan(self.voi, cfg.first_poses)
        self.plans: list[Plan] = [first]
        self.voxels = VoxelConfidence(self.voi, cfg.threshold)
        self.skipped_poses: list[tuple[int, tuple[float, float, float], str]] = []
        self.skipped_frames: dict[str, int] = {}
        self.visited: list[tuple[int, tuple[float, float, float]]] = []
        self._index = 0
        self._started_ns: int | None = None
        self._reached_ns: int | None = None
        self._pose: tuple[int, F64] | None = None
        self._history: deque[tuple[int, F64]] = deque(maxlen=256)  # recent poses, for frames that come late
        self._info: Any = None
        self._done_ns: int | None = None
        self._refusal: str | None = None
        self._max_pose_age_ns = round(cfg.max_pose_age_s * 1e9)
        ctx.log.info("first sweep: %s, %d poses; %d candidates", first.method, len(first), len(self.candidates))

    # -- inputs ----------------------------------------------------------------------------------

    def _skip_frame(self, reason: str) -> None:
        self.skipped_frames[reason] = self.skipped_frames.get(reason, 0) + 1

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if port == "probe_pose":
            m = _matrix_from_pose_msg(msg.pose)
            self._pose = None if m is None else (stamp_ns, m)
            if self._pose is not None:
                self._history.append(self._pose)
            return
        if port == "image_info":
            self._info = msg
            return
        if port == "status":
            if msg.event in REFUSALS:
                self._refusal = f"robot {msg.event}: {msg.reason}"
            return
        if port == "confidence":
            self._add_frame(msg, stamp_ns)
            return
        yield from self._tick(stamp_ns, ctx)

    def _add_frame(self, msg: Any, stamp_ns: int) -> None:
        if self._done_ns is not None:
            return
        pose = self._pose_at(stamp_ns)
        if pose is None:
            self._skip_frame("no pose")
            return
        if self._info is None:
            self._skip_frame("no image_info")
            return
        conf = np.asarray(array_from_image(msg), dtype=np.float64)
        m = pose
        self.voxels.add(conf, m, float(self._info.axial_spacing_m), float(self._info.lateral_spacing_m), pose_of(m))

    def _pose_at(self, stamp_ns: int) -> F64 | None:
        """The newest pose stamped at or before ``stamp_ns`` and at most ``max_pose_age_s`` older
        (in a feedback loop the frames may arrive after newer poses)."""
        for pose_ns, m in reversed(self._history):
            if pose_ns <= stamp_ns:
                return m if stamp_ns - pose_ns <= self._max_pose_age_ns else None
        return None

    # -- the state machine -------------------------------------------------------------------------

    @property
    def current(self) -> Plan:
        return self.plans[-1]

    def _target(self) -> tuple[float, float, float]:
        x, y, t = self.current.poses.as_array()[self._index]
        return float(x), float(y), float(t)

    def _advance(self, stamp_ns: int, ctx: Context) -> None:
        self._index += 1
        self._started_ns, self._reached_ns = stamp_ns, None
        if self._index < len(self.current):
            return
        if len(self.plans) == 1:
            self.plans.append(self._plan_second(ctx))
            self._index = 0
            if len(self.current):
                return
        self._done_ns = stamp_ns

    def _plan_second(self, ctx: Context) -> Plan:
        cfg = ctx.config
        covered = self.voxels.covered()
        target = ~covered
        plan = shadow_reduction_plan(self.candidates, self.coverage, target, covered, self.voxels.occluding_poses(),
                                     coef=self.coef, max_iter=cfg.max_iter)
        if cfg.max_second_poses is not None and len(plan) > cfg.max_second_poses:
            plan = Plan(plan.poses.take(np.arange(cfg.max_second_poses)), plan.method, plan.optimised)
        ctx.log.info("first sweep: %d frames, %d of %d voxels covered, %d occluded, %d unseen; shadow pass: %d poses",
                     self.voxels.n_frames, int(covered.sum()), covered.size, int(self.voxels.occluded().sum()),
                     int((~self.voxels.seen()).sum()), len(plan))
        return plan

    def _reached(self, target: tuple[float, float, float], ctx: Context) -> bool:
        if self._pose is None:
            return False
        m = self._pose[1]
        goal = world_from_probe(*target)
        # The probe axis is force controlled (the target's axial component is ignored): only the
        # error across the commanded axis counts.
        beam = goal[:3, 2]
        err = m[:3, 3] - goal[:3, 3]
        dxy_mm = 1e3 * float(np.linalg.norm(err - (err @ beam) * beam))
        angle = math.degrees(math.acos(float(np.clip(m[:3, 2] @ goal[:3, 2], -1.0, 1.0))))
        return dxy_mm <= ctx.config.tolerance_mm and angle <= ctx.config.tolerance_deg

    def _tick(self, stamp_ns: int, ctx: Context) -> Yields:
        cfg = ctx.config
        if self._done_ns is not None:
            if stamp_ns - self._done_ns >= cfg.hold_s * 1e9:
                ctx.finish()
                return
        else:
            if self._started_ns is None:
                self._started_ns = stamp_ns
            target = self._target()
            if self._refusal is not None:
                self.skipped_poses.append((len(self.plans), target, self._refusal))
                ctx.log.warning("pose %s skipped: %s", target, self._refusal)
                self._refusal = None
                self._advance(stamp_ns, ctx)
            elif self._reached(target, ctx):
                self._reached_ns = stamp_ns if self._reached_ns is None else self._reached_ns
                if stamp_ns - self._reached_ns >= cfg.settle_s * 1e9:
                    self.visited.append((len(self.plans), target))
                    self._advance(stamp_ns, ctx)
            else:
                self._reached_ns = None
                if stamp_ns - self._started_ns > cfg.pose_timeout_s * 1e9:
                    reason = f"not reached within {cfg.pose_timeout_s:g} s"
                    self.skipped_poses.append((len(self.plans), target, reason))
                    ctx.log.warning("pose %s skipped: %s", target, reason)
                    self._advance(stamp_ns, ctx)
        if self._done_ns is None:
            yield "command", self._command(self._target(), stamp_ns, cfg.force_n)
        elif self._pose is not None:  # hold where the sweep ended
            yield "command", self._command(pose_of(self._pose[1]), stamp_ns, cfg.force_n)

    @staticmethod
    def _command(target: tuple[float, float, float], stamp_ns: int, force_n: float) -> Any:
        from simrig.controller import Pose
        from simrig.ops.common import pose_msg

        m = world_from_probe(*target)
        msg = pose_msg(Pose(m[:3, 3], m[:3, :3]), stamp_ns=stamp_ns)
        return ProbeCommand(header=msg.header, target=msg.pose, force_n=force_n)

    def on_stop(self, ctx: Context) -> None:
        ctx.log.info("visited %d poses (%s), skipped %d poses %s; frames used %d, skipped %s",
                     len(self.visited), " + ".join(str(len(p)) for p in self.plans), len(self.skipped_poses),
                     sorted({r for *_, r in self.skipped_poses}), self.voxels.n_frames, self.skipped_frames or "none")


__all__ = ["PlanningError", "Poses", "ShadowAwarePlanner", "pose_of"]
