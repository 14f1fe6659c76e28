"""One operator as a process: Zenoh in, OperatorHost in the middle, Zenoh out.

Started by the launcher (or a compose service) as ``python -m sonoflow.node FLOW --operator ID
--connect ENDPOINT``. Subscriber callbacks only queue raw bytes; decoding, the operator and
publishing all run on the main thread, in the order the stamp merge releases messages.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from sonoflow.errors import MessageError, SonoflowError
from sonoflow.flow import Flow, OperatorSpec, load_flow
from sonoflow.harness import tick
from sonoflow.host import OperatorHost, Output, SourceRunner
from sonoflow.messages import decode
from sonoflow.operator import Source
from sonoflow.transport import (
    RECORDER_ID,
    GapCounter,
    SequencedPublisher,
    alive_key,
    control_key,
    open_client,
    raw_attachment,
    status_key,
    tune_allocator,
    unpack_attachment,
)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_SETUP_FAILED = 3
STATUS_PERIOD_S = 0.5
TRACEBACK_BEGIN = "--- traceback of operator "
TRACEBACK_END = "--- end of traceback ---"
START_WAIT_S = 120.0

log = logging.getLogger("sonoflow.node")


@dataclass
class PortQueue:
    """Raw arrivals of one input; a full queue drops its oldest entry and counts it."""

    key: str
    maxlen: int
    items: deque[tuple[bytes, bytes | None]] = field(default_factory=deque)
    dropped: int = 0


class Inbox:
    """Where Zenoh's threads leave samples for the main thread, one bounded queue per input."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.ports: dict[str, PortQueue] = {}
        self.control: deque[str] = deque()
        self.handler: Callable[[str, bytes, bytes | None], None] | None = None
        """Set while an operator without timers runs: samples are handled on Zenoh's thread, under
        ``cond``, instead of waking the main thread (that hand-off cost ~100 us per hop)."""

    def add_port(self, port: str, key: str, maxlen: int) -> None:
        self.ports[port] = PortQueue(key=key, maxlen=maxlen)

    def on_sample(self, port: str, sample: zenoh.Sample) -> None:
        attachment = raw_attachment(sample)
        payload = sample.payload.to_bytes()
        with self.cond:
            if self.handler is not None:
                self.handler(port, payload, attachment)
                self.cond.notify()
                return
            queue = self.ports[port]
            if len(queue.items) >= queue.maxlen:
                queue.items.popleft()
                queue.dropped += 1
            queue.items.append((payload, attachment))
            self.cond.notify()

    def on_control(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.control.append(sample.payload.to_bytes().decode(errors="replace"))
            self.cond.notify()

    def take_control(self, timeout_s: float) -> list[str]:
        """Control messages only: data that arrives before the start waits in its queue."""
        with self.cond:
            if not self.control:
                self.cond.wait(timeout_s)
            control = list(self.control)
            self.control.clear()
        return control

    def drain_data(self) -> list[tuple[str, bytes, bytes | None]]:
        """Everything queued, per port in arrival order; the caller holds ``cond``."""
        data = [(port, *item) for port, q in self.ports.items() for item in q.items]
        for q in self.ports.values():
            q.items.clear()
        return data

    def take(self, timeout_s: float) -> tuple[list[tuple[str, bytes, bytes | None]], list[str]]:
        with self.cond:
            if not self.control and not any(q.items for q in self.ports.values()):
                self.cond.wait(timeout_s)
            data = self.drain_data()
            control = list(self.control)
            self.control.clear()
        return data, control


class Timers:
    """Ticks on wall-clock pacing with logical stamps (index * period), so counts are deterministic."""

    def __init__(self, periods_ns: dict[str, int]) -> None:
        self.periods_ns = periods_ns
        self.next_index = dict.fromkeys(periods_ns, 0)
        self.t0_ns = 0

    def start(self) -> None:
        self.t0_ns = time.monotonic_ns()

    def due(self) -> list[tuple[str, Any]]:
        """Every tick whose time has come, in stamp order (ties by port order)."""
        now_ns = time.monotonic_ns() - self.t0_ns
        out: list[tuple[int, int, str, Any]] = []
        for rank, (port, period_ns) in enumerate(self.periods_ns.items()):
            while self.next_index[port] * period_ns <= now_ns:
                index = self.next_index[port]
                out.append((index * period_ns, rank, port, tick(index, period_ns)))
                self.next_index[port] += 1
        out.sort(key=lambda e: (e[0], e[1]))
        return [(port, msg) for _, _, port, msg in out]

    def next_stamps_ns(self) -> dict[str, int]:
        return {port: self.next_index[port] * period for port, period in self.periods_ns.items()}

    def seconds_to_next(self) -> float:
        if not self.periods_ns:
            return STATUS_PERIOD_S
        now_ns = time.monotonic_ns() - self.t0_ns
        nxt = min(self.next_index[p] * period for p, period in self.periods_ns.items())
        return max(0.0, (nxt - now_ns) / 1e9)


class Node:
    def __init__(self, flow: Flow, spec: OperatorSpec, session: zenoh.Session, *, instance: int) -> None:
        self.flow = flow
        self.spec = spec
        self.session = session
        self.instance = instance
        ns = flow.namespace
        self.log = logging.getLogger(f"sonoflow.op.{spec.id}")
        ordered = [p for p, i in spec.inputs.items() if i.ordered]
        self.host = OperatorHost(
            spec.cls,
            operator_id=spec.id,
            config=spec.config,
            seed=flow.seed,
            wired_inputs=list(spec.inputs),
            unordered_inputs=[p for p in spec.inputs if p not in ordered],
            timer_inputs=[p for p, i in spec.inputs.items() if i.kind == "timer"],
            log=self.log,
        )
        self.inbox = Inbox()
        self.timers = Timers({p: i.period_ns for p, i in spec.inputs.items() if i.kind == "timer" and i.period_ns})
        self.publishers = {
            port: SequencedPublisher(session, out.key, out.msgtype, instance=instance)
            for port, out in spec.outputs.items()
        }
        self.gaps = GapCounter()
        self.undecodable: dict[str, int] = {}
        self.in_by_port = dict.fromkeys(spec.inputs, 0)
        self.out_by_port = dict.fromkeys(spec.outputs, 0)
        self.state = "setup"
        self._subscribers = []
        for port, inp in spec.inputs.items():
            if inp.kind == "timer" or inp.key is None:
                continue
            self.inbox.add_port(port, inp.key, inp.queue_size)
            self._subscribers.append(session.declare_subscriber(inp.key, self._on_sample_for(port)))
        self._subscribers.append(session.declare_subscriber(control_key(ns, spec.id), self.inbox.on_control))
        self._subscribers.append(session.declare_subscriber(control_key(ns, "start"), self.inbox.on_control))
        self._status_pub = session.declare_publisher(status_key(ns, spec.id))
        self._token: Any = None
        self._last_status_s = 0.0
        self._publish_lock = threading.Lock()  # a source's device thread publishes beside the main thread
        self.source: SourceRunner | None = None
        if isinstance(self.host.operator, Source):
            self.source = SourceRunner(self.host, self._publish, on_end=self._wake)

    def _on_sample_for(self, port: str) -> Callable[[zenoh.Sample], None]:
        return lambda sample: self.inbox.on_sample(port, sample)

    # -- status -----------------------------------------------------------------------------------
    def publish_status(self, *, force: bool = False, error: str | None = None) -> None:
        now_s = time.monotonic()
        if not force and now_s - self._last_status_s < STATUS_PERIOD_S:
            return
        self._last_status_s = now_s
        status = {
            "id": self.spec.id,
            "instance": self.instance,
            "state": self.state,
            "in": sum(self.in_by_port.values()),
            "out": sum(self.out_by_port.values()),
            "in_by_port": self.in_by_port,
            "out_by_port": self.out_by_port,
            "missed": sum(self.gaps.missed.values()),
            "dropped": sum(q.dropped for q in self.inbox.ports.values()),
            "dropped_by_key": {q.key: q.dropped for q in self.inbox.ports.values() if q.dropped},
            "undecodable": self.undecodable,
            "error": error,
        }
        self._status_pub.put(json.dumps(status))

    # -- lifecycle --------------------------------------------------------------------------------
    def setup(self) -> None:
        self.host.setup()
        self.state = "ready"
        self._token = self.session.liveliness().declare_token(alive_key(self.flow.namespace, self.spec.id))
        self.publish_status(force=True)

    def wait_for_start(self, timeout_s: float, stop_event: threading.Event) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not stop_event.is_set():
            control = self.inbox.take_control(0.2)
            if "start" in control:
                return True
            if "stop" in control:
                return False
            self.publish_status()
        if stop_event.is_set():
            return False
        raise SonoflowError(f"operator {self.spec.id!r}: no start signal within {timeout_s:.0f} s")

    def wait_for_peers(self, timeout_s: float) -> None:
        """Start once every operator of the flow (and its recorder) is up: the barrier compose uses."""
        ns = self.flow.namespace
        wanted = set(self.flow.operators) | ({RECORDER_ID} if self.flow.record else set())
        seen: set[str] = set()
        lock = threading.Lock()

        def on_token(sample: zenoh.Sample) -> None:
            with lock:
                seen.add(str(sample.key_expr).rsplit("/", 1)[-1])

        sub = self.session.liveliness().declare_subscriber(alive_key(ns), on_token, history=True)
        deadline = time.monotonic() + timeout_s
        try:
            while time.monotonic() < deadline:
                with lock:
                    if wanted <= seen:
                        return
                self.publish_status()
                time.sleep(0.05)
        finally:
            sub.undeclare()
        raise SonoflowError(f"operator {self.spec.id!r}: peers {sorted(wanted - seen)} not up within {timeout_s:.0f} s")

    def _wake(self) -> None:
        with self.inbox.cond:
            self.inbox.cond.notify()

    def _source_ended(self) -> bool:
        """True once a source's device thread returned; what it raised is raised here."""
        if self.source is None or self.source.running:
            return False
        if self.source.error is not None:
            raise self.source.error
        return True

    def run(self, stop_event: threading.Event) -> None:
        self.state = "running"
        if self.source is not None:
            self.source.start()
        try:
            if self.timers.periods_ns:
                self._run_with_timers(stop_event)
            else:
                self._run_inline(stop_event)
        finally:
            if self.source is not None and not self.source.stop():
                self.log.warning("source thread did not return within 5 s of the stop; leaving it behind")
        self._source_ended()  # a failure raised after the stop still fails the operator
        self.state = "stopping"
        self._publish(self.host.stop())
        for pub in self.publishers.values():
            pub.end()
        self.state = "done"
        self.publish_status(force=True)

    def _run_inline(self, stop_event: threading.Event) -> None:
        """Data inputs only: handle each sample on the thread that received it, in order."""
        failure: list[BaseException] = []

        def handle(port: str, payload: bytes, raw_att: bytes | None) -> None:
            if failure or self.host.finished:
                return
            try:
                self._on_raw(port, payload, raw_att)
            except Exception as exc:  # raised again on the main thread, which reports and exits
                failure.append(exc)

        cond = self.inbox.cond
        with cond:
            for port, payload, raw_att in self.inbox.drain_data():  # what came before the start signal
                self._on_raw(port, payload, raw_att)
            self.inbox.handler = handle
            try:
                while not (self.host.finished or failure):
                    if stop_event.is_set() or "stop" in self.inbox.control or self._source_ended():
                        self.host.ctx.finish()
                        break
                    cond.wait(STATUS_PERIOD_S)
                    self.publish_status()
            finally:
                self.inbox.handler = None
        if failure:
            raise failure[0]

    def _run_with_timers(self, stop_event: threading.Event) -> None:
        self.timers.start()
        while not self.host.finished:
            if stop_event.is_set() or self._source_ended():
                self.host.ctx.finish()
                break
            for port, msg in self.timers.due():
                self.in_by_port[port] += 1
                self._publish(self.host.push(port, msg))
                if self.host.finished:
                    break
            for port, next_ns in self.timers.next_stamps_ns().items():
                # No earlier tick can come: let data stamped before the next tick through now.
                self._publish(self.host.advance(port, next_ns - 1))
            data, control = self.inbox.take(min(self.timers.seconds_to_next(), STATUS_PERIOD_S))
            if "stop" in control:
                self.host.ctx.finish()
            for port, payload, raw_att in data:
                self._on_raw(port, payload, raw_att)
            self.publish_status()

    def _on_raw(self, port: str, payload: bytes, raw_att: bytes | None) -> None:
        key = self.inbox.ports[port].key
        att = unpack_attachment(raw_att)
        if att is not None:
            self.gaps.observe(key, att)
            if att.end_of_stream:
                self._publish(self.host.end_input(port))
                return
        msgtype = self.spec.inputs[port].msgtype
        try:
            msg = decode(memoryview(payload), msgtype)  # a bytes slice would copy the pixels
        except MessageError as exc:
            count = self.undecodable.get(key, 0) + 1
            self.undecodable[key] = count
            if count == 1:
                self.log.error("undecodable payload on key %r (input %r): %s; skipping such payloads", key, port, exc)
            return
        self.in_by_port[port] += 1
        self._publish(self.host.push(port, msg))

    def _publish(self, outputs: list[Output]) -> None:
        with self._publish_lock:
            for port, msg in outputs:
                self.publishers[port].put_message(msg)
                self.out_by_port[port] += 1

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
        for sub in self._subscribers:
            sub.undeclare()


def process_parser(prog: str) -> argparse.ArgumentParser:
    """The arguments every runtime process (node, recorder) takes from the launcher or compose."""
    parser = argparse.ArgumentParser(prog=prog)
    parser.add_argument("flow")
    parser.add_argument("--connect", required=True)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--parent-pid", type=int)
    return parser


def prepare_process(args: argparse.Namespace) -> bool:
    """Logging, death with the launcher, allocator; False when the launcher is already gone."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s", stream=sys.stderr)
    if args.parent_pid:
        # Ask Linux to SIGTERM us when the launcher dies, so no process outlives it.
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        if os.getppid() != args.parent_pid:
            return False
    tune_allocator()
    return True


def main(argv: list[str] | None = None) -> int:
    parser = process_parser("python -m sonoflow.node")
    parser.add_argument("--operator", required=True)
    parser.add_argument("--instance", type=int, default=0)
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--no-wait", action="store_true", help="start at once (a restarted operator)")
    start.add_argument("--barrier", action="store_true",
                       help="start when every operator of the flow is up (no launcher, e.g. compose)")
    args = parser.parse_args(argv)
    if not prepare_process(args):
        return EXIT_FAILED
    stop_event = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop_event.set())
    signal.signal(signal.SIGINT, lambda *_: stop_event.set())

    try:
        flow = load_flow(args.flow, seed=args.seed, overrides=args.overrides)
    except SonoflowError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_SETUP_FAILED
    spec = flow.operators.get(args.operator)
    if spec is None:
        print(f"flow {flow.name!r} has no operator {args.operator!r}", file=sys.stderr)
        return EXIT_SETUP_FAILED
    session = open_client(args.connect)
    node: Node | None = None
    phase = "setup"
    try:
        node = Node(flow, spec, session, instance=args.instance)
        node.setup()
        phase = "start"
        if args.barrier:
            node.wait_for_peers(START_WAIT_S)
        elif not args.no_wait and not node.wait_for_start(START_WAIT_S, stop_event):
            return EXIT_OK
        phase = "run"
        node.run(stop_event)
        return EXIT_OK
    except Exception as exc:
        where = {"setup": "in setup", "start": "waiting for start", "run": "while running"}[phase]
        tb = traceback.format_exc()
        sys.stderr.write(f"{TRACEBACK_BEGIN}{spec.id!r} ({spec.use}) failed {where} ---\n{tb}{TRACEBACK_END}\n")
        sys.stderr.flush()
        if node is not None:
            node.state = "failed"
            node.publish_status(force=True, error=f"{type(exc).__name__}: {exc}")
        return EXIT_SETUP_FAILED if phase == "setup" else EXIT_FAILED
    finally:
        if node is not None:
            node.close()
        session.close()


if __name__ == "__main__":
    sys.exit(main())
