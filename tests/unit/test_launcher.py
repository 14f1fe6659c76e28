"""The launcher's end-of-flow bookkeeping, on real (short-lived) processes, without Zenoh."""

from __future__ import annotations

import io
import subprocess
import sys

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
