"""The runtime's own protocol: the keys and records launcher, nodes and recorder exchange.

Everything here lives under ``<namespace>/@...``: Zenoh's wildcards do not match chunks that start
with ``@``, so a recorder subscribed to ``<namespace>/**`` never records them. Records are small
typed values with one encoding each, defined once here and used by every process.
"""

from __future__ import annotations

import json
import struct
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any

RECORDER_ID = "_recorder"


def alive_key(namespace: str, operator_id: str = "*") -> str:
    return f"{namespace}/@alive/{operator_id}"


def status_key(namespace: str, operator_id: str = "*") -> str:
    return f"{namespace}/@status/{operator_id}"


def control_key(namespace: str, target: str) -> str:
    """``target`` is an operator id, or ``start`` for the flow-wide start signal."""
    return f"{namespace}/@ctl/{target}"


def ack_key(namespace: str, consumer: str, data_key: str) -> str:
    """Where ``consumer`` says how far it has handled ``data_key`` (sim-time flow control)."""
    return f"{namespace}/@ack/{consumer}/{data_key}"


def resend_key(namespace: str, consumer: str, data_key: str) -> str:
    """Where a producer re-sends what a restarted ``consumer`` had not handled yet."""
    return f"{namespace}/@resend/{consumer}/{data_key}"


class Control(Enum):
    START = "start"
    STOP = "stop"

    def encode(self) -> bytes:
        return self.value.encode()

    @classmethod
    def decode(cls, payload: bytes) -> Control | None:
        try:
            return cls(payload.decode(errors="replace"))
        except ValueError:
            return None


ACK = struct.Struct("<IQI")
"""producer instance, sequence handled through, consumer instance."""
ANY_INSTANCE = 0xFFFFFFFF
TAKEN_ALL = 0xFFFFFFFFFFFFFFFF
"""With ANY_INSTANCE: the consumer has ended and takes nothing more, so nobody waits for it."""


@dataclass(frozen=True)
class Ack:
    """``consumer_instance`` of a consumer has handled every message of ``producer_instance`` up to
    ``sequence`` (0: nothing yet; an instance above 0 saying 0 asks for a re-send)."""

    producer_instance: int
    sequence: int
    consumer_instance: int

    @classmethod
    def gone(cls, consumer_instance: int) -> Ack:
        return cls(ANY_INSTANCE, TAKEN_ALL, consumer_instance)

    @property
    def is_gone(self) -> bool:
        return self.producer_instance == ANY_INSTANCE and self.sequence == TAKEN_ALL

    def encode(self) -> bytes:
        return ACK.pack(self.producer_instance, self.sequence, self.consumer_instance)

    @classmethod
    def decode(cls, payload: bytes) -> Ack | None:
        if len(payload) != ACK.size:
            return None
        return cls(*ACK.unpack(payload))


@dataclass
class Status:
    """What an operator (or the recorder) reports about itself twice a second."""

    id: str
    state: str
    instance: int = 0
    received: int = 0
    emitted: int = 0
    in_by_port: dict[str, int] = field(default_factory=dict)
    out_by_port: dict[str, int] = field(default_factory=dict)
    missed: int = 0
    dropped_by_key: dict[str, int] = field(default_factory=dict)
    undecodable: dict[str, int] = field(default_factory=dict)
    waiting_for: str = ""
    """Sim time: who this operator waits on (a consumer's acknowledgement, an input), if anyone."""
    queue: int = 0
    error: str | None = None
    shm: dict[str, int] = field(default_factory=dict)
    """The process's shared-memory pool counts (sonoflow.shm.ShmStats): shared, exhausted, unavailable."""
    fields: dict[str, Any] = field(default_factory=dict)
    """The operator's own fields (Operator.status_fields), e.g. the robot's refusals per reason."""
    behind_ms: float = 0.0
    """Wall time: the most its timer ticks ran behind the wall clock. A simulated robot slower than
    real time falls ever further behind; its stale and retract checks count in its own ticks, so
    a frozen commander then shows late or not at all (sonoflow/faults/operator_stop.py)."""
    skipped_ticks: int = 0
    """Wall time, ``late_ticks: skip``: timer ticks it dropped because a newer one was due too."""

    @property
    def dropped(self) -> int:
        return sum(self.dropped_by_key.values())

    def fields_text(self, max_chars: int = 60) -> list[str]:
        """The operator's fields as short board entries (``refused 3 (not_finite 2, stale 1)``);
        empty ones are left out."""
        parts = []
        for name, value in self.fields.items():
            if not value:
                continue
            if isinstance(value, dict):
                total = sum(v for v in value.values() if isinstance(v, int | float))
                inner = ", ".join(f"{k} {v}" for k, v in value.items())
                parts.append(f"{name} {total:g} ({inner})")
            else:
                text = str(value)
                parts.append(f"{name} {text if len(text) <= max_chars else text[:max_chars - 3] + '...'}")
        return parts

    def encode(self) -> bytes:
        """JSON, with the totals tools read (``in``, ``out``, ``dropped``) beside the fields."""
        data = asdict(self)
        data.update({"in": self.received, "out": self.emitted, "dropped": self.dropped})
        return json.dumps(data).encode()

    @classmethod
    def decode(cls, payload: bytes) -> Status | None:
        try:
            data: Any = json.loads(payload)
            fields = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
            status = cls(**fields)
            return status if isinstance(status.fields, dict) else None
        except (ValueError, TypeError, AttributeError):
            return None
