"""SIGSTOP the operator commanding the robot: in wall time (the planner on ``late_ticks: skip``) the
robot holds after every stop it was tracking at, within 100 ms of stamps of the planner's last
command, with the force inside 2-15 N, and tracks again; in sim time the robot says it waits for
the planner and runs on after SIGCONT; a health timeout restarts a frozen operator."""

from __future__ import annotations

import pytest

from sonoflow.faults import operator_stop
from sonoflow.faults.robot_trace import HOLD_TARGET_MS

pytestmark = pytest.mark.slow


def test_every_wall_stop_the_robot_tracked_at_makes_it_hold_in_its_own_stamps() -> None:
    result = operator_stop.run("quick", parts=("wall",))
    assert result.ok, result.problems
    counts = str(result.figures["wall stops held / robot tracking at the stop / made"])
    held, tracking, made = (int(n) for n in counts.split(" / "))
    assert made == operator_stop.STOPS["quick"] and held == tracking >= 1, counts
    assert float(result.figures["last command→hold max (ms of stamps)"]) <= HOLD_TARGET_MS
    assert result.figures["robot commands dropped"] == 0


def test_a_sim_stop_is_waited_for_and_a_frozen_operator_is_restarted() -> None:
    result = operator_stop.run("quick", parts=("sim", "health"))
    assert result.ok, result.problems
    assert result.figures["sim: waiting_for"] == "input command (from planner)"
    assert isinstance(result.figures["health: SIGSTOP→restarted (s)"], float)
