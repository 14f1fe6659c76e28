"""Late wall ticks: ``catch_up`` fires every missed tick with its own stamp, ``skip`` fires the newest
due one and counts the rest; sim time is unaffected. A fake wall clock makes ticks late without sleeping."""

from __future__ import annotations

from typing import Any

import pytest

from sonoflow.messages import stamp_ns_of
from sonoflow.timers import Timers

MS = 1_000_000
T0_NS = 1_765_000_000_000 * MS  # a wall-clock instant on a 10 ms boundary


class FakeWall:
    def __init__(self, now_ns: int) -> None:
        self.now_ns = now_ns

    def __call__(self) -> int:
        return self.now_ns


def _stamps(fired: list[tuple[str, Any]]) -> list[tuple[str, int]]:
    return [(port, (stamp_ns_of(msg) or 0) - T0_NS) for port, msg in fired]


def _wall(late_ticks: str, periods_ms: dict[str, int], start_ns: int = T0_NS) -> tuple[Timers, FakeWall]:
    wall = FakeWall(start_ns)
    timers = Timers({p: ms * MS for p, ms in periods_ms.items()}, clock="wall",
                    late_ticks=late_ticks, wall_ns=wall)  # type: ignore[arg-type]
    timers.start()
    return timers, wall


def test_catch_up_is_the_default_and_fires_every_missed_tick_with_its_stamp() -> None:
    timers, wall = _wall("catch_up", {"tick": 10})
    assert Timers({"tick": 10 * MS}).late_ticks == "catch_up"
    wall.now_ns = T0_NS + 35 * MS  # frozen for 3.5 periods
    assert _stamps(timers.due()) == [("tick", s * MS) for s in (0, 10, 20, 30)]
    assert timers.skipped_total == 0


def test_skip_fires_only_the_newest_due_tick_and_counts_the_missed_ones() -> None:
    timers, wall = _wall("skip", {"tick": 10})
    wall.now_ns = T0_NS + 3_005 * MS  # a 3 s SIGSTOP
    fired = timers.due()
    assert _stamps(fired) == [("tick", 3_000 * MS)]  # the newest boundary at or before now
    assert fired[0][1].index == (T0_NS + 3_000 * MS) // (10 * MS)
    assert timers.skipped == {"tick": 300} and timers.skipped_total == 300
    assert timers.due() == []  # the next boundary has not come yet
    assert timers.next_stamp_ns("tick") == T0_NS + 3_010 * MS


def test_skip_leaves_punctual_ticks_alone() -> None:
    timers, wall = _wall("skip", {"tick": 10})
    fired: list[tuple[str, int]] = []
    for step_ms in (0, 10, 20, 29, 30, 41):  # each tick fires before the next is due (41: 1 ms late)
        wall.now_ns = T0_NS + step_ms * MS
        fired += _stamps(timers.due())
    assert fired == [("tick", s * MS) for s in (0, 10, 20, 30, 40)]
    assert timers.skipped_total == 0


def test_skip_counts_per_timer_ties_go_in_port_order_and_no_stamp_is_in_the_future() -> None:
    timers, wall = _wall("skip", {"fast": 10, "slow": 25})
    wall.now_ns = T0_NS + 107 * MS
    fired = _stamps(timers.due())
    assert fired == [("fast", 100 * MS), ("slow", 100 * MS)]
    assert timers.skipped == {"fast": 10, "slow": 4}
    assert all(stamp <= wall.now_ns - T0_NS for _, stamp in fired)


def test_skip_has_no_effect_in_sim_time() -> None:
    timers = Timers({"tick": 10 * MS}, clock="sim", rate=None, late_ticks="skip")
    timers.start()
    timers.skip_late(10**15)
    assert [timers.pop("tick").index for _ in range(3)] == [0, 1, 2]
    assert timers.skipped_total == 0


def test_an_unknown_late_ticks_policy_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="late_ticks 'drop': give one of catch_up, skip"):
        Timers({"tick": 10 * MS}, clock="wall", late_ticks="drop")  # type: ignore[arg-type]


FLOW = """\
flow: late
operators:
  - id: planner
    use: simrig.ops.sweep_planner:SweepPlanner
    inputs: {tick: timer/hz/100}
    late_ticks: skip
  - id: robot
    use: simrig.ops.robot_rig:RobotRig
    inputs: {command: planner/command, tick: timer/hz/100}
"""


def test_the_flow_setting_reaches_the_operator_spec_and_defaults_to_catch_up() -> None:
    from sonoflow.flow import parse_flow

    flow = parse_flow(FLOW)
    assert flow.operators["planner"].late_ticks == "skip"
    assert flow.operators["robot"].late_ticks == "catch_up"


def test_skipped_ticks_travel_in_the_status_and_show_on_the_board() -> None:
    import io
    from pathlib import Path

    from sonoflow.flow import load_flow
    from sonoflow.launcher import Child, Console, Launcher
    from sonoflow.protocol import Status

    demo = Path(__file__).resolve().parents[2] / "flows" / "demo.yaml"
    flow = load_flow(demo)
    launcher = Launcher(flow, flow_path=str(demo), console=Console(io.StringIO()))
    launcher.children["source"] = Child(id="source", argv=[], spec=flow.operators["source"])
    wire = Status(id="source", state="running", skipped_ticks=299).encode()
    status = Status.decode(wire)
    assert status is not None and status.skipped_ticks == 299
    launcher.board.latest["source"] = status
    assert any("skipped 299 late ticks" in line for line in launcher.status_lines())
