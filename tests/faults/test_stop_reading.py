"""How operator-stop reads a wall run, on made-up stamps: a stop the robot saw, one it ran too far
behind to see, and one it saw but never held at (a failure)."""

from __future__ import annotations

from sonoflow.faults.operator_stop import _read_wall, _RigWatch

MS = 1_000_000


def _watch(*, hold_at_ms: int | None, robot_behind_ms: int) -> _RigWatch:
    """Commands every 10 ms up to 1000 ms; wrench every 10 ms to 3000 ms, arriving ``robot_behind_ms``
    after its stamp; the robot's statuses: track at 0, then hold (if any) and track at 2000 ms."""
    watch = _RigWatch()
    watch.command_stamps = list(range(0, 1001 * MS, 10 * MS))
    watch.forces = [(s + robot_behind_ms * MS, s, 8.0) for s in range(0, 3001 * MS, 10 * MS)]
    watch.modes = [(0.0, 0, "track", "track")]
    if hold_at_ms is not None:
        watch.modes.append((0.0, hold_at_ms * MS, "hold", "stale_command"))
    watch.modes.append((0.0, 2000 * MS, "track", "fresh"))
    return watch


def test_a_seen_stop_gives_the_hold_delay_and_the_force_while_held() -> None:
    problems: list[str] = []
    read = _read_wall(_watch(hold_at_ms=1081, robot_behind_ms=50), [(1005 * MS, 1800 * MS)], problems)
    assert problems == []
    assert read["holds_ms"] == [81.0] and read["hidden"] == 0
    assert read["resume_ms"] == [200.0] and read["force"] == (8.0, 8.0)


def test_a_stop_shorter_than_the_robots_lag_is_hidden_not_failed() -> None:
    problems: list[str] = []
    read = _read_wall(_watch(hold_at_ms=None, robot_behind_ms=2000), [(1005 * MS, 1800 * MS)], problems)
    assert problems == [] and read["hidden"] == 1 and read["holds_ms"] == []


def test_a_seen_stop_without_a_hold_is_a_problem() -> None:
    problems: list[str] = []
    read = _read_wall(_watch(hold_at_ms=None, robot_behind_ms=50), [(1005 * MS, 1800 * MS)], problems)
    assert problems == ["stop 1: the robot did not hold while the planner was stopped"]
    assert read["hidden"] == 0
