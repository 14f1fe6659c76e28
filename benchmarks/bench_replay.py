"""Replay speed: ``sonoflow.replay.replay(..., through=["filter"])`` against its own parts, same run.

What is measured: a demo-like flow (``benchmarks/flows/sustained.yaml`` with 160x120 frames at 30 Hz,
1 kHz samples, the Butterworth filter at 1 kHz, the summary sink) is recorded once with
``sonoflow run ... --record`` (about 10 s; ``--recording FILE`` reuses one), then replayed through
the filter as fast as it goes. Baselines on the same file and the same values, each timed alone:

* ``read``: ``read_recording(path).messages()`` over every message (what replay iterates);
* ``read + decode``: the same, decoding the filter's input messages with ``sonoflow.messages.decode``;
* ``decode``: decoding the already read payloads only;
* ``StreamingSos.step``: the filter's pure core on the recorded values, nothing else;
* ``operator via host``: ``OperatorHost.push`` of the decoded messages into ButterworthFilter (stamp
  merge, output checks, Sample construction, the core) without reading or encoding;
* ``encode outputs``: ``bytes(encode(msg))`` of every output the filter produced, which replay does
  for each output;
* ``replay``: the whole thing (``compare=False``; a second, untimed ``compare=True`` replay checks the
  outputs are byte-identical to the recorded ones, and the live run's final status block is shown:
  an input a node dropped live (queue overflow) is replayed all the same, so its outputs differ).

How to read it: messages/s counts the filter's input messages (what ``replay`` reports as
``messages_in``); x real time is the recording's log span over the wall time. The parts' times are
shares of the replay's time; ``replay - parts`` is what replay spends on routing (the heap merge,
key lookups, lists of outputs). Best of ``--repeats`` runs (default 3; the machine is shared, its load
average is in the header).

Run: ``python benchmarks/bench_replay.py`` (about 25 s: 10 s of recording, start-up, replays);
``--seconds 30`` records longer, ``--recording FILE`` skips the recording, ``--through filter,sink``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sonoflow.flow import Flow, load_flow
from sonoflow.host import OperatorHost
from sonoflow.mcapio import read_recording
from sonoflow.messages import decode, encode
from sonoflow.replay import format_comparisons, replay

ROOT = Path(__file__).resolve().parents[1]
FLOW = ROOT / "benchmarks" / "flows" / "sustained.yaml"


def overrides(seconds: float, width: int, height: int) -> list[str]:
    return [f"source.duration_s={seconds}", f"source.width={width}", f"source.height={height}"]


def record(path: Path, sets: list[str]) -> tuple[float, list[str]]:
    """``sonoflow run`` the flow with the recorder on; returns its wall time and final status block."""
    argv = [sys.executable, "-m", "sonoflow.cli", "run", str(FLOW), "--record", str(path)]
    for item in sets:
        argv += ["--set", item]
    t0 = time.monotonic()
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, check=False)
    if done.returncode != 0 or not path.exists():
        raise RuntimeError(f"recording failed ({done.returncode}):\n{done.stdout}\n{done.stderr}")
    lines = [ln for ln in (done.stdout + done.stderr).splitlines() if ln.startswith("  ")]
    return time.monotonic() - t0, lines[-4:]


def best_of(repeats: int, fn: Callable[[], Any]) -> tuple[float, Any]:
    best, result = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def consumed(flow: Flow, through: list[str]) -> dict[str, tuple[str, str, str]]:
    """Recorded key -> (operator, port, msgtype) the replay feeds (keys produced inside are not)."""
    produced = {o.key for op in through for o in flow.operators[op].outputs.values()}
    out: dict[str, tuple[str, str, str]] = {}
    for op in through:
        for port, inp in flow.operators[op].inputs.items():
            if inp.key is not None and inp.key not in produced:
                out[inp.key] = (op, port, inp.msgtype)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the recording (default 10)")
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--recording", metavar="FILE", help="replay this recording of the flow instead of making one")
    parser.add_argument("--through", default="filter", help="operators to replay through (default filter)")
    parser.add_argument("--repeats", type=int, default=3, help="best of N for every timing (default 3)")
    parser.add_argument("--keep", metavar="FILE", help="copy the recording made here to FILE")
    args = parser.parse_args(argv)
    through = [t for t in args.through.split(",") if t]
    sets = overrides(args.seconds, args.width, args.height)
    flow = load_flow(FLOW, overrides=sets)
    load_start = os.getloadavg()

    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        path = Path(args.recording) if args.recording else Path(tmp) / "demo-like.mcap"
        record_s, live_status = (None, []) if args.recording else record(path, sets)
        if args.keep:
            shutil.copyfile(path, args.keep)
        rec = read_recording(path)
        feeds = consumed(flow, through)
        n_all = rec.message_count
        load_replay = os.getloadavg()

        # replay itself
        t_replay, result = best_of(args.repeats, lambda: replay(path, flow, through))
        check = replay(path, flow, through, compare=True)

        # baselines
        def read_all() -> int:
            return sum(1 for _ in read_recording(path).messages())

        def read_decode() -> int:
            n = 0
            for m in read_recording(path).messages():
                feed = feeds.get(m.key)
                if feed is not None:
                    decode(m.payload, feed[2])
                    n += 1
            return n

        t_read, _ = best_of(args.repeats, read_all)
        t_read_decode, n_in = best_of(args.repeats, read_decode)
        inputs = [(feeds[m.key], m.payload) for m in read_recording(path).messages() if m.key in feeds]
        t_decode, decoded = best_of(args.repeats, lambda: [(f, decode(p, f[2])) for f, p in inputs])

        values = [float(msg.value) for _, msg in decoded if hasattr(msg, "value")]
        filter_spec = flow.operators["filter"]

        def pure_core() -> float:
            from operators.butterworth import StreamingSos, design_butterworth

            cfg: Any = filter_spec.config
            sos = StreamingSos(design_butterworth(cutoff_hz=cfg.cutoff_hz, sample_rate_hz=cfg.sample_rate_hz,
                                                  order=cfg.order, btype=cfg.btype))
            acc = 0.0
            for v in values:
                acc += sos.step(v)
            return acc

        t_core, _ = best_of(args.repeats, pure_core)

        def via_host() -> list[Any]:
            hosts = {  # the replayed operators have data inputs only, so no timer_inputs here
                op: OperatorHost(flow.operators[op].cls, operator_id=op, config=flow.operators[op].config,
                                 seed=flow.seed, wired_inputs=list(flow.operators[op].inputs))
                for op in through
            }
            outs: list[Any] = []
            for host in hosts.values():
                host.setup()
            for (op, port, _), msg in decoded:
                outs.extend(hosts[op].push(port, msg))
            return outs

        t_host, outputs = best_of(args.repeats, via_host)
        t_encode, _ = best_of(args.repeats, lambda: [bytes(encode(msg)) for _, msg in outputs])
        load_end = os.getloadavg()

    span_s = result.duration_ns / 1e9
    n_out = sum(len(v) for v in result.outputs.values())
    print(f"replay through {','.join(through)}: {flow.name} recorded {args.seconds:g} s ({args.width}x{args.height} "
          f"frames at 30 Hz, 1 kHz samples), {n_all} messages in the file, {result.messages_in} fed to the replay, "
          f"{n_out} outputs; best of {args.repeats}")
    rec_note = f"recording took {record_s:.1f} s of wall time; " if record_s is not None else ""
    print(f"{rec_note}log span {span_s:.3f} s; load average {load_start[0]:.2f} at start, "
          f"{load_replay[0]:.2f} before the replays, {load_end[0]:.2f} at the end; {os.cpu_count()} cores (shared)")
    print(f"outputs byte-identical to the recorded ones (replay compare=True): {'yes' if check.identical else 'NO'}")
    if not check.identical:
        print("\n".join("  " + ln for ln in format_comparisons(check).splitlines()))
    if live_status:
        print("live run's final status (sonoflow run):")
        print("\n".join(f"  |{ln}" for ln in live_status))
        if any("dropped" in ln for ln in live_status):
            print("  a node's dropped inputs (queue overflow) were never seen live but are replayed, so that")
            print("  node's outputs cannot match the recording from its first drop on")
    print()
    head = f"{'what':<46} {'wall s':>8} {'msgs':>7} {'msg/s':>10} {'x real time':>11} {'% of replay':>11}"
    print(head)
    print("-" * len(head))

    def row(what: str, wall: float, msgs: int, share: bool = True) -> None:
        rate = msgs / wall if wall > 0 else float("inf")
        rt = span_s / wall if wall > 0 else float("inf")
        pct = f"{wall / t_replay * 100:>10.0f}%" if share else f"{'':>11}"
        print(f"{what:<46} {wall:>8.3f} {msgs:>7} {rate:>10.0f} {rt:>11.0f} {pct}")

    row(f"replay(through={through})", t_replay, result.messages_in)
    row("read_recording().messages(), every key", t_read, n_all)
    row("read + decode the replayed inputs", t_read_decode, n_in)
    row("  decode alone", t_decode, len(inputs))
    row("operator via OperatorHost.push (no I/O)", t_host, len(decoded))
    row("  StreamingSos.step alone (pure core)", t_core, len(values))
    row("encode outputs, bytes(encode(msg))", t_encode, len(outputs))
    parts = t_read_decode + t_host + t_encode
    row("sum: read + decode + host + encode", parts, result.messages_in)
    row("replay - that sum (routing, merge, bookkeeping)", max(0.0, t_replay - parts), result.messages_in)
    return 0


if __name__ == "__main__":
    sys.exit(main())
