"""The simulated rig end to end in real (headless) PyBullet, with short simulated durations.

Measured numbers are printed (``pytest -s``) and asserted against the targets of issue 3;
targets the rig does not meet are marked ``xfail(strict=True)`` with the measured value.
"""

from __future__ import annotations

import functools
import importlib.util
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d

from simrig.controller import ControllerConfig, quat_to_matrix
from simrig.ft_sensor import ForceSensorSpec
from simrig.robot import RigConfig, RobotSim, command_at
from simrig.safety import SafetyConfig, SafetyMode
from simrig.sweep import SEED_SPEEDS_MPS, SweepConfig, sweep_command, sweep_duration_ns
from simrig.tissue_contact import (
    TRANSVERSE_QUAT_XYZW,
    BumpTissue,
    FlatTissue,
    GriddedTissue,
    TissueSurface,
)

FloatArray = NDArray[np.float64]
MS = 1_000_000
FORCE_RMS_FLAT_N = 0.1
FORCE_RMS_SLIDING_N = 0.3
CENTRE_TOLERANCE_M = 0.003

#: Two spinous-process phantoms 35 mm apart (lumbar spacing) under 20 mm of soft tissue.
SPINE = BumpTissue(thickness_m=0.020, bump_y_m=(0.020, 0.055))
SPINE_LENGTH_M = 0.075
#: The same ridges under 40 mm (higher BMI) whose skin shows half as much of them.
THICK_SPINE = BumpTissue(thickness_m=0.040, bump_y_m=(0.020, 0.055), skin_follow=0.2)

HAVE_PATIENT = importlib.util.find_spec("simrig.patient") is not None


@dataclass(frozen=True, eq=False)
class Trace:
    t_s: FloatArray
    y_m: FloatArray
    force_z_n: FloatArray  # sensor: push along the probe axis
    force_y_n: FloatArray  # sensor: tangential along the spine (probe y = patient y)
    true_normal_n: FloatArray  # contact model ground truth
    moving: NDArray[np.bool_]
    wall_s: float


def drive_sweep(sim: RobotSim, cfg: SweepConfig, surface: TissueSurface) -> Trace:
    steps = sweep_duration_ns(cfg) // sim.step_ns
    rows = np.empty((steps, 5))
    start = time.perf_counter()
    for k in range(steps):
        sim.submit_command(sweep_command(sim.sim_time_ns, 0, cfg, surface))
        sim.step(1)
        wrench = sim.probe_wrench()
        rows[k] = (
            sim.sim_time_ns / 1e9,
            sim.patient_from_probe().position_m[1],
            wrench.force_n[2],
            wrench.force_n[1],
            sim.contact().normal_force_n,
        )
    wall = time.perf_counter() - start
    moving = rows[:, 0] > cfg.force_ramp_s + cfg.settle_s
    return Trace(rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3], rows[:, 4], moving, wall)


@functools.cache
def sweep(surface: TissueSurface, speed_mps: float, force_n: float, length_m: float) -> Trace:
    cfg = SweepConfig(speed_mps=speed_mps, length_m=length_m, force_n=force_n)
    with RobotSim(RigConfig(), surface) as sim:
        return drive_sweep(sim, cfg, surface)


def force_rms(trace: Trace, force_n: float) -> float:
    return float(np.sqrt(np.mean((trace.force_z_n[trace.moving] - force_n) ** 2)))


def swings(trace: Trace, bumps_m: tuple[float, ...], detrend_sigma_m: float = 0.0) -> list[tuple[float, float]]:
    """(centre, peak-to-peak) of the tangential swing at each bump, plus the lobe count check.

    The signal is resampled onto a 0.25 mm grid of probe position (like the seed's resampling in
    space); the seed's drift removal is a high-pass, here subtracting a wide Gaussian average.
    """
    y = trace.y_m[trace.moving]
    fy = trace.force_y_n[trace.moving]
    order = np.argsort(y, kind="stable")
    grid = np.arange(y.min(), y.max(), 0.00025)
    signal = np.interp(grid, y[order], fy[order])
    if detrend_sigma_m > 0.0:
        signal = signal - gaussian_filter1d(signal, detrend_sigma_m / 0.00025, mode="nearest")
    out = []
    for bump in bumps_m:
        window = np.abs(grid - bump) < 0.0125
        g, s = grid[window], signal[window]
        hi, lo = int(np.argmax(s)), int(np.argmin(s))
        assert g[hi] < bump < g[lo], "probe-on-patient push peaks before the ridge, pull after it"
        out.append(((g[hi] + g[lo]) / 2.0, float(s[hi] - s[lo])))
    # One swing per bump: with hysteresis of a quarter of the smallest swing around the median
    # (friction offsets the signal), count push-lobe -> pull-lobe transitions.
    band = 0.25 * min(p for _, p in out)
    centred = signal - np.median(signal)
    state, transitions = 0, 0
    for value in centred:
        if value > band:
            state = 1
        elif value < -band:
            transitions += state == 1
            state = -1
    assert transitions == len(bumps_m), f"{transitions} swings for {len(bumps_m)} bumps"
    return out


