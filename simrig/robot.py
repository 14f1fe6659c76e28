"""Simulated rig, robot side: a KUKA LBR iiwa with a force-torque sensor and a probe, in PyBullet.

One :class:`RobotSim` owns one headless PyBullet client (``DIRECT``, never the GUI) and advances
in whole physics steps, so everything it reports is a function of the config, the patient and
the commands it was given: no wall clock, no randomness, no state shared with other instances.
Per physics step it computes the skin contact in Python (:mod:`simrig.tissue_contact`) and
applies it to the probe link; per control tick it reads the flange force-torque sensor, asks
the :class:`~simrig.safety.SafetySupervisor` what to do and turns that into joint torques with
the hybrid force/impedance controller (:mod:`simrig.controller`).

PyBullet facts this relies on (facts.md): the default velocity motors must be disabled for
torque control; ``calculateInverseDynamics`` ignores joint and link damping, so all damping is
zeroed; ``calculateJacobian`` takes its point relative to the link's centre of mass; the joint
force-torque sensor reports, in the child link frame and about the child's centre of mass, the
wrench the parent applies to the child, including the probe's weight.  The process-global
``contactBreakingThreshold`` is never touched, and the probe has no collision shape, so
PyBullet's own (chattering) contact never acts on it.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb
import pybullet_data
from numpy.typing import ArrayLike, NDArray

from simrig import contact_kernels
from simrig.controller import (
    ControllerConfig,
    ControlOutput,
    ControlReference,
    HybridForceImpedanceController,
    Pose,
    RobotState,
    quat_to_matrix,
)
from simrig.ft_sensor import ForceSensor, ForceSensorSpec
from simrig.safety import (
    ProbeCommand,
    Refusal,
    SafetyConfig,
    SafetyDecision,
    SafetyEvent,
    SafetyMode,
    SafetySupervisor,
)
from simrig.tissue_contact import (
    NO_CONTACT,
    TRANSVERSE_QUAT_XYZW,
    ContactConfig,
    ContactResult,
    GriddedTissue,
    TissueSurface,
    face_samples_probe_m,
    tissue_contact,
)
from simrig.tissue_models import TissueRealism, TissueState

FloatArray = NDArray[np.float64]

NS_PER_S = 1_000_000_000
ARM_JOINTS = 7
PROBE_LINK = 7  # the fixed joint link_7 -> probe carries the force-torque sensor


@dataclass(frozen=True)
class ProbeConfig:
    """Holder plus L8-3 probe as one rigid body bolted to the flange (behind the sensor)."""

    mass_kg: float = 0.40
    com_from_flange_m: tuple[float, float, float] = (0.0, 0.0, 0.06)
    inertia_kg_m2: tuple[float, float, float] = (1.2e-3, 1.2e-3, 2.0e-4)
    tip_from_flange_m: float = 0.17
    flange_from_link7_m: float = 0.045  # iiwa 7 R800 media flange


@dataclass(frozen=True)
class RigConfig:
    """Everything that defines one simulated rig; equal configs give identical runs.

    The patient frame sits on a table in front of the robot at ``world_from_patient_*``; its
    axes are aligned with the world (patient prone: z up out of the back, y cranial).

    ``force_sensor`` and ``tissue`` default to the ideal sensor and the bare elastic layer, the
    controller's test bench; :meth:`realistic` gives a real back measured by a real sensor.
    ``noise_seed`` seeds every random draw of both (sensor noise and drifts, tissue fields), so a
    config still defines its run bit for bit.
    """

    physics_hz: int = 1000
    ft_sensor_hz: int = 1000
    gravity_mps2: float = 9.81
    probe: ProbeConfig = field(default_factory=ProbeConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    world_from_patient_position_m: tuple[float, float, float] = (0.55, -0.10, 0.20)
    world_from_patient_quat_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    start_patient_xy_m: tuple[float, float] = (0.0, 0.0)  # the sacrum
    start_clearance_m: float = 0.001  # tip height above the skin at start
    start_quat_patient_xyzw: tuple[float, float, float, float] = TRANSVERSE_QUAT_XYZW
    ik_seed_joint_positions_rad: tuple[float, ...] = (0.0, 0.6, 0.0, -1.3, 0.0, 1.2, 0.0)
    force_sensor: ForceSensorSpec = field(default_factory=ForceSensorSpec.ideal)
    tissue: TissueRealism = field(default_factory=TissueRealism.off)
    noise_seed: int = 0

    @staticmethod
    def realistic(sensor: str = "ati_gamma", *, noise_seed: int = 0, breathing: bool = False,
                  **overrides: object) -> RigConfig:
        """The seed's rig on a real back: a wrist F/T sensor (``sensor``: a
        :data:`simrig.ft_sensor.SENSOR_MODELS` name) and every tissue disturbance, breathing
        only when asked (the seed scans in breath-hold)."""
        from dataclasses import replace

        from simrig.tissue_models import Breathing

        tissue = replace(TissueRealism(), breathing=Breathing(enabled=breathing))
        return RigConfig(force_sensor=ForceSensorSpec.named(sensor), tissue=tissue, noise_seed=noise_seed,
                         **overrides)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        check_rates(self.physics_hz, self.controller.control_hz, self.ft_sensor_hz)
        if self.controller.max_push_force_n > self.safety.max_force_n:
            raise ValueError("controller max_push_force_n exceeds the safety max_force_n")

    @property
    def world_from_patient(self) -> Pose:
        return Pose.from_quat(self.world_from_patient_position_m, self.world_from_patient_quat_xyzw)


def check_rates(physics_hz: int, control_hz: int, ft_sensor_hz: int) -> None:
    """Rates must divide evenly so every tick falls on a physics step and stamps are exact ns."""
    if physics_hz <= 0 or control_hz <= 0 or ft_sensor_hz <= 0:
        raise ValueError("rates must be positive")
    if NS_PER_S % physics_hz:
        raise ValueError(f"physics_hz {physics_hz} does not divide 1e9 ns")
    for name, rate in (("control_hz", control_hz), ("ft_sensor_hz", ft_sensor_hz)):
        if physics_hz % rate:
            raise ValueError(f"{name} {rate} does not divide physics_hz {physics_hz}")


@dataclass(frozen=True, eq=False)
class JointState:
    positions_rad: FloatArray
    velocities_rad_s: FloatArray
    torques_nm: FloatArray  # last commanded


@dataclass(frozen=True, eq=False)
class ProbeWrench:
    """Wrench the probe applies to the patient, at the tip, in the probe frame.

    From the flange sensor with the probe's weight removed (its inertia is not: like a real
    sensor without an accelerometer).  ``force_n[2]`` is the push along the probe axis.
    """

    stamp_ns: int
    force_n: FloatArray
    torque_nm: FloatArray


@dataclass(frozen=True, eq=False)
class _Kinematics:
    """Everything read from PyBullet after a physics step, computed once and shared by the skin
    contact, the control tick and the sensor (each used to derive its own copy)."""

    q_rad: FloatArray
    qd_rad_s: FloatArray
    world_from_probe: Pose
    patient_from_probe: Pose
    jacobian: FloatArray  # 6 x 7 at the probe tip, linear rows first
    twist_world: FloatArray  # (linear m/s, angular rad/s) of the tip
    linear_velocity_patient_mps: FloatArray
    angular_velocity_patient_rad_s: FloatArray
    sensor_reading: tuple[float, ...]  # flange joint reaction wrench (child frame, about its CoM)


def _probe_urdf(probe: ProbeConfig) -> str:
    """The pybullet_data iiwa URDF with absolute mesh paths and the probe on a fixed joint."""
    base = os.path.join(pybullet_data.getDataPath(), "kuka_iiwa")
    with open(os.path.join(base, "model.urdf"), encoding="utf-8") as handle:
        text = handle.read()
    text = text.replace('filename="meshes/', f'filename="{os.path.join(base, "meshes")}/')
    cx, cy, cz = probe.com_from_flange_m
    ixx, iyy, izz = probe.inertia_kg_m2
    probe_xml = f"""
  <joint name="probe_ft_joint" type="fixed">
    <parent link="lbr_iiwa_link_7"/>
    <child link="probe_link"/>
    <origin rpy="0 0 0" xyz="0 0 {probe.flange_from_link7_m}"/>
  </joint>
  <link name="probe_link">
    <inertial>
      <origin rpy="0 0 0" xyz="{cx} {cy} {cz}"/>
      <mass value="{probe.mass_kg}"/>
      <inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/>
    </inertial>
  </link>
