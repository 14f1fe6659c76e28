"""The transport-free engine around one operator: stamp-ordered merge, lifecycle, output checks.

The node process (live), the test harness and replay all drive an operator through this one class,
which is why a replay reproduces a live run: only the source of the messages differs.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from sonoflow.errors import OperatorError
from sonoflow.messages import msgtype_of, stamp_ns_of
from sonoflow.operator import Context, Emitted, Operator, Source, derive_rng

if TYPE_CHECKING:
    from sonoflow.flow import InputSpec, OperatorSpec

Output = tuple[str, Any]


class StampMerge:
    """Releases messages of several inputs in (stamp, port order), whatever order they arrive in.

    A message is released once every other live input has either a queued message or has already
    shown a stamp at least as late (its watermark), assuming stamps rise on each input. An input
    that has ended no longer holds the others back. Unordered inputs (feedback loops, where waiting
    would deadlock) bypass the merge and are released on arrival.

    A lagged input (``lags``: port -> (lag_ns, producer)) is feedback kept in order: its messages
    take their place ``lag_ns`` after their stamp, so a tick at t waits only for feedback stamped
    before t - lag, which the loop produced from earlier ticks. The inputs of one producer share a
    watermark: a robot that has shown a pose stamped t has sent every event (status) before t, so
    an input that speaks only on events does not hold the loop back. That needs the producer to
    stamp its outputs in order, which is checked.
    """

    def __init__(self, ports: Sequence[str], *, unordered: Sequence[str] = (),
                 lags: Mapping[str, tuple[int, str]] | None = None) -> None:
        self._rank = {port: i for i, port in enumerate(ports)}
        self._unordered = set(unordered)
        ordered = [p for p in ports if p not in self._unordered]
        self._queues: dict[str, deque[tuple[int, Any]]] = {p: deque() for p in ordered}
        self._watermark_ns: dict[str, int] = {p: -1 for p in ordered}
        self._lag_ns = {p: lag for p, (lag, _) in (lags or {}).items() if p in self._queues}
        self._group = {p: producer for p, (_, producer) in (lags or {}).items() if p in self._queues}
        self._group_seen_ns: dict[str, tuple[int, str]] = {}
        for port, lag_ns in self._lag_ns.items():  # stamps start at 0: the first lag needs no feedback
            self._watermark_ns[port] = lag_ns - 1
        self._ended: set[str] = set()
        self._bypass: deque[tuple[str, Any]] = deque()
        self.released = dict.fromkeys(ports, 0)
        """How many messages of each port the merge has let through (what a consumer acknowledges)."""

    def pending(self, port: str) -> int:
        """Messages of ``port`` waiting in the merge."""
        queue = self._queues.get(port)
        return len(queue) if queue is not None else sum(1 for p, _ in self._bypass if p == port)

    def push(self, port: str, stamp_ns: int | None, item: Any) -> None:
        if port in self._ended:
            raise OperatorError(f"input {port!r} received a message after it ended")
        if port in self._unordered or stamp_ns is None:
            self._bypass.append((port, item))
            return
        if port in self._lag_ns:
            self._push_lagged(port, stamp_ns, item)
            return
        self._queues[port].append((stamp_ns, item))
        if stamp_ns > self._watermark_ns[port]:
            self._watermark_ns[port] = stamp_ns

    def _push_lagged(self, port: str, stamp_ns: int, item: Any) -> None:
        group = self._group[port]
        seen_ns, seen_port = self._group_seen_ns.get(group, (-1, port))
        if stamp_ns < seen_ns:
            raise OperatorError(
                f"feedback input {port!r} got a message stamped {stamp_ns} ns after {seen_port!r} of the same "
                f"producer {group!r} had one stamped {seen_ns} ns: a lagged input needs its producer to stamp "
                "its outputs in order")
        self._group_seen_ns[group] = (stamp_ns, port)
        self._queues[port].append((stamp_ns + self._lag_ns[port], item))
        for other, other_group in self._group.items():  # stamps before this one are all in
            if other_group == group:
                self.advance(other, stamp_ns - 1 + self._lag_ns[other])

    def end(self, port: str) -> None:
        self._ended.add(port)

    def advance(self, port: str, watermark_ns: int) -> None:
        """Promise that ``port`` will bring nothing stamped at or before ``watermark_ns``."""
        if port in self._watermark_ns and watermark_ns > self._watermark_ns[port]:
            self._watermark_ns[port] = watermark_ns

    def ended(self, ports: Sequence[str]) -> bool:
        return self._ended >= set(ports)

    def pop_ready(self) -> Iterator[tuple[str, Any]]:
        while True:
            while self._bypass:
                item = self._bypass.popleft()
                self.released[item[0]] += 1
                yield item
            heads = [(q[0][0], self._rank[p], p) for p, q in self._queues.items() if q]
            if not heads:
                return
            stamp_ns, _, port = min(heads)
            for other, queue in self._queues.items():
                if other == port or queue or other in self._ended:
                    continue
                if self._watermark_ns[other] < stamp_ns:
                    return
            self.released[port] += 1
            yield port, self._queues[port].popleft()[1]


class OperatorHost:
    """Owns one operator instance and its context; feeds it, collects and checks its outputs."""

    def __init__(
        self,
        cls: type[Operator],
        *,
        operator_id: str,
        config: BaseModel | Mapping[str, Any] | None = None,
        seed: int = 0,
        wired_inputs: Sequence[str] | None = None,
        unordered_inputs: Sequence[str] = (),
        lagged_inputs: Mapping[str, tuple[int, str]] | None = None,
        timer_inputs: Sequence[str] = (),
        log: logging.Logger | None = None,
    ) -> None:
        if config is None or isinstance(config, Mapping):
            config = cls.Config.model_validate(dict(config or {}))
        self.cls = cls
        self.operator_id = operator_id
        self.ctx = Context(
            operator_id=operator_id,
            config=config,
            seed=seed,
            rng=derive_rng(seed, operator_id),
            log=log or logging.getLogger(f"sonoflow.op.{operator_id}"),
        )
        ports = list(cls.inputs) if wired_inputs is None else list(wired_inputs)
        unknown = [p for p in ports if p not in cls.inputs]
        if unknown:
            raise OperatorError(f"operator {operator_id!r} has no input port(s) {unknown}")
        self.wired_inputs = ports
        self._data_inputs = [p for p in ports if p not in set(timer_inputs)]
        self._timer_inputs = set(timer_inputs)
        self._last_data_ns = -1
        self._merge = StampMerge(ports, unordered=unordered_inputs, lags=lagged_inputs)
        self.operator = cls()
        self._stopped = False
        self._setup_done = False
        self.received = 0
        self.emitted = 0

    def setup(self) -> None:
        self.operator.setup(self.ctx)
        self._setup_done = True

    def status_fields(self) -> dict[str, Any]:
        """The operator's own status fields (none before its setup returned). A hook that raises
        is reported in them instead of hiding the node's status (or the error it is reporting)."""
        if not self._setup_done:
            return {}
        try:
            return dict(self.operator.status_fields())
        except Exception as exc:  # reported in the status block, not swallowed
            return {"status_fields_error": f"{type(exc).__name__}: {exc}"}

    @property
    def data_ended(self) -> bool:
        """Every data input ended (False for an operator fed by timers alone)."""
        return bool(self._data_inputs) and self._merge.ended(self._data_inputs)

    @property
    def last_data_ns(self) -> int:
        """The latest stamp seen on a data input (-1 before any): timers tick up to it at the end."""
        return self._last_data_ns

    @property
    def merge(self) -> StampMerge:
        return self._merge

    @property
    def finished(self) -> bool:
        """True once the operator said so, or once every data input ended (timers never end, so
        an operator fed by timers alone must say so itself)."""
        return self.ctx.finished or self.data_ended

    def push(self, port: str, msg: Any) -> list[Output]:
        """Queue one message and run the operator on everything the merge now releases."""
        if self.ctx.finished:
            return []
        self.received += 1
        stamp_ns = stamp_ns_of(msg)
        if port not in self._timer_inputs and stamp_ns is not None:
            self._last_data_ns = max(self._last_data_ns, stamp_ns)
        self._merge.push(port, stamp_ns, msg)
        return self._drain()

    def advance(self, port: str, watermark_ns: int) -> list[Output]:
        """A timer's promise: nothing earlier than its next tick will come on ``port``."""
        self._merge.advance(port, watermark_ns)
        return self._drain()

    def from_source(self, port: str, msg: Any) -> list[Output]:
        """Check one message a source's device thread emitted."""
        return [] if self.ctx.finished else self._collect([(port, msg)])

    def end_input(self, port: str) -> list[Output]:
        self._merge.end(port)
        return self._drain()

    def stop(self) -> list[Output]:
        """Call on_stop once (idempotent)."""
        if self._stopped:
            return []
        self._stopped = True
        return self._collect(self.operator.on_stop(self.ctx))

    def _drain(self) -> list[Output]:
        out: list[Output] = []
        data_ended = bool(self._data_inputs) and self._merge.ended(self._data_inputs)
        for port, msg in self._merge.pop_ready():
            if self.ctx.finished:
                break
            if data_ended and port in self._timer_inputs and (stamp_ns_of(msg) or 0) > self._last_data_ns:
                continue  # ticks past the end of the data: how many fired live is only a matter of timing
            out.extend(self._collect(self.operator.on_input(port, msg, self.ctx)))
        return out

    def _collect(self, emitted: Emitted) -> list[Output]:
        if emitted is None:
            return []
        out = list(emitted)
        for item in out:
            if not (isinstance(item, tuple) and len(item) == 2):
                raise OperatorError(
                    f"operator {self.operator_id!r} must emit (port, message) pairs, got {item!r:.80}"
                )
            port, msg = item
            declared = self.cls.outputs.get(port)
            if declared is None:
                raise OperatorError(
                    f"operator {self.operator_id!r} emitted on unknown output port {port!r} "
                    f"(declares {sorted(self.cls.outputs)})"
                )
            if not isinstance(msg, declared):
                raise OperatorError(
                    f"operator {self.operator_id!r} emitted {type(msg).__name__} on {port!r}, "
                    f"which is declared as {msgtype_of(declared)}"
                )
        self.emitted += len(out)
        return out