# --------------------------------------------------------------------------- basics


def test_start_pose_frames_and_gravity_compensation() -> None:
    with RobotSim(RigConfig(), FlatTissue(0.02)) as sim:
        assert sim.sim_time_ns == 0 and sim.step_ns == MS
        pose = sim.patient_from_probe()
        assert pose.position_m == pytest.approx([0.0, 0.0, 0.001], abs=1e-3)
        assert np.allclose(pose.rotation, quat_to_matrix(TRANSVERSE_QUAT_XYZW), atol=1e-3)
        sim.step(300)
        assert sim.sim_time_ns == 300 * MS
        assert sim.safety_mode is SafetyMode.IDLE
        drift = np.linalg.norm(sim.patient_from_probe().position_m - pose.position_m)
        assert drift < 1e-4
        wrench = sim.probe_wrench()
        assert wrench.stamp_ns == 300 * MS
        assert np.abs(wrench.force_n).max() < 0.01  # the probe's 0.4 kg weight is compensated
        joints = sim.joint_state()
        assert joints.positions_rad.shape == (7,) and joints.torques_nm.shape == (7,)
        assert not sim.contact().in_contact


def test_rates_must_divide_evenly() -> None:
    with pytest.raises(ValueError, match="control_hz"):
        RigConfig(controller=ControllerConfig(control_hz=300))
    with pytest.raises(ValueError, match="ft_sensor_hz"):
        RigConfig(ft_sensor_hz=700)
    with pytest.raises(ValueError, match="1e9"):
        RigConfig(physics_hz=3000, ft_sensor_hz=1000, controller=ControllerConfig(control_hz=1000))
    RigConfig(physics_hz=1000, ft_sensor_hz=500, controller=ControllerConfig(control_hz=500))


def test_slower_control_and_sensor_rates_still_hold_force() -> None:
    cfg = RigConfig(ft_sensor_hz=500, controller=ControllerConfig(control_hz=500))
    with RobotSim(cfg, FlatTissue(0.02)) as sim:
        forces = []
        for _ in range(1500):
            t = sim.sim_time_ns
            sim.submit_command(command_at(t, (0, 0, 0), min(10.0, 10.0 * t / 0.5e9)))
            sim.step(1)
            forces.append(sim.probe_wrench().force_n[2])
            assert sim.probe_wrench().stamp_ns % (2 * MS) == 0
    rms = float(np.sqrt(np.mean((np.array(forces[1000:]) - 10.0) ** 2)))
    print(f"\n500 Hz control: force RMS 1.0-1.5 s {rms:.4f} N")
    assert rms <= FORCE_RMS_FLAT_N


def test_flat_tissue_holds_10n() -> None:
    with RobotSim(RigConfig(), FlatTissue(0.02)) as sim:
        sensed, true = [], []
        for _ in range(2000):
            t = sim.sim_time_ns
            sim.submit_command(command_at(t, (0, 0, 0), min(10.0, 10.0 * t / 0.5e9)))
            sim.step(1)
            sensed.append(sim.probe_wrench().force_n[2])
            true.append(sim.contact().normal_force_n)
    settled = np.array(sensed[1000:]) - 10.0
    rms = float(np.sqrt(np.mean(settled**2)))
    rms_true = float(np.sqrt(np.mean((np.array(true[1000:]) - 10.0) ** 2)))
    print(f"\nflat 10 N, 1-2 s: sensor RMS {rms:.4f} N, contact-model RMS {rms_true:.4f} N")
    assert rms <= FORCE_RMS_FLAT_N
    assert rms_true <= FORCE_RMS_FLAT_N


# --------------------------------------------------------------------------- sliding over bumps


def _bump_case(speed: float) -> object:
    return pytest.param(speed, id=f"{speed * 1e3:.0f}mm_s")


