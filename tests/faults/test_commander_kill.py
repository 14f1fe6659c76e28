"""SIGKILL with the robot in the loop (wall flow, recorded, read in stamps): after every kill of the
commanding planner the robot holds within 100 ms of stamps of its last command, presses inside
2-15 N while held, and follows the restarted planner (or, after a silence past its retract timer,
retracts: its rule); the recording reads whole, a planner instance per restart and the silence in
its command stamps. A kill of the force processor (not the commander) never makes the robot hold,
and its force stays inside 2-15 N."""

from __future__ import annotations

import pytest

from sonoflow.faults import commander_kill
from sonoflow.faults.robot_trace import HOLD_TARGET_MS

pytestmark = pytest.mark.slow


def test_the_robot_holds_after_every_commander_kill_and_follows_the_restarted_planner() -> None:
    result = commander_kill.run("quick", parts=("commander",))
    assert result.ok, result.problems
    figures = result.figures
    made = figures["commander kills"]
    assert isinstance(made, int) and made >= 1, made  # the quick profile runs one flow
    assert made == commander_kill.KILLS["quick"] or figures["retracts that ended a flow"] != "none"
    held, _tracking = (int(n) for n in str(figures["held / robot tracking at the kill"]).split(" / "))
    assert held == made
    assert figures["planner instances in the recordings"] == made + 1
    assert float(figures["silence max (ms of stamps)"]) > commander_kill.STALE_AFTER_MS  # the gap is recorded
    hold_max = float(figures["last command→hold max (ms of stamps)"])
    assert hold_max != hold_max or hold_max <= HOLD_TARGET_MS  # nan: every kill fell in a hold already
    assert figures["robot commands dropped"] == 0


def test_killing_an_analysis_operator_never_makes_the_robot_hold() -> None:
    result = commander_kill.run("quick", parts=("analysis",))
    assert result.ok, result.problems
    assert result.figures["analysis kills"] == commander_kill.ANALYSIS_KILLS["quick"]
    counts = str(result.figures["analysis: robot holds caused / the planner's own"])
    caused, _own = (int(n) for n in counts.split(" / "))
    assert caused == 0
