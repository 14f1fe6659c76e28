"""The guidance state machine (operators/guidance/core.py) against a perfect robot, without Zenoh:
the stages in order, a bad target, a target the count did not find, a servo that cannot converge."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from operators.guidance.core import GuidanceCore, GuidanceSettings
from operators.guidance.servo import ServoConfig
from operators.guidance.targets import CountedLevels
from simrig.controller import quat_to_matrix
from simrig.sweep import SweepConfig

TICK_NS = 10_000_000
FRAME_NS = 76_923_077
TIPS = {"S1": 0.0, "L5": 0.037, "L4": 0.077, "L3": 0.116}


class FlatBack:
    """Skin at z = 0 everywhere."""

    def skin_z_m(self, x: Any, y: Any) -> np.ndarray:
        return np.zeros_like(np.asarray(x, dtype=np.float64))


def vertebra_probability(y_m: float) -> float:
    """1 over a spinous process (8 mm either side of each tip), 0 over the gaps."""
    return float(any(abs(y_m - tip) < 0.008 for tip in TIPS.values()))


def settings(target: str, **servo: Any) -> GuidanceSettings:
    return GuidanceSettings(
        target=target, sweep=SweepConfig(speed_mps=0.02, length_m=0.13, force_n=10.0),
        servo=ServoConfig(**servo), sagittal_length_m=0.02, sagittal_speed_mps=0.01)


def run(core: GuidanceCore, *, count: CountedLevels | None, probability: Any = vertebra_probability,
        true_x_m: float = 0.0, limit_s: float = 120.0) -> list[tuple[int, str, Any]]:
    """Tick the core with a robot that is where it was told, pressing as hard as it was told."""
    trail = []
    next_frame = 0
    t = 0
    while not core.finished and t < limit_s * 1e9:
        command = core.step(t)
        trail.append((t, core.stage, command))
        if command is not None:
            rotation = quat_to_matrix(command.quat_xyzw)
            core.observe_pose(t, command.position_m, rotation)
            core.observe_force(command.force_n)
            if t >= next_frame:
                x, y = float(command.position_m[0]), float(command.position_m[1])
                p = probability(y)
                lateral_probe = (true_x_m - x) / rotation[0, 0] if p >= 0.5 else None
                core.observe_frame(t, p, lateral_probe)
                next_frame += FRAME_NS
        ready = core.count_ready_at_ns()
        if core.needs_count and ready is not None and t >= ready:
            core.set_count(t, count)
        t += TICK_NS
    return trail


def counted(*levels: str, error_m: float = 0.0) -> CountedLevels:
    return CountedLevels(tuple(levels), tuple(TIPS[v] + error_m for v in levels),
                         tuple((0.0, TIPS[v] + error_m, 0.0) for v in levels))


def stages_in_order(trail: list[tuple[int, str, Any]]) -> list[str]:
    out: list[str] = []
    for _, stage, _ in trail:
        if not out or out[-1] != stage:
            out.append(stage)
    return out


def test_the_stages_in_order_and_the_servo_corrects_the_count() -> None:
    core = GuidanceCore(settings("L3-L4"), FlatBack())
    trail = run(core, count=counted("S1", "L5", "L4", "L3", error_m=0.004), true_x_m=0.002)
    assert stages_in_order(trail) == [
        "sweep", "count", "return", "servo", "lift_left", "transit_left", "descend_left", "contact_left",
        "sagittal_left", "lift_right", "transit_right", "descend_right", "contact_right", "sagittal_right",
        "retract", "done"]
    report = core.report()
    assert report["outcome"] == "done" and report["reason"] == ""
    servo = report["servo"]
    assert servo["outcome"] == "converged"
    gap_y = 0.5 * (TIPS["L4"] + TIPS["L3"])
    base_x, base_y = servo["final_base_m"]
    assert abs(base_y - gap_y) < abs(gap_y + 0.004 - gap_y)  # closer than the count's 4 mm
    assert abs(base_x - 0.002) <= 0.0015
    sides = [s["side"] for s in report["sagittal"]]
    assert sides == ["left", "right"]
    left, right = report["sagittal"]
    assert left["plane_x_m"] < base_x < right["plane_x_m"]
    assert left["start_ns"] < left["end_ns"] < right["start_ns"] < right["end_ns"]
    # the sagittal sweeps press with the configured 2 N, along the spine, over the joint
    sag = [c for _, s, c in trail if s == "sagittal_left"]
    assert all(c.force_n == 2.0 for c in sag)
    ys = [float(c.position_m[1]) for c in sag]
    assert max(ys) - min(ys) == pytest.approx(0.02, abs=1e-3)
    assert abs(0.5 * (max(ys) + min(ys)) - left["centre_y_m"]) < 1e-3
    # the probe ends lifted off the skin under a pose command
    last = trail[-2][2]
    assert last.force_n == 0.0 and last.position_m[2] == pytest.approx(0.03)


def test_a_target_outside_l1_s1_retracts_at_once_with_the_reason() -> None:
    core = GuidanceCore(settings("T12-L1"), FlatBack())
    trail = run(core, count=None)
    assert stages_in_order(trail) == ["retract", "failed"]
    assert "outside L1-S1" in core.reason and core.failed_stage == "target"
    assert all(c is None or c.force_n == 0.0 for _, _, c in trail)
    assert trail[-1][0] < 2e9  # no sweep


def test_a_target_the_count_did_not_find() -> None:
    core = GuidanceCore(settings("L2-L3"), FlatBack())
    trail = run(core, count=counted("S1", "L5", "L4", "L3"))
    assert stages_in_order(trail) == ["sweep", "count", "retract", "failed"]
    assert "did not find L2" in core.reason
    assert core.report()["servo"]["outcome"] == "not_run"


def test_no_count_at_all() -> None:
    core = GuidanceCore(settings("L4"), FlatBack())
    run(core, count=None)
    assert core.stage == "failed" and core.reason.startswith("level count:")


def test_a_servo_that_cannot_converge_ends_the_guidance() -> None:
    core = GuidanceCore(settings("L3", time_limit_ns=9_000_000_000), FlatBack())
    trail = run(core, count=counted("S1", "L5", "L4", "L3"), probability=lambda y: 0.0)
    assert stages_in_order(trail) == ["sweep", "count", "return", "servo", "retract", "failed"]
    assert "time limit without converging" in core.reason and "along unknown" in core.reason
    servo = [t for t, s, _ in trail if s == "servo"]
    assert (servo[-1] - servo[0]) / 1e9 == pytest.approx(9.0, abs=0.02)
    assert core.report()["servo"]["outcome"] == "time_limit"


def test_contact_ramps_the_force_up_before_the_sweep() -> None:
    core = GuidanceCore(settings("L3-L4"), FlatBack())
    trail = run(core, count=counted("S1", "L5", "L4", "L3"))
    forces = [c.force_n for _, s, c in trail if s == "contact_left"]
    assert forces[0] < 0.1 and forces[-1] == pytest.approx(2.0)
    assert np.all(np.diff(forces) >= -1e-12)
    descend = [c for _, s, c in trail if s == "descend_left"]
    assert len(descend) >= 20  # the probe settles 0.2 s at the goal before the force takes over
    assert all(c.force_n == 0.0 and c.position_m[2] == pytest.approx(0.003) for c in descend[1:])  # [0]: the transit's


def test_a_hold_of_the_robots_own_ends_the_guidance() -> None:
    core = GuidanceCore(settings("L3-L4"), FlatBack())
    for t in range(0, 2_000_000_000, TICK_NS):
        command = core.step(t)
        assert command is not None
        core.observe_pose(t, command.position_m, quat_to_matrix(command.quat_xyzw))
    core.observe_rig(2_000_000_000, "hold", "mode", "contact lost")
    assert core.stage == "retract" and "contact lost" in core.reason and core.failed_stage == "sweep"
    t = 2_000_000_000
    while not core.finished and t < 20e9:  # the robot never moves again: the retract times out
        core.step(t)
        t += TICK_NS
    assert core.finished and core.stage == "failed" and "did not reach the retract pose" in core.retract_note
    assert core.report()["rig_events"][0]["reason"] == "contact lost"


def test_the_report_is_plain_json() -> None:
    import json

    core = GuidanceCore(settings("L3-L4"), FlatBack())
    run(core, count=counted("S1", "L5", "L4", "L3"))
    text = json.dumps(core.report(), sort_keys=True)
    assert not math.isnan(json.loads(text)["servo"]["along_error_mm"])