@pytest.mark.parametrize("speed", [_bump_case(s) for s in SEED_SPEEDS_MPS])
def test_force_while_sliding_over_spine_phantom(speed: float) -> None:
    trace = sweep(SPINE, speed, 10.0, SPINE_LENGTH_M)
    rms = force_rms(trace, 10.0)
    sim_s = trace.t_s[-1]
    print(
        f"\nphantom {speed * 1e3:.0f} mm/s at 10 N: force RMS {rms:.3f} N ({sim_s:.1f} s sim in {trace.wall_s:.1f} s)"
    )
    assert rms <= FORCE_RMS_SLIDING_N


@pytest.mark.parametrize("speed", [_bump_case(s) for s in SEED_SPEEDS_MPS])
def test_tangential_force_swings_once_per_bump_centred(speed: float) -> None:
    trace = sweep(SPINE, speed, 10.0, SPINE_LENGTH_M)
    found = swings(trace, SPINE.bump_y_m)
    for bump, (centre, pp) in zip(SPINE.bump_y_m, found, strict=True):
        print(
            f"\n{speed * 1e3:.0f} mm/s bump {bump * 1e3:.0f} mm: "
            f"centre {(centre - bump) * 1e3:+.2f} mm, Fy p-p {pp:.2f} N"
        )
        assert abs(centre - bump) <= CENTRE_TOLERANCE_M


def test_tangential_swing_grows_with_force_and_fades_with_thickness() -> None:
    """Seed Fig. 6.8: higher force shows the vertebrae better; higher BMI shows them less."""
    speed = 0.040
    pp = {}
    for name, surface, force in (
        ("2 N", SPINE, 2.0),
        ("10 N", SPINE, 10.0),
        ("15 N", SPINE, 15.0),
        ("15 N thick", THICK_SPINE, 15.0),
    ):
        trace = sweep(surface, speed, force, SPINE_LENGTH_M)
        pp[name] = float(np.mean([p for _, p in swings(trace, surface.bump_y_m)]))
    print("\nFy peak-to-peak at 40 mm/s: " + ", ".join(f"{k} {v:.2f} N" for k, v in pp.items()))
    assert pp["2 N"] < pp["10 N"] < pp["15 N"]
    assert pp["15 N thick"] < pp["15 N"]


# --------------------------------------------------------------------------- safety in the loop


@pytest.mark.parametrize("thickness_m", [0.020, 0.008])
def test_force_step_2_to_15n_stays_under_limit(thickness_m: float) -> None:
    with RobotSim(RigConfig(), FlatTissue(thickness_m)) as sim:
        forces, true = [], []
        for k in range(2500):
            t = sim.sim_time_ns
            setpoint = min(2.0, 2.0 * t / 0.3e9) if k < 1000 else 15.0
            sim.submit_command(command_at(t, (0, 0, 0), setpoint))
            sim.step(1)
            forces.append(sim.probe_wrench().force_n[2])
            true.append(sim.contact().normal_force_n)
        assert sim.last_control is not None
    limit = SafetyConfig().max_force_n
    peak, peak_true = max(forces[1000:]), max(true[1000:])
    print(
        f"\nstep 2->15 N on {thickness_m * 1e3:.0f} mm: peak sensor {peak:.2f} N, contact {peak_true:.2f} N, "
        f"final {forces[-1]:.2f} N"
    )
    assert peak < limit and peak_true < limit
    assert forces[-1] == pytest.approx(15.0, abs=0.1)


def test_setpoint_at_the_limit_never_exceeds_it() -> None:
    with RobotSim(RigConfig(), FlatTissue(0.004)) as sim:
        peak = 0.0
        for _ in range(3000):
            t = sim.sim_time_ns
            sim.submit_command(command_at(t, (0, 0, 0), min(20.0, 20.0 * t / 0.5e9)))
            sim.step(1)
            peak = max(peak, sim.probe_wrench().force_n[2])
    print(f"\n20 N setpoint on 4 mm: peak {peak:.3f} N")
    assert peak <= SafetyConfig().max_force_n


def _settled_sim(config: RigConfig | None = None) -> RobotSim:
    sim = RobotSim(config or RigConfig(), FlatTissue(0.02))
    for _ in range(1000):
        t = sim.sim_time_ns
        sim.submit_command(command_at(t, (0, 0.01 * t / 1e9, 0), min(10.0, 10.0 * t / 0.5e9)))
        sim.step(1)
    return sim


