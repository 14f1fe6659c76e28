"""The force sensor's error model: each part measured on what the sensor outputs."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from simrig.ft_sensor import ForceSensor, ForceSensorSpec, bias_std_over_time, psd_slope

ZERO6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def readings(spec: ForceSensorSpec, true: tuple[float, ...], n: int, seed: int = 1, hz: int = 1000) -> np.ndarray:
    sensor = ForceSensor(spec, np.random.default_rng(seed), hz)
    return np.array([sensor.measure(true, k / hz) for k in range(n)])


def only(name: str, values: tuple[float, ...], **more: float) -> ForceSensorSpec:
    return replace(ForceSensorSpec("test"), **{name: values}, **more)  # type: ignore[arg-type]


def test_bias_random_walk_has_a_minus_two_spectrum_and_grows_as_sqrt_t() -> None:
    walk = (0.05, 0.0, 0.0, 0.0, 0.0, 0.0)
    spec = only("bias_walk_per_sqrt_s", walk)
    fx = readings(spec, ZERO6, 60_000)[:, 0]
    slope = psd_slope(fx, 1000.0, (0.5, 20.0))
    print(f"\nbias walk PSD slope 0.5-20 Hz: {slope:.2f}")
    assert -2.3 < slope < -1.7
    for lag_s in (0.1, 1.0):
        lag = round(lag_s * 1000)
        std = float(np.std(fx[lag:] - fx[:-lag]))
        expected = bias_std_over_time(spec, lag_s)[0]
        print(f"bias change over {lag_s} s: std {std:.4f} N, configured {expected:.4f} N")
        assert std == pytest.approx(expected, rel=0.25)


def test_gauss_markov_bias_is_bounded() -> None:
    spec = only("bias_walk_per_sqrt_s", (0.05, 0.0, 0.0, 0.0, 0.0, 0.0), bias_time_constant_s=0.2)
    fx = readings(spec, ZERO6, 40_000)[:, 0]
    stationary = 0.05 * math.sqrt(0.2 / 2.0)
    assert float(np.std(fx[2000:])) == pytest.approx(stationary, rel=0.25)
    assert bias_std_over_time(spec, 100.0)[0] == pytest.approx(stationary, rel=1e-6)
    slope_low = psd_slope(fx, 1000.0, (0.1, 0.3), nperseg=16384)  # below the 0.8 Hz corner: flat
    slope_high = psd_slope(fx, 1000.0, (8.0, 50.0))  # above: a walk
    assert slope_low > -1.0 and slope_high < -1.6


def test_noise_floor_does_not_depend_on_the_force() -> None:
    spec = ForceSensorSpec.ati_gamma()
    light = readings(spec, (0.0, 0.0, 2.0, 0.0, 0.0, 0.0), 5000)
    hard = readings(spec, (0.0, 0.5, 15.0, 0.0, 0.0, 0.0), 5000, seed=2)
    # high-pass by first differences: the drifts vanish, the white part doubles in variance
    std_light = np.std(np.diff(light[:, 2])) / math.sqrt(2)
    std_hard = np.std(np.diff(hard[:, 2])) / math.sqrt(2)
    expected = math.hypot(spec.noise_std[2], spec.resolution[2] / math.sqrt(12))
    print(f"\nATI Gamma Fz noise: {std_light:.4f} N at 2 N, {std_hard:.4f} N at 15 N, model {expected:.4f} N")
    assert std_light == pytest.approx(expected, rel=0.1)
    assert std_hard == pytest.approx(std_light, rel=0.1)


def test_warm_up_follows_its_exponential_from_the_tare() -> None:
    spec = only("warmup_offset", (0.5, 0.5, 0.5, 0.0, 0.0, 0.0), warmup_elapsed_s=0.0, warmup_time_constant_s=2.0)
    fx = readings(spec, ZERO6, 12_000, hz=1000)[:, 0]
    final = fx[-1] / (1 - math.exp(-12.0 / 2.0))
    assert fx[0] == pytest.approx(0.0, abs=1e-3)  # tared at power-on
    assert 0.0 < abs(final) <= 0.5
    for t_s in (1.0, 2.0, 6.0):
        assert fx[round(t_s * 1000)] == pytest.approx(final * (1 - math.exp(-t_s / 2.0)), rel=1e-2, abs=1e-6)


def test_readings_are_quantised_to_the_resolution() -> None:
    spec = ForceSensorSpec.ati_mini45()
    out = readings(spec, (0.3, -1.7, 9.9, 0.01, 0.0, 0.0), 200)
    for axis in range(6):
        steps = out[:, axis] / spec.resolution[axis]
        assert np.allclose(steps, np.round(steps), atol=1e-6)


def test_iiwa_estimate_errs_with_the_pose_and_the_friction_sign() -> None:
    spec = replace(ForceSensorSpec.iiwa_torque(), noise_std=ZERO6, bias_walk_per_sqrt_s=ZERO6, warmup_offset=ZERO6,
                   resolution=ZERO6)
    q0 = [0.0, 0.6, 0.0, -1.3, 0.0, 1.2, 0.0]
    sensor = ForceSensor(spec, np.random.default_rng(5), 1000, 7, q0)
    still = np.array(sensor.measure(ZERO6, 0.0, q0, [0.0] * 7))
    assert np.abs(still).max() < 1e-9  # tared in the start pose
    moved = np.array(sensor.measure(ZERO6, 0.0, [0.3, 0.9, -0.2, -1.0, 0.4, 1.0, 0.2], [0.0] * 7))
    forward = np.array(sensor.measure(ZERO6, 0.0, q0, [0.1] * 7))
    backward = np.array(sensor.measure(ZERO6, 0.0, q0, [-0.1] * 7))
    assert 0.2 < np.linalg.norm(moved[:3]) < 5.0
    assert np.allclose(forward, -backward)  # the friction error flips with the velocity sign
    assert 0.1 < np.linalg.norm(forward[:3]) < 3.0
    # over many random poses the configuration error has the configured RMS
    rng = np.random.default_rng(0)
    poses = rng.uniform(-2.0, 2.0, (400, 7))
    errs = np.array([sensor.measure(ZERO6, 0.0, list(q), [0.0] * 7)[0] for q in poses])
    assert float(np.std(errs)) == pytest.approx(spec.pose_error[0], rel=0.3)


def test_seeded_and_deterministic() -> None:
    spec = ForceSensorSpec.iiwa_torque()
    a = readings(spec, (0.0, 0.0, 10.0, 0.0, 0.0, 0.0), 2000, seed=3)
    b = readings(spec, (0.0, 0.0, 10.0, 0.0, 0.0, 0.0), 2000, seed=3)
    c = readings(spec, (0.0, 0.0, 10.0, 0.0, 0.0, 0.0), 2000, seed=4)
    assert a.tobytes() == b.tobytes() and a.tobytes() != c.tobytes()


def test_presets_and_names() -> None:
    assert ForceSensorSpec.named("ideal").is_ideal
    for name in ("iiwa_torque", "ati_gamma", "ati_mini45"):
        assert not ForceSensorSpec.named(name).is_ideal
    # the joint-torque estimate is an order of magnitude worse than a wrist sensor
    assert ForceSensorSpec.iiwa_torque().noise_std[2] > 10 * ForceSensorSpec.ati_gamma().noise_std[2]
    with pytest.raises(ValueError, match="unknown force sensor"):
        ForceSensorSpec.named("gamma")
    with pytest.raises(ValueError, match="6 values"):
        ForceSensorSpec("x", noise_std=(1.0, 2.0))  # type: ignore[arg-type]
