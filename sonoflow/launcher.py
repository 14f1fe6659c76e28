"""Launcher and supervisor: one process per operator, restart policies, graceful stop, status.

The launcher hosts the embedded Zenoh router (or joins one with ``--connect``), starts the recorder
first and every operator in its own process group, releases them together once each has declared
its liveliness token, and ends the flow when every operator has ended (sources finish, end-of-stream
markers drain the rest) or when asked to stop: sources first, then everyone, then SIGTERM, SIGKILL.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import zenoh

from sonoflow.flow import Flow, OperatorSpec
from sonoflow.node import TRACEBACK_BEGIN, TRACEBACK_END
from sonoflow.protocol import RECORDER_ID, Ack, Control, Status, ack_key, alive_key, control_key, status_key
from sonoflow.security import LAUNCHER_ID, SecureLab
from sonoflow.transport import free_loopback_endpoint, open_client, open_router, put_end
from sonoflow.zygote import ForkedProcess, Zygote

BEHIND_WARN_MS = 1000.0
"""Ticks this late in a wall flow are reported (board, end-of-run warning); a loaded machine's
scheduling alone makes a few hundred ms."""


def runtime_file(namespace: str) -> Path:
    """Where a running flow leaves its router endpoint for ``sonoflow echo``/``hz``."""
    return Path(tempfile.gettempdir()) / f"sonoflow-{os.getuid()}" / f"{namespace}.json"


@dataclass
class Child:
    id: str
    argv: list[str]
    spec: OperatorSpec | None
    proc: subprocess.Popen[bytes] | ForkedProcess | None = None
    instance: int = 0
    restarts: int = 0
    restart_at: float | None = None
    exit_code: int | None = None
    state: str = "starting"
    outcome: str = ""
    started_at: float = 0.0
    reader: threading.Thread | None = None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


@dataclass
class StatusBoard:
    """Latest status per operator from their status keys, plus rates computed here."""

    latest: dict[str, Status] = field(default_factory=dict)
    rate_hz: dict[str, tuple[float, float]] = field(default_factory=dict)
    """Messages per second in and out, over the last status period or so."""
    _prev: dict[str, tuple[float, int, int]] = field(default_factory=dict)
    seen_at: dict[str, float] = field(default_factory=dict)
    """When each operator's latest status came (monotonic s): its heartbeat, for health timeouts."""
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_status(self, sample: zenoh.Sample) -> None:
        status = Status.decode(sample.payload.to_bytes())
        if status is None:
            return
        now = time.monotonic()
        op = status.id
        with self.lock:
            self.latest[op] = status
            self.seen_at[op] = now
            prev = self._prev.get(op)
            n_in, n_out = status.received, status.emitted
            if prev is not None and now - prev[0] >= 0.4:
                dt = now - prev[0]
                self.rate_hz[op] = (max(0.0, (n_in - prev[1]) / dt), max(0.0, (n_out - prev[2]) / dt))
                self._prev[op] = (now, n_in, n_out)
            elif prev is None:
                self._prev[op] = (now, n_in, n_out)


class Console:
    """Serialises log lines and the live status block; redraws the block in place on a terminal."""

    def __init__(self, stream: IO[str]) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.lock = threading.Lock()
        self._block_lines = 0
        self._last_plain = 0.0

    def line(self, text: str) -> None:
        with self.lock:
            self._erase()
            self.stream.write(text + "\n")
            self.stream.flush()

    def status(self, lines: Sequence[str], *, force: bool = False) -> None:
        with self.lock:
            if self.tty:
                self._erase()
                self.stream.write("\n".join(lines) + "\n")
                self._block_lines = len(lines)
            elif force or time.monotonic() - self._last_plain >= 5.0:
                self._last_plain = time.monotonic()
                self.stream.write("\n".join(lines) + "\n")
            self.stream.flush()

    def _erase(self) -> None:
        if self.tty and self._block_lines:
            self.stream.write(f"\x1b[{self._block_lines}F\x1b[J")
            self._block_lines = 0


