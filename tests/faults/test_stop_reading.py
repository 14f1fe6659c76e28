"""How the robot-in-the-loop scenarios read a recording, on made-up stamps: a stop the robot held
at, one it was not tracking at (not seen), one it never held at and one it retracted at (failures),
and the commander's own silences told apart from the injected ones."""

from __future__ import annotations

from sonoflow.faults.operator_stop import _read_stops
from sonoflow.faults.robot_trace import RobotTrace, check_hold, command_gaps, holds_in, read_hold, seen

MS = 1_000_000


def _trace(*, hold_at_ms: int | None, retract_at_ms: int | None = None, force_n: float = 8.0) -> RobotTrace:
    """Commands every 10 ms to 1000 ms, silent until 1510 ms, then on to 3000 ms; wrench every 10 ms;
    the robot tracks from 0, holds (if it does) and tracks again 10 ms before the next command."""
    trace = RobotTrace()
    trace.commands = [*range(0, 1001 * MS, 10 * MS), *range(1510 * MS, 3001 * MS, 10 * MS)]
    trace.forces = [(s, force_n) for s in range(0, 3001 * MS, 10 * MS)]
    trace.events = [(0, "track", "following commands")]
    if hold_at_ms is not None:
        trace.events += [(hold_at_ms * MS, "stale_command", "data older than the stale limit"),
                         (hold_at_ms * MS, "hold", "stale_command")]
    if retract_at_ms is not None:
        trace.events.append((retract_at_ms * MS, "retract", "stale past retract_after_ns"))
    else:
        trace.events.append((1500 * MS, "track", "following commands"))
    return trace


def test_a_held_stop_gives_the_hold_delay_the_force_while_held_and_the_silence() -> None:
    reading = read_hold(_trace(hold_at_ms=1081), 1005 * MS)
    assert seen(reading) and reading.mode_before == "track"
    assert reading.hold_ms == 81.0 and reading.gap_ms == 510.0 and reading.back_ms == -10.0
    assert reading.force_hold_n == (8.0, 8.0) and reading.retract_ns is None
    problems: list[str] = []
    read = _read_stops(_trace(hold_at_ms=1081), [(1005 * MS, 1505 * MS)], problems)
    assert problems == [] and read["other_holds"].startswith("0 ")


def test_a_stop_while_the_robot_was_not_pressing_is_not_seen() -> None:
    reading = read_hold(_trace(hold_at_ms=1081, force_n=0.3), 1005 * MS)
    assert not seen(reading)
    problems: list[str] = []
    _read_stops(_trace(hold_at_ms=1081, force_n=0.3), [(1005 * MS, 1505 * MS)], problems)
    assert problems == ["the robot was tracking at none of the stops"]


def test_no_hold_a_retract_or_a_force_outside_the_band_are_problems() -> None:
    problems: list[str] = []
    check_hold(read_hold(_trace(hold_at_ms=None), 1005 * MS), "stop 1", problems, retract_ok=False)
    assert problems == ["stop 1: the robot did not hold after the commander's last command"]
    problems.clear()
    retracted = read_hold(_trace(hold_at_ms=1081, retract_at_ms=2081), 1005 * MS)
    assert retracted.retract_ns == 2081 * MS and retracted.force_hold_n == (8.0, 8.0)
    check_hold(retracted, "kill 1", problems, retract_ok=False)
    assert problems == ["kill 1: the robot retracted (1000 ms of stamps after its hold)"]
    problems.clear()
    check_hold(retracted, "kill 1", problems, retract_ok=True)
    assert problems == []
    check_hold(read_hold(_trace(hold_at_ms=1081, force_n=16.0), 1005 * MS), "stop 2", problems, retract_ok=False)
    assert problems == ["stop 2: force while held 16.0-16.0 N, outside 2-15 N"]


def test_the_commanders_own_silences_are_told_apart_from_the_injected_one() -> None:
    trace = _trace(hold_at_ms=1081)
    assert command_gaps(trace, 80 * MS) == [(1000 * MS, 510 * MS)]
    assert command_gaps(trace, 80 * MS, skip=[(1000 * MS, 1510 * MS)]) == []
    assert holds_in(trace, 0, 3000 * MS, 80 * MS) == [(1081 * MS, "stale_command", True)]
    trace.events.append((2500 * MS, "hold", "stale_force"))  # not the commander's silence
    assert holds_in(trace, 2000 * MS, 3000 * MS, 80 * MS) == [(2500 * MS, "stale_force", False)]


def test_a_commander_kill_may_retract_the_robot_only_after_a_silence_past_its_timers() -> None:
    from sonoflow.faults.commander_kill import _judge_kill

    held = read_hold(_trace(hold_at_ms=1081), 1005 * MS)  # silent 510 ms: it must track again
    problems: list[str] = []
    _judge_kill(held, "kill 1", problems)
    assert problems == []
    long = _trace(hold_at_ms=1081, retract_at_ms=2081)
    long.commands = [s for s in long.commands if not 1000 * MS < s < 2200 * MS]  # silent 1200 ms
    _judge_kill(read_hold(long, 1005 * MS), "kill 2", problems)
    assert problems == []  # its rule: retract
    early = _trace(hold_at_ms=1081, retract_at_ms=1300)  # silent 510 ms, yet retracted
    _judge_kill(read_hold(early, 1005 * MS), "kill 3", problems)
    assert problems == ["kill 3: the robot retracted (219 ms of stamps after its hold)"]
