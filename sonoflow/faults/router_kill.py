"""SIGKILL the Zenoh router of a multi-host flow (``sonoflow run --connect``), then bring it back on
the same endpoint: does every operator's session come back, and what did the robot do meanwhile?

The router is a process of its own (``sonoflow.transport.open_router``, as compose's router
service). While it is down nothing reaches anyone; our own session (a client of the same router)
sees every operator's liveliness token go. The robot's ticks are local, so the planner's commands
stop arriving and its stale-data hold, then its retract timer (1 s), act on their own; its status
events are read after the router is back (a robot running behind the wall clock publishes them
then; one that keeps up published them into the outage, and they are lost). The router stays down
for DOWN_S; when it is back, each operator's token reappearing is its reconnection, and the
planner's commands flowing again is the flow resuming.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import suppress
from pathlib import Path

from sonoflow.faults import ScenarioResult
from sonoflow.faults.operator_stop import FORCE_BAND_N, _watch, rig_flow
from sonoflow.faults.rig import REPO, ScenarioError, running_flow

NAME = "router-kill"
KILLS = {"quick": 1, "full": 5}
DOWN_S = 2.0
"""How long the router stays dead: past the robot's 80 ms stale limit and its 1 s retract timer."""
RECONNECT_TIMEOUT_S = 60.0
OPERATORS = ("planner", "robot")

ROUTER = """\
import signal, sys
from sonoflow.transport import open_router
session = open_router(sys.argv[1])
print("up", flush=True)
signal.sigwait({signal.SIGTERM, signal.SIGINT})
session.close()
"""


def start_router(endpoint: str) -> subprocess.Popen[str]:
    """A Zenoh router listening on ``endpoint`` in a process of its own, once it listens."""
    proc = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True, start_new_session=True)
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()  # the router prints "up" once it listens
    if line != "up":
        kill_router(proc)
        raise ScenarioError(f"the router did not start: {line!r}")
    return proc


def kill_router(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        with suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()


def run(profile: str = "quick") -> ScenarioResult:
    from sonoflow.transport import free_loopback_endpoint

    kills = KILLS[profile]
    result = ScenarioResult(
        scenario=NAME,
        injected=f"SIGKILL of the Zenoh router of a `--connect` wall flow (planner + robot), {kills} times, "
                 f"down {DOWN_S:g} s each, then a new router on the same endpoint",
        reaction="",
    )
    problems = result.problems
    endpoint = free_loopback_endpoint()
    name = f"faultrouter{os.getpid()}"
    text = rig_flow(name)
    gone_s: list[float] = []
    back_s: list[float] = []
    resumed_s: list[float] = []
    windows: list[tuple[int, int]] = []
    pause = threading.Event()  # never set: its timed wait is the outage
    router = start_router(endpoint)
    with tempfile.TemporaryDirectory(prefix="sonoflow-faults-") as tmp:
        try:
            with running_flow(Path(tmp), name, text, "--connect", endpoint, "--no-record", "--grace", "1") as flow:
                watch = _watch(flow)
                if not watch.wait(lambda: sum(1 for _, _, f in watch.forces if f >= FORCE_BAND_N[0]) >= 20, 120):
                    raise ScenarioError(f"the robot never pressed the skin: {flow.log()[-2000:]}")
                for index in range(kills):
                    os.killpg(router.pid, signal.SIGKILL)
                    t_kill, kill_ns = time.monotonic(), time.time_ns()
                    kill_router(router)
                    gone = [flow.wait_token(op, alive=False, after_s=t_kill, timeout_s=30) for op in OPERATORS]
                    if any(g is None for g in gone):
                        problems.append(f"kill {index + 1}: not every token went with the router")
                    else:
                        gone_s.append(max(g for g in gone if g is not None) - t_kill)
                    pause.wait(DOWN_S)
                    router = start_router(endpoint)
                    t_up, up_ns = time.monotonic(), time.time_ns()
                    windows.append((kill_ns, up_ns))
                    back = [flow.wait_token(op, alive=True, after_s=t_up, timeout_s=RECONNECT_TIMEOUT_S)
                            for op in OPERATORS]
                    if any(b is None for b in back):
                        missing = [op for op, b in zip(OPERATORS, back, strict=True) if b is None]
                        problems.append(f"kill {index + 1}: {missing} did not reconnect within "
                                        f"{RECONNECT_TIMEOUT_S:g} s")
                        break
                    back_s.append(max(b for b in back if b is not None) - t_up)
                    before = watch.commands
                    if not watch.wait(lambda before=before: watch.commands >= before + 20, 30):
                        problems.append(f"kill {index + 1}: the planner's commands did not flow again")
                        break
                    resumed_s.append(time.monotonic() - t_up)
                # The robot's events of the outages, once its stamps have passed them.
                end_ns = windows[-1][1] if windows else time.time_ns()
                watch.wait(lambda: bool(watch.forces) and watch.forces[-1][1] >= end_ns, 120)
                code = flow.stop()
                if code not in (0, 1):
                    problems.append(f"the launcher exited {code}")
        finally:
            kill_router(router)
    with watch.cond:
        modes = list(watch.modes)
    hold_ms = retract_ms = None
    if windows:
        kill_ns, up_ns = windows[0]
        hold = next((s for _, s, m, _ in modes if m == "hold" and kill_ns - 200_000_000 <= s <= up_ns), None)
        retract = next((s for _, s, m, _ in modes if m == "retract" and kill_ns - 200_000_000 <= s <= up_ns), None)
        hold_ms = None if hold is None else round((hold - kill_ns) / 1e6, 1)
        retract_ms = None if retract is None else round((retract - kill_ns) / 1e6, 1)
    result.figures = {
        "router kills": len(windows),
        "kill→every token gone, max (s)": round(max(gone_s, default=float("nan")), 3),
        "router back→every operator reconnected, max (s)": round(max(back_s, default=float("nan")), 3),
        "router back→commands flow, max (s)": round(max(resumed_s, default=float("nan")), 3),
        "robot hold after the kill (ms of stamps)": "not seen" if hold_ms is None else hold_ms,
        "robot retract after the kill (ms of stamps)": "not seen" if retract_ms is None else retract_ms,
        "robot behind the wall clock, most (s)": round(watch.lag_s, 2),
    }
    result.ok = not problems
    result.reaction = (
        f"every operator's token went with the router {len(gone_s)}/{kills} times and came back "
        f"{len(back_s)}/{kills} times (the clients reconnect by themselves); commands flowed again "
        f"{len(resumed_s)}/{kills} times; the robot's first outage: hold "
        f"{'seen' if hold_ms is not None else 'not seen'}, retract {'seen' if retract_ms is not None else 'not seen'}"
    )
    return result
