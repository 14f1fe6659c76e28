"""Zenoh plumbing: session configs, sequence-numbered publishing with flow control, gap counting.

Operators run as clients that listen nowhere (a listening peer would accept connections that bypass
the router's access control) with multicast scouting off. Every message carries a sequence number
in its attachment. In wall time data goes out with congestion control DROP, so one stalled
subscriber cannot freeze a publisher, and the numbers count what that costs; in sim time consumers
acknowledge what they handled and publishers wait for them (credit-based flow control), so no
message is ever lost and the results cannot depend on which process was faster.
"""

from __future__ import annotations

import ctypes
import json
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from sonoflow.messages import encode, msgtype_of
from sonoflow.protocol import Ack, resend_key
from sonoflow.shm import ShmPool, ShmSettings, session_config

# Zenoh's own log goes to stderr only when asked for (RUST_LOG=zenoh=debug, for instance).
zenoh.try_init_log_from_env()

ATTACHMENT = struct.Struct("<2sBBIQ")
"""magic b"sf", version, flags, publisher instance (restart count), sequence number."""
ATTACHMENT_MAGIC = b"sf"
ATTACHMENT_VERSION = 1
FLAG_END_OF_STREAM = 0x01
FLAG_RESEND_DONE = 0x02
"""On a re-send key: everything up to the sequence was re-sent (with END, and the stream ended)."""

def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def free_loopback_endpoint() -> str:
    """A Zenoh TCP endpoint on a loopback port that was free a moment ago."""
    return f"tcp/127.0.0.1:{free_loopback_port()}"


LOSSLESS_BLOCK_WAIT_US = 60 * 10**6
"""Sim time: how long a BLOCK put may wait for room in a link's queue before Zenoh closes the link.

Zenoh's default (5 s) closes it, and drops what was queued on it, when a consumer has not read for
that long; the link then reconnects and nothing says what was lost but a sequence gap (a consumer
stopped for 7 s lost 78 of 200 480 KB frames so; tests/integration/test_flow_control.py). In sim time the
credit protocol already paces every producer to its consumers, and a consumer's receiving thread
only queues, so a live process drains its link within moments even on a loaded machine: a
minute is far past any such stall, yet bounds how long an outside subscriber frozen for good (a
stopped ``sonoflow echo``) can hold a sim flow. Wall time keeps Zenoh's 5 s.
"""


def block_wait_config(lossless: bool) -> dict[str, str]:
    """Config entries (path -> JSON5) for the BLOCK wait of a session of a sim flow, or none."""
    if not lossless:
        return {}
    return {"transport/link/tx/queue/congestion_control/block/wait_before_close": str(LOSSLESS_BLOCK_WAIT_US)}


def _config(mode: str, *, listen: list[str], connect: list[str], shm: ShmSettings | None = None,
            lossless: bool = False) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    # Two 64 KiB batches (the default) cannot hold one 480 KB frame: a frame plus a burst of small
    # messages then overflows and DROP discards them. Sixteen batches absorb a scheduling hiccup.
    conf.insert_json5("transport/link/tx/queue/size/data", "16")
    for path, value in {**session_config(shm), **block_wait_config(lossless)}.items():  # None: Zenoh's defaults
        conf.insert_json5(path, value)
    return conf


def open_router(listen_endpoint: str, *, shm: ShmSettings | None = None, lossless: bool = False) -> zenoh.Session:
    """The launcher's embedded router: the only thing that listens. ``lossless``: a sim flow's
    (``LOSSLESS_BLOCK_WAIT_US``)."""
    return zenoh.open(_config("router", listen=[listen_endpoint], connect=[], shm=shm, lossless=lossless))