class SourceRunner:
    """Runs a source operator's ``run_source`` on its own thread and hands each emitted message,
    checked, to ``publish`` (which must be safe to call from that thread).

    ``on_end`` is called once from the thread when ``run_source`` returns or raises; ``error`` then
    holds what it raised.
    """

    def __init__(self, host: OperatorHost, publish: Callable[[list[Output]], None],
                 on_end: Callable[[], None] = lambda: None) -> None:
        if not isinstance(host.operator, Source):
            raise OperatorError(f"operator {host.operator_id!r} is not a Source")
        self.host = host
        self._publish = publish
        self._on_end = on_end
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name=f"source-{host.operator_id}", daemon=True)

    # SourceIO
    def emit(self, port: str, msg: Any) -> None:
        self._publish(self.host.from_source(port, msg))

    def stopping(self) -> bool:
        return self._stop.is_set() or self.host.ctx.finished

    def wait(self, seconds: float) -> bool:
        return self._stop.wait(seconds) or self.host.ctx.finished

    def receive_stamp_ns(self) -> int:
        return time.time_ns()

    # lifecycle
    def start(self) -> None:
        self._thread.start()

    def _main(self) -> None:
        try:
            operator = self.host.operator
            assert isinstance(operator, Source)
            operator.run_source(self.host.ctx, self)
        except BaseException as exc:  # handed to the owner, which reports it and fails the operator
            self.error = exc
        finally:
            self._on_end()

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def stop(self, timeout_s: float = 5.0) -> bool:
        """Ask the thread to return and wait for it; False if it did not within ``timeout_s``."""
        self._stop.set()
        if self._thread.ident is not None:
            self._thread.join(timeout_s)
        return not self._thread.is_alive()


def lagged_inputs(inputs: Mapping[str, InputSpec]) -> dict[str, tuple[int, str]]:
    """Port -> (lag in ns, producer) of the lagged ones: what a :class:`StampMerge` takes as ``lags``."""
    return {p: (i.lag_ns, i.operator or i.source) for p, i in inputs.items() if i.lag_ns}


def host_for(spec: OperatorSpec, *, seed: int, log: logging.Logger | None = None) -> OperatorHost:
    """The host of one operator of a flow, wired as the flow says (live, replay and tests alike)."""
    return OperatorHost(
        spec.cls,
        operator_id=spec.id,
        config=spec.config,
        seed=seed,
        wired_inputs=list(spec.inputs),
        unordered_inputs=[p for p, i in spec.inputs.items() if not i.ordered],
        lagged_inputs=lagged_inputs(spec.inputs),
        timer_inputs=[p for p, i in spec.inputs.items() if i.kind == "timer"],
        log=log,
    )
