"""Hybrid force/impedance control of the probe (seed eq. 4.22-4.31), as pure numpy maths.

The robot obeys ``H qdd + S qd + tau_g = tau + J^T F`` (eq. 4.23).  The controller commands
the wrench the robot applies to the patient at the probe tip and maps it to joint torques with
``tau = J^T F + S qd + tau_g`` (eq. 4.25 with the inertia-shaping of eq. 4.28 chosen as
``M_m = H_x``, which cancels the force-feedback term of eq. 4.28 and leaves a spring-damper in
every impedance direction).  Along the probe axis the wrench is the PI force law of eq. 4.31,
``F = F_d + K_fp F_e + K_fi int(F_e)``; the other five directions follow eq. 4.27
(``-K_m (x - x_d) - D_m (xd - xd_d)``): the hybrid scheme of seed section 4.2.5.  A null-space
stiffness keeps the redundant seventh joint near its rest posture without disturbing the tip
(dynamically consistent projector built from the mass matrix).

Nothing here touches PyBullet: the simulator facade supplies ``J``, ``H`` and ``S qd + tau_g``
(``calculateJacobian``, ``calculateMassMatrix``, ``calculateInverseDynamics``) and tests call
the functions directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.linalg import _umath_linalg
from numpy.linalg._linalg import _raise_linalgerror_singular  # type: ignore[attr-defined]
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: KUKA LBR iiwa 7 R800 maximum joint torques (datasheet), used to clamp the controller output.
IIWA7_TORQUE_LIMITS_NM: tuple[float, ...] = (176.0, 176.0, 110.0, 110.0, 110.0, 40.0, 40.0)


# --------------------------------------------------------------------------- rotations


def as_vector(values: ArrayLike, size: int, name: str) -> FloatArray:
    """A float64 copy of ``values`` with the expected length, so shape errors fail loudly."""
    array = np.array(values, dtype=np.float64).reshape(-1)
    if array.shape != (size,):
        raise ValueError(f"{name} must have {size} elements, got shape {array.shape}")
    return array


def cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """``np.cross`` for (..., 3) arrays without its axis bookkeeping (about 10x faster here)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def quat_to_matrix(quat_xyzw: ArrayLike) -> FloatArray:
    """Rotation matrix of a (normalised here) quaternion in PyBullet's x, y, z, w order.

    Plain tuples and lists of four (what PyBullet returns, every physics step) skip the array
    round trip; the arithmetic is the same either way.
    """
    if isinstance(quat_xyzw, tuple | list) and len(quat_xyzw) == 4:
        x, y, z, w = (float(v) for v in quat_xyzw)
    else:
        x, y, z, w = as_vector(quat_xyzw, 4, "quat_xyzw").tolist()
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not norm > 0.0:
        raise ValueError("quaternion has zero or NaN norm")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ],
        dtype=np.float64,
    )


