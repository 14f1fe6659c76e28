"""One operator as a process: Zenoh in, OperatorHost in the middle, Zenoh out.

Started by the launcher (or a compose service) as ``python -m sonoflow.node FLOW --operator ID
--connect ENDPOINT``. Subscriber callbacks only queue raw bytes; decoding, the operator and
publishing run on the main thread, in the order the stamp merge releases messages. In wall time
that also bounds memory: a slow operator's input queues drop the oldest (``queue_size``, counted),
where handling on Zenoh's callback thread would let zenoh-python's channel grow without limit.

In sim time the node acknowledges what its operator handled on each input, and its publishers
wait for their consumers' acknowledgements (``transport.FlowControl``): the flow runs as fast as
its slowest operator and never drops. A restarted instance asks its producers to re-send what its
predecessor had not handled, so the clock is paused across a restart, not skipped.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import logging
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from sonoflow.errors import MessageError, SonoflowError
from sonoflow.flow import Flow, OperatorSpec, load_flow
from sonoflow.host import Output, SourceRunner, host_for
from sonoflow.messages import decode
from sonoflow.operator import Source
from sonoflow.protocol import (
    RECORDER_ID,
    Ack,
    Control,
    Status,
    ack_key,
    alive_key,
    control_key,
    resend_key,
    status_key,
)
from sonoflow.shm import ShmPool
from sonoflow.timers import Timers, parse_rate
from sonoflow.transport import (
    Attachment,
    FlowControl,
    GapCounter,
    SequencedPublisher,
    open_client,
    raw_attachment,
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
FAILED_HAND_OVER_S = 10.0
RECORDER_WINDOW = 512
"""Sim time: how many messages of one key a publisher may be ahead of the recorder's writer."""
LATENESS_NS = 5_000_000
"""Wall time: how late data may arrive before a timer tick no longer waits for it."""

log = logging.getLogger("sonoflow.node")


@dataclass
class PortQueue:
    """Raw arrivals of one input. In wall time a full queue drops its oldest entry and counts it;
    in sim time it never drops (the producers' flow control bounds it)."""

    key: str
    maxlen: int | None
    items: deque[tuple[int, bytes, bytes | None, bool]] = field(default_factory=deque)
    """(arrival number, payload, attachment, re-sent) in arrival order."""
    dropped: int = 0


class Inbox:
    """Where Zenoh's threads leave samples for the main thread, one queue per input; they are
    taken in the order they arrived across inputs (what one producer sent on several keys stays in
    its order, which a lagged feedback input relies on)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self._arrivals = 0
        self.ports: dict[str, PortQueue] = {}
        self.control: deque[Control] = deque()
        self.stop_requested = False

    def add_port(self, port: str, key: str, maxlen: int | None) -> None:
        self.ports[port] = PortQueue(key=key, maxlen=maxlen)

    def on_sample(self, port: str, sample: zenoh.Sample, *, resent: bool = False) -> None:
        attachment = raw_attachment(sample)
        payload = sample.payload.to_bytes()
        with self.cond:
            queue = self.ports[port]
            if queue.maxlen is not None and len(queue.items) >= queue.maxlen:
                queue.items.popleft()
                queue.dropped += 1
            self._arrivals += 1
            queue.items.append((self._arrivals, payload, attachment, resent))
            self.cond.notify()

    def on_control(self, sample: zenoh.Sample) -> None:
        control = Control.decode(sample.payload.to_bytes())
        if control is None:
            return
        with self.cond:
            self.control.append(control)
            self.stop_requested |= control is Control.STOP
            self.cond.notify()

    def wake(self) -> None:
        with self.cond:
            self.cond.notify()

    def take_control(self, timeout_s: float) -> list[Control]:
        """Control messages only: data that arrives before the start waits in its queue."""
        with self.cond:
            if not self.control:
                self.cond.wait(timeout_s)
            control = list(self.control)
            self.control.clear()
        return control

    def drain_data(self) -> list[tuple[str, bytes, bytes | None, bool]]:
        """Everything queued, in arrival order across ports; the caller holds ``cond``."""
        arrived = sorted((item[0], port, item[1:]) for port, q in self.ports.items() for item in q.items)
        for q in self.ports.values():
            q.items.clear()
        return [(port, *rest) for _, port, rest in arrived]

    def take(self, timeout_s: float) -> list[tuple[str, bytes, bytes | None, bool]]:
        with self.cond:
            if timeout_s > 0 and not self.stop_requested and not any(q.items for q in self.ports.values()):
                self.cond.wait(timeout_s)
            return self.drain_data()


@dataclass
class _Consumed:
    """Sim time, one input: what arrived and what the operator has handled, for acknowledgements."""

    last_seen: tuple[int, int] = (-1, 0)
    """(producer instance, sequence) of the newest message taken in (later duplicates are dropped)."""
    in_merge: deque[tuple[int, int] | None] = field(default_factory=deque)
    """(instance, sequence) of messages in the stamp merge, oldest first (None: a foreign one)."""
    released: int = 0
    handled: tuple[int, int] = (0, 0)
    acked: tuple[int, int] = (0, 0)
    syncing: bool = False
    """A restarted consumer: live messages wait in ``held`` until the producer's re-send is done."""
    held: deque[tuple[bytes, bytes | None]] = field(default_factory=deque)


