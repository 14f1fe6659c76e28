"""What every fault scenario needs: a flow started by the real CLI, a Zenoh session beside it, the
processes found in /proc, and waits that end on events with a deadline (never a sleep for correctness).

A scenario writes its flow into a private directory, so the flow's path on the command lines of
its processes tells them apart from any other run on the machine, and the ``finally`` of
:class:`RunningFlow` leaves none of them behind.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import zenoh

from sonoflow.errors import SonoflowError

REPO = Path(__file__).resolve().parents[2]
"""The checkout: the flows name test operators (``tests.operators...``) importable from here."""

START_TIMEOUT_S = 90.0
"""A flow start on a loaded 2-core machine (imports in the zygote, every operator's setup)."""


class ScenarioError(SonoflowError):
    """A scenario could not inject its fault (the flow did not start, a process was not found)."""


class KeyCount:
    """A subscriber's count of a key's messages and its newest payload; wakes a waiter at a count."""

    def __init__(self) -> None:
        self.count = 0
        self.payload = b""
        self.cond = threading.Condition()

    def on_sample(self, sample: Any) -> None:
        payload = sample.payload.to_bytes()
        with self.cond:
            self.count += 1
            self.payload = payload
            self.cond.notify_all()

    def wait_for(self, count: int, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.count >= count, timeout_s)


def wait_for(predicate: Callable[[], bool], timeout_s: float, *, poll_s: float = 0.01) -> bool:
    """Poll a cheap predicate (a process state in /proc) until it holds or the deadline passes."""
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)


def processes(marker: str) -> dict[int, str]:
    """Live (not zombie) sonoflow processes whose command line mentions ``marker``: pid -> cmdline."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if marker in cmdline and "sonoflow." in cmdline and state != "Z":
            found[int(entry.name)] = cmdline
    return found


def process_state(pid: int) -> str:
    """The kernel's one-letter state (R, S, T for stopped, Z); '' once the process is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return ""


@dataclass
class Token:
    """A liveliness change seen by the scenario's own session."""

    at_s: float
    operator: str
    alive: bool


@dataclass
class RunningFlow:
    """A ``sonoflow run`` in a subprocess, with a client session on its router."""

    flow_path: Path
    proc: subprocess.Popen[str]
    namespace: str
    log_path: Path
    session: Any = None
    tokens: list[Token] = field(default_factory=list)
    changed: threading.Condition = field(default_factory=threading.Condition)
    _subs: list[Any] = field(default_factory=list)

    # -- processes --------------------------------------------------------------------------------
    def pid_of(self, operator: str) -> int | None:
        """The node process running ``operator`` (a restarted one has a new pid)."""
        for pid, cmdline in processes(str(self.flow_path)).items():
            if "sonoflow.node" in cmdline and f"--operator {operator} " in cmdline + " ":
                return pid
        return None

    def recorder_pid(self) -> int | None:
        return next((pid for pid, cmd in processes(str(self.flow_path)).items() if "sonoflow.recorder" in cmd), None)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    # -- liveliness -------------------------------------------------------------------------------
    def _on_token(self, sample: zenoh.Sample) -> None:
        op = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.changed:
            self.tokens.append(Token(time.monotonic(), op, sample.kind == zenoh.SampleKind.PUT))
            self.changed.notify_all()

    def wait_token(self, operator: str, *, alive: bool, after_s: float, timeout_s: float) -> float | None:
        """When ``operator``'s token appeared (or went) after ``after_s``; None by the deadline."""
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while True:
                hit = next((t.at_s for t in self.tokens
                            if t.operator == operator and t.alive == alive and t.at_s >= after_s), None)
                left = deadline - time.monotonic()
                if hit is not None or left <= 0 or self.proc.poll() is not None:
                    return hit
                self.changed.wait(left)

    def subscribe(self, key: str, callback: Callable[[zenoh.Sample], None]) -> None:
        self._subs.append(self.session.declare_subscriber(key, callback))

    # -- end --------------------------------------------------------------------------------------
    def stop(self, timeout_s: float = 60.0) -> int:
        """Ctrl-C, as a user would; the launcher stops the flow gracefully."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            return self.proc.wait()

    def kill(self) -> None:
        """No process of this flow outlives the scenario: SIGCONT (a stopped one cannot die of
        SIGTERM) and SIGKILL everything whose command line names the flow."""
        for pid in processes(str(self.flow_path)):
            with suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        if self.proc.poll() is None:
            with suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        wait_for(lambda: not processes(str(self.flow_path)), 5.0, poll_s=0.05)
        for pid in processes(str(self.flow_path)):
            with suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)

    def close_session(self) -> None:
        for sub in self._subs:
            with suppress(Exception):
                sub.undeclare()
        self._subs.clear()
        if self.session is not None:
            with suppress(Exception):
                self.session.close()
            self.session = None


def sonoflow_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "sonoflow.cli", *args]


@contextmanager
def running_flow(workdir: Path, name: str, flow_text: str, *run_args: str) -> Iterator[RunningFlow]:
    """Start ``sonoflow run`` on ``flow_text`` (written to ``workdir/name.yaml``); yield once every
    operator's liveliness token is seen by a session of our own; stop and clean up on the way out."""
    from sonoflow.launcher import runtime_file
    from sonoflow.protocol import alive_key
    from sonoflow.transport import open_client

    flow_path = workdir / f"{name}.yaml"
    flow_path.write_text(flow_text)
    log_path = workdir / f"{name}.log"
    log: IO[str] = log_path.open("w")
    proc = subprocess.Popen(
        sonoflow_argv("run", str(flow_path), *run_args), cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL, text=True, start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    namespace = _namespace_of(flow_text)
    flow = RunningFlow(flow_path=flow_path, proc=proc, namespace=namespace, log_path=log_path)
    try:
        marker = runtime_file(namespace)

        def started() -> bool:
            try:
                return bool(json.loads(marker.read_text())["pid"] == proc.pid)
            except (OSError, ValueError, KeyError):
                return False

        if not wait_for(lambda: started() or proc.poll() is not None, START_TIMEOUT_S, poll_s=0.05) or not started():
            raise ScenarioError(f"flow {name} did not start (exit {proc.poll()}): {log_path.read_text()[-2000:]}")
        flow.session = open_client(json.loads(marker.read_text())["endpoint"])
        flow._subs.append(flow.session.liveliness().declare_subscriber(
            alive_key(namespace), flow._on_token, history=True))
        yield flow
    finally:
        flow.close_session()
        flow.kill()
        log.close()


def _namespace_of(flow_text: str) -> str:
    """The namespace line of a scenario's flow (its flow name when it has none)."""
    fields = dict(line.split(":", 1) for line in flow_text.splitlines() if line and not line[0].isspace()
                  and ":" in line and not line.startswith("#"))
    return (fields.get("namespace") or fields["flow"]).strip()


def percentile(values: list[float], q: float) -> float:
    """The ``q`` quantile (0..1) by nearest rank; nan for no values."""
    if not values:
        return float("nan")
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q * (len(ordered) - 1))))]
