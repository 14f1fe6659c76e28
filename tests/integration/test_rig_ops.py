"""The rig's operators through the harness: what a planner or a bridge sees on their keys."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from simrig.controller import Pose, quat_to_matrix
from simrig.ops.common import SubjectConfig, pose_from_msg, pose_msg
from simrig.ops.robot_rig import RobotRig
from simrig.ops.sweep_planner import SweepPlanner
from simrig.tissue_contact import TRANSVERSE_QUAT_XYZW
from simrig.ultrasound import ProbeGeometry, render_frame
from sonoflow.harness import run_operator
from sonoflow.messages import ProbeCommand

TICK_NS = 10_000_000


def command(stamp_ns: int, y_m: float, force_n: float) -> Any:
    target = pose_msg(Pose(np.array([0.0, y_m, 0.0]), quat_to_matrix(TRANSVERSE_QUAT_XYZW)), stamp_ns=stamp_ns)
    return ProbeCommand(header=target.header, target=target.pose, force_n=force_n)


def test_bad_commands_are_refused_on_the_status_key_and_the_robot_holds() -> None:
    commands = [command(i * TICK_NS, 0.0, min(10.0, i * 0.2)) for i in range(150)]
    nan = command(150 * TICK_NS, 0.0, 10.0)
    nan.target.position.y = math.nan
    over = command(151 * TICK_NS, 0.0, 35.0)
    commands += [nan, over] + [command(i * TICK_NS, 0.0, 10.0) for i in range(152, 200)]
    out = run_operator(RobotRig, [("command", c) for c in commands], timers={"tick": TICK_NS}, seed=3,
                       config={"max_force_n": 20.0})
    refused = [m for port, m in out if port == "status" and m.event == "refused"]
    assert len(refused) == 2
    assert "non-finite value in command" in refused[0].reason
    assert "force setpoint 35.0 N over the limit 20.0 N" in refused[1].reason
    forces = np.array([m.wrench.force.z for port, m in out if port == "wrench"])
    assert forces.max() < 20.0
    assert abs(forces[-20:].mean() - 10.0) < 0.3  # still pressing at 10 N after the refusals
    poses = [m.pose.position for port, m in out if port == "probe_pose"]
    assert all(math.isfinite(p.y) and abs(p.y) < 0.002 for p in poses)
    assert sum(port == "ground_truth" for port, _ in out) == 1


def test_a_paramedian_sagittal_sweep_holds_its_force_off_the_midline() -> None:
    sweep = {"length_mm": 20, "speed_mm_s": 20, "orientation": "paramedian_sagittal", "force_n": 10.0}
    commands = run_operator(SweepPlanner, config=sweep, timers={"tick": TICK_NS}, seed=3)
    out = run_operator(RobotRig, [("command", c) for _, c in commands], timers={"tick": TICK_NS}, seed=3)
    forces = np.array([m.wrench.force.z for port, m in out if port == "wrench"])
    assert abs(forces[150:].mean() - 10.0) < 0.1 and forces.max() < 20.0
    last = [m.pose for port, m in out if port == "probe_pose"][-1]
    assert abs(last.position.x - 0.015) < 0.002 and abs(last.position.y - 0.020) < 0.002
    along_spine = quat_to_matrix([last.orientation.x, last.orientation.y, last.orientation.z, last.orientation.w])
    assert along_spine[1, 0] > 0.9  # the array (probe x) points cranially (measured 0.97: ~13 deg of tilt)


def test_the_probe_is_placed_where_the_planner_starts_the_sweep() -> None:
    """With ``start_xy_mm: subject`` the probe ramps its force at the subject's drawn start, where the
    planner's first command is; on S1 (the default) it moves there during the ramp."""
    from simrig.patient import Patient

    start_y_m = Patient.from_seed(1).draw.sweep_start_offset_m
    assert start_y_m < -0.008  # far enough from S1 to tell the two apart
    commands = run_operator(SweepPlanner, config={"speed_mm_s": 20}, timers={"tick": TICK_NS}, seed=1)[:100]
    assert commands[0][1].target.position.y == pytest.approx(start_y_m, abs=1e-6)
    placed, rest = ([m.pose.position.y for port, m in run_operator(
        RobotRig, [("command", c) for _, c in commands], timers={"tick": TICK_NS}, seed=1,
        config={"start_xy_mm": start}) if port == "probe_pose"] for start in ("subject", None))
    assert placed[0] == pytest.approx(start_y_m, abs=0.001) and np.ptp(placed) < 0.002
    assert rest[0] == pytest.approx(0.0, abs=0.001) and rest[-1] == pytest.approx(start_y_m, abs=0.002)


def _dark_line_fractions(follow_skin: bool) -> list[float]:
    """Fraction of scanlines with no echo (face off the skin) in frames over the sacral slope, 2 N."""
    sweep = {"length_mm": 40, "speed_mm_s": 40, "orientation": "paramedian_sagittal", "force_n": 2.0,
             "follow_skin": follow_skin}
    commands = run_operator(SweepPlanner, config=sweep, timers={"tick": TICK_NS}, seed=3)
    out = run_operator(RobotRig, [("command", c) for _, c in commands], timers={"tick": TICK_NS}, seed=3)
    patient, probe = SubjectConfig().build(3), ProbeGeometry.linear()
    poses = [m.pose for port, m in out if port == "probe_pose"][120:220:20]
    frames = [render_frame(patient, pose_from_msg(p).matrix, probe, force_n=2.0) for p in poses]
    return [float((f.bmode.max(axis=0) == 0).mean()) for f in frames]


def test_a_sagittal_sweep_pitches_the_array_onto_the_skin_so_no_end_lifts_off() -> None:
    level = _dark_line_fractions(follow_skin=False)
    assert max(level) > 0.05  # the lordotic slope lifts one end of a level 38 mm face at 2 N ...
    assert max(_dark_line_fractions(follow_skin=True)) == 0.0  # ... and not of one on the skin chord
