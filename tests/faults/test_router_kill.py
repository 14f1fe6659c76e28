"""SIGKILL the router of a `--connect` flow and bring it back: every operator's token goes with it
and comes back (the clients reconnect by themselves), and the planner's commands flow again. The
robot's hold and retract during the outage are figures: whether their status events survive
depends on how far the robot runs behind the wall clock."""

from __future__ import annotations

import pytest

from sonoflow.faults import router_kill

pytestmark = pytest.mark.slow


def test_operators_lose_the_router_and_reconnect_when_it_returns() -> None:
    result = router_kill.run("quick")
    assert result.ok, result.problems
    assert result.figures["router kills"] == router_kill.KILLS["quick"]
    assert isinstance(result.figures["router back→every operator reconnected, max (s)"], float)
    assert isinstance(result.figures["router back→commands flow, max (s)"], float)
