"""Replay a recording through chosen operators, lock-step and as fast as they go.

The recorded inputs go through the same OperatorHost a live node uses, in recorded order; the stamp
merge then gives each operator exactly the sequence it saw live, so its outputs can be compared
byte for byte with the recorded ones.
"""

from __future__ import annotations

import difflib
import heapq
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sonoflow.errors import SonoflowError
from sonoflow.flow import Flow, load_flow, parse_flow
from sonoflow.harness import timer_ticks
from sonoflow.host import OperatorHost, Output, host_for
from sonoflow.mcapio import (
    ENDED_METADATA,
    FLOW_METADATA,
    MISSED_METADATA,
    REPLAY_METADATA,
    RecordedMessage,
    Recording,
    RecordingWriter,
    read_recording,
)
from sonoflow.messages import decode, encode, has_header, msgdef, stamp_ns_of


@dataclass(frozen=True)
class KeyComparison:
    key: str
    recorded: int
    replayed: int
    first_difference: int | None
    """Index of the first message that differs (or where one stream ends); None if identical."""

    @property
    def identical(self) -> bool:
        return self.first_difference is None


@dataclass
class ReplayResult:
    recording: Recording
    through: list[str]
    messages_in: int = 0
    outputs: dict[str, list[bytes]] = field(default_factory=dict)
    comparisons: list[KeyComparison] = field(default_factory=list)
    duration_ns: int = 0
    """Span of recorded time the replay covered (for the real-time multiple)."""

    @property
    def identical(self) -> bool:
        return all(c.identical for c in self.comparisons)


@dataclass
class _Route:
    host: OperatorHost
    output_keys: dict[str, str]


def flow_of_recording(
    recording_path: str | Path,
    *,
    flow_path: str | Path | None = None,
    seed: int | None = None,
    overrides: Sequence[str] | None = None,
) -> Flow:
    """The flow a recording was made with: its YAML, seed and ``--set`` overrides from the metadata;
    ``flow_path``, ``seed`` and ``overrides`` replace what they name."""
    import json

    meta = read_recording(recording_path).metadata.get(FLOW_METADATA, {})
    if overrides is None:
        try:
            overrides = [str(o) for o in json.loads(meta.get("overrides", "[]"))]
        except ValueError:
            overrides = []
    if seed is None and meta.get("seed", "").isdigit():
        seed = int(meta["seed"])
    clock = meta.get("clock") if meta.get("clock") in ("sim", "wall") else None
    if flow_path is not None:
        return load_flow(flow_path, seed=seed, overrides=overrides, clock=clock)  # type: ignore[arg-type]
    if not meta.get("yaml"):
        raise SonoflowError(f"{recording_path}: the recording carries no flow; give --flow")
    return parse_flow(meta["yaml"], source=f"{recording_path} (recorded flow)", seed=seed, overrides=overrides,
                      clock=clock)  # type: ignore[arg-type]


