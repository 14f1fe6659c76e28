"""Guidance pure cores: targets (parse, locate in the count) and the servo law (operators/guidance)."""

from __future__ import annotations

import numpy as np
import pytest

from operators.guidance.servo import (
    Servo,
    ServoConfig,
    ServoSample,
    along_error_m,
    converged,
    dither_offset_m,
    lateral_error_m,
    limited_step,
)
from operators.guidance.targets import CountedLevels, TargetError, locate, parse_target


def test_targets_parse_and_normalise() -> None:
    t = parse_target(" l4-L3 ")
    assert (t.name, t.kind, t.vertebrae, t.joint, t.upper) == ("L3-L4", "gap", ("L3", "L4"), "L3-L4", "L3")
    v = parse_target("L3")
    assert (v.kind, v.joint) == ("vertebra", "L3-L4")
    assert parse_target("S1").joint == "L5-S1" and parse_target("L5-S1").vertebrae == ("L5", "S1")


@pytest.mark.parametrize(("text", "words"), [
    ("T12", "outside L1-S1"), ("T12-L1", "outside L1-S1"), ("C7", "outside L1-S1"),
    ("L2-L4", "not neighbours"), ("banana", "not a vertebra"), ("", "not a vertebra")])
def test_bad_targets_say_why(text: str, words: str) -> None:
    with pytest.raises(TargetError, match=words):
        parse_target(text)


def test_locate_in_the_count() -> None:
    count = CountedLevels(("S1", "L5", "L4", "L3"), (0.0, 0.037, 0.077, 0.116),
                          ((0.0, 0.0, 0.01), (0.001, 0.037, 0.012), (0.002, 0.077, 0.014), (0.0, 0.116, 0.01)))
    assert np.allclose(locate(parse_target("L3-L4"), count), [0.001, 0.0965, 0.012])
    assert np.allclose(locate(parse_target("L4"), count), [0.002, 0.077, 0.014])
    with pytest.raises(TargetError, match=r"did not find L2 .*found S1, L5, L4, L3"):
        locate(parse_target("L2-L3"), count)
    with pytest.raises(TargetError, match="no level at all"):
        locate(parse_target("L5"), CountedLevels((), (), ()))


def test_dither_is_a_closed_triangle() -> None:
    cfg = ServoConfig(dither_m=0.01, dither_speed_mps=0.01)
    assert cfg.period_ns == 4_000_000_000
    values = [dither_offset_m(t, cfg) for t in range(0, cfg.period_ns + 1, 100_000_000)]
    assert values[0] == 0.0 and values[-1] == 0.0
    assert max(values) == pytest.approx(0.01) and min(values) == pytest.approx(-0.01)
    assert dither_offset_m(1_000_000_000, cfg) == pytest.approx(0.01)
    assert np.all(np.abs(np.diff(values)) <= 0.001 + 1e-12)  # 10 mm/s over 0.1 s


def _profile(y: np.ndarray, centre: float, half: float) -> np.ndarray:
    return (np.abs(y - centre) < half).astype(float)


def test_along_error_is_the_weighted_centre() -> None:
    cfg = ServoConfig()
    ys = np.linspace(-0.01, 0.01, 41) + 0.100
    p = _profile(ys, 0.103, 0.008)  # a vertebra 3 mm cranial of the base
    samples = [ServoSample(float(y), float(q), None, 5.0) for y, q in zip(ys, p, strict=True)]
    err = along_error_m(samples, 0.100, "vertebra", cfg)
    assert err is not None and 0.001 < err < 0.004
    gap = along_error_m(samples, 0.100, "gap", cfg)  # the gap's weight is the rest: the other way
    assert gap is not None and gap < 0
    none = [ServoSample(float(y), 0.0, None, 5.0) for y in ys]
    assert along_error_m(none, 0.100, "vertebra", cfg) is None


def test_lateral_error_needs_frames_that_show_a_process() -> None:
    cfg = ServoConfig(min_lateral_frames=3)
    seen = [ServoSample(0.1, 0.9, 0.002, 5.0)] * 2 + [ServoSample(0.1, 0.2, 0.010, 5.0)] * 5
    assert lateral_error_m(seen, cfg) is None  # two vertebra frames only
    assert lateral_error_m([*seen, ServoSample(0.1, 0.8, 0.004, 5.0)], cfg) == pytest.approx(0.002)


def test_step_is_limited_and_convergence_rules() -> None:
    cfg = ServoConfig(gain=1.0, max_step_m=0.004)
    dx, dy = limited_step(0.006, 0.008, cfg)
    assert np.hypot(dx, dy) == pytest.approx(0.004) and dy / dx == pytest.approx(0.008 / 0.006)
    assert limited_step(None, 0.001, cfg) == (0.0, pytest.approx(0.001))
    assert converged(0.001, 0.001, "vertebra", cfg)
    assert not converged(None, 0.001, "vertebra", cfg) and converged(None, 0.001, "gap", cfg)
    assert not converged(0.001, None, "gap", cfg) and not converged(0.003, 0.0, "gap", cfg)


def _run_servo(servo: Servo, *, centre_y: float, true_x: float, force_n: float = 5.0,
               probability: float | None = None) -> list[tuple[float, float]]:
    """A perfect robot at the servo's setpoint and a frame every 77 ms of a vertebra 16 mm long."""
    trail = []
    t = servo.start_ns
    next_frame = t
    while servo.outcome is None and t < servo.start_ns + 60_000_000_000:
        x, y = servo.setpoint(t)
        trail.append((x, y))
        if t >= next_frame:
            p = probability if probability is not None else float(abs(y - centre_y) < 0.008)
            servo.add(t, ServoSample(y, p, true_x - x if p >= 0.5 else None, force_n))
            next_frame += 76_923_077
        t += 10_000_000
    return trail


def test_servo_converges_onto_a_vertebra_with_limited_steps() -> None:
    cfg = ServoConfig(max_step_m=0.004)
    servo = Servo(cfg, "vertebra", base_x_m=0.004, base_y_m=0.106, start_ns=0)
    _run_servo(servo, centre_y=0.100, true_x=0.0)
    assert servo.outcome == "converged"
    assert abs(servo.base_y_m - 0.100) <= 0.003 and abs(servo.base_x_m) <= 0.002
    steps = [np.hypot(*u.step_m) for u in servo.updates]
    assert max(steps) <= 0.004 + 1e-12 and len(servo.updates) >= 2


def test_servo_that_cannot_converge_ends_by_its_time_limit() -> None:
    cfg = ServoConfig(time_limit_ns=12_000_000_000)
    servo = Servo(cfg, "vertebra", base_x_m=0.0, base_y_m=0.100, start_ns=5_000_000_000)
    trail = _run_servo(servo, centre_y=0.100, true_x=0.0, probability=0.0)  # nothing in view, ever
    assert servo.outcome == "time_limit"
    assert len(trail) == pytest.approx(1200, abs=2)
    assert all(u.along_m is None for u in servo.updates)
    assert (servo.base_x_m, servo.base_y_m) == (0.0, 0.100)  # no information: no move


def test_servo_over_the_force_limit_moves_nothing_and_stops() -> None:
    cfg = ServoConfig(max_force_n=10.0, max_force_periods=2)
    servo = Servo(cfg, "vertebra", base_x_m=0.003, base_y_m=0.104, start_ns=0)
    _run_servo(servo, centre_y=0.100, true_x=0.0, force_n=14.0)
    assert servo.outcome == "force_limit"
    assert all(u.over_force and u.step_m == (0.0, 0.0) for u in servo.updates)
    assert (servo.base_x_m, servo.base_y_m) == (0.003, 0.104)