class Node:
    def __init__(self, flow: Flow, spec: OperatorSpec, session: zenoh.Session, *, instance: int,
                 rate: float | None = 1.0, recorder: bool = False, ended_keys: Sequence[str] = ()) -> None:
        self.flow = flow
        self.spec = spec
        self.session = session
        self.instance = instance
        self.sim = flow.clock == "sim"
        ns = flow.namespace
        self.log = logging.getLogger(f"sonoflow.op.{spec.id}")
        self.host = host_for(spec, seed=flow.seed, log=self.log)
        self.inbox = Inbox()
        self.timers = Timers({p: i.period_ns for p, i in spec.inputs.items() if i.kind == "timer" and i.period_ns},
                             clock=flow.clock, rate=rate, late_ticks=spec.late_ticks)
        self.shm = ShmPool(flow.shm)  # one per process: a node process runs one operator
        self.publishers = {
            port: SequencedPublisher(session, out.key, out.msgtype, instance=instance,
                                     flow_control=self._flow_control(out.key, recorder) if self.sim else None,
                                     pool=self.shm)
            for port, out in spec.outputs.items()
        }
        self.gaps = GapCounter()
        self.undecodable: dict[str, int] = {}
        self.in_by_port = dict.fromkeys(spec.inputs, 0)
        self.out_by_port = dict.fromkeys(spec.outputs, 0)
        self.state = "setup"
        self.waiting_for = ""
        self.behind_ms = 0.0  # wall time: the most this operator's ticks have run behind the wall clock
        self.consumed: dict[str, _Consumed] = {}
        self._stop_event = threading.Event()
        self._ended_at_start = [p for p, i in spec.inputs.items() if i.key is not None and i.key in set(ended_keys)]
        self._subscribers = []
        for port, inp in spec.inputs.items():
            if inp.kind == "timer" or inp.key is None:
                continue
            self.inbox.add_port(port, inp.key, None if self.sim else inp.queue_size)
            self.consumed[port] = _Consumed(syncing=self.sim and instance > 0 and inp.kind == "operator"
                                            and port not in self._ended_at_start)
            self._subscribers.append(session.declare_subscriber(inp.key, self._on_sample_for(port)))
            if self.consumed[port].syncing:
                self._subscribers.append(session.declare_subscriber(
                    resend_key(ns, spec.id, inp.key), self._on_sample_for(port, resent=True)))
        self._subscribers.append(session.declare_subscriber(control_key(ns, spec.id), self.inbox.on_control))
        self._subscribers.append(session.declare_subscriber(control_key(ns, "start"), self.inbox.on_control))
        self._status_pub = session.declare_publisher(status_key(ns, spec.id))
        self._token: Any = None
        self._last_status_s = 0.0
        self._publish_lock = threading.Lock()  # a source's device thread publishes beside the main thread
        self.source: SourceRunner | None = None
        if isinstance(self.host.operator, Source):
            self.source = SourceRunner(self.host, self._publish, on_end=self.inbox.wake)

    def _flow_control(self, key: str, recorder: bool) -> FlowControl:
        windows = self.flow.consumers_of(key)
        if recorder and self.flow.records(key):  # ``--record`` without a record section too
            windows[RECORDER_ID] = RECORDER_WINDOW
        restartable = any(self.flow.operators[c].restart.policy != "never" for c in windows if c != RECORDER_ID)
        return FlowControl(self.flow.namespace, windows, retain=restartable,
                           abort=lambda: self.inbox.stop_requested or self._stop_event.is_set(),
                           on_wait=self._on_wait, serve_all=self._serve_all)

    def _serve_all(self) -> None:
        for pub in self.publishers.values():
            pub.serve()

    def _on_wait(self, who: str) -> None:
        self.waiting_for = who
        self.publish_status()

    def _on_sample_for(self, port: str, *, resent: bool = False) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            self.inbox.on_sample(port, sample, resent=resent)

        if not self.sim:
            return on_sample
        # Sim time: run the callback on Zenoh's receiving thread, not one Python thread per
        # subscriber (zenoh-python's default), so what one producer sent on several keys reaches the
        # inbox in the order it was sent. The callback only queues (no Zenoh call), so it cannot block
        # that thread on itself. (``indirect`` is marked unstable in zenoh-python 1.x.)
        return zenoh.handlers.Callback(on_sample, indirect=False)

    # -- status -----------------------------------------------------------------------------------
    def publish_status(self, *, force: bool = False, error: str | None = None) -> None:
        now_s = time.monotonic()
        if not force and now_s - self._last_status_s < STATUS_PERIOD_S:
            return
        self._last_status_s = now_s
        status = Status(
            id=self.spec.id, state=self.state, instance=self.instance,
            received=sum(self.in_by_port.values()), emitted=sum(self.out_by_port.values()),
            in_by_port=self.in_by_port, out_by_port=self.out_by_port,
            missed=self._transport_missed(),
            dropped_by_key={q.key: q.dropped for q in self.inbox.ports.values() if q.dropped},
            undecodable=self.undecodable, waiting_for=self.waiting_for, error=error, behind_ms=round(self.behind_ms, 1),
            skipped_ticks=self.timers.skipped_total,
            shm=self.shm.stats.as_dict(), fields=self.host.status_fields(),
        )
        self._status_pub.put(status.encode())

    def _transport_missed(self) -> int:
        """Sequence gaps less what this node's own input queues dropped: a dropped message is a gap
        in what the operator handled too, but it is counted once, in ``dropped_by_key``. Exact
        once the queues are drained (at the end); a drop is counted before its gap shows."""
        dropped: dict[str, int] = {}
        for q in self.inbox.ports.values():
            dropped[q.key] = dropped.get(q.key, 0) + q.dropped
        return sum(max(0, n - dropped.get(key, 0)) for key, n in self.gaps.missed.items())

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
            if Control.START in control:
                return True
            if Control.STOP in control:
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
        ready = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            seen.add(str(sample.key_expr).rsplit("/", 1)[-1])
            if wanted <= seen:
                ready.set()

        sub = self.session.liveliness().declare_subscriber(alive_key(ns), on_token, history=True)
        deadline = time.monotonic() + timeout_s
        try:
            while not ready.wait(STATUS_PERIOD_S):
                if time.monotonic() > deadline:
                    raise SonoflowError(
                        f"operator {self.spec.id!r}: peers {sorted(wanted - seen)} not up within {timeout_s:.0f} s")
                self.publish_status()
        finally:
            sub.undeclare()

    def _source_ended(self) -> bool:
        """True once a source's device thread returned; what it raised is raised here."""
        if self.source is None or self.source.running:
            return False
        if self.source.error is not None:
            raise self.source.error
        return True

    def run(self, stop_event: threading.Event) -> None:
        self._stop_event = stop_event
        self.state = "running"
        for port in self._ended_at_start:  # its producer finished before this instance started
            self._publish(self.host.end_input(port))
        if self.source is not None:
            self.source.start()
        try:
            if self.sim:
                self._run_sim(stop_event)
            else:
                self._run_wall(stop_event)
        finally:
            if self.source is not None and not self.source.stop():
                self.log.warning("source thread did not return within 5 s of the stop; leaving it behind")
        self._source_ended()  # a failure raised after the stop still fails the operator
        self.state = "stopping"
        self._publish(self.host.stop())
        self.waiting_for = ""
        for pub in self.publishers.values():
            pub.end()
        self._send_acks()
        if self.sim:  # whatever still comes is not taken: producers must not wait for this process
            for port in self.consumed:
                key = self.inbox.ports[port].key
                self.session.put(ack_key(self.flow.namespace, self.spec.id, key), Ack.gone(self.instance).encode())
        for pub in self.publishers.values():
            pub.wait_taken()
        self.state = "done"
        self.publish_status(force=True)

    def hand_over_after_failure(self, timeout_s: float) -> None:
        """Sim time, a failed instance: wait (at most ``timeout_s`` in all) until the consumers
        have taken what it already put, which closing the session would otherwise drop from
        Zenoh's queue (lost from the recording under load). Its restart resends nothing of it."""
        if not self.sim:
            return
        deadline = time.monotonic() + timeout_s
        for key, pub in self.publishers.items():
            if not pub.wait_taken(max(0.0, deadline - time.monotonic())):
                self.log.warning("failed instance closes with %s not taken by every consumer within %.0f s",
                                 key, timeout_s)
                return

    # -- sim time ---------------------------------------------------------------------------------
    def _run_sim(self, stop_event: threading.Event) -> None:
        """Virtual time: ticks fire when the operator has taken everything before them (and, with
        a rate, not before their time); nothing is dropped; what was handled is acknowledged."""
        ns = self.flow.namespace
        for port, state in self.consumed.items():
            if state.syncing:  # a restarted instance asks for what its predecessor had not handled
                key = self.inbox.ports[port].key
                self.session.put(ack_key(ns, self.spec.id, key), Ack(0, 0, self.instance).encode())
        self.timers.start()
        wait_s = 0.0
        while True:
            if stop_event.is_set() or self.inbox.stop_requested or self._source_ended():
                self.host.ctx.finish()
                return
            for port, payload, raw_att, resent in self.inbox.take(wait_s):
                self._on_raw(port, payload, raw_att, resent=resent)
            busy = self._fire_ticks()
            self._send_acks()
            for pub in self.publishers.values():
                pub.serve()
            if self.host.ctx.finished or (self.host.data_ended and not self._ticks_left()):
                return
            self.waiting_for = "" if busy else self._blocked_on()
            self.publish_status()
            wait_s = 0.0 if busy else min(self.timers.seconds_to_next(STATUS_PERIOD_S), STATUS_PERIOD_S)

    def _ticks_left(self) -> bool:
        return any(self.timers.next_stamp_ns(p) <= self.host.last_data_ns for p in self.timers.periods_ns)

    def _fire_ticks(self, limit: int = 64) -> bool:
        """Push the ticks that may fire now; True if any did (more may follow at once)."""
        fired = 0
        for port in self.timers.periods_ns:
            while fired < limit and not self.host.ctx.finished:
                stamp_ns = self.timers.next_stamp_ns(port)
                if self.host.data_ended:
                    if stamp_ns > self.host.last_data_ns:
                        break  # the data ended before this tick: it never fires
                elif self.host.merge.pending(port) or self.timers.seconds_to(stamp_ns) > 0:
                    break  # the last tick still waits for data, or it is not yet its time
                self.in_by_port[port] += 1
                self._publish(self.host.push(port, self.timers.pop(port)))
                fired += 1
            self._publish(self.host.advance(port, self.timers.next_stamp_ns(port) - 1))
        return fired > 0

    def _blocked_on(self) -> str:
        """Which inputs the stamp merge waits for, and whose outputs they are (for the status block
        of a stalled sim flow: ``input command (from planner)``). Held back are other inputs' messages
        or a tick (a robot's tick waits for its one data input: nothing else is queued then)."""
        waiting = [p for p, st in self.consumed.items() if not st.in_merge and self.host.merge.pending(p) == 0]
        held = (any(st.in_merge for st in self.consumed.values())
                or any(self.host.merge.pending(p) for p in self.timers.periods_ns))
        if not waiting or not held:
            return ""
        return "input " + ", ".join(f"{p} (from {self.spec.inputs[p].operator or self.spec.inputs[p].key})"
                                    for p in waiting)

    def _send_acks(self) -> None:
        if not self.sim:
            return
        for port, state in self.consumed.items():
            released = self.host.merge.released[port]
            while state.released < released and state.in_merge:
                seq = state.in_merge.popleft()
                state.handled = seq if seq is not None else state.handled
                state.released += 1
            if state.handled != state.acked:
                state.acked = state.handled
                key = self.inbox.ports[port].key
                ack = Ack(state.handled[0], state.handled[1], self.instance)
                self.session.put(ack_key(self.flow.namespace, self.spec.id, key), ack.encode())

    def _take_in(self, port: str, att: Attachment, *, resent: bool, raw: tuple[bytes, bytes | None]) -> bool:
        """Sim time: False for a message this instance must not hand on (a duplicate, or a live one
        that waits for the re-send of what came before it)."""
        state = self.consumed[port]
        if state.syncing:
            if not resent:
                state.held.append(raw)
                return False
            if state.last_seen[0] < 0:  # what came before the re-send was its predecessor's, not missed
                key = self.inbox.ports[port].key
                self.gaps.last[key] = (att.instance, att.sequence if att.resend_done else att.sequence - 1)
            if att.resend_done:
                state.syncing = False
                state.last_seen = (att.instance, att.sequence)
                if att.end_of_stream:
                    self._end_input(port)
                held, state.held = state.held, deque()
                for payload, raw_att in held:
                    self._on_raw(port, payload, raw_att)
                return False
        elif resent:
            return False
        instance, last = state.last_seen
        if instance == att.instance and att.sequence <= last and not att.end_of_stream:
            return False
        state.last_seen = (att.instance, att.sequence)
        return True

    def _end_input(self, port: str) -> None:
        self._publish(self.host.end_input(port))

    # -- wall time --------------------------------------------------------------------------------
    def _run_wall(self, stop_event: threading.Event) -> None:
        """Ticks fire on the wall clock; data late by more than LATENESS_NS no longer holds them
        back (a frozen producer must not freeze a robot's control loop). Every sample comes through
        the bounded input queues, so an operator slower than its input drops (and counts) the oldest
        instead of falling ever further behind: handled inline on zenoh-python's callback thread, a
        10 Hz consumer of 30 Hz frames saw every frame, 13 s late, and its memory grew 114 -> 209 MB
        in 20 s (sonoflow/faults/load.py, benchmarks/bench_load.py --default-queue)."""
        data_ports = [p for p in self.consumed if self.spec.inputs[p].ordered]
        self.timers.start()
        while not self.host.finished:
            if stop_event.is_set() or self.inbox.stop_requested or self._source_ended():
                self.host.ctx.finish()
                break
            if self.timers.periods_ns:
                self.timers.skip_late(time.time_ns())  # late_ticks: skip; skipped ticks are not behind
                oldest_ns = min(self.timers.next_stamp_ns(p) for p in self.timers.periods_ns)
                self.behind_ms = max(self.behind_ms, (time.time_ns() - oldest_ns) / 1e6)
            for port, msg in self.timers.due():
                self.in_by_port[port] += 1
                self._publish(self.host.push(port, msg))
                if self.host.finished:
                    break
            watermark_ns = time.time_ns() - LATENESS_NS
            # Data that came before the watermark's instant goes into the merge before the watermark
            # lets ticks past it: a robot behind the wall clock otherwise stepped a batch of ticks
            # without the commands waiting in its inbox, held, then refused them as stale.
            for port, payload, raw_att, _ in self.inbox.take(0.0):
                self._on_raw(port, payload, raw_att)
            for port in data_ports:
                self._publish(self.host.advance(port, watermark_ns))
            for port in self.timers.periods_ns:
                # No earlier tick can come: let data stamped before the next tick through now.
                self._publish(self.host.advance(port, self.timers.next_stamp_ns(port) - 1))
            for port, payload, raw_att, _ in self.inbox.take(self.timers.seconds_to_next(STATUS_PERIOD_S)):
                self._on_raw(port, payload, raw_att)
            self.publish_status()

    # -- both -------------------------------------------------------------------------------------
    def _on_raw(self, port: str, payload: bytes, raw_att: bytes | None, *, resent: bool = False) -> None:
        key = self.inbox.ports[port].key
        att = unpack_attachment(raw_att)
        if att is not None:
            if self.sim and not self._take_in(port, att, resent=resent, raw=(payload, raw_att)):
                return
            self.gaps.observe(key, att)
            if att.end_of_stream:
                self._end_input(port)
                return
        msgtype = self.spec.inputs[port].msgtype
        seq = (att.instance, att.sequence) if att is not None else None
        try:
            msg = decode(memoryview(payload), msgtype)  # a bytes slice would copy the pixels
        except MessageError as exc:
            count = self.undecodable.get(key, 0) + 1
            self.undecodable[key] = count
            if count == 1:
                self.log.error("undecodable payload on key %r (input %r): %s; skipping such payloads", key, port, exc)
            self._handled_at_once(port, seq)
            return
        self.in_by_port[port] += 1
        if self.host.ctx.finished:
            self._handled_at_once(port, seq)
            return
        if self.sim:
            self.consumed[port].in_merge.append(seq)  # None: a foreign publisher's, nothing to acknowledge
        self._publish(self.host.push(port, msg))

    def _handled_at_once(self, port: str, seq: tuple[int, int] | None) -> None:
        state = self.consumed.get(port)
        if self.sim and state is not None and seq is not None and not state.in_merge:
            state.handled = seq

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
        for pub in self.publishers.values():
            pub.undeclare()