def test_refused_commands_hold_the_pose_with_a_reason() -> None:
    with _settled_sim() as sim:
        sim.pop_events()
        good = sim.patient_from_probe().position_m.copy()
        for position, force, expect in (
            ((np.nan, 0.0, 0.0), 10.0, "non-finite"),
            ((0.0, 0.6, 0.0), 10.0, "workspace"),
            ((0.0, 0.01, 0.0), 25.0, "over the limit"),
        ):
            held = sim.patient_from_probe().position_m.copy()
            for _ in range(200):
                refusal = sim.submit_command(command_at(sim.sim_time_ns, position, force))
                assert refusal is not None and expect in refusal.reason
                sim.step(1)
                assert sim.safety_mode is SafetyMode.HOLD
                assert np.linalg.norm(sim.patient_from_probe().position_m - held) < 5e-4
            decision = sim.last_decision
            assert decision is not None and decision.hold_reason is not None
            assert expect in decision.hold_reason
            assert sim.probe_wrench().force_n[2] == pytest.approx(10.0, abs=0.5)  # still pressing as before
            for _ in range(200):  # a good command resumes tracking
                sim.submit_command(command_at(sim.sim_time_ns, good, 10.0))
                sim.step(1)
            assert sim.safety_mode is SafetyMode.TRACK
        kinds = [e.kind for e in sim.pop_events()]
        assert kinds.count("refused") == 600 and kinds.count("hold") == 3


@pytest.mark.parametrize("fault", ["commands", "force_sensor"])
def test_stale_data_holds_then_retracts(fault: str) -> None:
    cfg = RigConfig(safety=SafetyConfig(retract_after_ns=300 * MS, retract_distance_m=0.03, retract_speed_mps=0.02))
    with _settled_sim(cfg) as sim:
        before = sim.patient_from_probe().position_m.copy()
        if fault == "force_sensor":
            sim.set_force_sensor_frozen(True)
        modes = []
        for _ in range(1400):
            if fault == "force_sensor":
                sim.submit_command(command_at(sim.sim_time_ns, (0, 0.01, 0), 10.0))
            sim.step(1)
            modes.append(sim.safety_mode)
        after = sim.patient_from_probe().position_m
        contact = sim.contact()
    first_hold = modes.index(SafetyMode.HOLD)
    first_retract = modes.index(SafetyMode.RETRACT)
    print(
        f"\nstale {fault}: hold at +{first_hold + 1} ms, retract at +{first_retract + 1} ms, "
        f"lifted {(after[2] - before[2]) * 1e3:.1f} mm, force now {contact.normal_force_n:.2f} N"
    )
    assert first_hold + 1 in (100, 101, 102)  # stale once older than 100 ms (sim time)
    assert all(m is SafetyMode.HOLD for m in modes[first_hold:first_retract])
    assert first_retract - first_hold == 300
    assert after[2] - before[2] > 0.015  # moved away from the patient, along the probe axis
    assert not contact.in_contact


class LedgeTissue:
    """A table edge: 20 mm of tissue up to ``edge_y_m``, nothing (60 mm lower) beyond."""

    def __init__(self, edge_y_m: float) -> None:
        self.edge_y_m = edge_y_m

    def skin_z_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return np.where(np.asarray(y_m) < self.edge_y_m, 0.0, -0.06) + 0.0 * np.asarray(x_m)

    def bone_depth_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return np.full(np.broadcast(x_m, y_m).shape, 0.02)

    def soft_tissue_thickness_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return self.bone_depth_m(x_m, y_m)


