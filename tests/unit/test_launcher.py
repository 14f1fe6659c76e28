"""The launcher's end-of-flow bookkeeping, on real (short-lived) processes, without Zenoh."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from sonoflow.flow import load_flow
from sonoflow.launcher import Child, Console, Launcher
from tests.conftest import REPO


def test_a_child_that_exits_after_the_reap_is_reaped_before_the_flow_ends() -> None:
    """Under load an operator can exit between the launcher's reap and its "anything running?" check;
    the flow must not end then, or a clean run leaves that operator without an outcome and exits 1."""
    flow = load_flow(REPO / "flows" / "demo.yaml")
    launcher = Launcher(flow, flow_path=str(REPO / "flows" / "demo.yaml"), console=Console(io.StringIO()))
    spec = next(iter(flow.operators.values()))
    child = Child(id=spec.id, argv=[], spec=spec)
    child.proc = subprocess.Popen([sys.executable, "-c", "pass"])
    launcher.children[child.id] = child
    launcher._reap(0.0)  # still running, or already done: either way the next steps must agree
    child.proc.wait()  # it has exited now, perhaps after the reap
    assert launcher.busy() == (child.exit_code is None)
    launcher._reap(0.0)
    assert not launcher.busy()
    assert child.outcome == "done"


def _gone(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


def test_an_operator_whose_launcher_died_ends_even_without_the_parent_death_signal() -> None:
    """The kernel's parent-death signal was once missed in CI (a node adopted by init ran on); the
    node's parent watch ends it anyway.  Here the "launcher" is a shell that starts the process in
    the background and exits, and nothing arms the parent-death signal."""
    code = ("import sys, threading, time; from sonoflow.node import _watch_parent; "
            "threading.Thread(target=_watch_parent, args=(int(sys.argv[1]),), daemon=True).start(); time.sleep(60)")
    shell = subprocess.run(["sh", "-c", f'"{sys.executable}" -c "{code}" $$ >/dev/null 2>&1 & echo $!'],
                           cwd=REPO, capture_output=True, text=True, check=True, timeout=30)
    pid = int(shell.stdout.strip())
    deadline = time.monotonic() + 20.0
    while not _gone(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    if not _gone(pid):
        os.kill(pid, signal.SIGKILL)
        raise AssertionError(f"process {pid} outlived its parent by 20 s")


def test_ticks_behind_the_wall_clock_are_reported_on_the_board_and_at_the_end() -> None:
    """A simulated robot slower than real time in a wall flow: its safety timers run late by as much,
    which nothing said before (the fault suite's SIGSTOPs were hidden 20-116 s behind)."""
    from sonoflow.launcher import BEHIND_WARN_MS
    from sonoflow.protocol import Status

    flow = load_flow(REPO / "flows" / "demo.yaml")
    launcher = Launcher(flow, flow_path=str(REPO / "flows" / "demo.yaml"), console=Console(io.StringIO()))
    assert launcher.behind_summary() is None
    wire = Status(id="robot", state="running", behind_ms=20_300.0).encode()
    launcher.board.latest["robot"] = Status.decode(wire)  # type: ignore[assignment]
    launcher.board.latest["source"] = Status(id="source", state="running", behind_ms=BEHIND_WARN_MS / 2)
    summary = launcher.behind_summary()
    assert summary is not None and "robot up to 20.3 s" in summary and "source" not in summary
