"""Control laws, rotation helpers, the tissue contact model and the sweep planner: no PyBullet."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simrig.controller import (
    ControllerConfig,
    ControlReference,
    HybridForceImpedanceController,
    Pose,
    RobotState,
    axis_force_command,
    cross,
    force_pi,
    impedance_wrench,
    joint_torques,
    matrix_to_quat,
    nullspace_projector,
    orientation_error,
    quat_to_matrix,
    rotation_from_vector,
    rotation_vector,
)
from simrig.sweep import (
    SEED_SPEEDS_MPS,
    SweepConfig,
    default_force_n,
    sweep_command,
    sweep_duration_ns,
    sweep_setpoint,
)
from simrig.tissue_contact import (
    TRANSVERSE_QUAT_XYZW,
    BumpTissue,
    ContactConfig,
    ContactResult,
    FlatTissue,
    TissueSurface,
    face_samples_probe_m,
    layer_energy_j_per_m3,
    layer_pressure_pa,
    tissue_contact,
)

RNG_SEED = 1234


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return rotation_from_vector(rng.normal(size=3))


# --------------------------------------------------------------------------- rotations


def test_quaternion_round_trip_and_log_exp() -> None:
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(50):
        rot = random_rotation(rng)
        assert np.allclose(quat_to_matrix(matrix_to_quat(rot)), rot, atol=1e-12)
        assert np.allclose(rotation_from_vector(rotation_vector(rot)), rot, atol=1e-9)
    assert np.allclose(quat_to_matrix(TRANSVERSE_QUAT_XYZW), np.diag([-1.0, 1.0, -1.0]))


def test_cross_matches_numpy() -> None:
    rng = np.random.default_rng(RNG_SEED)
    a, b = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    assert np.allclose(cross(a, b), np.cross(a, b))
    assert np.allclose(cross(a[0], b[0]), np.cross(a[0], b[0]))


def test_orientation_error_is_small_rotation_vector() -> None:
    desired = rotation_from_vector([0.2, -0.1, 0.4])
    delta = np.array([0.01, -0.02, 0.005])
    current = rotation_from_vector(delta) @ desired
    assert np.allclose(orientation_error(current, desired), delta, atol=1e-9)


def test_pose_compose_and_inverse() -> None:
    rng = np.random.default_rng(RNG_SEED)
    a = Pose(rng.normal(size=3), random_rotation(rng))
    b = Pose(rng.normal(size=3), random_rotation(rng))
    ab = a @ b
    assert np.allclose(ab.matrix, a.matrix @ b.matrix)
    ident = a @ a.inverse()
    assert np.allclose(ident.matrix, np.eye(4), atol=1e-12)
    pts = rng.normal(size=(4, 3))
    assert np.allclose(ab.apply(pts), a.apply(b.apply(pts)))


# --------------------------------------------------------------------------- control laws


def test_impedance_wrench_is_spring_damper() -> None:
    k = np.array([3000.0, 3000.0, 3000.0, 60.0, 60.0, 60.0])
    d = np.array([150.0, 150.0, 150.0, 5.0, 5.0, 1.0])
    e = np.array([0.001, -0.002, 0.0, 0.01, 0.0, -0.02])
    ed = np.array([0.0, 0.01, 0.0, 0.0, 0.1, 0.0])
    w = impedance_wrench(e, ed, k, d)
    assert np.allclose(w, -k * e - d * ed)
    assert w[0] == pytest.approx(-3.0)
    assert w[1] == pytest.approx(6.0 - 1.5)


def test_force_pi_integrates_and_clamps() -> None:
    pi, integral = force_pi(2.0, 0.0, dt_s=0.001, kp=0.5, ki_per_s=15.0, integral_limit_n=5.0)
    assert integral == pytest.approx(0.03)
    assert pi == pytest.approx(1.0 + 0.03)
    integral = 0.0
    for _ in range(10_000):  # a sustained error (lost contact) cannot wind up past the clamp
        pi, integral = force_pi(10.0, integral, dt_s=0.001, kp=0.5, ki_per_s=15.0, integral_limit_n=5.0)
    assert integral == pytest.approx(5.0)
    assert pi == pytest.approx(10.0)
    _, integral = force_pi(-10.0, -4.99, dt_s=0.001, kp=0.5, ki_per_s=15.0, integral_limit_n=5.0)
    assert integral == pytest.approx(-5.0)


def test_axis_force_command_damps_brakes_and_clamps() -> None:
    kwargs = dict(damping_n_s_per_m=120.0, speed_limit_mps=0.05, brake_n_s_per_m=600.0, max_force_n=20.0)
    assert axis_force_command(10.0, 1.0, 0.0, **kwargs) == pytest.approx(11.0)
    assert axis_force_command(10.0, 0.0, 0.01, **kwargs) == pytest.approx(10.0 - 1.2)
    # above the approach speed limit the brake adds its damping on the excess
    assert axis_force_command(10.0, 0.0, 0.06, **kwargs) == pytest.approx(10.0 - 7.2 - 6.0)
    assert axis_force_command(15.0, 30.0, 0.0, **kwargs) == 20.0
    assert axis_force_command(0.0, -50.0, 0.0, **kwargs) == -20.0
    # the ceiling backs off once the measured force is within 1 N of the limit
    assert axis_force_command(15.0, 0.0, 0.0, measured_force_n=18.9, **kwargs) == pytest.approx(15.0)
    assert axis_force_command(15.0, 0.0, 0.0, measured_force_n=19.5, **kwargs) == pytest.approx(15.0 - 1.5)


def _random_arm(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    jac = rng.normal(size=(6, 7))
    a = rng.normal(size=(7, 7))
    mass = a @ a.T + 7.0 * np.eye(7)
    return jac, mass


def test_nullspace_projector_is_dynamically_consistent() -> None:
    rng = np.random.default_rng(RNG_SEED)
    jac, mass = _random_arm(rng)
    proj = nullspace_projector(jac, mass)
    tau0 = rng.normal(size=7)
    # torques through N^T cause no tip acceleration: J H^-1 N^T tau0 = 0
    assert np.allclose(jac @ np.linalg.solve(mass, proj @ tau0), 0.0, atol=1e-10)
    assert np.allclose(proj @ proj, proj, atol=1e-10)  # a projector
    # and the projector leaves task wrenches alone: N H^-1 J^T F = 0
    wrench = rng.normal(size=6)
    assert np.allclose(proj.T @ np.linalg.solve(mass, jac.T @ wrench), 0.0, atol=1e-10)


def test_joint_torques_adds_terms_and_clamps() -> None:
    rng = np.random.default_rng(RNG_SEED)
    jac, mass = _random_arm(rng)
    bias = rng.normal(size=7)
    wrench = rng.normal(size=6)
    limits = np.full(7, 1e6)
    tau = joint_torques(jac, mass, bias, wrench, np.zeros(7), limits)
    assert np.allclose(tau, jac.T @ wrench + bias)
    tau = joint_torques(jac, mass, bias, 1e4 * wrench, np.zeros(7), np.full(7, 3.0))
    assert np.all(np.abs(tau) <= 3.0)


def _state(force_n: float, velocity_z: float = 0.0) -> RobotState:
    jac = np.hstack([np.eye(6), np.zeros((6, 1))])
    jac[0, 6] = 0.3  # redundant joint
    return RobotState(
        joint_positions_rad=np.zeros(7),
        joint_velocities_rad_s=np.zeros(7),
        world_from_probe=Pose(np.zeros(3), np.diag([-1.0, 1.0, -1.0])),
        probe_twist_world=np.array([0.0, 0.0, -velocity_z, 0.0, 0.0, 0.0]),
        jacobian=jac,
        mass_matrix=np.eye(7),
        bias_torques_nm=np.zeros(7),
        measured_push_force_n=force_n,
    )


def test_hybrid_controller_force_axis_follows_eq_4_31() -> None:
    cfg = ControllerConfig()
    ctrl = HybridForceImpedanceController(cfg, np.zeros(7))
    ref = ControlReference(
        world_from_probe=Pose(np.array([0.001, 0.0, -0.05]), np.diag([-1.0, 1.0, -1.0])),
        velocity_world_mps=np.zeros(3),
        force_setpoint_n=10.0,
        force_axis_active=True,
    )
    out = ctrl.compute(_state(8.0), ref)
    error = 2.0
    expected_push = 10.0 + cfg.force_kp * error + cfg.force_ki_per_s * error * cfg.dt_s
    assert out.push_force_n == pytest.approx(expected_push)
    # the target's z (5 cm away along the axis) is ignored; x is impedance controlled:
    # probe x = -world x, position error in probe frame = -(0 - 0.001) -> force -3 N in probe x
    assert out.wrench_probe[0] == pytest.approx(-3.0)
    # world force = R @ probe force: the push points down (world -z) with the probe axis
    tau_expected_z = -expected_push
    assert out.joint_torques_nm[2] == pytest.approx(tau_expected_z)
    # moving into the patient is damped
    out_moving = HybridForceImpedanceController(cfg, np.zeros(7)).compute(_state(8.0, 0.01), ref)
    assert out_moving.push_force_n == pytest.approx(expected_push - cfg.force_damping_n_s_per_m * 0.01)


def test_hybrid_controller_push_never_exceeds_limit() -> None:
    cfg = ControllerConfig(max_push_force_n=20.0)
    ctrl = HybridForceImpedanceController(cfg, np.zeros(7))
    ref = ControlReference(Pose(np.zeros(3), np.diag([-1.0, 1.0, -1.0])), np.zeros(3), 20.0, True)
    for _ in range(2000):
        out = ctrl.compute(_state(0.0), ref)  # no contact: error stays 20 N
        assert out.push_force_n <= 20.0
    assert ctrl.force_integral_n == pytest.approx(cfg.force_integral_limit_n)
    hold = ControlReference(Pose(np.array([0, 0, -1.0]), np.diag([-1.0, 1.0, -1.0])), np.zeros(3), 0.0, False, 15.0)
    out = ctrl.compute(_state(0.0), hold)  # 1 m position error plus feed-forward: still clamped
    assert out.push_force_n == 20.0
    assert ctrl.force_integral_n == 0.0


# --------------------------------------------------------------------------- tissue contact

TRANSVERSE = quat_to_matrix(TRANSVERSE_QUAT_XYZW)


def probe_at(x: float, y: float, z: float) -> Pose:
    return Pose(np.array([x, y, z]), TRANSVERSE)


def contact(
    surface: TissueSurface,
    pose: Pose,
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
    config: ContactConfig | None = None,
) -> ContactResult:
    return tissue_contact(surface, pose, np.array(velocity), np.zeros(3), config or ContactConfig())


def test_flat_contact_matches_the_layer_law() -> None:
    cfg = ContactConfig()
    tissue = FlatTissue(0.02)
    assert not contact(tissue, probe_at(0, 0, 0.001)).in_contact
    res = contact(tissue, probe_at(0.0, 0.05, -0.005), config=cfg)
    area = cfg.face_width_m * cfg.face_length_m
    expected = area * float(layer_pressure_pa(np.array(0.25), cfg.youngs_modulus_pa, cfg.stiffening))
    assert res.normal_force_n == pytest.approx(expected, rel=1e-9)
    assert res.force_patient_n[:2] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert res.point_patient_m[:2] == pytest.approx([0.0, 0.05])
    assert res.max_penetration_m == pytest.approx(0.005)


def test_thinner_tissue_is_stiffer() -> None:
    depth = -0.004
    thick = contact(FlatTissue(0.04), probe_at(0, 0, depth)).normal_force_n
    thin = contact(FlatTissue(0.01), probe_at(0, 0, depth)).normal_force_n
    assert thin > 4.0 * thick


def test_pressure_is_derivative_of_energy() -> None:
    s = np.linspace(0.0, 0.9, 50)
    ds = 1e-6
    numeric = (layer_energy_j_per_m3(s + ds, 15e3, 3.0) - layer_energy_j_per_m3(s - ds, 15e3, 3.0)) / (2 * ds)
    assert np.allclose(numeric[1:], layer_pressure_pa(s, 15e3, 3.0)[1:], rtol=1e-5)


def test_tangential_force_is_conservative_gradient() -> None:
    """The tangential force equals minus the numeric gradient of the stored elastic energy."""
    cfg = ContactConfig(friction_coefficient=0.0, viscous_time_s=0.0)
    tissue = BumpTissue()
    face = face_samples_probe_m(cfg)
    area = cfg.face_width_m * cfg.face_length_m / face.shape[0]

    def energy(y: float, z: float) -> float:
        pts = probe_at(0.0, y, z).apply(face)
        skin = tissue.skin_z_m(pts[:, 0], pts[:, 1])
        h = np.maximum(tissue.soft_tissue_thickness_m(pts[:, 0], pts[:, 1]), cfg.min_thickness_m)
        s = (skin - pts[:, 2]) / h
        return float((area * h * layer_energy_j_per_m3(s, cfg.youngs_modulus_pa, cfg.stiffening)).sum())

    for y in (0.020, 0.026, 0.030, 0.034, 0.045):
        z = -0.006
        res = contact(tissue, probe_at(0.0, y, z), config=cfg)
        dy = 1e-5
        numeric = -(energy(y + dy, z) - energy(y - dy, z)) / (2 * dy)
        assert res.force_patient_n[1] == pytest.approx(numeric, rel=0.02, abs=2e-3)


def test_bump_gives_two_lobes_scaling_with_force_and_thickness() -> None:
    cfg = ContactConfig(friction_coefficient=0.0, viscous_time_s=0.0)

    def lobes(tissue: BumpTissue, depth: float) -> tuple[float, float, float]:
        ys = np.linspace(0.0, 0.06, 121)
        fy = np.array([contact(tissue, probe_at(0.0, y, -depth), config=cfg).force_patient_n[1] for y in ys])
        return float(fy.max()), float(fy.min()), float(ys[np.argmax(fy)] + ys[np.argmin(fy)]) / 2

    thin = BumpTissue(thickness_m=0.020, bump_y_m=(0.03,))
    hi, lo, centre = lobes(thin, 0.006)
    assert hi > 0.0 > lo  # the tissue pushes the probe back before the ridge, forward after it
    assert centre == pytest.approx(0.03, abs=0.001)
    hi2, lo2, _ = lobes(thin, 0.010)  # pressing deeper = more force = a bigger swing
    assert hi2 - lo2 > 1.5 * (hi - lo)
    # thicker tissue (higher BMI) pressed to the same normal force: a weaker swing, weaker
    # still when the thicker layer also smooths the skin over the ridge
    thick = BumpTissue(thickness_m=0.040, bump_y_m=(0.03,))
    smooth = BumpTissue(thickness_m=0.040, bump_y_m=(0.03,), skin_follow=0.2)
    f_thin = contact(thin, probe_at(0, 0.0, -0.006), config=cfg).normal_force_n
    f_thick = contact(thick, probe_at(0, 0.0, -0.012), config=cfg).normal_force_n
    assert f_thick == pytest.approx(f_thin, rel=0.01)
    hi3, lo3, _ = lobes(thick, 0.012)
    hi4, lo4, _ = lobes(smooth, 0.012)
    assert hi3 - lo3 < 0.85 * (hi - lo)
    assert hi4 - lo4 < 0.7 * (hi3 - lo3)


def test_damping_and_friction_act_against_motion() -> None:
    tissue = FlatTissue(0.02)
    still = contact(tissue, probe_at(0, 0, -0.005)).normal_force_n
    pressing = contact(tissue, probe_at(0, 0, -0.005), velocity=(0.0, 0.0, -0.01)).normal_force_n
    leaving = contact(tissue, probe_at(0, 0, -0.005), velocity=(0.0, 0.0, 0.01)).normal_force_n
    assert pressing > still > leaving
    sliding = contact(tissue, probe_at(0, 0, -0.005), velocity=(0.0, 0.02, 0.0))
    assert sliding.force_patient_n[1] == pytest.approx(-0.08 * sliding.normal_force_n, rel=0.01)


# --------------------------------------------------------------------------- sweep planner


def test_force_from_bmi() -> None:
    assert default_force_n(21.0) == 10.0
    assert default_force_n(22.99) == 10.0
    assert default_force_n(23.0) == 15.0
    assert default_force_n(31.0) == 15.0
    with pytest.raises(ValueError):
        default_force_n(math.nan)
    assert SweepConfig.for_subject(25.0).force_n == 15.0


@pytest.mark.parametrize("speed", SEED_SPEEDS_MPS)
def test_sweep_profile(speed: float) -> None:
    cfg = SweepConfig(speed_mps=speed, length_m=0.2, force_n=10.0)
    start = sweep_setpoint(0, cfg)
    assert start.phase == "ramp" and start.force_n == 0.0
    assert np.allclose(start.position_patient_m, 0.0)
    assert np.allclose(start.quat_patient_xyzw, TRANSVERSE_QUAT_XYZW)
    assert sweep_setpoint(250_000_000, cfg).force_n == pytest.approx(5.0)
    assert sweep_setpoint(800_000_000, cfg).phase == "settle"
    end_ns = sweep_duration_ns(cfg)
    assert end_ns / 1e9 == pytest.approx(1.0 + 0.2 / speed + speed / 0.1, rel=1e-9)
    times = np.arange(0, end_ns + 500_000_000, 10_000_000)
    points = [sweep_setpoint(int(t), cfg) for t in times]
    y = np.array([p.position_patient_m[1] for p in points])
    assert np.all(np.diff(y) >= -1e-15)  # monotonic, cranial
    assert y[-1] == pytest.approx(0.2)
    assert points[-1].phase == "done"
    v = np.array([p.velocity_patient_mps[1] for p in points])
    assert v.max() == pytest.approx(speed)
    assert all(p.force_n == 10.0 for p in points if p.phase in ("move", "done"))


def test_sweep_follows_skin_and_stamps_commands() -> None:
    tissue = BumpTissue()
    cfg = SweepConfig(length_m=0.1)
    cmd = sweep_command(5_000_000_000 + 3_000_000_000, 5_000_000_000, cfg, tissue)
    assert cmd.stamp_ns == 8_000_000_000
    y = cmd.position_patient_m[1]
    assert cmd.position_patient_m[2] == pytest.approx(float(tissue.skin_z_m(np.array([0.0]), np.array([y]))[0]))


def test_short_sweep_is_triangular() -> None:
    cfg = SweepConfig(speed_mps=0.04, length_m=0.004, acceleration_mps2=0.1)
    peak = max(sweep_setpoint(int(t), cfg).velocity_patient_mps[1] for t in np.arange(0, 2e9, 1e6))
    assert peak < 0.04
    assert sweep_setpoint(int(5e9), cfg).position_patient_m[1] == pytest.approx(0.004)
