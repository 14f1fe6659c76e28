"""The guidance state machine (seed ch. 6.2.3): sweep, count, return, servo, sagittal sweeps, retract.

Pure: it sees sim-time stamps, the probe's measured pose and force, each transverse frame's
classifier probability and lateral offset, and the count when it is ready; each tick it returns
the probe command.  The operator (``operators.guidance.planner``) only adapts messages to it.

Stages, in order: ``sweep`` (the transverse sweep from the sacrum, ``simrig.sweep``'s setpoints
as the sweep planner makes them) -> ``count`` (hold at the end until the level count is in) ->
``return`` (slide to the target's estimated position) -> ``servo`` (``operators.guidance.servo``)
-> per side, left then right: ``lift_<side>``, ``transit_<side>`` (turn to paramedian-sagittal
above the sweep's start), ``contact_<side>``, ``sagittal_<side>`` (2 N, 5 mm/s over the joint)
-> ``retract`` -> ``done``.  Any failure (a bad target, a target the count did not find, a move or
contact that does not come, a servo that does not converge) goes to ``retract`` with its reason,
then ``failed``: the probe is lifted off the skin under a pure pose command and held there.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from operators.guidance.servo import Servo, ServoConfig, ServoSample
from operators.guidance.targets import CountedLevels, Target, TargetError, locate, parse_target
from simrig.controller import matrix_to_quat, quat_to_matrix
from simrig.sweep import SweepConfig, on_skin_chord, sweep_setpoint
from simrig.tissue_contact import TRANSVERSE_QUAT_XYZW

SAGITTAL_ROTATION = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""patient_from_probe of a paramedian-sagittal view (as ``simrig.ops.sweep_planner``)."""
ARRAY_LENGTH_M = 0.038
SIDES: tuple[str, ...] = ("left", "right")
SIDE_SIGN = {"left": -1.0, "right": 1.0}


@dataclass(frozen=True)
class Command:
    position_m: np.ndarray
    quat_xyzw: np.ndarray
    force_n: float


@dataclass(frozen=True)
class GuidanceSettings:
    target: str
    sweep: SweepConfig
    sweep_hold_ns: int = 500_000_000
    count_wait_ns: int = 150_000_000
    """After the sweep's end the count waits this long: the feedback (pose, force, frames) reaches
    the planner lagged, and the count needs all of the sweep."""
    servo: ServoConfig = field(default_factory=ServoConfig)
    servo_force_n: float = 5.0
    move_tolerance_m: float = 0.002
    angle_tolerance_rad: float = math.radians(3.0)
    move_time_limit_ns: int = 10_000_000_000
    contact_time_limit_ns: int = 5_000_000_000
    lift_m: float = 0.010
    descend_above_m: float = 0.003
    settle_ns: int = 200_000_000
    """A pose move is done when the probe has stayed within tolerance this long: stopping, not passing
    through (a probe still falling when the force takes over hits the skin, bounces and loses contact)."""
    contact_ramp_ns: int = 500_000_000
    contact_hold_ns: int = 200_000_000
    retract_time_limit_ns: int = 5_000_000_000
    retract_m: float = 0.030
    end_hold_ns: int = 500_000_000
    sagittal_force_n: float = 2.0
    sagittal_speed_mps: float = 0.005
    sagittal_length_m: float = 0.050
    joint_offset_y_m: float = -0.010
    """The joint's mean offset along the spine from its upper vertebra's spinous tip (the facet
    dataset's no-image prior, ``operators.facets.dataset.reference_table``)."""
    joint_x_m: float = 0.015
    """The joint's mean distance from the midline (same table): where the sagittal plane goes."""


@dataclass
class _Move:
    goal_m: np.ndarray
    quat_xyzw: np.ndarray
    force_n: float
    start_ns: int
    within_since_ns: int | None = None


@dataclass
class StageLog:
    stage: str
    start_ns: int
    end_ns: int | None = None


