"""The operator API: declared ports, a typed config, and a lifecycle the runtime drives.

An operator never touches Zenoh, the wall clock or global randomness: the runtime hands it messages
in stamp order, a generator seeded from the flow seed and its id, and a logger. That is what makes a
replay through it reproduce the live run byte for byte.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict

Emitted = Iterable[tuple[str, Any]] | None
"""What ``on_input``/``on_stop`` return: ``(output_port, message)`` pairs, or None."""
Yields = Iterator[tuple[str, Any]]
"""The annotation for hooks written as generators."""


class NoConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


def derive_rng(seed: int, operator_id: str) -> np.random.Generator:
    """A generator that depends only on the flow seed and the operator id (not on start order)."""
    id_key = int.from_bytes(hashlib.sha256(operator_id.encode()).digest()[:8], "little")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, id_key])))


@dataclass
class Context:
    """What an operator may use besides its inputs."""

    operator_id: str
    config: Any
    seed: int
    rng: np.random.Generator
    log: logging.Logger
    finished: bool = field(default=False)

    def finish(self) -> None:
        """Say this operator has produced all it will: the runtime calls on_stop and ends it."""
        self.finished = True


class Operator:
    """Base class. Subclasses set ``Config``, ``inputs`` and ``outputs`` and override hooks."""

    Config: ClassVar[type[BaseModel]] = NoConfig
    inputs: ClassVar[Mapping[str, type]] = {}
    outputs: ClassVar[Mapping[str, type]] = {}

    def setup(self, ctx: Context) -> None:
        """Allocate state; raising here fails the operator's start."""

    def on_input(self, port: str, msg: Any, ctx: Context) -> Emitted:
        """Handle one message; return or yield ``(port, message)`` pairs."""
        return None

    def on_stop(self, ctx: Context) -> Emitted:
        """Flush: called once, after the inputs ended or the operator finished."""
        return None

    def status_fields(self) -> Mapping[str, Any]:
        """Operator-specific counts for the status block (JSON values: numbers, strings, dicts of
        them), e.g. a robot's refusals per reason. The node reads it twice a second, also after
        on_stop, so keep it cheap and safe then; the launcher board and the recording show it."""
        return {}


class SourceIO(Protocol):
    """What the runtime gives a source's device thread."""

    def emit(self, port: str, msg: Any) -> None:
        """Publish one message now (checked against the declared outputs)."""

    def stopping(self) -> bool:
        """True once the flow is stopping: return from ``run_source`` soon after."""

    def wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds`` (a reconnect backoff); True if the flow is stopping."""

    def receive_stamp_ns(self) -> int:
        """Wall-clock time now (ns since the Unix epoch), for stamping data as it arrives."""


class Source(Operator):
    """An operator fed from outside the flow: a socket, a frame grabber, a robot controller.

    This is where the world, and its clock, come in. ``run_source`` runs on a thread of its own and
    may block on the device; the messages it emits are stamped with the device's time or with
    ``io.receive_stamp_ns()``, the one clock an operator may read. Sources are not deterministic, so
    a recording keeps what they emitted and replay starts downstream of them. Returning from
    ``run_source`` ends the operator (the device ran out); raising fails it.
    """

    def run_source(self, ctx: Context, io: SourceIO) -> None:
        raise NotImplementedError