def open_client(connect_endpoint: str, *, shm: ShmSettings | None = None, lossless: bool = False) -> zenoh.Session:
    """An operator's session: a client of one router, listening nowhere. ``shm``: the flow's
    shared-memory settings (None: Zenoh's defaults). An endpoint of a password lab names the
    identity's password file (sonoflow/security.py), read here into the session config."""
    auth: dict[str, str] = {}
    if "#" in connect_endpoint:
        from sonoflow.security import password_config, split_password_endpoint

        connect_endpoint, password_file = split_password_endpoint(connect_endpoint)
        auth = password_config(password_file) if password_file is not None else {}
    conf = _config("client", listen=[], connect=[connect_endpoint], shm=shm, lossless=lossless)
    for name, value in auth.items():
        conf.insert_json5(f"transport/auth/usrpwd/{name}", json.dumps(value))
    # Fail fast when the router is not there instead of retrying forever.
    conf.insert_json5("connect/timeout_ms", "10000")
    return zenoh.open(conf)


def encoding_for(msgtype: str) -> zenoh.Encoding:
    """CDR with the ROS 2 type as schema, so tools can decode a key without the flow file."""
    return zenoh.Encoding(f"application/cdr;{msgtype}")


def msgtype_from_encoding(encoding: Any) -> str | None:
    text = str(encoding)
    prefix = "application/cdr;"
    return text[len(prefix) :] if text.startswith(prefix) else None


def _as_buffer(payload: bytes | memoryview) -> bytes | bytearray:
    """What zenoh's put accepts, without copying the encoder's whole bytearray once more."""
    if isinstance(payload, memoryview):
        owner = payload.obj
        if isinstance(owner, bytearray) and len(owner) == payload.nbytes:
            return owner
        return bytes(payload)
    return payload


