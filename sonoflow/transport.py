"""Zenoh plumbing: session configs, sequence-numbered publishing, gap counting, control keys.

Operators run as clients that listen nowhere (a listening peer would accept connections that bypass
the router's access control) with multicast scouting off. Data goes out with congestion control
DROP, so one stalled subscriber cannot freeze a publisher; every message carries a sequence number
in its attachment, so what DROP costs is counted instead of hidden.
"""

from __future__ import annotations

import ctypes
import json
import socket
import struct
from dataclasses import dataclass, field
from typing import Any

import zenoh

from sonoflow.messages import encode, msgtype_of

ATTACHMENT = struct.Struct("<2sBBIQ")
"""magic b"sf", version, flags, publisher instance (restart count), sequence number."""
ATTACHMENT_MAGIC = b"sf"
ATTACHMENT_VERSION = 1
FLAG_END_OF_STREAM = 0x01

RECORDER_ID = "_recorder"


def alive_key(namespace: str, operator_id: str = "*") -> str:
    return f"{namespace}/@alive/{operator_id}"


def status_key(namespace: str, operator_id: str = "*") -> str:
    return f"{namespace}/@status/{operator_id}"


def control_key(namespace: str, target: str) -> str:
    """``target`` is an operator id, or ``start`` for the flow-wide start signal."""
    return f"{namespace}/@ctl/{target}"


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def free_loopback_endpoint() -> str:
    """A Zenoh TCP endpoint on a loopback port that was free a moment ago."""
    return f"tcp/127.0.0.1:{free_loopback_port()}"


def _config(mode: str, *, listen: list[str], connect: list[str]) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    # Two 64 KiB batches (the default) cannot hold one 480 KB frame: a frame plus a burst of small
    # messages then overflows and DROP discards them. Sixteen batches absorb a scheduling hiccup.
    conf.insert_json5("transport/link/tx/queue/size/data", "16")
    return conf


def open_router(listen_endpoint: str) -> zenoh.Session:
    """The launcher's embedded router: the only thing that listens."""
    return zenoh.open(_config("router", listen=[listen_endpoint], connect=[]))


def open_client(connect_endpoint: str) -> zenoh.Session:
    """An operator's session: a client of one router, listening nowhere."""
    conf = _config("client", listen=[], connect=[connect_endpoint])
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


class SequencedPublisher:
    """One output key: DROP congestion control, a rising sequence number, and an end marker."""

    def __init__(self, session: zenoh.Session, key: str, msgtype: str, *, instance: int = 0) -> None:
        self.key = key
        self.msgtype = msgtype
        self._session = session
        self._instance = instance
        self._encoding = encoding_for(msgtype)
        self._publisher = session.declare_publisher(
            key, encoding=self._encoding, congestion_control=zenoh.CongestionControl.DROP
        )
        self.sequence = 0

    def put(self, payload: bytes | memoryview) -> None:
        self.sequence += 1
        self._publisher.put(_as_buffer(payload), attachment=pack_attachment(self.sequence, instance=self._instance))

    def put_message(self, msg: Any) -> None:
        if msgtype_of(msg) != self.msgtype:
            raise TypeError(f"{self.key} carries {self.msgtype}, not {msgtype_of(msg)}")
        self.put(encode(msg))

    def end(self) -> None:
        """Tell subscribers this stream is complete. BLOCK so the marker itself is never dropped."""
        self._session.put(
            self.key,
            b"",
            encoding=self._encoding,
            attachment=pack_attachment(self.sequence, instance=self._instance, flags=FLAG_END_OF_STREAM),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def undeclare(self) -> None:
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