@dataclass
class GuidanceCore:
    """The state machine; ``skin_z`` maps (x, y) to the skin's height (the patient's surface)."""

    cfg: GuidanceSettings
    surface: Any
    stage: str = "sweep"
    reason: str = ""
    failed_stage: str = ""
    target: Target | None = None
    stages: list[StageLog] = field(default_factory=list)
    count: CountedLevels | None = None
    count_reason: str = ""
    target_point_m: np.ndarray | None = None
    servo: Servo | None = None
    sagittal: list[dict[str, Any]] = field(default_factory=list)
    _poses: deque[tuple[int, np.ndarray, np.ndarray]] = field(default_factory=lambda: deque(maxlen=64))
    _force_n: float = 0.0
    _sweep_t0_ns: int | None = None
    _sweep_done_ns: int | None = None
    _sweep_end_ns: int | None = None
    _move: _Move | None = None
    _side_index: int = 0
    _sag_cfg: SweepConfig | None = None
    _sag_t0_ns: int | None = None
    _last: Command | None = None
    _end_ns: int | None = None
    _blind_retract: bool = False
    _contact_since_ns: int | None = None
    rig_events: list[dict[str, Any]] = field(default_factory=list)
    finished: bool = False
    retract_note: str = ""

    def __post_init__(self) -> None:
        try:
            self.target = parse_target(self.cfg.target)
        except TargetError as exc:
            self._fail(0, str(exc), stage="target")
            self.stages.append(StageLog("retract", 0))
            return
        self.stages.append(StageLog("sweep", 0))

    # --- observations ------------------------------------------------------------------------
    def observe_pose(self, stamp_ns: int, position_m: np.ndarray, rotation: np.ndarray) -> None:
        self._poses.append((stamp_ns, np.asarray(position_m, dtype=np.float64), np.asarray(rotation)))

    def observe_rig(self, stamp_ns: int, mode: str, event: str, reason: str) -> None:
        """The robot's safety events: a hold of its own (contact lost) ends the guidance, it will not
        move again until reset."""
        if event in ("mode", "contact_lost", "refused", "force_limit", "stale_command", "stale_force") \
                and len(self.rig_events) < 50:
            self.rig_events.append({"t_s": stamp_ns / 1e9, "mode": mode, "event": event, "reason": reason})
        if mode in ("hold", "retract") and event == "mode" and not self.reason and not self.finished:
            self._fail(stamp_ns, f"the robot went to {mode} by its own safety rule ({reason or 'no reason given'})")

    def observe_force(self, force_n: float) -> None:
        self._force_n = float(force_n)

    def pose_at(self, stamp_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The newest measured pose stamped at or before ``stamp_ns`` (what the frame was rendered from)."""
        best = None
        for s, p, r in self._poses:
            if s <= stamp_ns:
                best = (p, r)
            else:
                break
        return best

    def observe_frame(self, stamp_ns: int, probability: float, lateral_probe_m: float | None) -> None:
        """One transverse frame: the classifier's P(vertebra), the process's offset along the array."""
        if self.stage != "servo" or self.servo is None or not math.isfinite(probability):
            return
        pose = self.pose_at(stamp_ns)
        if pose is None:
            return
        position, rotation = pose
        lateral = None if lateral_probe_m is None else float(rotation[0, 0] * lateral_probe_m)
        self.servo.add(stamp_ns, ServoSample(float(position[1]), float(probability), lateral, self._force_n))

    @property
    def needs_count(self) -> bool:
        return self.stage == "count" and self.count is None and not self.count_reason

    def count_ready_at_ns(self) -> int | None:
        return None if self._sweep_end_ns is None else self._sweep_end_ns + self.cfg.count_wait_ns

    @property
    def sweep_end_ns(self) -> int | None:
        """The last stamp of the transverse sweep (its end and hold): the count reads up to it."""
        return self._sweep_end_ns

    def set_count(self, now_ns: int, count: CountedLevels | None, reason: str = "") -> None:
        """The level count (None with the reason when there is none); locates the target."""
        assert self.target is not None
        self.count = count
        if count is None:
            self.count_reason = reason or "no level estimate"
            self._fail(now_ns, f"level count: {self.count_reason}")
            return
        try:
            self.target_point_m = locate(self.target, count)
        except TargetError as exc:
            self.count_reason = str(exc)
            self._fail(now_ns, str(exc))
            return
        x, y = float(self.target_point_m[0]), float(self.target_point_m[1])
        self._start_move(now_ns, "return", np.array([x, y, self._skin_z(x, y)]),
                         np.asarray(TRANSVERSE_QUAT_XYZW, dtype=np.float64), self.cfg.servo_force_n)

    # --- the tick ----------------------------------------------------------------------------
    def step(self, now_ns: int) -> Command | None:
        """The command for this tick; None once the guidance has ended (the operator finishes)."""
        if self.finished:
            return None
        handler = getattr(self, f"_tick_{self.stage.split('_')[0]}")
        command: Command | None = handler(now_ns)
        if command is not None:
            self._last = command
        return command

    def _tick_sweep(self, now_ns: int) -> Command:
        if self._sweep_t0_ns is None:
            self._sweep_t0_ns = now_ns
        point = sweep_setpoint(now_ns - self._sweep_t0_ns, self.cfg.sweep, self.surface)
        if point.phase == "done":
            if self._sweep_done_ns is None:
                self._sweep_done_ns = now_ns
            if now_ns - self._sweep_done_ns >= self.cfg.sweep_hold_ns:
                self._sweep_end_ns = now_ns
                self._enter(now_ns, "count")
        return Command(point.position_patient_m, np.asarray(point.quat_patient_xyzw), point.force_n)

    def _tick_count(self, now_ns: int) -> Command:
        assert self._last is not None
        return self._last  # hold the sweep's end until the count is in (set_count moves on)

    def _tick_return(self, now_ns: int) -> Command:
        command = self._moving(now_ns)
        if self.stage == "return" and self._reached(force_controlled=True):
            assert self.target_point_m is not None
            self._enter(now_ns, "servo")
            self.servo = Servo(self.cfg.servo, self.target.kind if self.target else "gap",
                               float(self.target_point_m[0]), float(self.target_point_m[1]), now_ns)
        return command

    def _tick_servo(self, now_ns: int) -> Command:
        assert self.servo is not None
        x, y = self.servo.setpoint(now_ns)
        outcome = self.servo.outcome
        command = Command(np.array([x, y, self._skin_z(x, y)]), np.asarray(TRANSVERSE_QUAT_XYZW, dtype=np.float64),
                          self.cfg.servo_force_n)
        if outcome == "converged":
            self._next_side(now_ns)
        elif outcome is not None:
            lateral, along = self.servo.last_errors
            self._fail(now_ns, f"servo ended by its {outcome.replace('_', ' ')} without converging "
                               f"(last errors: along {_mm(along)}, lateral {_mm(lateral)}; tolerances "
                               f"{self.cfg.servo.along_tol_m * 1e3:g} / {self.cfg.servo.lateral_tol_m * 1e3:g} mm)")
        return command

    def _tick_lift(self, now_ns: int) -> Command:
        command = self._moving(now_ns)
        if self.stage.startswith("lift") and self._reached(force_controlled=False):
            side = SIDES[self._side_index]
            x0, y0 = self._sag_cfg.start_patient_xy_m if self._sag_cfg else (0.0, 0.0)
            quat = on_skin_chord(self.surface, x0, y0, matrix_to_quat(SAGITTAL_ROTATION), ARRAY_LENGTH_M)
            self._start_move(now_ns, f"transit_{side}", np.array([x0, y0, self._skin_z(x0, y0) + self.cfg.lift_m]),
                             quat, 0.0)
        return command

    def _tick_transit(self, now_ns: int) -> Command:
        command = self._moving(now_ns)
        if self.stage.startswith("transit") and self._reached(force_controlled=False):
            side = SIDES[self._side_index]
            assert self._sag_cfg is not None
            first = sweep_setpoint(0, self._sag_cfg, self.surface)
            cfg_above = self.cfg.descend_above_m
            self._start_move(now_ns, f"descend_{side}", first.position_patient_m + np.array([0.0, 0.0, cfg_above]),
                             first.quat_patient_xyzw, 0.0)
        return command

    def _tick_descend(self, now_ns: int) -> Command:
        """Down to a millimetre above the skin under pose control: a force-controlled fall from the
        transit height hits the skin fast enough to bounce off it, which the rig latches as lost contact."""
        command = self._moving(now_ns)
        if self.stage.startswith("descend") and self._reached(force_controlled=False):
            assert self._move is not None
            self._start_move(now_ns, f"contact_{SIDES[self._side_index]}", self._move.goal_m, self._move.quat_xyzw,
                             self.cfg.sagittal_force_n)
            self._contact_since_ns = None
        return command

    def _tick_contact(self, now_ns: int) -> Command:
        """Force ramped up over ``contact_ramp_ns``; the sweep starts once it has held 70 % of the
        setpoint for ``contact_hold_ns``."""
        command = self._moving(now_ns)
        if not self.stage.startswith("contact"):
            return command
        assert self._move is not None
        ramp = min(1.0, (now_ns - self._move.start_ns) / max(1, self.cfg.contact_ramp_ns))
        if self._force_n >= 0.7 * self.cfg.sagittal_force_n:
            self._contact_since_ns = now_ns if self._contact_since_ns is None else self._contact_since_ns
        else:
            self._contact_since_ns = None
        held_ns = None if self._contact_since_ns is None else now_ns - self._contact_since_ns
        if ramp >= 1.0 and held_ns is not None and held_ns >= self.cfg.contact_hold_ns:
            self._enter(now_ns, f"sagittal_{SIDES[self._side_index]}")
            self._sag_t0_ns = now_ns
        return Command(command.position_m, command.quat_xyzw, command.force_n * ramp)

    def _tick_sagittal(self, now_ns: int) -> Command:
        assert self._sag_cfg is not None and self._sag_t0_ns is not None
        point = sweep_setpoint(now_ns - self._sag_t0_ns, self._sag_cfg, self.surface)
        command = Command(point.position_patient_m, np.asarray(point.quat_patient_xyzw), point.force_n)
        if point.phase == "done":
            self.sagittal[-1]["end_ns"] = now_ns
            self._side_index += 1
            self._next_side(now_ns)
        return command

    def _tick_retract(self, now_ns: int) -> Command:
        if self._move is not None and self._blind_retract and self._poses:
            self._blind_retract = False  # failed before any pose came: lift from where the probe is
            here = self._poses[-1][1]
            self._move.goal_m = np.array([here[0], here[1], self._skin_z(here[0], here[1]) + self.cfg.retract_m])
            self._move.quat_xyzw = self._last_quat()
        command = self._moving(now_ns)
        assert self._move is not None
        if self._end_ns is None and self._reached(force_controlled=False):
            self._end_ns = now_ns
        elif self._end_ns is None and now_ns - self._move.start_ns >= self.cfg.retract_time_limit_ns:
            self._end_ns = now_ns  # the robot cannot (it holds on its own safety rule): end holding
            missed_mm = self._distance_m(self._move) * 1e3
            self.retract_note = (f"the probe did not reach the retract pose within "
                                 f"{self.cfg.retract_time_limit_ns / 1e9:g} s ({missed_mm:.1f} mm from it); the "
                                 "robot holds where it is")
        if self._end_ns is not None and now_ns - self._end_ns >= self.cfg.end_hold_ns:
            self._enter(now_ns, "failed" if self.reason else "done")
            self.finished = True
        return command

    def _tick_done(self, now_ns: int) -> None:
        return None

    _tick_failed = _tick_done

    # --- helpers -----------------------------------------------------------------------------
    def _next_side(self, now_ns: int) -> None:
        """Lift and go to the next side's sagittal sweep, or retract when both are done."""
        if self._side_index >= len(SIDES):
            self._retract(now_ns)
            return
        side = SIDES[self._side_index]
        assert self.servo is not None and self.target is not None and self.target_point_m is not None
        cfg = self.cfg
        shift_y = self.servo.base_y_m - float(self.target_point_m[1])
        upper_y = self.count.point_of(self.target.upper)[1] if self.count else float(self.target_point_m[1])
        centre_y = float(upper_y) + shift_y + cfg.joint_offset_y_m
        plane_x = self.servo.base_x_m + SIDE_SIGN[side] * cfg.joint_x_m
        self._sag_cfg = SweepConfig(
            speed_mps=cfg.sagittal_speed_mps, length_m=cfg.sagittal_length_m, force_n=cfg.sagittal_force_n,
            start_patient_xy_m=(plane_x, centre_y - 0.5 * cfg.sagittal_length_m), force_ramp_s=0.0, settle_s=0.3,
            quat_patient_xyzw=tuple(matrix_to_quat(SAGITTAL_ROTATION)), skin_chord_m=ARRAY_LENGTH_M)
        self.sagittal.append({"side": side, "joint": self.target.joint, "centre_y_m": centre_y, "plane_x_m": plane_x,
                              "expected_joint_m": [plane_x, centre_y, self._skin_z(plane_x, centre_y)],
                              "start_ns": None, "end_ns": None})
        here = self._here()
        self._start_move(now_ns, f"lift_{side}", np.array([here[0], here[1], self._skin_z(here[0], here[1])
                                                           + cfg.lift_m]), self._last_quat(), 0.0)

    def _enter(self, now_ns: int, stage: str) -> None:
        if self.stages:
            self.stages[-1].end_ns = now_ns
        self.stages.append(StageLog(stage, now_ns))
        self.stage = stage
        if stage.startswith("sagittal"):
            self.sagittal[-1]["start_ns"] = now_ns

    def _start_move(self, now_ns: int, stage: str, goal_m: np.ndarray, quat: Any, force_n: float) -> None:
        self._move = _Move(np.asarray(goal_m, dtype=np.float64), np.asarray(quat, dtype=np.float64), force_n, now_ns)
        self._enter(now_ns, stage)

    def _moving(self, now_ns: int) -> Command:
        assert self._move is not None
        move = self._move
        limit = self.cfg.contact_time_limit_ns if self.stage.startswith("contact") else self.cfg.move_time_limit_ns
        if now_ns - move.start_ns >= limit and self.stage != "retract":
            what = "no contact" if self.stage.startswith("contact") else "the probe did not reach its goal"
            self._fail(now_ns, f"{self.stage}: {what} within {limit / 1e9:g} s (force {self._force_n:.2f} N, "
                               f"{self._distance_m(move) * 1e3:.1f} mm from the goal)")
        return Command(move.goal_m, move.quat_xyzw, move.force_n)

    def _distance_m(self, move: _Move, *, xy_only: bool = False) -> float:
        if not self._poses:
            return math.inf
        delta = self._poses[-1][1] - move.goal_m
        return float(np.linalg.norm(delta[:2] if xy_only else delta))

    def _reached(self, *, force_controlled: bool) -> bool:
        """Within tolerance of the move's goal (xy only under force control), for ``settle_ns``."""
        move = self._move
        if move is None or not self._poses:
            return False
        stamp_ns, _, rotation = self._poses[-1]
        goal = quat_to_matrix(move.quat_xyzw)
        cos = (np.trace(goal.T @ rotation) - 1.0) / 2.0
        within = (self._distance_m(move, xy_only=force_controlled) <= self.cfg.move_tolerance_m
                  and math.acos(max(-1.0, min(1.0, cos))) <= self.cfg.angle_tolerance_rad)
        if not within or move.within_since_ns is None:
            move.within_since_ns = stamp_ns if within else None
            return within and self.cfg.settle_ns <= 0
        return stamp_ns - move.within_since_ns >= self.cfg.settle_ns

    def _here(self) -> np.ndarray:
        if self._poses:
            return self._poses[-1][1]
        if self._last is not None:
            return self._last.position_m
        x, y = self.cfg.sweep.start_patient_xy_m
        return np.array([x, y, self._skin_z(x, y)])

    def _last_quat(self) -> np.ndarray:
        if self._poses:
            return np.asarray(matrix_to_quat(self._poses[-1][2]), dtype=np.float64)
        return np.asarray(self.cfg.sweep.quat_patient_xyzw, dtype=np.float64)

    def _skin_z(self, x: float, y: float) -> float:
        return float(np.asarray(self.surface.skin_z_m(np.array([x]), np.array([y])), dtype=np.float64)[0])

    def _fail(self, now_ns: int, reason: str, *, stage: str | None = None) -> None:
        if self.reason:
            return
        self.reason = reason
        self.failed_stage = stage or self.stage
        self._retract(now_ns)

    def _retract(self, now_ns: int) -> None:
        """Off the skin under a pure pose command, along the patient's z (out of the back)."""
        here = self._here()
        goal = np.array([here[0], here[1], self._skin_z(here[0], here[1]) + self.cfg.retract_m])
        self._end_ns = None
        self._blind_retract = not self._poses
        if self.stages:
            self._start_move(now_ns, "retract", goal, self._last_quat(), 0.0)
        else:
            self._move = _Move(goal, self._last_quat(), 0.0, now_ns)
            self.stage = "retract"

    # --- report ------------------------------------------------------------------------------
    def report(self) -> dict[str, Any]:
        servo: dict[str, Any] = {"outcome": "not_run"}
        if self.servo is not None:
            lateral, along = self.servo.last_errors
            end = next((s.end_ns for s in self.stages if s.stage == "servo"), None)
            servo = {
                "outcome": self.servo.outcome or "interrupted", "updates": len(self.servo.updates),
                "along_error_mm": None if along is None else round(along * 1e3, 3),
                "lateral_error_mm": None if lateral is None else round(lateral * 1e3, 3),
                "start_s": self.servo.start_ns / 1e9, "end_s": None if end is None else end / 1e9,
                "final_base_m": [self.servo.base_x_m, self.servo.base_y_m],
                "history": [{"t_s": u.stamp_ns / 1e9, "along_mm": _round_mm(u.along_m),
                             "lateral_mm": _round_mm(u.lateral_m), "step_mm": [round(v * 1e3, 3) for v in u.step_m],
                             "frames": u.frames, "over_force": u.over_force} for u in self.servo.updates],
            }
        return {
            "target": self.target.name if self.target else self.cfg.target,
            "target_kind": self.target.kind if self.target else None,
            "joint": self.target.joint if self.target else None,
            "outcome": "failed" if self.reason else ("done" if self.finished else "interrupted"),
            "reason": self.reason, "failed_stage": self.failed_stage,
            "stages": [{"stage": s.stage, "start_s": s.start_ns / 1e9,
                        "end_s": None if s.end_ns is None else s.end_ns / 1e9} for s in self.stages],
            "count_reason": self.count_reason, "retract_note": self.retract_note, "rig_events": self.rig_events,
            "target_estimate_m": None if self.target_point_m is None else [float(v) for v in self.target_point_m],
            "servo": servo,
            "sagittal": [dict(s) for s in self.sagittal],
        }


def _mm(v: float | None) -> str:
    return "unknown" if v is None else f"{v * 1e3:+.1f} mm"


def _round_mm(v: float | None) -> float | None:
    return None if v is None else round(v * 1e3, 3)


def with_target(cfg: GuidanceSettings, target: str) -> GuidanceSettings:
    return replace(cfg, target=target)