def process_parser(prog: str) -> argparse.ArgumentParser:
    """The arguments every runtime process (node, recorder) takes from the launcher or compose."""
    parser = argparse.ArgumentParser(prog=prog)
    parser.add_argument("flow")
    parser.add_argument("--connect", required=True)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--clock", choices=["sim", "wall"])
    parser.add_argument("--rate", default="1", help="sim time: a multiple of real time, or max")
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
        threading.Thread(target=_watch_parent, args=(args.parent_pid,), name="parent-watch", daemon=True).start()
    tune_allocator()
    return True


PARENT_POLL_S = 0.5


def _watch_parent(parent_pid: int) -> None:
    """Send ourselves the parent-death signal once the launcher is gone, in case the kernel's was
    missed: CI once found a node adopted by init, still running 9 minutes after its launcher was
    SIGKILLed, which a SIGTERM by hand then ended.  The process's own SIGTERM handling decides
    what that means (a node exits, a recorder closes its file)."""
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    os.kill(os.getpid(), signal.SIGTERM)


def main(argv: list[str] | None = None) -> int:
    parser = process_parser("python -m sonoflow.node")
    parser.add_argument("--operator", required=True)
    parser.add_argument("--instance", type=int, default=0)
    parser.add_argument("--recorder", action="store_true",
                        help="a recorder takes the flow's keys (sim time waits for it)")
    parser.add_argument("--ended", action="append", default=[], metavar="KEY",
                        help="an input key whose producer has already finished")
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--no-wait", action="store_true", help="start at once (a restarted operator)")
    start.add_argument("--barrier", action="store_true",
                       help="start when every operator of the flow is up (no launcher, e.g. compose)")
    args = parser.parse_args(argv)
    if not prepare_process(args):
        return EXIT_FAILED
    stop_event = threading.Event()
    try:
        flow = load_flow(args.flow, seed=args.seed, overrides=args.overrides, clock=args.clock, only=args.operator)
        rate = parse_rate(args.rate)
    except (SonoflowError, ValueError) as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_SETUP_FAILED
    spec = flow.operators.get(args.operator)
    if spec is None:
        print(f"flow {flow.name!r} has no operator {args.operator!r}", file=sys.stderr)
        return EXIT_SETUP_FAILED
    # Until it is open, SIGTERM (the launcher's death) just ends us.
    session = open_client(args.connect, shm=flow.shm, lossless=flow.clock == "sim")

    def on_term(*_: Any) -> None:
        if args.parent_pid and os.getppid() != args.parent_pid:
            os._exit(EXIT_FAILED)  # the launcher (and its router) died: nobody to stop gracefully for
        stop_event.set()

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, lambda *_: stop_event.set())
    node: Node | None = None
    phase = "setup"
    try:
        node = Node(flow, spec, session, instance=args.instance, rate=rate, recorder=args.recorder,
                    ended_keys=args.ended)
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
            node.hand_over_after_failure(FAILED_HAND_OVER_S)
        return EXIT_SETUP_FAILED if phase == "setup" else EXIT_FAILED
    finally:
        if node is not None:
            node.close()
        session.close()


if __name__ == "__main__":
    sys.exit(main())