def tune_allocator() -> None:
    """Keep glibc from handing large freed blocks back to the OS.

    By default every 480 KB frame lands in fresh mmap'd pages, and faulting them in (~440 minor
    faults per frame) doubled the latency of one hop in benchmarks/bench_hop_latency.py.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    libc.mallopt(m_mmap_threshold, 16 * 1024 * 1024)
    libc.mallopt(m_trim_threshold, 64 * 1024 * 1024)


@dataclass(frozen=True)
class Attachment:
    flags: int
    instance: int
    sequence: int

    @property
    def end_of_stream(self) -> bool:
        return bool(self.flags & FLAG_END_OF_STREAM)

    @property
    def resend_done(self) -> bool:
        return bool(self.flags & FLAG_RESEND_DONE)


def raw_attachment(sample: zenoh.Sample) -> bytes | None:
    return sample.attachment.to_bytes() if sample.attachment is not None else None


def pack_attachment(sequence: int, *, instance: int = 0, flags: int = 0) -> bytes:
    return ATTACHMENT.pack(ATTACHMENT_MAGIC, ATTACHMENT_VERSION, flags, instance, sequence)


def unpack_attachment(raw: bytes | None) -> Attachment | None:
    """Our attachment, or None for a payload published by a foreign program."""
    if raw is None or len(raw) != ATTACHMENT.size:
        return None
    magic, version, flags, instance, sequence = ATTACHMENT.unpack(raw)
    if magic != ATTACHMENT_MAGIC or version != ATTACHMENT_VERSION:
        return None
    return Attachment(flags=flags, instance=instance, sequence=sequence)


def put_end(session: zenoh.Session, key: str, msgtype: str, *, sequence: int, instance: int) -> None:
    """The end marker of a stream (``sequence``: its last message). BLOCK so it is never dropped."""
    session.put(key, b"", encoding=encoding_for(msgtype),
                attachment=pack_attachment(sequence, instance=instance, flags=FLAG_END_OF_STREAM),
                congestion_control=zenoh.CongestionControl.BLOCK)


@dataclass
class FlowControl:
    """Sim time: how one output key is paced by the consumers the flow wires to it.

    ``windows`` maps each consumer id (the recorder's too) to how many messages the publisher may be
    ahead of it; ``retain`` keeps the unacknowledged ones for a consumer that restarts; ``abort``
    says the flow is stopping, so a wait must give up; ``on_wait`` is called about twice a second
    while a put waits, with who it waits for.
    """

    namespace: str
    windows: dict[str, int]
    retain: bool = False
    abort: Callable[[], bool] = lambda: False
    on_wait: Callable[[str], None] = lambda _who: None
    serve_all: Callable[[], None] | None = None
    """Re-send for every publisher of the process while one waits: a restarted consumer of another
    key may be what the wait is waiting on (None: this publisher only)."""


class _Credit:
    """The acknowledgements of one key's consumers, and what it must re-send to a restarted one."""

    def __init__(self, session: zenoh.Session, key: str, control: FlowControl, instance: int) -> None:
        self.key = key
        self.control = control
        self.instance = instance
        self.cond = threading.Condition()
        self.acked = dict.fromkeys(control.windows, 0)
        self.consumer_instance = dict.fromkeys(control.windows, 0)
        self.requests: list[str] = []
        self.retained: deque[tuple[int, bytes]] = deque()
        self._prefix = f"{control.namespace}/@ack/"
        self._sub = session.declare_subscriber(f"{self._prefix}*/{key}", self._on_ack)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        consumer = str(sample.key_expr)[len(self._prefix):].split("/", 1)[0]
        ack = Ack.decode(sample.payload.to_bytes())
        if ack is None or consumer not in self.acked:
            return
        with self.cond:
            if ack.consumer_instance > self.consumer_instance[consumer]:
                self.consumer_instance[consumer] = ack.consumer_instance
                if ack.sequence == 0:
                    self.requests.append(consumer)  # a restarted consumer: send it what is retained
            if ack.is_gone or (ack.producer_instance == self.instance and ack.sequence > self.acked[consumer]):
                self.acked[consumer] = ack.sequence
                floor = min(self.acked.values())
                while self.retained and self.retained[0][0] <= floor:
                    self.retained.popleft()
            self.cond.notify_all()

    def behind(self, sequence: int) -> str | None:
        """The first consumer that ``sequence`` would put more than its window ahead of."""
        for consumer, window in self.control.windows.items():
            if sequence - self.acked[consumer] > window:
                return consumer
        return None

    def wait(self, ready: Callable[[], str | None], serve: Callable[[], None],
             timeout_s: float | None = None) -> bool:
        """Wait until ``ready()`` names no one to wait for; False if the flow stops, or
        ``timeout_s`` passes, first."""
        waited_s = 0.0
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            with self.cond:
                who = ready()
                if who is None and not self.requests:
                    return True
                if not self.requests:
                    self.cond.wait(0.05)
                    waited_s += 0.05
            serve()
            if self.control.abort() or (deadline is not None and time.monotonic() >= deadline):
                return False
            if waited_s >= 0.5:
                waited_s = 0.0
                if who is not None:
                    self.control.on_wait(f"{who} to take {self.key}")

    def close(self) -> None:
        self._sub.undeclare()


class SequencedPublisher:
    """One output key: a rising sequence number in the attachment, and an end marker.

    Without flow control (wall time) it publishes with congestion control DROP, so one stalled
    subscriber cannot freeze the publisher, and the sequence numbers count what that costs. With it
    (sim time) it publishes with BLOCK and waits while any consumer is a window behind, so nothing
    is ever dropped: a slow consumer slows the flow instead of changing its results.

    With a ``pool`` (the process's shared-memory pool), payloads at or above its threshold go
    out as shared-memory buffers; the bytes that arrive are the same.
    """

    def __init__(self, session: zenoh.Session, key: str, msgtype: str, *, instance: int = 0,
                 flow_control: FlowControl | None = None, pool: ShmPool | None = None) -> None:
        self.key = key
        self._pool = pool
        self.msgtype = msgtype
        self._session = session
        self._instance = instance
        self._encoding = encoding_for(msgtype)
        congestion = zenoh.CongestionControl.BLOCK if flow_control else zenoh.CongestionControl.DROP
        self._publisher = session.declare_publisher(key, encoding=self._encoding, congestion_control=congestion)
        self._credit = _Credit(session, key, flow_control, instance) if flow_control else None
        self.sequence = 0
        self.ended = False

    def _serve_while_waiting(self) -> None:
        control = self._credit.control if self._credit is not None else None
        (control.serve_all if control is not None and control.serve_all is not None else self.serve)()

    def put(self, payload: bytes | memoryview) -> None:
        credit = self._credit
        if credit is not None and not credit.wait(lambda: credit.behind(self.sequence + 1),
                                                  self._serve_while_waiting):
            return  # the flow is stopping: nobody will take it
        self.sequence += 1
        buffer = _as_buffer(payload)
        data = self._pool.payload(buffer) if self._pool is not None else buffer
        self._publisher.put(data, attachment=pack_attachment(self.sequence, instance=self._instance))
        if credit is not None and credit.control.retain:
            with credit.cond:
                credit.retained.append((self.sequence, bytes(buffer)))

    def put_message(self, msg: Any) -> None:
        if msgtype_of(msg) != self.msgtype:
            raise TypeError(f"{self.key} carries {self.msgtype}, not {msgtype_of(msg)}")
        self.put(encode(msg))

    def end(self) -> None:
        """Tell subscribers this stream is complete."""
        self.ended = True
        put_end(self._session, self.key, self.msgtype, sequence=self.sequence, instance=self._instance)

    def wait_taken(self, timeout_s: float | None = None) -> bool:
        """Sim time, after ``end``: wait until every consumer has taken the whole stream, so one
        that restarts on the way still gets what it missed from this process. End every stream of
        a process before waiting on any: a consumer may need another one's end to go on.

        Also before a failed process closes: what it put may still be in Zenoh's queue, and
        closing the session does not flush it. False if ``timeout_s`` passed first."""
        credit = self._credit
        if credit is None:
            return True
        final = self.sequence

        def waiting() -> str | None:
            return next((c for c, seq in credit.acked.items() if seq < final), None)

        return credit.wait(waiting, self._serve_while_waiting, timeout_s)

    def serve(self) -> None:
        """Re-send what restarted consumers had not taken (called on the publishing thread)."""
        credit = self._credit
        if credit is None:
            return
        with credit.cond:
            requests, credit.requests = credit.requests, []
            pending = {c: [(s, p) for s, p in credit.retained if s > credit.acked[c]] for c in requests}
        for consumer, items in pending.items():
            key = resend_key(credit.control.namespace, consumer, self.key)
            for sequence, payload in items:
                self._session.put(key, payload, encoding=self._encoding,
                                  attachment=pack_attachment(sequence, instance=self._instance),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
            flags = FLAG_RESEND_DONE | (FLAG_END_OF_STREAM if self.ended else 0)
            self._session.put(key, b"", encoding=self._encoding,
                              attachment=pack_attachment(self.sequence, instance=self._instance, flags=flags),
                              congestion_control=zenoh.CongestionControl.BLOCK)

    def undeclare(self) -> None:
        if self._credit is not None:
            self._credit.close()
        self._publisher.undeclare()


@dataclass
class GapCounter:
    """Counts messages missed per key from sequence numbers; a new instance restarts the count."""

    last: dict[str, tuple[int, int]] = field(default_factory=dict)
    missed: dict[str, int] = field(default_factory=dict)

    def observe(self, key: str, att: Attachment) -> int:
        """Record one arrival (or end marker) and return how many messages were missed before it."""
        seen_through = att.sequence if att.end_of_stream else att.sequence - 1
        instance, last = self.last.get(key, (att.instance, 0))
        if instance != att.instance:
            last = 0  # a restarted publisher counts from 1 again
        gap = max(0, seen_through - last)
        self.last[key] = (att.instance, max(last, att.sequence))
        self.missed[key] = self.missed.get(key, 0) + gap
        return gap