</robot>"""
    if text.count("</robot>") != 1:
        raise RuntimeError("unexpected pybullet_data kuka_iiwa/model.urdf layout")
    return text.replace("</robot>", probe_xml)


class RobotSim:
    """Step-based simulator facade: ``submit_command`` then ``step(n)``; read state between.

    ``surface`` is queried at 225 points every physics step: pass analytic phantoms directly
    and wrap a ``simrig.patient.Patient`` (whose bone depth is ray-marched) in
    ``GriddedTissue.from_surface``.  ``surface=None`` is free air.
    """

    def __init__(self, config: RigConfig | None = None, surface: TissueSurface | None = None) -> None:
        self.config = config if config is not None else RigConfig()
        self.surface = surface
        cfg = self.config
        self._step_ns = NS_PER_S // cfg.physics_hz
        self._control_every = cfg.physics_hz // cfg.controller.control_hz
        self._ft_every = cfg.physics_hz // cfg.ft_sensor_hz
        self._step_count = 0
        self._world_from_patient = cfg.world_from_patient
        self._patient_from_world = self._world_from_patient.inverse()
        self._joints = list(range(ARM_JOINTS))
        self._zeros = [0.0] * ARM_JOINTS
        probe = cfg.probe
        self._tip_local = np.array([0.0, 0.0, probe.tip_from_flange_m])
        self._com_local = np.asarray(probe.com_from_flange_m, dtype=np.float64)
        self._jac_point = (self._tip_local - self._com_local).tolist()
        self._tip_from_com_m = (self._tip_local - self._com_local).tolist()
        self._gravity_world = np.array([0.0, 0.0, -probe.mass_kg * cfg.gravity_mps2])
        self._state_joints = [*range(ARM_JOINTS), PROBE_LINK]  # the arm plus the sensor joint
        self._face = face_samples_probe_m(cfg.contact)
        self._client = pb.connect(pb.DIRECT)
        if self._client < 0:
            raise RuntimeError("could not start a PyBullet DIRECT client")
        try:
            self._robot = self._build()
            rest = self._solve_start_pose()
        except Exception:
            pb.disconnect(physicsClientId=self._client)
            raise
        sensor_seq, tissue_seq = np.random.SeedSequence(cfg.noise_seed).spawn(2)
        self._sensor: ForceSensor | None = None
        if not cfg.force_sensor.is_ideal:
            self._sensor = ForceSensor(cfg.force_sensor, np.random.default_rng(sensor_seq), cfg.ft_sensor_hz,
                                       ARM_JOINTS, rest.tolist())
        self._tissue: TissueState | None = None
        if cfg.tissue.any_enabled:
            self._tissue = TissueState(cfg.tissue, np.random.default_rng(tissue_seq))
            if isinstance(surface, GriddedTissue):
                contact_kernels.warm()  # here, not in the first step of a running flow
        self._controller = HybridForceImpedanceController(cfg.controller, rest)
        self._safety = SafetySupervisor(cfg.safety, cfg.controller.dt_s)
        self._torques = np.zeros(ARM_JOINTS)
        self._wrench = ProbeWrench(0, np.zeros(3), np.zeros(3))  # sensor tared at start
        self._sensor_frozen = False
        self._contact = NO_CONTACT
        self._events: list[SafetyEvent] = []
        self._decision: SafetyDecision | None = None
        self._output: ControlOutput | None = None
        self._kin = self._kinematics()

    # ------------------------------------------------------------------ construction

    def _build(self) -> int:
        cid = self._client
        pb.resetSimulation(physicsClientId=cid)
        pb.setTimeStep(1.0 / self.config.physics_hz, physicsClientId=cid)
        pb.setGravity(0.0, 0.0, -self.config.gravity_mps2, physicsClientId=cid)
        with tempfile.TemporaryDirectory(prefix="simrig-") as tmp:
            path = os.path.join(tmp, "iiwa_probe.urdf")
            with open(path, "w", encoding="utf-8") as handle:
                handle.write(_probe_urdf(self.config.probe))
            robot = int(
                pb.loadURDF(
                    path,
                    useFixedBase=True,
                    flags=pb.URDF_USE_INERTIA_FROM_FILE,
                    physicsClientId=cid,
                )
            )
        if pb.getNumJoints(robot, physicsClientId=cid) != ARM_JOINTS + 1:
            raise RuntimeError("robot model does not have 7 arm joints plus the probe joint")
        for link in range(-1, ARM_JOINTS + 1):
            pb.changeDynamics(
                robot,
                link,
                linearDamping=0.0,
                angularDamping=0.0,
                jointDamping=0.0,
                physicsClientId=cid,
            )
        pb.setJointMotorControlArray(robot, self._joints, pb.VELOCITY_CONTROL, forces=self._zeros, physicsClientId=cid)
        pb.enableJointForceTorqueSensor(robot, PROBE_LINK, True, physicsClientId=cid)
        return robot

    def _solve_start_pose(self) -> FloatArray:
        """Inverse kinematics for the tip just above the skin at the start point."""
        cfg = self.config
        cid, robot = self._client, self._robot
        x, y = cfg.start_patient_xy_m
        skin = 0.0
        if self.surface is not None:
            skin = float(np.asarray(self.surface.skin_z_m(np.array([x]), np.array([y])), dtype=np.float64)[0])
        tip_patient = Pose.from_quat((x, y, skin + cfg.start_clearance_m), cfg.start_quat_patient_xyzw)
        tip_world = self._world_from_patient @ tip_patient
        flange_world = tip_world @ Pose(-self._tip_local, np.eye(3))
        lower, upper = [], []
        for joint in self._joints:
            info = pb.getJointInfo(robot, joint, physicsClientId=cid)
            lower.append(float(info[8]))
            upper.append(float(info[9]))
        seed = list(cfg.ik_seed_joint_positions_rad)
        for joint, angle in zip(self._joints, seed, strict=True):
            pb.resetJointState(robot, joint, angle, 0.0, physicsClientId=cid)
        solution = seed
        for _ in range(4):  # PyBullet's IK starts from the current state; refine a few times
            solution = list(
                pb.calculateInverseKinematics(
                    robot,
                    PROBE_LINK,
                    flange_world.position_m.tolist(),
                    flange_world.quat_xyzw.tolist(),
                    lowerLimits=lower,
                    upperLimits=upper,
                    jointRanges=[u - lo for lo, u in zip(lower, upper, strict=True)],
                    restPoses=seed,
                    maxNumIterations=500,
                    residualThreshold=1e-9,
                    physicsClientId=cid,
                )
            )[:ARM_JOINTS]
            for joint, angle in zip(self._joints, solution, strict=True):
                pb.resetJointState(robot, joint, angle, 0.0, physicsClientId=cid)
        reached = self.world_from_probe()
        error_m = float(np.linalg.norm(reached.position_m - tip_world.position_m))
        if error_m > 1e-3:
            raise RuntimeError(f"start pose unreachable: IK error {error_m * 1e3:.2f} mm")
        return np.asarray(solution, dtype=np.float64)

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        if self._client >= 0:
            pb.disconnect(physicsClientId=self._client)
            self._client = -1

    def __enter__(self) -> RobotSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ time and inputs

    @property
    def sim_time_ns(self) -> int:
        return self._step_count * self._step_ns

    @property
    def step_count(self) -> int:
        return self._step_count

    @property
    def step_ns(self) -> int:
        return self._step_ns

    def submit_command(self, command: ProbeCommand) -> Refusal | None:
        """Hand a command to the safety supervisor; a refusal is returned and also reported."""
        return self._safety.submit(command, self.sim_time_ns)

    @property
    def refusal_counts(self) -> dict[str, int]:
        """Commands refused since the rig was made, per reason code (kept across reset_safety)."""
        return {str(code): n for code, n in sorted(self._safety.refusal_counts.items())}

    def reset_safety(self) -> None:
        """Clear latched faults (lost contact, retraction); the robot idles until commanded."""
        self._safety.reset()

    def set_force_sensor_frozen(self, frozen: bool) -> None:
        """Fault injection: a frozen sensor stops producing samples, so its stamp goes stale."""
        self._sensor_frozen = frozen

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps (control ticks and sensor samples fall on their rates)."""
        if n < 0:
            raise ValueError("n must be non-negative")
        for _ in range(n):
            self._physics_step()

    # ------------------------------------------------------------------ outputs

    @property
    def world_from_patient(self) -> Pose:
        return self._world_from_patient

    def joint_state(self) -> JointState:
        kin = self._kin
        return JointState(kin.q_rad.copy(), kin.qd_rad_s.copy(), self._torques.copy())

    def world_from_probe(self) -> Pose:
        """Probe tip frame in the world (z along the probe axis, out of the face)."""
        state = pb.getLinkState(self._robot, PROBE_LINK, computeForwardKinematics=1, physicsClientId=self._client)
        rotation = quat_to_matrix(state[5])
        return Pose(np.asarray(state[4], dtype=np.float64) + np.dot(rotation, self._tip_local), rotation)

    def patient_from_probe(self) -> Pose:
        return self._patient_from_world @ self.world_from_probe()

    def anatomy_from_probe(self) -> Pose:
        """The probe relative to the (breathing) anatomy: :meth:`patient_from_probe` with the
        back's respiratory lift taken off, what an image of the patient is rendered from.  The
        same pose when breathing is off."""
        pose = self.patient_from_probe()
        lift_m = self.surface_lift_m()
        if lift_m == 0.0:
            return pose
        return Pose(pose.position_m - np.array([0.0, 0.0, lift_m]), pose.rotation)

    def surface_lift_m(self) -> float:
        """How far breathing has lifted the back now (0 without breathing)."""
        if self._tissue is None or not self._tissue.breathing_enabled:
            return 0.0
        return self._tissue.surface_lift(self.sim_time_ns / NS_PER_S)[0]

    @property
    def tissue_state(self) -> TissueState | None:
        """The realistic back's fields and memory (None for the bare elastic layer)."""
        return self._tissue

    def probe_twist_patient(self) -> FloatArray:
        """(linear m/s, angular rad/s) of the probe tip in the patient frame."""
        kin = self._kin
        return np.concatenate([kin.linear_velocity_patient_mps, kin.angular_velocity_patient_rad_s])

    def probe_wrench(self) -> ProbeWrench:
        return self._wrench

    def contact(self) -> ContactResult:
        """Ground truth of the last physics step: tissue force on the probe, patient frame."""
        return self._contact

    @property
    def safety_mode(self) -> SafetyMode:
        return self._safety.mode

    @property
    def last_decision(self) -> SafetyDecision | None:
        return self._decision

    @property
    def last_control(self) -> ControlOutput | None:
        return self._output

    def pop_events(self) -> list[SafetyEvent]:
        events, self._events = self._events, []
        return events

    # ------------------------------------------------------------------ internals

    def _kinematics(self) -> _Kinematics:
        """One read of the robot per physics step: joint states (the sensor joint included),
        the probe link pose and the tip Jacobian; derived frames and velocities once."""
        cid, robot = self._client, self._robot
        states = pb.getJointStates(robot, self._state_joints, physicsClientId=cid)
        arm = states[:ARM_JOINTS]
        q = [s[0] for s in arm]
        qd = [s[1] for s in arm]
        world_from_probe = self.world_from_probe()
        lin, ang = pb.calculateJacobian(robot, PROBE_LINK, self._jac_point, q, qd, self._zeros, physicsClientId=cid)
        jacobian = np.array((*lin, *ang), dtype=np.float64)
        qd_arr = np.array(qd, dtype=np.float64)
        twist = np.dot(jacobian, qd_arr)
        rot = self._patient_from_world.rotation
        return _Kinematics(
            q_rad=np.array(q, dtype=np.float64),
            qd_rad_s=qd_arr,
            world_from_probe=world_from_probe,
            patient_from_probe=self._patient_from_world @ world_from_probe,
            jacobian=jacobian,
            twist_world=twist,
            linear_velocity_patient_mps=np.dot(rot, twist[:3]),
            angular_velocity_patient_rad_s=np.dot(rot, twist[3:]),
            sensor_reading=tuple(states[ARM_JOINTS][2]),
        )

    def _physics_step(self) -> None:
        cid, robot = self._client, self._robot
        if self._step_count % self._control_every == 0:
            self._control_tick()
        self._apply_contact()
        pb.setJointMotorControlArray(
            robot, self._joints, pb.TORQUE_CONTROL, forces=self._torques.tolist(), physicsClientId=cid
        )
        pb.stepSimulation(physicsClientId=cid)
        self._step_count += 1
        self._kin = self._kinematics()
        if self._step_count % self._ft_every == 0 and not self._sensor_frozen:
            self._wrench = self._read_sensor()

    def _read_sensor(self) -> ProbeWrench:
        """The tip wrench from the flange reading taken with this step's kinematics, in floats."""
        fx, fy, fz, mx, my, mz = self._kin.sensor_reading
        if self._sensor is not None:
            kin = self._kin
            fx, fy, fz, mx, my, mz = self._sensor.measure(
                kin.sensor_reading, self.sim_time_ns / NS_PER_S, kin.q_rad.tolist(), kin.qd_rad_s.tolist()
            )
        rows = self._kin.world_from_probe.rotation.tolist()
        g = self._gravity_world.tolist()
        # weight in the probe frame (R^T g), then the non-gravity force on the probe
        ex = -fx - (rows[0][0] * g[0] + rows[1][0] * g[1] + rows[2][0] * g[2])
        ey = -fy - (rows[0][1] * g[0] + rows[1][1] * g[1] + rows[2][1] * g[2])
        ez = -fz - (rows[0][2] * g[0] + rows[1][2] * g[1] + rows[2][2] * g[2])
        # moment about the tip: -reading + (com - tip) x external
        cx, cy, cz = (-c for c in self._tip_from_com_m)
        tx = -mx + (cy * ez - cz * ey)
        ty = -my + (cz * ex - cx * ez)
        tz = -mz + (cx * ey - cy * ex)
        return ProbeWrench(self.sim_time_ns, np.array([-ex, -ey, -ez]), np.array([-tx, -ty, -tz]))

    def _apply_contact(self) -> None:
        if self.surface is None:
            return
        kin = self._kin
        if self._tissue is not None:
            self._tissue.begin_step(self.sim_time_ns / NS_PER_S, self._step_ns / NS_PER_S)
        self._contact = tissue_contact(
            self.surface,
            kin.patient_from_probe,
            kin.linear_velocity_patient_mps,
            kin.angular_velocity_patient_rad_s,
            self.config.contact,
            self._face,
            self._tissue,
        )
        if self._contact.in_contact:
            w = self._world_from_patient
            pb.applyExternalForce(
                self._robot,
                PROBE_LINK,
                np.dot(w.rotation, self._contact.force_patient_n).tolist(),
                w.apply(self._contact.point_patient_m).tolist(),
                pb.WORLD_FRAME,
                physicsClientId=self._client,
            )

    def _control_tick(self) -> None:
        cid, robot = self._client, self._robot
        kin = self._kin
        q, qd = kin.q_rad, kin.qd_rad_s
        now = self.sim_time_ns
        push_n = float(self._wrench.force_n[2])
        decision = self._safety.update(now, kin.patient_from_probe, push_n, self._wrench.stamp_ns)
        self._events.extend(decision.events)
        q_list, qd_list = q.tolist(), qd.tolist()
        mass = np.asarray(pb.calculateMassMatrix(robot, q_list, physicsClientId=cid))
        bias = np.asarray(pb.calculateInverseDynamics(robot, q_list, qd_list, self._zeros, physicsClientId=cid))
        w = self._world_from_patient
        reference = ControlReference(
            world_from_probe=w @ decision.patient_from_probe_target,
            velocity_world_mps=np.dot(w.rotation, decision.velocity_patient_mps),
            force_setpoint_n=decision.force_setpoint_n,
            force_axis_active=decision.force_axis_active,
            feedforward_force_n=decision.feedforward_force_n,
            acceleration_world_mps2=np.dot(w.rotation, decision.acceleration_patient_mps2),
            speed_limit_mps=self.config.safety.max_speed_mps,
        )
        state = RobotState(
            joint_positions_rad=q,
            joint_velocities_rad_s=qd,
            world_from_probe=kin.world_from_probe,
            probe_twist_world=kin.twist_world,
            jacobian=kin.jacobian,
            mass_matrix=mass,
            bias_torques_nm=bias,
            measured_push_force_n=push_n,
        )
        self._output = self._controller.compute(state, reference)
        self._torques = self._output.joint_torques_nm
        self._decision = decision


def command_at(
    stamp_ns: int,
    position_patient_m: ArrayLike,
    force_n: float,
    quat_patient_xyzw: ArrayLike = TRANSVERSE_QUAT_XYZW,
) -> ProbeCommand:
    """Convenience: a transverse-probe command (the sweep orientation) at a patient position."""
    return ProbeCommand.make(stamp_ns, position_patient_m, quat_patient_xyzw, force_n)
