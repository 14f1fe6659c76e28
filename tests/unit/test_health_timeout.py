"""health_timeout_s: the flow setting (located errors for bad values) and the launcher's check,
which kills an instance whose status heartbeats stopped (a frozen process keeps its token)."""

from __future__ import annotations

import io
import signal
import subprocess
import sys
import time

import pytest

from sonoflow.errors import FlowError
from sonoflow.flow import parse_flow
from sonoflow.launcher import Child, Console, Launcher
from sonoflow.protocol import Status

FLOW = """\
flow: health
operators:
  - id: source
    use: operators.demo:DemoSource
    inputs: {{frame_tick: timer/hz/30, sample_tick: timer/ms/4}}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    inputs: {{signal: source/signal}}
    restart: {{policy: on-failure, max: 1}}
{health}
"""


def test_health_timeout_is_read_per_operator_and_absent_by_default() -> None:
    flow = parse_flow(FLOW.format(health="    health_timeout_s: 2"))
    assert flow.operators["filter"].health_timeout_s == 2.0
    assert flow.operators["source"].health_timeout_s is None


@pytest.mark.parametrize("value", ["0", "-1.5", "soon", "[1]"])
def test_a_bad_health_timeout_is_located(value: str) -> None:
    with pytest.raises(FlowError) as info:
        parse_flow(FLOW.format(health=f"    health_timeout_s: {value}"), source="health.yaml")
    message = str(info.value)
    assert "health.yaml:10:" in message and "operators[1].health_timeout_s" in message, message


def _launcher_with(limit: float | None) -> tuple[Launcher, Child, io.StringIO]:
    flow = parse_flow(FLOW.format(health="" if limit is None else f"    health_timeout_s: {limit}"))
    out = io.StringIO()
    launcher = Launcher(flow, flow_path="health.yaml", console=Console(out))
    spec = flow.operators["filter"]
    child = Child(id=spec.id, argv=[], spec=spec)
    child.proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], start_new_session=True)
    child.started_at = time.monotonic() - 10.0
    launcher.children[child.id] = child
    return launcher, child, out


def _beat(launcher: Launcher, child: Child, at_s: float, instance: int = 0) -> None:
    with launcher.board.lock:
        launcher.board.latest[child.id] = Status(id=child.id, state="running", instance=instance)
        launcher.board.seen_at[child.id] = at_s


def test_a_silent_instance_is_killed_and_restarted_by_its_policy() -> None:
    launcher, child, out = _launcher_with(2.0)
    assert child.proc is not None
    try:
        now = time.monotonic()
        _beat(launcher, child, now - 1.0)
        launcher._reap(now)  # within its limit
        assert child.running
        _beat(launcher, child, now - 3.0)
        launcher._reap(now)
        assert child.proc.wait(timeout=10) == -signal.SIGKILL
        assert "[filter] no status for 3.0 s, over its health timeout of 2 s: killing it" in out.getvalue()
        launcher._reap(time.monotonic())
        assert child.outcome == "failed (exit code -9)" and child.restart_at is not None  # on-failure, 1 left
    finally:
        if child.proc.poll() is None:
            child.proc.kill()
            child.proc.wait()


@pytest.mark.parametrize("case", ["no limit", "no heartbeat yet", "an older instance's heartbeat", "stopping"])
def test_no_kill_without_a_limit_a_heartbeat_of_this_instance_or_while_stopping(case: str) -> None:
    launcher, child, _ = _launcher_with(None if case == "no limit" else 2.0)
    assert child.proc is not None
    try:
        now = time.monotonic()
        if case == "an older instance's heartbeat":
            child.instance = 1
        if case != "no heartbeat yet":
            _beat(launcher, child, now - 30.0)
        if case == "stopping":
            launcher.stop_reason = "interrupted"
        launcher._check_health(now)
        assert child.proc.poll() is None
    finally:
        child.proc.kill()
        child.proc.wait()
