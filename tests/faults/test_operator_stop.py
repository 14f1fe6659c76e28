"""SIGSTOP the operator commanding the robot: in sim time the robot says it waits for the planner
and runs on after SIGCONT; a health timeout restarts a frozen operator; in wall time every stop the
robot could see (it was not running behind by more than the stop) makes it hold and track again."""

from __future__ import annotations

import pytest

from sonoflow.faults import operator_stop

pytestmark = pytest.mark.slow


def test_stops_are_held_waited_for_and_a_frozen_operator_is_restarted() -> None:
    result = operator_stop.run("quick")
    assert result.ok, result.problems
    assert result.figures["sim: waiting_for"] == "input command (from planner)"
    assert isinstance(result.figures["health: SIGSTOP→restarted (s)"], float)
    counts = str(result.figures["wall stops held / seen / hidden by robot lag"])
    held, seen, hidden = (int(n) for n in counts.split(" / "))
    assert held == seen and seen + hidden == operator_stop.STOPS["quick"]