def _quat_of_rows(rows: list[list[float]]) -> tuple[float, float, float, float]:
    """Shepperd's method on a rotation matrix given as nested lists: plain floats, no arrays."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = rows
    trace = m00 + m11 + m22
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        x, y, z, w = (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        x, y, z, w = 0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        x, y, z, w = (m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        x, y, z, w = (m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0.0:
        norm = -norm
    return x / norm, y / norm, z / norm, w / norm


def matrix_to_quat(rotation: FloatArray) -> FloatArray:
    """Quaternion (x, y, z, w, with w >= 0) of a rotation matrix (Shepperd's method)."""
    return np.array(_quat_of_rows(np.asarray(rotation, dtype=np.float64).tolist()), dtype=np.float64)


def rotation_vector_of_rows(rows: list[list[float]]) -> tuple[float, float, float]:
    """Log map of a rotation given as nested lists (``matrix.tolist()``), in plain floats.

    The per-tick form of :func:`rotation_vector`: the controller and the safety limiter each
    need one every control tick, where array round trips would cost more than the maths.
    """
    x, y, z, w = _quat_of_rows(rows)
    sin_half = math.sqrt(x * x + y * y + z * z)
    if sin_half < 1e-12:
        return 0.0, 0.0, 0.0
    scale = 2.0 * math.atan2(sin_half, w) / sin_half
    return x * scale, y * scale, z * scale


def rotation_vector(rotation: FloatArray) -> FloatArray:
    """Log map: axis * angle (rad, in [0, pi]) of a rotation matrix."""
    return np.array(rotation_vector_of_rows(np.asarray(rotation, dtype=np.float64).tolist()), dtype=np.float64)


def rotation_from_vector(rotvec: ArrayLike) -> FloatArray:
    """Exp map (Rodrigues): the rotation of ``|rotvec|`` rad about ``rotvec``."""
    vec = as_vector(rotvec, 3, "rotvec")
    angle = float(np.linalg.norm(vec))
    if angle < 1e-12:
        return np.eye(3)
    kx, ky, kz = vec / angle
    skew = np.array([[0.0, -kz, ky], [kz, 0.0, -kx], [-ky, kx, 0.0]])
    return np.asarray(
        np.eye(3) + math.sin(angle) * skew + (1.0 - math.cos(angle)) * (skew @ skew),
        dtype=np.float64,
    )


def orientation_error(rotation: FloatArray, desired_rotation: FloatArray) -> FloatArray:
    """Rotation vector taking the desired orientation to the current one, in the world frame."""
    return rotation_vector(rotation @ desired_rotation.T)


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid transform ``a_from_b``: position (m) and rotation matrix of frame b in frame a."""

    position_m: FloatArray
    rotation: FloatArray

    @staticmethod
    def identity() -> Pose:
        return Pose(np.zeros(3), np.eye(3))

    @staticmethod
    def from_quat(position_m: ArrayLike, quat_xyzw: ArrayLike) -> Pose:
        return Pose(as_vector(position_m, 3, "position_m"), quat_to_matrix(quat_xyzw))

    @property
    def quat_xyzw(self) -> FloatArray:
        return matrix_to_quat(self.rotation)

    @property
    def matrix(self) -> FloatArray:
        out = np.eye(4)
        out[:3, :3] = self.rotation
        out[:3, 3] = self.position_m
        return out

    def __matmul__(self, other: Pose) -> Pose:
        return Pose(self.position_m + np.dot(self.rotation, other.position_m), np.dot(self.rotation, other.rotation))

    def inverse(self) -> Pose:
        rot_t = self.rotation.T
        return Pose(-(rot_t @ self.position_m), rot_t.copy())

    def apply(self, points_m: FloatArray) -> FloatArray:
        """Transform points given as ``(..., 3)`` from frame b into frame a."""
        if isinstance(points_m, np.ndarray) and points_m.ndim <= 2:  # np.dot: matmul's BLAS call, less overhead
            return np.asarray(np.dot(points_m, self.rotation.T) + self.position_m, dtype=np.float64)
        return np.asarray(points_m @ self.rotation.T + self.position_m, dtype=np.float64)


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and rate of the hybrid controller; defaults are the gains that held in PyBullet.

    Directions are in the probe frame: x along the transducer array, y across it (the sweep
    direction in transverse orientation), z along the probe axis into the patient.  The z
    translational stiffness and damping apply only while the force axis is inactive (hold,
    retract, positioning in air).  Translational damping above about 1400 N s/m is unstable at
    a 1 kHz step (the tip has about 0.7 kg effective mass).  Rotational damping is per axis:
    about the probe axis (z) the wrist plus probe has only ~5e-4 kg m^2, so 1 N m s/rad is near
    the 1 kHz stability limit, while tilting about the tip moves the whole wrist (~0.1 kg m^2)
    and with 1 N m s/rad rang at ~1.3 Hz for seconds (0.3 N of force ripple on flat tissue);
    5 N m s/rad about x and y damps it (force ripple under 0.01 N).
    """

    control_hz: int = 1000
    translational_stiffness_n_per_m: tuple[float, float, float] = (3000.0, 3000.0, 3000.0)
    translational_damping_n_s_per_m: tuple[float, float, float] = (150.0, 150.0, 150.0)
    rotational_stiffness_nm_per_rad: tuple[float, float, float] = (60.0, 60.0, 60.0)
    rotational_damping_nm_s_per_rad: tuple[float, float, float] = (5.0, 5.0, 1.0)
    force_kp: float = 0.5
    force_ki_per_s: float = 15.0
    force_integral_limit_n: float = 5.0
    force_damping_n_s_per_m: float = 40.0  # facts.md's 120 resisted following the skin at 40 mm/s
    max_push_force_n: float = 20.0
    speed_limit_mps: float = 0.05
    speed_brake_n_s_per_m: float = 600.0
    nullspace_stiffness_nm_per_rad: float = 5.0
    nullspace_damping_nm_s_per_rad: float = 0.5
    joint_torque_limits_nm: tuple[float, ...] = IIWA7_TORQUE_LIMITS_NM

    def __post_init__(self) -> None:
        if self.control_hz <= 0:
            raise ValueError("control_hz must be positive")
        if self.max_push_force_n <= 0.0 or self.force_integral_limit_n < 0.0:
            raise ValueError("force limits must be positive")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.control_hz

    @property
    def stiffness_6(self) -> FloatArray:
        return np.array(
            self.translational_stiffness_n_per_m + self.rotational_stiffness_nm_per_rad,
            dtype=np.float64,
        )

    @property
    def damping_6(self) -> FloatArray:
        return np.array(
            self.translational_damping_n_s_per_m + self.rotational_damping_nm_s_per_rad,
            dtype=np.float64,
        )


# --------------------------------------------------------------------------- pure control laws


def impedance_wrench(
    pose_error: FloatArray,
    twist_error: FloatArray,
    stiffness: FloatArray,
    damping: FloatArray,
) -> FloatArray:
    """Spring-damper wrench ``-K e - D e_dot`` (eq. 4.27 with ``M_m = H_x``), diagonal gains.

    ``pose_error`` is (position error m, rotation error rad) and ``twist_error`` the matching
    velocity error, all six in one frame; the result is the wrench (N, N m) in that frame.
    """
    return np.asarray(-stiffness * pose_error - damping * twist_error, dtype=np.float64)


def force_pi(
    force_error_n: float,
    integral_n: float,
    *,
    dt_s: float,
    kp: float,
    ki_per_s: float,
    integral_limit_n: float,
) -> tuple[float, float]:
    """PI correction of eq. 4.31: returns ``(K_fp F_e + I, I)`` with ``I = K_fi int(F_e)``.

    The integral term is clamped to +-``integral_limit_n`` (anti-windup), so losing contact
    cannot build up an unbounded push.
    """
    integral = integral_n + ki_per_s * force_error_n * dt_s
    integral = min(max(integral, -integral_limit_n), integral_limit_n)
    return kp * force_error_n + integral, integral


def axis_force_command(
    force_setpoint_n: float,
    pi_correction_n: float,
    axis_velocity_mps: float,
    *,
    damping_n_s_per_m: float,
    speed_limit_mps: float,
    brake_n_s_per_m: float,
    max_force_n: float,
    measured_force_n: float = 0.0,
    ceiling_band_n: float = 1.0,
    ceiling_gain: float = 3.0,
) -> float:
    """Push force along the probe axis: eq. 4.31 plus damping, a speed brake and a ceiling.

    The damping term is what keeps the force loop calm on stiff tissue; the brake adds extra
    damping only above ``speed_limit_mps`` so an approach in free space stays slow.  The
    ceiling backs the push off by ``ceiling_gain`` N per N that the *measured* force climbs
    into the last ``ceiling_band_n`` below ``max_force_n`` (a 20 N setpoint on 4 mm of tissue
    peaked at 20.32 N without it); the final clamp keeps the command within +-``max_force_n``.
    """
    push = force_setpoint_n + pi_correction_n - damping_n_s_per_m * axis_velocity_mps
    if axis_velocity_mps > speed_limit_mps:
        push -= brake_n_s_per_m * (axis_velocity_mps - speed_limit_mps)
    excess = measured_force_n - (max_force_n - ceiling_band_n)
    if excess > 0.0:
        push -= ceiling_gain * excess
    return min(max(push, -max_force_n), max_force_n)


def speed_brake_force(velocity_mps: FloatArray, speed_limit_mps: float, brake_n_s_per_m: float) -> FloatArray:
    """Extra damping on the part of the speed above the limit (zero below it).

    The reference already obeys the speed limit; this clamps what the tip itself does when the
    dynamics would carry it past (a free-space approach under force control, a catch-up).
    """
    speed = float(np.linalg.norm(velocity_mps))
    if speed <= speed_limit_mps:
        return np.zeros_like(velocity_mps)
    return np.asarray(-brake_n_s_per_m * (speed - speed_limit_mps) * velocity_mps / speed, dtype=np.float64)


def task_inertia(jacobian: FloatArray, mass_matrix: FloatArray) -> FloatArray:
    """``Lambda = H_x = (J H^-1 J^T)^-1``, the tip's Cartesian inertia of eq. 4.24."""
    return np.asarray(np.linalg.inv(jacobian @ np.linalg.solve(mass_matrix, jacobian.T)), dtype=np.float64)


def nullspace_projector(jacobian: FloatArray, mass_matrix: FloatArray, inertia: FloatArray | None = None) -> FloatArray:
    """Dynamically consistent torque projector ``N^T = I - J^T (H^-1 J^T Lambda)^T``.

    Torques passed through ``N^T`` produce no acceleration at the tip; ``inertia`` may pass a
    precomputed :func:`task_inertia`.
    """
    lam = task_inertia(jacobian, mass_matrix) if inertia is None else inertia
    jac_bar = np.linalg.solve(mass_matrix, jacobian.T) @ lam
    return np.asarray(np.eye(mass_matrix.shape[0]) - jacobian.T @ jac_bar.T, dtype=np.float64)


def joint_torques(
    jacobian: FloatArray,
    mass_matrix: FloatArray,
    bias_torques_nm: FloatArray,
    wrench_world: FloatArray,
    nullspace_torques_nm: FloatArray,
    torque_limits_nm: FloatArray,
    projector: FloatArray | None = None,
) -> FloatArray:
    """``tau = J^T F + (S qd + tau_g) + N^T tau_0``, clamped to the joint torque limits.

    ``bias_torques_nm`` is gravity plus Coriolis/centrifugal (inverse dynamics at zero joint
    acceleration); ``wrench_world`` is (force, torque) applied by the tip, world frame.
    """
    proj = nullspace_projector(jacobian, mass_matrix) if projector is None else projector
    tau = jacobian.T @ wrench_world + bias_torques_nm + proj @ nullspace_torques_nm
    return np.asarray(np.clip(tau, -torque_limits_nm, torque_limits_nm), dtype=np.float64)


# --------------------------------------------------------------------------- stateful controller


@dataclass(frozen=True, eq=False)
class RobotState:
    """What the controller needs from one instant of the robot, all in the world frame."""

    joint_positions_rad: FloatArray
    joint_velocities_rad_s: FloatArray
    world_from_probe: Pose
    probe_twist_world: FloatArray  # (linear m/s, angular rad/s) of the probe tip
    jacobian: FloatArray  # 6 x n at the probe tip (linear rows first)
    mass_matrix: FloatArray  # n x n
    bias_torques_nm: FloatArray  # gravity + Coriolis at zero acceleration
    measured_push_force_n: float  # force the probe applies along its own axis (sensor)


@dataclass(frozen=True, eq=False)
class ControlReference:
    """Setpoint for one control tick.

    With ``force_axis_active`` the probe-axis translation is force controlled to
    ``force_setpoint_n`` and the target position along that axis is ignored; otherwise it is
    impedance controlled and ``feedforward_force_n`` is added (so a hold keeps its force).
    ``acceleration_world_mps2`` is the reference's acceleration, fed forward through ``H_x``
    (the ``x_dd`` term of eq. 4.28), so following a ramping reference builds no lag that the
    spring would later release as a speed overshoot.
    """

    world_from_probe: Pose
    velocity_world_mps: FloatArray
    force_setpoint_n: float
    force_axis_active: bool
    feedforward_force_n: float = 0.0
    acceleration_world_mps2: FloatArray | None = None
    speed_limit_mps: float | None = None  # tighter than the config's, e.g. the safety limit


@dataclass(frozen=True, eq=False)
class ControlOutput:
    joint_torques_nm: FloatArray
    wrench_probe: FloatArray  # commanded wrench applied by the tip, probe frame
    push_force_n: float  # commanded force along the probe axis
    force_integral_n: float


Vec3 = tuple[float, float, float]


def _to_probe(rows: list[list[float]], v: Vec3 | list[float]) -> Vec3:
    """``R^T v`` for a rotation given as nested lists: world frame into the probe frame."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rows
    x, y, z = v
    return r00 * x + r10 * y + r20 * z, r01 * x + r11 * y + r21 * z, r02 * x + r12 * y + r22 * z


def _to_world(rows: list[list[float]], v: Vec3 | list[float]) -> Vec3:
    """``R v`` for a rotation given as nested lists: probe frame into the world frame."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rows
    x, y, z = v
    return r00 * x + r01 * y + r02 * z, r10 * x + r11 * y + r12 * z, r20 * x + r21 * y + r22 * z


@dataclass
class HybridForceImpedanceController:
    """Holds the only controller state, the force integral, and applies the laws above.

    :meth:`compute` runs every control tick (1 kHz), so it does the 3- and 6-vector maths in
    plain floats (a numpy call costs about a microsecond whatever its size) and keeps numpy
    for the 7-joint linear algebra; the laws are those of the functions above.
    """

    config: ControllerConfig
    rest_joint_positions_rad: FloatArray
    force_integral_n: float = field(default=0.0)

    def __post_init__(self) -> None:
        cfg = self.config
        self._stiffness_6 = cfg.stiffness_6.tolist()
        self._damping_6 = cfg.damping_6.tolist()
        self._torque_max_nm = np.asarray(cfg.joint_torque_limits_nm, dtype=np.float64)
        self._torque_min_nm = -self._torque_max_nm

    def reset(self) -> None:
        self.force_integral_n = 0.0

    def compute(self, state: RobotState, reference: ControlReference) -> ControlOutput:
        cfg = self.config
        rot = state.world_from_probe.rotation
        rows = rot.tolist()
        position = state.world_from_probe.position_m.tolist()
        target = reference.world_from_probe.position_m.tolist()
        twist = state.probe_twist_world.tolist()
        pos_err = _to_probe(rows, [p - t for p, t in zip(position, target, strict=True)])
        rot_err = _to_probe(rows, rotation_vector_of_rows(np.dot(rot, reference.world_from_probe.rotation.T).tolist()))
        lin_vel = _to_probe(rows, twist[:3])
        ang_vel = _to_probe(rows, twist[3:])
        ref_vel = _to_probe(rows, reference.velocity_world_mps.tolist())
        vel_err = [v - r for v, r in zip(lin_vel, ref_vel, strict=True)]
        # impedance_wrench: -K e - D e_dot, probe frame
        k, dmp = self._stiffness_6, self._damping_6
        pose_err = (*pos_err, *rot_err)
        twist_err = (*vel_err, *ang_vel)
        wrench = [-k[i] * pose_err[i] - dmp[i] * twist_err[i] for i in range(6)]
        speed_limit = cfg.speed_limit_mps
        if reference.speed_limit_mps is not None:
            speed_limit = min(speed_limit, reference.speed_limit_mps)
        # speed_brake_force: extra damping on the speed above the limit
        vx, vy, vz = lin_vel
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        brake = (0.0, 0.0, 0.0)
        if speed > speed_limit:
            gain = -cfg.speed_brake_n_s_per_m * (speed - speed_limit)
            brake = (gain * vx / speed, gain * vy / speed, gain * vz / speed)
        wrench[0] += brake[0]  # along the axis: inside the force law, or below when impedance
        wrench[1] += brake[1]
        jac, mass = state.jacobian, state.mass_matrix
        # H^-1 J^T, shared by the inertia and the projector, and task_inertia: np.linalg.solve and
        # inv's own LAPACK gufuncs under their error state, without their per-call checks (~25 us)
        with np.errstate(call=_raise_linalgerror_singular, invalid="call", over="ignore", divide="ignore",
                         under="ignore"):
            h_inv_jt = _umath_linalg.solve(mass, jac.T, signature="dd->d")
            inertia = _umath_linalg.inv(np.dot(jac, h_inv_jt), signature="d->d")
        if reference.acceleration_world_mps2 is not None:
            inertial_world = np.dot(inertia[:, :3], reference.acceleration_world_mps2).tolist()
            inertial = (*_to_probe(rows, inertial_world[:3]), *_to_probe(rows, inertial_world[3:]))
            wrench = [w + f for w, f in zip(wrench, inertial, strict=True)]
        if reference.force_axis_active:
            error_n = reference.force_setpoint_n - state.measured_push_force_n
            pi_n, self.force_integral_n = force_pi(
                error_n,
                self.force_integral_n,
                dt_s=cfg.dt_s,
                kp=cfg.force_kp,
                ki_per_s=cfg.force_ki_per_s,
                integral_limit_n=cfg.force_integral_limit_n,
            )
            push_n = axis_force_command(
                reference.force_setpoint_n,
                pi_n,
                vz,
                damping_n_s_per_m=cfg.force_damping_n_s_per_m,
                speed_limit_mps=speed_limit,
                brake_n_s_per_m=cfg.speed_brake_n_s_per_m,
                max_force_n=cfg.max_push_force_n,
                measured_force_n=state.measured_push_force_n,
            )
        else:
            self.force_integral_n = 0.0
            push_n = (wrench[2] + brake[2]) + reference.feedforward_force_n
            push_n = min(max(push_n, -cfg.max_push_force_n), cfg.max_push_force_n)
        wrench[2] = push_n
        wrench_world = np.array((*_to_world(rows, wrench[:3]), *_to_world(rows, wrench[3:])), dtype=np.float64)
        null_tau = (
            cfg.nullspace_stiffness_nm_per_rad * (self.rest_joint_positions_rad - state.joint_positions_rad)
            - cfg.nullspace_damping_nm_s_per_rad * state.joint_velocities_rad_s
        )
        # joint_torques with the projector applied without forming it:
        # N^T tau_0 = tau_0 - J^T (H^-1 J^T Lambda)^T tau_0.
        task_null = np.dot(inertia.T, np.dot(h_inv_jt.T, null_tau))
        tau = np.dot(jac.T, wrench_world - task_null) + state.bias_torques_nm + null_tau
        tau = np.minimum(np.maximum(tau, self._torque_min_nm), self._torque_max_nm)
        return ControlOutput(tau, np.array(wrench, dtype=np.float64), push_n, self.force_integral_n)