def test_loss_of_contact_is_detected_and_holds() -> None:
    surface = LedgeTissue(0.020)
    cfg = SweepConfig(speed_mps=0.02, length_m=0.06, force_n=10.0)
    with RobotSim(RigConfig(), surface) as sim:
        mode_at_edge = None
        z_at_loss = None
        for _ in range(sweep_duration_ns(cfg) // sim.step_ns):
            sim.submit_command(sweep_command(sim.sim_time_ns, 0, cfg, surface))
            sim.step(1)
            events = sim.pop_events()
            if any(e.kind == "contact_lost" for e in events):
                z_at_loss = sim.patient_from_probe().position_m[2]
                mode_at_edge = sim.safety_mode
        final = sim.patient_from_probe().position_m
        speed = float(np.linalg.norm(sim.probe_twist_patient()[:3]))
    assert z_at_loss is not None, "contact loss was not reported"
    assert mode_at_edge is SafetyMode.HOLD
    print(f"\nledge: lost contact at y {final[1] * 1e3:.1f} mm, fell {(z_at_loss - final[2]) * 1e3:.1f} mm more after")
    assert final[1] < 0.035  # stopped near the edge instead of sweeping on
    assert abs(final[2] - z_at_loss) < 0.01 and speed < 1e-3


def test_speed_limit_in_free_air() -> None:
    cfg = RigConfig(safety=SafetyConfig(max_speed_mps=0.03))
    with RobotSim(cfg, None) as sim:
        start = sim.patient_from_probe().position_m.copy()
        target = start + np.array([0.03, 0.05, 0.04])
        speeds = []
        for _ in range(3000):
            sim.submit_command(command_at(sim.sim_time_ns, target, 0.0))
            sim.step(1)
            speeds.append(float(np.linalg.norm(sim.probe_twist_patient()[:3])))
        reached = sim.patient_from_probe().position_m
    print(f"\nfree-air move at limit 30 mm/s: peak speed {max(speeds) * 1e3:.4f} mm/s")
    assert max(speeds) <= 0.03 + 1e-6  # never past the limit (1 um/s of numerical slack)
    assert np.linalg.norm(reached - target) < 1e-3


def test_same_config_gives_identical_traces() -> None:
    def run(force_n: float) -> bytes:
        cfg = SweepConfig(speed_mps=0.04, length_m=0.03, force_n=force_n)
        with RobotSim(RigConfig(), SPINE) as sim:
            rows = []
            for _ in range(1600):
                sim.submit_command(sweep_command(sim.sim_time_ns, 0, cfg, SPINE))
                sim.step(1)
                wrench = sim.probe_wrench()
                rows.append(np.concatenate([wrench.force_n, wrench.torque_nm, sim.joint_state().positions_rad]))
        return np.array(rows).tobytes()

    first = run(10.0)
    assert len(first) == 1600 * 13 * 8
    assert first == run(10.0)
    assert first != run(10.5)  # and the comparison is sensitive


# --------------------------------------------------------------------------- the real patient


@pytest.fixture(scope="module")
def lean_patient() -> tuple[Any, GriddedTissue]:
    if not HAVE_PATIENT:
        pytest.skip("simrig.patient not available")
    from simrig.patient import Patient

    patient = Patient.from_seed(7, bmi=21.0)
    return patient, GriddedTissue.from_surface(
        patient, x_range_m=(-0.03, 0.03), y_range_m=(-0.03, max(0.24, _sweep_end_m(patient) + 0.03)), step_x_m=0.002
    )


def _sweep_end_m(patient: Any) -> float:
    """Sacrum to 20 mm past L1: the sweep follows the subject (issue 9: L1 always inside)."""
    return float(next(v.spinous_y_m for v in patient.vertebrae if v.level == "L1")) + 0.020


def _levels(patient: Any, end_m: float) -> list[tuple[str, float]]:
    """Levels whose whole swing lies inside the sweep (S1 is where it starts)."""
    return [(v.level, v.spinous_y_m) for v in patient.vertebrae if 0.012 < v.spinous_y_m < end_m - 0.012]


@pytest.mark.skipif(not HAVE_PATIENT, reason="simrig.patient not available")
def test_patient_swing_centred_on_each_spinous_process(lean_patient: tuple[Any, GriddedTissue]) -> None:
    patient, surface = lean_patient
    end_m = _sweep_end_m(patient)
    trace = sweep(surface, 0.040, 10.0, end_m)
    levels = _levels(patient, end_m)
    assert [name for name, _ in levels] == ["L5", "L4", "L3", "L2", "L1"]
    found = swings(trace, tuple(y for _, y in levels), detrend_sigma_m=0.015)
    for (name, y), (centre, pp) in zip(levels, found, strict=True):
        print(
            f"\npatient BMI 21, 40 mm/s, {name} at {y * 1e3:.1f} mm: "
            f"centre {(centre - y) * 1e3:+.2f} mm, p-p {pp:.2f} N"
        )
    for (_, y), (centre, _) in zip(levels, found, strict=True):
        assert abs(centre - y) <= CENTRE_TOLERANCE_M


@pytest.mark.skipif(not HAVE_PATIENT, reason="simrig.patient not available")
def test_patient_force_rms_at_20mm_s(lean_patient: tuple[Any, GriddedTissue]) -> None:
    _, surface = lean_patient
    trace = sweep(surface, 0.020, 10.0, 0.12)
    rms = force_rms(trace, 10.0)
    print(f"\npatient BMI 21, 20 mm/s, L5-L3: force RMS {rms:.3f} N")
    assert rms <= FORCE_RMS_SLIDING_N


@pytest.mark.skipif(not HAVE_PATIENT, reason="simrig.patient not available")
def test_patient_force_rms_at_40mm_s(lean_patient: tuple[Any, GriddedTissue]) -> None:
    _, surface = lean_patient
    trace = sweep(surface, 0.040, 10.0, 0.20)
    rms = force_rms(trace, 10.0)
    print(f"\npatient BMI 21, 40 mm/s, L5-L1: force RMS {rms:.3f} N")
    assert rms <= FORCE_RMS_SLIDING_N


# --------------------------------------------------------------------------- a real back, a real sensor


def _hold_trace(config: RigConfig, force_n: float, steps: int = 1500) -> tuple[FloatArray, FloatArray]:
    """Sensed and true push on flat tissue; the last second (after the ramp) of each."""
    with RobotSim(config, FlatTissue(0.02)) as sim:
        sensed, true = [], []
        for _ in range(steps):
            t = sim.sim_time_ns
            sim.submit_command(command_at(t, (0, 0, 0), min(force_n, force_n * t / 0.3e9)))
            sim.step(1)
            sensed.append(sim.probe_wrench().force_n[2])
            true.append(sim.contact().normal_force_n)
    return np.array(sensed[500:]), np.array(true[500:])


def _high_passed_std(signal: FloatArray) -> float:
    return float(np.std(np.diff(signal)) / np.sqrt(2.0))  # first differences: the white part, drifts gone


def test_sensor_noise_floor_does_not_scale_with_the_contact_force() -> None:
    """The issue's complaint: the only noise was the loop's ripple, which scaled with the force.
    With the iiwa's torque estimate the floor is the sensor's: pressing harder raises the SNR."""
    floors = {}
    for force in (2.0, 15.0):
        sensed, true = _hold_trace(RigConfig(force_sensor=ForceSensorSpec.iiwa_torque(), noise_seed=4), force)
        floors[force] = _high_passed_std(sensed)
        print(f"\niiwa estimate at {force:.0f} N: sensed high-pass std {floors[force]:.3f} N, "
              f"mean true force {true.mean():.2f} N")
    expected = ForceSensorSpec.iiwa_torque().noise_std[2]
    assert floors[2.0] == pytest.approx(expected, rel=0.3)
    assert floors[15.0] == pytest.approx(floors[2.0], rel=0.2)


def test_realistic_sweep_sticks_and_slips_and_still_holds_its_force() -> None:
    cfg = SweepConfig(speed_mps=0.020, length_m=0.04, force_n=10.0)
    with RobotSim(RigConfig.realistic(noise_seed=2), SPINE) as sim:
        trace = drive_sweep(sim, cfg, SPINE)
        state = sim.tissue_state
        assert state is not None and state.skin is not None
        slips = state.skin.slip_events
        mode = sim.safety_mode
    rms_true = float(np.sqrt(np.mean((trace.true_normal_n[trace.moving] - 10.0) ** 2)))
    rms_sensed = force_rms(trace, 10.0)
    moving_s = float(trace.t_s[trace.moving][-1] - trace.t_s[trace.moving][0])
    print(f"\nrealistic 20 mm/s sweep at 10 N: {slips} slips in {moving_s:.1f} s, Fz RMS sensed {rms_sensed:.3f} N, "
          f"true {rms_true:.3f} N")
    assert mode is SafetyMode.TRACK
    assert slips >= 3  # the skin breaks loose again and again, not once
    assert rms_true < 1.0 and rms_sensed < 1.0


def test_realistic_rig_is_deterministic_per_noise_seed() -> None:
    def run(seed: int) -> bytes:
        cfg = SweepConfig(speed_mps=0.04, length_m=0.02, force_n=10.0)
        with RobotSim(RigConfig.realistic("iiwa_torque", noise_seed=seed, breathing=True), SPINE) as sim:
            rows = []
            for _ in range(900):
                sim.submit_command(sweep_command(sim.sim_time_ns, 0, cfg, SPINE))
                sim.step(1)
                rows.append(np.concatenate([sim.probe_wrench().force_n, sim.joint_state().positions_rad]))
        return np.array(rows).tobytes()

    first = run(1)
    assert first == run(1)
    assert first != run(2)
