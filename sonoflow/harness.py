"""Run an operator in-process on scripted inputs (dora's MockNode, for sonoflow).

Tests use it to check an operator without Zenoh; replay uses it to run operators lock-step on a
recording. Timer inputs get the same ticks a live node would generate, interleaved in stamp order.
"""

from __future__ import annotations

import heapq
import itertools
import threading
from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any

from pydantic import BaseModel

from sonoflow.host import OperatorHost, Output, SourceRunner
from sonoflow.messages import stamp_ns_of
from sonoflow.operator import Operator
from sonoflow.timers import tick


def timer_ticks(port: str, period_ns: int, until_ns: int | None) -> Iterator[tuple[int, int, str, Any]]:
    for index in itertools.count():
        stamp_ns = index * period_ns
        if until_ns is not None and stamp_ns > until_ns:
            return
        yield stamp_ns, 0, port, tick(index, period_ns)


def run_host(
    host: OperatorHost,
    messages: Iterable[tuple[str, Any]],
    *,
    timers: Mapping[str, int] | None = None,
    until_ns: int | None = None,
    max_ticks: int = 10_000_000,
) -> list[Output]:
    """Feed ``messages`` (port, msg) in the given order plus timer ticks; return all outputs.

    Ticks are merged with the data by stamp so a timer never races ahead of the recording, and
    end with the data's last stamp unless ``until_ns`` says otherwise. A timer-only operator runs
    until it finishes (bounded by ``until_ns`` or ``max_ticks``).
    """
    timers = dict(timers or {})
    host.setup()
    out: list[Output] = []
    recorded = [(stamp_ns_of(msg) or 0, 1, port, msg) for port, msg in messages]
    if until_ns is None and recorded:  # timers beside data tick over the data's span, as live
        until_ns = max(stamp for stamp, *_ in recorded)
    data = iter(recorded)
    ticks = [timer_ticks(port, period_ns, until_ns) for port, period_ns in timers.items()]
    fed_ticks = 0
    # heapq.merge keeps the data in its recorded order (ties keep input order), ticks by stamp.
    for _stamp, is_data, port, msg in heapq.merge(data, *ticks, key=lambda e: (e[0], e[1])):
        if host.finished:
            break
        if not is_data:
            fed_ticks += 1
            if fed_ticks > max_ticks:
                break
        out.extend(host.push(port, msg))
    for port in host.wired_inputs:
        out.extend(host.end_input(port))
    out.extend(host.stop())
    return out


def run_operator(
    cls: type[Operator],
    inputs: Sequence[tuple[str, Any]] | Mapping[str, Sequence[Any]] = (),
    *,
    config: BaseModel | Mapping[str, Any] | None = None,
    seed: int = 0,
    operator_id: str = "op",
    timers: Mapping[str, int] | None = None,
    until_ns: int | None = None,
) -> list[Output]:
    """Run ``cls`` on ``inputs`` (pairs in arrival order, or a list per port) and return its outputs."""
    if isinstance(inputs, Mapping):
        pairs: list[tuple[str, Any]] = [(port, msg) for port, msgs in inputs.items() for msg in msgs]
        ports = list(inputs)
    else:
        pairs = list(inputs)
        ports = sorted({port for port, _ in pairs}, key=list(cls.inputs).index)
    wired = [p for p in cls.inputs if p in set(ports) | set(timers or {})]
    host = OperatorHost(cls, operator_id=operator_id, config=config, seed=seed, wired_inputs=wired,
                        timer_inputs=list(timers or {}))
    return run_host(host, pairs, timers=timers, until_ns=until_ns)


def run_source(
    cls: type[Operator],
    *,
    config: BaseModel | Mapping[str, Any] | None = None,
    seed: int = 0,
    operator_id: str = "op",
    max_outputs: int | None = None,
    timeout_s: float = 10.0,
) -> list[Output]:
    """Run a source's device thread until it returns, has emitted ``max_outputs`` messages or
    ``timeout_s`` passed; return what it emitted. What ``run_source`` raised is raised here."""
    host = OperatorHost(cls, operator_id=operator_id, config=config, seed=seed, wired_inputs=[])
    host.setup()
    out: list[Output] = []
    lock = threading.Lock()
    done = threading.Event()

    def collect(outputs: list[Output]) -> None:
        with lock:
            out.extend(outputs)
            if max_outputs is not None and len(out) >= max_outputs:
                done.set()

    runner = SourceRunner(host, collect, on_end=done.set)
    runner.start()
    done.wait(timeout_s)
    runner.stop()
    if runner.error is not None:
        raise runner.error
    with lock:
        out.extend(host.stop())
        return list(out)