class Launcher:
    def __init__(
        self,
        flow: Flow,
        *,
        flow_path: str,
        seed_args: Sequence[str] = (),
        record_path: str | None = None,
        duration_s: float | None = None,
        connect: str | None = None,
        grace_s: float = 5.0,
        console: Console | None = None,
        zygote: Zygote | None = None,
        view_port: int | None = None,
        secure: SecureLab | None = None,
    ) -> None:
        self.flow = flow
        self.flow_path = flow_path
        self.common_args = list(seed_args)
        self.record_path = record_path
        self.duration_s = duration_s
        self.connect = connect
        self.grace_s = grace_s
        self.console = console or Console(sys.stderr)
        self.zygote = zygote
        """Forks the operator processes with the imports done (None: plain processes)."""
        self.board = StatusBoard()
        self.alive: set[str] = set()
        self.alive_lock = threading.Lock()
        self.children: dict[str, Child] = {}
        self.recorder: Child | None = None
        self.view_port = view_port
        """Serve the flow's keys to Foxglove on this port (None: no view)."""
        self.view: Child | None = None
        self.secure = secure
        """Mutual TLS (or user/password) and access control (sonoflow/security.py): each process
        connects with its own certificate or password (None: plain TCP on loopback)."""
        self.seen_tracebacks: set[str] = set()
        self.interrupts = 0
        self.stop_reason = ""
        self.failed = False

    # -- processes --------------------------------------------------------------------------------
    def _spawn(self, child: Child) -> None:
        argv = list(child.argv)
        if child.instance:
            argv += ["--instance", str(child.instance), "--no-wait"]
            for key in self._ended_keys():
                argv += ["--ended", key]
        child.proc = None
        if self.zygote is not None and self.zygote.ready():
            try:
                child.proc = self.zygote.spawn(argv)
            except OSError as exc:
                self.console.line(f"[{child.id}] starting it as a plain process: {exc}")
        if child.proc is None:
            child.proc = subprocess.Popen(
                argv,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                start_new_session=True,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        child.exit_code = None
        child.state = "starting"
        child.started_at = time.monotonic()
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc), daemon=True)
        child.reader.start()

    def _pump(self, child: Child, proc: subprocess.Popen[bytes] | ForkedProcess) -> None:
        """Prefix each output line with the operator id; show a traceback once per distinct error."""
        assert proc.stdout is not None
        block: list[str] | None = None
        for raw in proc.stdout:
            text = raw.decode(errors="replace").rstrip("\n")
            if text.startswith(TRACEBACK_BEGIN):
                block = [text]
                continue
            if block is not None:
                if text != TRACEBACK_END:
                    block.append(text)
                    continue
                digest = hashlib.sha256("\n".join(block[1:]).encode()).hexdigest()
                if digest in self.seen_tracebacks:
                    last = next((b for b in reversed(block) if b.strip()), "")
                    self.console.line(f"[{child.id}] failed again with the same error: {last.strip()}")
                else:
                    self.seen_tracebacks.add(digest)
                    self.console.line("\n".join(f"[{child.id}] {b}" for b in block))
                block = None
                continue
            self.console.line(f"[{child.id}] {text}")

    def _ended_keys(self) -> list[str]:
        """Output keys of the operators that have finished: a late subscriber ends those inputs."""
        return [out.key for c in self.children.values() if c.outcome == "done" and c.spec is not None
                for out in c.spec.outputs.values()]

    def _base_argv(self, module: str, identity: str) -> list[str]:
        endpoint = self.secure.client_endpoint(self.endpoint, identity) if self.secure else self.endpoint
        return [sys.executable, "-m", module, self.flow_path, "--connect", endpoint,
                "--parent-pid", str(os.getpid()), *self.common_args]

    # -- main -------------------------------------------------------------------------------------
    def run(self) -> int:
        self.endpoint = self.connect or free_loopback_endpoint()
        lossless = self.flow.clock == "sim"  # the router forwards: it must not drop a slow consumer's link
        if self.secure is not None:
            self.endpoint = self.connect or f"{self.secure.scheme}/" + self.endpoint.split("/", 1)[1]
            session = (open_client(self.secure.client_endpoint(self.endpoint, LAUNCHER_ID), lossless=lossless)
                       if self.connect else self.secure.open_router(self.endpoint, lossless=lossless))
        else:
            session = (open_client(self.endpoint, lossless=lossless) if self.connect
                       else open_router(self.endpoint, lossless=lossless))
        ns = self.flow.namespace
        marker = runtime_file(ns)
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps({"endpoint": self.endpoint, "pid": os.getpid(), "flow": self.flow.name}))
        subs = [
            session.liveliness().declare_subscriber(alive_key(ns), self._on_alive, history=True),
            session.declare_subscriber(status_key(ns), self.board.on_status),
        ]
        previous = signal.signal(signal.SIGINT, self._on_sigint)
        try:
            return self._supervise(session)
        finally:
            signal.signal(signal.SIGINT, previous)
            self._kill_all()
            if self.zygote is not None:
                self.zygote.close()
            for sub in subs:
                sub.undeclare()
            try:
                session.close()
            except zenoh.ZError as exc:  # e.g. a frozen outside subscriber still holds BLOCK traffic
                self.console.line(f"warning: the router did not close cleanly: {exc}")
            marker.unlink(missing_ok=True)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        op = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.alive_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(op)
            else:
                self.alive.discard(op)

    def _on_sigint(self, *_: Any) -> None:
        self.interrupts += 1

    def _supervise(self, session: zenoh.Session) -> int:
        ns = self.flow.namespace
        if self.record_path:
            self.recorder = Child(
                id=RECORDER_ID, spec=None,
                argv=[*self._base_argv("sonoflow.recorder", RECORDER_ID), "--out", self.record_path],
            )
            self._spawn(self.recorder)  # starts beside the operators; the start signal waits for all
        if self.view_port is not None:
            self._start_view(self.view_port)
        recorder_flag = ["--recorder"] if self.recorder else []
        for spec in self.flow.operators.values():
            child = Child(id=spec.id, spec=spec,
                          argv=[*self._base_argv("sonoflow.node", spec.id), "--operator", spec.id, *recorder_flag])
            self.children[spec.id] = child
            self._spawn(child)
        stop_phase = 0
        stop_since = 0.0
        everyone = [*([self.recorder] if self.recorder else []), *self.children.values()]
        if self._wait_ready(everyone, None):
            session.put(control_key(ns, "start"), Control.START.encode())
        elif self.interrupts:  # interrupted while starting: nothing ran, so everyone may stop at once
            self.stop_reason = "interrupted"
            self.console.line("stopping flow: interrupted before it started")
            stop_phase, stop_since = 2, time.monotonic()
            for c in self.children.values():
                if c.running:
                    session.put(control_key(ns, c.id), Control.STOP.encode())
        else:
            self.failed = True
            self._stop_everything()
            return 1
        t_start = time.monotonic()
        while True:
            now = time.monotonic()
            for ended in self._reap(now):
                self._settle(ended, session)
            if not self.busy():
                break
            wants_stop = (
                self.interrupts > 0
                or self.failed
                or (self.duration_s is not None and now - t_start >= self.duration_s)
            )
            if wants_stop and stop_phase == 0:
                self.stop_reason = (
                    "interrupted" if self.interrupts else "operator failed" if self.failed else "duration reached"
                )
                self.console.line(f"stopping flow: {self.stop_reason}")
                stop_phase, stop_since = 1, now
                for c in self.children.values():
                    c.restart_at = None
                    if c.spec is not None and c.spec.is_origin and c.running:
                        session.put(control_key(ns, c.id), Control.STOP.encode())
            elif stop_phase == 1 and (now - stop_since > self.grace_s or self.interrupts > 1):
                stop_phase, stop_since = 2, now
                for c in self.children.values():
                    if c.running:
                        session.put(control_key(ns, c.id), Control.STOP.encode())
            elif stop_phase == 2 and (now - stop_since > self.grace_s or self.interrupts > 1):
                stop_phase, stop_since = 3, now
                self._signal_all(signal.SIGTERM)
            elif stop_phase == 3 and now - stop_since > self.grace_s:
                stop_phase = 4
                self._signal_all(signal.SIGKILL)
            self._show_status()
            time.sleep(0.05)
        self._stop_recorder(session)
        self._stop_view()
        self._show_status(force=True)
        for summary in (self.drop_summary(), self.behind_summary()):
            if summary:
                self.console.line(summary)
        ok = all(c.outcome == "done" for c in self.children.values())
        return 0 if ok and not self.failed else 1

    def busy(self) -> bool:
        """True while an operator runs, waits to restart, or has exited unreaped. The last matters:
        a child that exits between ``_reap`` and this check would otherwise end the flow with no
        outcome, and a clean run would exit 1 (seen under load)."""
        return any(c.running or c.restart_at is not None or (c.proc is not None and c.exit_code is None)
                   for c in self.children.values())

    def _wait_ready(self, children: list[Child], timeout_s: float | None) -> bool:
        """Wait for each child's liveliness token within its start deadline; a child that exits fails."""
        while True:
            now = time.monotonic()
            pending = False
            for c in children:
                with self.alive_lock:
                    alive = c.id in self.alive
                if alive:
                    c.state = "ready"
                    continue
                if not c.running:
                    c.exit_code = c.proc.wait() if c.proc else None
                    c.outcome = f"failed to start (exit code {c.exit_code})"
                    c.state = "failed"
                    self._join_reader(c)
                    self.console.line(f"[{c.id}] {c.outcome}")
                    return False
                deadline = timeout_s if timeout_s is not None else (c.spec.start_timeout_s if c.spec else 30.0)
                if now - c.started_at > deadline:
                    c.outcome = f"did not become ready within its start deadline of {deadline:.0f} s"
                    c.state = "failed"
                    self.console.line(f"[{c.id}] {c.outcome}")
                    return False
                pending = True
            if not pending:
                return True
            self._show_status()
            if self.interrupts:
                return False
            time.sleep(0.02)

    def _check_health(self, now: float) -> None:
        """SIGKILL a running instance whose heartbeats stopped for its ``health_timeout_s`` (a frozen
        process keeps its liveliness token); ``_reap`` then applies its restart policy. Only once
        this instance has sent a status: before that its start deadline applies."""
        if self.stop_reason:
            return
        for c in self.children.values():
            limit = c.spec.health_timeout_s if c.spec else None
            if limit is None or not c.running or c.proc is None:
                continue
            with self.board.lock:
                status, seen = self.board.latest.get(c.id), self.board.seen_at.get(c.id)
            if status is None or seen is None or status.instance != c.instance or seen < c.started_at:
                continue
            if now - seen > limit:
                self.console.line(f"[{c.id}] no status for {now - seen:.1f} s, over its health timeout of "
                                  f"{limit:g} s: killing it")
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, signal.SIGKILL)
                with self.board.lock:
                    self.board.seen_at.pop(c.id, None)  # one kill per silence

    def _reap(self, now: float) -> list[Child]:
        """Restart what its policy restarts; return the children that ended well for good."""
        ended: list[Child] = []
        self._check_health(now)
        for c in self.children.values():
            if c.restart_at is not None and now >= c.restart_at:
                c.restart_at = None
                c.restarts += 1
                c.instance += 1
                limit = c.spec.restart.max_restarts if c.spec else 0
                self.console.line(f"[{c.id}] restarting (restart {c.restarts} of {limit})")
                self._spawn(c)
                continue
            if c.proc is None or c.exit_code is not None or c.proc.poll() is None:
                continue
            c.exit_code = c.proc.returncode
            self._join_reader(c)
            policy = c.spec.restart if c.spec else None
            stopping = bool(self.stop_reason)
            if c.exit_code == 0:
                c.state = c.outcome = "done"
                if policy and policy.policy == "always" and not stopping and c.restarts < policy.max_restarts:
                    c.restart_at = now + policy.delay_s(c.restarts)
                else:
                    ended.append(c)
                continue
            c.state = "failed"
            c.outcome = f"failed (exit code {c.exit_code})"
            if (
                policy
                and policy.policy in ("on-failure", "always")
                and c.restarts < policy.max_restarts
                and not stopping
            ):
                c.restart_at = now + policy.delay_s(c.restarts)
                self.console.line(f"[{c.id}] {c.outcome}; restart in {c.restart_at - now:.1f} s")
            else:
                if not stopping:
                    self.console.line(f"[{c.id}] {c.outcome}; restart policy exhausted, stopping the flow")
                self.failed = True
        return ended

    def _settle(self, child: Child, session: zenoh.Session) -> None:
        """Sim time: say again what the last messages of an operator that ended cleanly said (its
        inputs take nothing more, its outputs have ended), since they can die with its process:
        Zenoh's close does not flush what is still queued. Seen under load: a producer waited for
        the acknowledgements, and a consumer for the end, of a process that was gone. Every data
        message was taken before the process could end (it waits for that), so nothing but
        these markers can still be on the way."""
        if self.flow.clock != "sim" or child.spec is None:
            return
        gone = Ack.gone(child.instance).encode()
        for inp in child.spec.inputs.values():
            if inp.key:
                session.put(ack_key(self.flow.namespace, child.id, inp.key), gone)
        for out in child.spec.outputs.values():  # sequence 0: no gap is counted, whatever the last was
            put_end(session, out.key, out.msgtype, sequence=0, instance=child.instance)

    def _join_reader(self, child: Child) -> None:
        if child.reader is not None:
            child.reader.join(timeout=2.0)

    def _signal_all(self, signum: int) -> None:
        for c in self.children.values():
            if c.running and c.proc is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, signum)

    def _stop_everything(self) -> None:
        self._signal_all(signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        while time.monotonic() < deadline and any(c.running for c in self.children.values()):
            time.sleep(0.05)
        self._signal_all(signal.SIGKILL)
        if self.recorder and self.recorder.running and self.recorder.proc:
            os.killpg(self.recorder.proc.pid, signal.SIGTERM)
            self.recorder.proc.wait(timeout=10)

    def _stop_recorder(self, session: zenoh.Session) -> None:
        rec = self.recorder
        if rec is None or rec.proc is None:
            return
        session.put(control_key(self.flow.namespace, RECORDER_ID), Control.STOP.encode())
        try:
            rec.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(rec.proc.pid, signal.SIGTERM)
            try:
                rec.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(rec.proc.pid, signal.SIGKILL)
                rec.proc.wait()
        self._join_reader(rec)
        rec.exit_code = rec.proc.returncode
        rec.outcome = "done" if rec.exit_code == 0 else f"failed (exit code {rec.exit_code})"
        if rec.exit_code != 0:
            self.console.line(f"[{RECORDER_ID}] failed (exit code {rec.proc.returncode})")
            self.failed = True

    def _start_view(self, port: int) -> None:
        """The Foxglove view, a plain process beside the recorder: nothing waits for it, and its
        failure is reported but never stops the flow."""
        from sonoflow.view import VIEW_ID, key_args

        argv = [*self._base_argv("sonoflow.view", VIEW_ID), "--port", str(port), *key_args(self.flow)]
        self.view = Child(id=VIEW_ID, spec=None, argv=argv)
        self.view.proc = subprocess.Popen(
            self.view.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self.view.reader = threading.Thread(target=self._pump, args=(self.view, self.view.proc), daemon=True)
        self.view.reader.start()
        self.console.line(f"view: ws://127.0.0.1:{port} (Foxglove: Open connection > Foxglove WebSocket)")

    def _stop_view(self) -> None:
        view = self.view
        if view is None or view.proc is None:
            return
        if view.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(view.proc.pid, signal.SIGTERM)
            try:
                view.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(view.proc.pid, signal.SIGKILL)
                view.proc.wait()
        elif view.proc.returncode != 0:
            self.console.line(f"[{view.id}] had failed (exit code {view.proc.returncode}); the flow ran on without it")
        self._join_reader(view)

    def _kill_all(self) -> None:
        """Last resort on the way out: no process group of ours survives the launcher."""
        others = [c for c in (self.recorder, self.view) if c is not None]
        for c in [*self.children.values(), *others]:
            if c.proc is not None and c.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, signal.SIGKILL)
                c.proc.wait()

    # -- status -----------------------------------------------------------------------------------
    def status_lines(self) -> list[str]:
        lines = []
        with self.board.lock:
            latest = dict(self.board.latest)
            rates = dict(self.board.rate_hz)
        for c in [*self.children.values(), *([self.recorder] if self.recorder else [])]:
            st = latest.get(c.id) or Status(id=c.id, state=c.state)
            state = c.outcome or (st.state if c.running else c.state) or c.state
            extra = []
            if st.missed:
                extra.append(f"missed {st.missed}")
            if st.dropped:
                extra.append(f"dropped {st.dropped}")
            if st.undecodable:
                extra.append(f"undecodable {sum(st.undecodable.values())}")
            if st.shm.get("exhausted") or st.shm.get("unavailable"):  # large payloads sent by copy instead
                extra.append(f"shm exhausted {st.shm.get('exhausted', 0)} unavailable {st.shm.get('unavailable', 0)}")
            extra += st.fields_text()
            if c.restarts:
                extra.append(f"restarts {c.restarts}")
            if st.waiting_for and c.running:
                extra.append(f"waits for {st.waiting_for}")
            if st.behind_ms >= BEHIND_WARN_MS:
                extra.append(f"behind the wall clock {st.behind_ms / 1e3:.1f} s")
            if st.skipped_ticks:
                extra.append(f"skipped {st.skipped_ticks} late ticks")
            rate_in, rate_out = rates.get(c.id, (0.0, 0.0))
            lines.append(
                f"  {c.id:<14} {state:<24} in {st.received:>8} ({rate_in:7.1f}/s)"
                f"  out {st.emitted:>8} ({rate_out:7.1f}/s)  {'  '.join(extra)}".rstrip()
            )
        return lines

    def drop_summary(self) -> str | None:
        """One warning for the end of a run: what the flow dropped, per operator and key."""
        with self.board.lock:
            drops = {(op, key): n for op, st in self.board.latest.items() for key, n in st.dropped_by_key.items()}
            missed = {op: st.missed for op, st in self.board.latest.items() if st.missed}
        if not drops and not missed:
            return None
        parts = [f"{op} dropped {n} on {key}" for (op, key), n in sorted(drops.items())]
        parts += [f"{op} missed {n} in transport" for op, n in sorted(missed.items())]
        return ("warning: this run lost messages (a real-time system under load; the recording's "
                "sonoflow.dropped metadata has them): " + "; ".join(parts))

    def behind_summary(self) -> str | None:
        """One warning for the end of a wall-time run whose operators' ticks fell behind real time:
        their safety timers (the robot's stale hold, its retract) then run late by as much."""
        with self.board.lock:
            behind = {op: st.behind_ms for op, st in self.board.latest.items() if st.behind_ms >= BEHIND_WARN_MS}
        if not behind:
            return None
        parts = [f"{op} up to {ms / 1e3:.1f} s" for op, ms in sorted(behind.items())]
        return ("warning: timer ticks ran behind the wall clock (this machine is too slow for them in real "
                "time; what they do on a tick, a robot's stale hold and retract included, came that much late): "
                + "; ".join(parts))

    def _show_status(self, *, force: bool = False) -> None:
        self.console.status(self.status_lines(), force=force)
