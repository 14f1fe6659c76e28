"""The simulated robot as an operator: iiwa + FT sensor + patient skin, stepped on its tick stamps.

Sim time is the tick stamp: on each tick the physics advances to it and the robot publishes the
simulation clock, joint states, the probe pose in the patient frame, the wrench in the probe frame
and its safety status.
Commands are merged in stamp order with the ticks, so a run is a function of the flow and seed.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from simrig.ops.common import PROBE_FRAME, SubjectConfig, ground_truth_msg, pose_from_msg, pose_msg
from simrig.safety import ProbeCommand as Command
from simrig.safety import SafetyConfig
from simrig.sweep import planned_span_m
from simrig.tissue_contact import GriddedTissue
from sonoflow.messages import (
    Clock,
    GroundTruth,
    JointState,
    PoseStamped,
    ProbeCommand,
    RigStatus,
    Tick,
    Vector3,
    Wrench,
    WrenchStamped,
    header,
    stamp_ns_of,
    time_from_ns,
)
from sonoflow.operator import Context, Operator, Yields

#: Contact grids by patient (``SubjectConfig.build`` returns one object per subject and seed): a
#: process that sets up the robot again, as tests through the harness do, marches the bone once.
_GRIDS: dict[int, tuple[Any, GriddedTissue]] = {}


def contact_grid(patient: Any) -> GriddedTissue:
    """``GriddedTissue.from_surface(patient)``, computed once per patient object (read-only arrays)."""
    hit = _GRIDS.get(id(patient))
    if hit is None or hit[0] is not patient:  # the patient is kept alive, so its id is not reused
        grid = GriddedTissue.from_surface(patient)
        for array in (grid.skin_grid_m, grid.bone_grid_m, grid.thickness_grid_m):
            array.flags.writeable = False
        hit = _GRIDS[id(patient)] = (patient, grid)
    return hit[1]


JOINT_NAMES = [f"iiwa_joint_{i + 1}" for i in range(7)]


def start_xy_m(start_xy_mm: tuple[float, float] | Literal["subject"] | None, patient: Any) -> tuple[float, float]:
    """The probe's start (patient x, y in m) from ``RobotRig.Config.start_xy_mm``: started on S1 while the
    planner starts elsewhere, the robot moves there during the force ramp and the recorded sweep begins
    on S1 whatever the planned start (docs/levels.md)."""
    if start_xy_mm is None:
        return 0.0, 0.0
    if start_xy_mm == "subject":
        return 0.0, planned_span_m(patient, None, None)[0]
    x_mm, y_mm = start_xy_mm
    return x_mm / 1000, y_mm / 1000


class RobotRig(Operator):
    """KUKA LBR iiwa under hybrid force/impedance control on a simulated lumbar patient."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        subject: SubjectConfig = SubjectConfig()
        physics_hz: int = Field(1000, gt=0)
        max_force_n: float = Field(20.0, gt=0, le=40)
        max_speed_mps: float = Field(0.05, gt=0, le=0.25)
        stale_after_ms: float = Field(
            80.0, gt=0, description="hold when the newest command or force is older: with 100 Hz ticks the hold "
                                    "comes at most one tick later, so inputs that stop are held on within 90 ms")
        retract_after_ms: float = Field(1000.0, ge=0)
        force_sensor: Literal["ideal", "iiwa_torque", "ati_gamma", "ati_mini45"] = Field(
            "ati_gamma", description="the seed's rig has a SCHUNK FTD-Gamma (ATI Gamma) at the flange; iiwa_torque: "
                                     "the robot's joint-torque estimate instead (simrig.ft_sensor)")
        tissue: Literal["ideal", "realistic"] = Field(
            "realistic", description="realistic: stick-slip gel friction, viscoelastic tissue, stiffness varying "
                                     "along the spine (simrig.tissue_models); ideal: the bare elastic layer")
        breathing: bool = Field(False, description="respiratory motion of the back (the seed scans in breath-hold)")
        breathing_hz: float = Field(0.25, gt=0, le=1)
        breathing_amplitude_mm: float = Field(1.5, ge=0, le=10)
        start_xy_mm: tuple[float, float] | Literal["subject"] | None = Field(
            None, description="where the probe is placed before the first command (patient x, y mm, y from the "
                              "S1 tubercle), as a hand places it at the sweep's start; subject: the subject's drawn "
                              "sweep start (0, offset), where SweepPlanner starts a sweep that follows the subject "
                              "(no length, no offset); None: on S1, the rig's rest")

    inputs = {"command": ProbeCommand, "tick": Tick}
    outputs = {
        "joint_states": JointState,
        "probe_pose": PoseStamped,
        "wrench": WrenchStamped,
        "status": RigStatus,
        "ground_truth": GroundTruth,
        "clock": Clock,
    }

    _last_refusal = ""
    """The last refused command's reason (a class default, so subclasses' own setup need not set it)."""

    def setup(self, ctx: Context) -> None:
        from dataclasses import replace

        from simrig.ft_sensor import ForceSensorSpec
        from simrig.robot import RigConfig, RobotSim  # pybullet prints on import: only where it runs
        from simrig.tissue_models import Breathing, TissueRealism

        cfg = ctx.config
        self.patient = cfg.subject.build(ctx.seed)
        safety = SafetyConfig(
            max_force_n=cfg.max_force_n,
            max_speed_mps=cfg.max_speed_mps,
            stale_after_ns=round(cfg.stale_after_ms * 1e6),
            retract_after_ns=round(cfg.retract_after_ms * 1e6),
        )
        tissue = TissueRealism() if cfg.tissue == "realistic" else TissueRealism.off()
        tissue = replace(tissue, breathing=Breathing(cfg.breathing, cfg.breathing_hz, cfg.breathing_amplitude_mm / 1e3))
        # One draw from the operator's generator seeds the sensor noise and the tissue fields.
        noise_seed = int(ctx.rng.integers(0, 2**63))
        rig = RigConfig(physics_hz=cfg.physics_hz, safety=safety, force_sensor=ForceSensorSpec.named(cfg.force_sensor),
                        tissue=tissue, noise_seed=noise_seed,
                        start_patient_xy_m=start_xy_m(cfg.start_xy_mm, self.patient))
        self.sim = RobotSim(rig, contact_grid(self.patient))
        self._published_truth = False
        self._mode = ""
        self._origin_ns: int | None = None

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if self._origin_ns is None:  # a wall-clock flow stamps in ns since the epoch; physics counts from 0
            self._origin_ns = stamp_ns - stamp_ns % self.sim.step_ns
        sim_ns = stamp_ns - self._origin_ns
        if port == "command":
            target = pose_from_msg(msg.target)
            # The position as sent, so a refusal names the coordinate that was bad (pose_from_msg
            # blanks the whole pose); a bad quaternion comes back NaN and is named as such.
            p = msg.target.position
            sent_m = np.array([p.x, p.y, p.z], dtype=np.float64)
            # A refusal comes back as a safety event, published on the status key with the next tick.
            refusal = self.sim.submit_command(Command.make(sim_ns, sent_m, target.quat_xyzw, msg.force_n))
            if refusal is not None:
                self._last_refusal = f"{refusal.code}: {refusal.reason}"
            return
        steps = (sim_ns - self.sim.sim_time_ns) // self.sim.step_ns
        if steps > 0:
            self.sim.step(steps)
        # The events of the steps just taken, stamped when they happened, go out before this tick's
        # outputs: every output is stamped in order (a lagged feedback input relies on it).
        for event in self.sim.pop_events():
            yield "status", self._status(event.stamp_ns + stamp_ns - sim_ns, event=event.kind, reason=event.detail)
        if not self._published_truth:
            self._published_truth = True
            yield "ground_truth", ground_truth_msg(self.patient, stamp_ns=stamp_ns)
        yield "clock", Clock(clock=time_from_ns(self.sim.sim_time_ns))
        joints = self.sim.joint_state()
        yield "joint_states", JointState(
            header=header(stamp_ns, "iiwa_base"), name=JOINT_NAMES,
            position=joints.positions_rad, velocity=joints.velocities_rad_s, effort=joints.torques_nm,
        )
        # Relative to the (breathing) anatomy, the frame the emulator renders the patient in.
        yield "probe_pose", pose_msg(self.sim.anatomy_from_probe(), stamp_ns=stamp_ns)
        wrench = self.sim.probe_wrench()
        f, t = wrench.force_n, wrench.torque_nm
        yield "wrench", WrenchStamped(
            header=header(stamp_ns, PROBE_FRAME),
            wrench=Wrench(force=Vector3(x=float(f[0]), y=float(f[1]), z=float(f[2])),
                          torque=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2]))),
        )
        if self.sim.safety_mode != self._mode:
            self._mode = str(self.sim.safety_mode)
            decision = self.sim.last_decision
            reason = (decision.hold_reason or "") if decision else ""
            yield "status", self._status(stamp_ns, event="mode", reason=reason)

    def _status(self, stamp_ns: int, *, event: str, reason: str) -> Any:
        decision = self.sim.last_decision
        return RigStatus(
            header=header(stamp_ns, PROBE_FRAME), mode=str(self.sim.safety_mode),
            in_contact=bool(decision.in_contact) if decision else False, event=event, reason=reason,
        )

    def status_fields(self) -> dict[str, Any]:
        """Refused commands per reason and the last refusal, for the status block and the recording
        (the events themselves go out on the status key; these say how many there were)."""
        return {"refused": self.sim.refusal_counts, "last_refusal": self._last_refusal}

    def on_stop(self, ctx: Context) -> None:
        self.sim.close()