def _check_through(flow: Flow, through: Sequence[str]) -> None:
    for op in through:
        if op not in flow.operators:
            close = difflib.get_close_matches(op, list(flow.operators), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise SonoflowError(f"--through: flow {flow.name!r} has no operator {op!r}{hint}")
        if flow.operators[op].reads_device:
            raise SonoflowError(
                f"--through: operator {op!r} ({flow.operators[op].use}) is a source that reads a device; "
                "its recorded outputs are replayed, so replay through the operators downstream of it"
            )


def replay(
    recording_path: str | Path,
    flow: Flow,
    through: Sequence[str],
    *,
    out_path: str | Path | None = None,
    compare: bool = False,
) -> ReplayResult:
    _check_through(flow, through)
    rec = read_recording(recording_path)
    result = ReplayResult(recording=rec, through=list(through))
    routes = {
        op: _Route(
            host=host_for(flow.operators[op], seed=flow.seed),
            output_keys={p: o.key for p, o in flow.operators[op].outputs.items()},
        )
        for op in through
    }
    produced = {key for r in routes.values() for key in r.output_keys.values()}
    consumers: dict[str, list[tuple[str, str, str]]] = {}  # key -> [(op, port, msgtype)]
    timers: list[Iterator[tuple[int, int, str, Any]]] = []
    timer_owner: dict[str, str] = {}
    until_ns: int | None = None
    for op in through:
        for port, inp in flow.operators[op].inputs.items():
            if inp.kind == "timer" and inp.period_ns:
                if until_ns is None:  # ticks cover the recorded span of stamps, as they did live
                    stamped = [k for k, t in rec.channels.items() if has_header(t)]
                    until_ns = max((m.publish_time_ns for m in rec.messages(keys=stamped)), default=0)
                tag = f"{op}\x00{port}"
                timer_owner[tag] = op
                timers.append(timer_ticks(tag, inp.period_ns, until_ns))
            elif inp.key is not None:
                if inp.key not in produced and inp.key not in rec.channels:
                    raise SonoflowError(
                        f"{rec.path}: has no key {inp.key!r}, needed by input {port!r} of operator {op!r}"
                    )
                consumers.setdefault(inp.key, []).append((op, port, inp.msgtype))
    writer = RecordingWriter(out_path) if out_path else None
    if writer:
        for name, data in rec.metadata.items():
            if name != MISSED_METADATA:
                writer.add_metadata(name, data)
        writer.add_metadata(REPLAY_METADATA, {"source": str(rec.path), "through": ",".join(through)})
    for r in routes.values():
        r.host.setup()
    sequence: dict[str, int] = {}
    first_ns: int | None = None
    last_ns = 0

    finished: set[str] = set()

    def route(op: str, outputs: list[Output], log_time_ns: int) -> None:
        pending = [(op, outputs)]
        while pending:
            src, outs = pending.pop(0)
            for port, msg in outs:
                key = routes[src].output_keys[port]
                payload = bytes(encode(msg))
                result.outputs.setdefault(key, []).append(payload)
                if writer:
                    msgtype = flow.operators[src].outputs[port].msgtype
                    writer.add_channel(key, msgtype, msgdef(msgtype))
                    sequence[key] = sequence.get(key, 0) + 1
                    stamp = stamp_ns_of(msg)
                    writer.write(key, payload, log_time_ns=log_time_ns,
                                 publish_time_ns=stamp if stamp is not None else log_time_ns,
                                 sequence=sequence[key])
                for dst, dst_port, _ in consumers.get(key, []):
                    if dst in routes:
                        pending.append((dst, routes[dst].host.push(dst_port, msg)))
            if routes[src].host.finished and src not in finished:
                finished.add(src)  # its streams end here, as they did live: on_stop first, then the ends
                route(src, routes[src].host.stop(), log_time_ns)
                for key in routes[src].output_keys.values():
                    for dst, dst_port, _ in consumers.get(key, []):
                        if dst in routes:
                            route(dst, routes[dst].host.end_input(dst_port), log_time_ns)

    def recorded() -> Iterator[tuple[int, int, str, Any]]:
        stamp_ns = 0  # a headerless message's publish_time is its log time: keep it where it was
        for m in rec.messages():
            if has_header(m.msgtype):
                stamp_ns = m.publish_time_ns
            yield stamp_ns, 1, "", m

    ended_after = {k: int(v) for k, v in rec.metadata.get(ENDED_METADATA, {}).items() if v.isdigit()}
    fed: dict[str, int] = {}
    events = heapq.merge(recorded(), *timers, key=lambda e: (e[0], e[1])) if timers else recorded()
    for _stamp, is_data, tag, item in events:
        if not is_data:
            op = timer_owner[tag]
            if not routes[op].host.finished:
                route(op, routes[op].host.push(tag.split("\x00", 1)[1], item), last_ns)
            continue
        m: RecordedMessage = item
        first_ns = m.log_time_ns if first_ns is None else first_ns
        last_ns = m.log_time_ns
        if m.key in produced:
            continue  # regenerated by the replay
        if writer:
            writer.add_channel(m.key, m.msgtype, rec.msgdefs.get(m.msgtype, ""))
            writer.write(m.key, m.payload, log_time_ns=m.log_time_ns,
                         publish_time_ns=m.publish_time_ns, sequence=m.sequence)
        for op, port, msgtype in consumers.get(m.key, []):
            result.messages_in += 1
            route(op, routes[op].host.push(port, decode(m.payload, msgtype)), m.log_time_ns)
        fed[m.key] = fed.get(m.key, 0) + 1
        if fed[m.key] == ended_after.get(m.key):  # the stream ended here live: end it here too
            for op, port, _ in consumers.get(m.key, []):
                route(op, routes[op].host.end_input(port), m.log_time_ns)
        if timers and all(r.host.finished for r in routes.values()):
            break
    for op in flow.topological_order():
        if op in routes:
            host = routes[op].host
            for port in host.wired_inputs:
                route(op, host.end_input(port), last_ns)
            route(op, host.stop(), last_ns)
    if writer:
        missed = rec.metadata.get(MISSED_METADATA, {})
        writer.close(missed_per_key={k: int(v) for k, v in missed.items() if k not in produced})
    result.duration_ns = last_ns - (first_ns or last_ns)
    if compare:
        for key in sorted(produced):
            live = [m.payload for m in rec.messages(keys=[key])]
            again = result.outputs.get(key, [])
            diff = next((i for i, (a, b) in enumerate(zip(live, again, strict=False)) if a != b), None)
            if diff is None and len(live) != len(again):
                diff = min(len(live), len(again))
            result.comparisons.append(KeyComparison(key, len(live), len(again), diff))
    return result


def format_comparisons(result: ReplayResult) -> str:
    lines = [f"{'key':<40} {'recorded':>9} {'replayed':>9}  result"]
    for c in result.comparisons:
        verdict = "identical" if c.identical else f"DIFFERENT from message {c.first_difference}"
        lines.append(f"{c.key:<40} {c.recorded:>9} {c.replayed:>9}  {verdict}")
    return "\n".join(lines)
