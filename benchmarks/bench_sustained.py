"""Sustained load: 30 Hz 800x600 images plus 1 kHz samples through a 3-operator flow with the recorder
on, against raw zenoh-python into a plain ``mcap.writer.Writer``, in the same run.

What is measured:

* ``sonoflow``: ``sonoflow run benchmarks/flows/sustained.yaml --set source.duration_s=S --record F``
  (``flows/demo.yaml`` at the issue's rates: DemoSource publishes a fresh 800x600 mono8 frame at
  30 Hz and a sample at 1 kHz, ButterworthFilter filters the samples at 1 kHz, SummarySink reads
  frames and filtered samples; the recorder writes every key). This script joins the launcher's
  router as one more client, only to read the operators' status keys.
* ``raw`` (the baseline): a router process, one zenoh-python publisher process putting the same
  payloads (CDR of the same types and sizes, demo frames pre-encoded) at the same rates on three keys
  (image 30 Hz, signal 1 kHz, filtered 1 kHz), paced like ``sonoflow.node.Timers`` (ticks at
  index * period), and one subscriber process that queues samples to a writer thread writing them
  with plain ``mcap.writer.Writer`` (zstd, 256 KiB chunks like the recorder). Same zenoh configs
  (``sonoflow.transport``). It has no filter or sink process and does no per-message encoding or
  frame generation: the difference to ``sonoflow`` is the cost of the runtime *and* of the demo
  operators' work, which the last table measures in-process so the two can be told apart.

Tables, both runs side by side:

1. per key: messages published (operators' final status / the raw publisher's count), recorded,
   missed according to the recording's ``sonoflow.missed`` metadata, missed by counting sequence
   gaps in the recording ourselves (including a lost tail: published but never recorded);
2. nodes: in/out/missed/dropped from each operator's final status (``dropped`` = node input queue
   overflow), and the recorder's largest backlog;
3. recording: file size, messages, log-time span, msg/s and payload MB/s of log time, file MB/s;
4. CPU per process from /proc/PID/stat (utime+stime): % of one core over the steady window (source
   running / raw publisher publishing) and total CPU seconds including start-up and imports;
5. real time: ticks published vs duration x rate, the slope of recorded log time over stamp
   (1.0000 = the timers kept real time), how late messages reached the recorder relative to their
   schedule (lateness of each message minus the smallest, p50/p99/max) and their inter-arrival
   times (a 1 kHz key should show ~1 ms; bursts show as p50 ~0 with a large p99);
6. operator work in-process (no runtime): what the demo operators cost per message and at their
   rates, to subtract from table 4.

Read it as: runtime loss should be 0 everywhere; CPU % of sonoflow minus raw minus operator work is
the runtime's cost. The machine is shared: the load average of each run is in its header.

Run: ``python benchmarks/bench_sustained.py`` (20 s per run, about 60 s in all);
``--seconds 60`` for the issue's figure (about 2.5 min); ``--keep DIR`` keeps both recordings.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from procfs import cmdline, cpu_ns, cpu_pct, stop_group
from raw_zenoh import START_TIMEOUT_S, role_router, role_writer, spawn, stats_line, wait_matched, wait_text

from sonoflow.flow import load_flow
from sonoflow.launcher import runtime_file
from sonoflow.mcapio import MISSED_METADATA, read_recording
from sonoflow.messages import Sample, array_from_image, encode, header, image_from_array
from sonoflow.protocol import status_key
from sonoflow.transport import (
    ATTACHMENT,
    FLAG_END_OF_STREAM,
    encoding_for,
    free_loopback_endpoint,
    open_client,
    pack_attachment,
)

ROOT = Path(__file__).resolve().parents[1]
FLOW = ROOT / "benchmarks" / "flows" / "sustained.yaml"
RAW_NS = "bench_raw"
IMAGE_TYPE, SAMPLE_TYPE = "sensor_msgs/msg/Image", "sonoflow_msgs/msg/Sample"
RAW_STREAMS = {  # key -> (msgtype, period ns)
    f"{RAW_NS}/source/image": (IMAGE_TYPE, 1_000_000_000 // 30),
    f"{RAW_NS}/source/signal": (SAMPLE_TYPE, 1_000_000),
    f"{RAW_NS}/filter/filtered": (SAMPLE_TYPE, 1_000_000),
}
RATES_HZ = {"image": 30.0, "signal": 1000.0, "filtered": 1000.0}
SAMPLE_PERIOD_S = 0.2


# ------------------------------------------------------------------------------------------------
# Raw baseline roles (this file, started with a hidden --role).


def demo_payloads(count: int = 8) -> list[bytes]:
    """CDR of demo frames (same generator and size as DemoSource), so compression is comparable."""
    from operators.demo import demo_frame

    rng = np.random.default_rng(7)
    return [
        bytes(encode(image_from_array(demo_frame(i, width=800, height=600, rng=rng), stamp_ns=i, frame_id="c")))
        for i in range(count)
    ]


def _scheduled_ns(key: str, payload: bytes, sequence: int) -> int:
    """A record's publish time: its tick's schedule (sequence 1 is tick 0), from the publisher's start."""
    return max(0, sequence - 1) * RAW_STREAMS[key][1]


def role_publisher(endpoint: str, seconds: float) -> int:
    session = open_client(endpoint)
    frames = demo_payloads()
    sample = bytes(encode(Sample(header=header(0, "demo_sensor"), value=0.5)))
    pubs = {
        key: session.declare_publisher(key, encoding=encoding_for(t), congestion_control=zenoh.CongestionControl.DROP)
        for key, (t, _) in RAW_STREAMS.items()
    }
    if not wait_matched(pubs.values()):
        print("no subscriber matched", flush=True)
        return 1
    print("start", flush=True)
    periods = {key: period for key, (_, period) in RAW_STREAMS.items()}
    next_index = dict.fromkeys(RAW_STREAMS, 0)
    published = dict.fromkeys(RAW_STREAMS, 0)
    lateness_ns: list[int] = []
    end_ns = int(seconds * 1e9)
    t0 = time.monotonic_ns()
    while True:
        now = time.monotonic_ns() - t0
        due = sorted(
            (next_index[k] * periods[k], k)
            for k in RAW_STREAMS
            if next_index[k] * periods[k] <= now and next_index[k] * periods[k] < end_ns
        )
        for stamp, key in due:
            next_index[key] += 1
            payload = frames[published[key] % len(frames)] if "image" in key else sample
            published[key] += 1
            pubs[key].put(payload, attachment=pack_attachment(published[key]))
            lateness_ns.append(time.monotonic_ns() - t0 - stamp)
        if all(next_index[k] * periods[k] >= end_ns for k in RAW_STREAMS):
            break  # every tick stamped below the duration is out, as DemoSource stops
        nxt = min(next_index[k] * periods[k] for k in RAW_STREAMS)
        delay = (nxt - (time.monotonic_ns() - t0)) / 1e9
        if delay > 0:
            time.sleep(delay)
    wall_s = (time.monotonic_ns() - t0) / 1e9
    print("end", flush=True)
    for key, (msgtype, _) in RAW_STREAMS.items():
        session.put(
            key, b"", encoding=encoding_for(msgtype), congestion_control=zenoh.CongestionControl.BLOCK,
            attachment=pack_attachment(published[key], flags=FLAG_END_OF_STREAM),
        )
    late = np.asarray(lateness_ns, dtype=float) / 1e6
    print("stats " + json.dumps({
        "published": published, "wall_s": wall_s,
        "late_p50_ms": float(np.percentile(late, 50)), "late_p99_ms": float(np.percentile(late, 99)),
        "late_max_ms": float(late.max()),
    }), flush=True)
    time.sleep(0.5)
    session.close()
    return 0


# ------------------------------------------------------------------------------------------------
# Driver helpers.


@dataclass
class CpuTrack:
    """utime+stime samples of one process; the last one survives the process."""

    name: str
    pid: int
    samples: list[tuple[float, int]] = field(default_factory=list)

    def sample(self, now: float) -> None:
        value = cpu_ns(self.pid)
        if value is not None:
            self.samples.append((now, value))

    def window_pct(self, t_a: float, t_b: float) -> float:
        return cpu_pct(self.samples, t_a, t_b)

    @property
    def total_s(self) -> float:
        return self.samples[-1][1] / 1e9 if self.samples else float("nan")


@dataclass
class KeyFigures:
    key: str
    expected: int
    published: int | None
    recorded: int = 0
    missed_meta: int | None = None
    gaps: int = 0
    tail: int = 0
    lateness_ms: tuple[float, float, float] = (float("nan"),) * 3
    rate_ratio: float = float("nan")
    """Slope of a line fit of log time over stamp: 1.0000 = the timers kept real time."""
    gap_ms: tuple[float, float] = (float("nan"),) * 2
    """Inter-arrival time at the recorder, p50 and p99: bursts show as p50 ~0 and a large p99."""


@dataclass
class RunResult:
    name: str
    load: tuple[float, float, float]
    keys: list[KeyFigures]
    cpu: list[tuple[str, float, float]]  # process, steady % of a core, total CPU s
    file_bytes: int
    messages: int
    payload_bytes: int
    log_span_s: float
    steady_s: float
    nodes: list[dict[str, Any]] = field(default_factory=list)
    status_lines: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)


def analyse_recording(path: Path, published: dict[str, int], expected: dict[str, int]) -> tuple[
    list[KeyFigures], int, int, float
]:
    """Per key counts, sequence gaps (ours), metadata misses, lateness vs schedule; totals."""
    rec = read_recording(path)
    missed_meta = rec.metadata.get(MISSED_METADATA, {})
    seqs: dict[str, list[int]] = {}
    times: dict[str, list[tuple[int, int]]] = {}
    payload_bytes = 0
    first_log, last_log = None, 0
    for m in rec.messages():
        seqs.setdefault(m.key, []).append(m.sequence)
        times.setdefault(m.key, []).append((m.log_time_ns, m.publish_time_ns))
        payload_bytes += len(m.payload)
        first_log = m.log_time_ns if first_log is None else min(first_log, m.log_time_ns)
        last_log = max(last_log, m.log_time_ns)
    figures = []
    for key in sorted(set(published) | set(seqs)):
        got = seqs.get(key, [])
        fig = KeyFigures(key, expected.get(key, 0), published.get(key), recorded=len(got))
        if key in missed_meta:
            fig.missed_meta = int(missed_meta[key])
        if got:
            ordered = sorted(got)
            fig.gaps = (ordered[0] - 1) + sum(max(0, b - a - 1) for a, b in itertools.pairwise(ordered))
            if fig.published is not None:
                fig.tail = max(0, fig.published - ordered[-1])
        elif fig.published:
            fig.tail = fig.published
        pairs = times.get(key, [])
        if len(pairs) > 2:
            logs = np.asarray([p[0] for p in pairs], dtype=float)
            stamps = np.asarray([p[1] for p in pairs], dtype=float)
            late = (logs - logs[0]) - (stamps - stamps[0])
            late = (late - late.min()) / 1e6
            fig.lateness_ms = (float(np.percentile(late, 50)), float(np.percentile(late, 99)), float(late.max()))
            if stamps[-1] > stamps[0]:
                fig.rate_ratio = float(np.polyfit(stamps - stamps[0], logs - logs[0], 1)[0])
            gaps = np.diff(np.sort(logs)) / 1e6
            fig.gap_ms = (float(np.percentile(gaps, 50)), float(np.percentile(gaps, 99)))
        figures.append(fig)
    span = (last_log - first_log) / 1e9 if first_log is not None else 0.0
    return figures, rec.message_count, payload_bytes, span


# ------------------------------------------------------------------------------------------------
# The two runs.


def run_sonoflow(seconds: float, out: Path, logdir: Path) -> RunResult:
    load = os.getloadavg()
    flow = load_flow(FLOW, overrides=[f"source.duration_s={seconds}"])
    ns = flow.namespace
    log = logdir / "sonoflow-run.log"
    launcher = spawn([sys.executable, "-m", "sonoflow.cli", "run", str(FLOW), "--set",
                      f"source.duration_s={seconds}", "--record", str(out)], log, cwd=ROOT)
    tracks: dict[int, CpuTrack] = {launcher.pid: CpuTrack("launcher + router", launcher.pid)}
    statuses: dict[str, dict[str, Any]] = {}
    max_queue = 0
    lock = threading.Lock()
    t_running: float | None = None
    t_done: float | None = None
    session = None
    try:
        marker = runtime_file(ns)
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            with suppress(OSError, ValueError):
                info = json.loads(marker.read_text())
                if info.get("pid") == launcher.pid:
                    break
            if launcher.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"sonoflow run did not start:\n{log.read_text(errors='replace')}")
            time.sleep(0.02)
        session = open_client(str(info["endpoint"]))

        def on_status(sample: zenoh.Sample) -> None:
            nonlocal max_queue
            with suppress(ValueError):
                st = json.loads(sample.payload.to_bytes())
                with lock:
                    statuses[str(st.get("id"))] = st
                    max_queue = max(max_queue, int(st.get("queue", 0) or 0))

        sub = session.declare_subscriber(status_key(ns), on_status)
        me = str(launcher.pid)
        while launcher.poll() is None:
            now = time.monotonic()
            for entry in os.listdir("/proc"):
                if entry.isdigit() and int(entry) not in tracks:
                    argv = cmdline(int(entry))
                    if me in argv and str(FLOW) in argv:
                        if "sonoflow.recorder" in argv:
                            tracks[int(entry)] = CpuTrack("recorder", int(entry))
                        elif "sonoflow.node" in argv and "--operator" in argv:
                            tracks[int(entry)] = CpuTrack(argv[argv.index("--operator") + 1], int(entry))
            for track in tracks.values():
                track.sample(now)
            with lock:
                state = statuses.get("source", {}).get("state")
            if state == "running" and t_running is None:
                t_running = now
            if state in ("stopping", "done") and t_done is None and t_running is not None:
                t_done = now
            time.sleep(SAMPLE_PERIOD_S)
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        stop_group(launcher)
    published: dict[str, int] = {}
    for op in flow.operators.values():
        by_port = statuses.get(op.id, {}).get("out_by_port", {})
        for port, spec in op.outputs.items():
            published[spec.key] = int(by_port.get(port, 0))
    ticks = flow.operators["source"].inputs
    frame_ns, sample_ns = ticks["frame_tick"].period_ns or 1, ticks["sample_tick"].period_ns or 1
    expected = {  # DemoSource emits on every tick stamped below duration_s
        f"{ns}/source/image": int(np.ceil(seconds * 1e9 / frame_ns)),
        f"{ns}/source/signal": int(np.ceil(seconds * 1e9 / sample_ns)),
        f"{ns}/filter/filtered": int(np.ceil(seconds * 1e9 / sample_ns)),
        f"{ns}/sink/summary": 1,
    }
    keys, messages, payload, span = analyse_recording(out, published, expected)
    t_a, t_b = t_running or 0.0, t_done or time.monotonic()
    order = ["launcher + router", "source", "filter", "sink", "recorder"]
    ranked = sorted(tracks.values(), key=lambda t: order.index(t.name) if t.name in order else 99)
    cpu = [(t.name, t.window_pct(t_a, t_b), t.total_s) for t in ranked]
    lines = log.read_text(errors="replace").splitlines()
    final = [ln for ln in lines if ln.startswith("  ")][-(len(flow.operators) + 1):]
    nodes = [statuses[op] for op in [*flow.operators, "_recorder"] if op in statuses]
    return RunResult("sonoflow", load, keys, cpu, out.stat().st_size, messages, payload, span, t_b - t_a,
                     nodes=nodes, status_lines=final, extra={"recorder_max_queue": max_queue})


def run_raw(seconds: float, out: Path, logdir: Path) -> RunResult:
    load = os.getloadavg()
    me = [sys.executable, str(Path(__file__).resolve())]
    endpoint = free_loopback_endpoint()
    logs = {name: logdir / f"raw-{name}.log" for name in ("router", "writer", "publisher")}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    tracks: list[CpuTrack] = []
    t_start: float | None = None
    t_end: float | None = None
    try:
        procs["router"] = spawn([*me, "--role", "router", "--endpoint", endpoint], logs["router"], cwd=ROOT)
        wait_text(logs["router"], procs["router"], "ready")
        procs["writer"] = spawn([*me, "--role", "writer", "--endpoint", endpoint, "--out", str(out)], logs["writer"],
                                cwd=ROOT)
        wait_text(logs["writer"], procs["writer"], "ready")
        procs["publisher"] = spawn(
            [*me, "--role", "publisher", "--endpoint", endpoint, "--seconds", str(seconds)], logs["publisher"], cwd=ROOT
        )
        tracks = [CpuTrack(name, procs[name].pid) for name in ("router", "publisher", "writer")]
        while procs["writer"].poll() is None or procs["publisher"].poll() is None:
            now = time.monotonic()
            for track in tracks:
                track.sample(now)
            text = logs["publisher"].read_text(errors="replace")
            if t_start is None and "start" in text:
                t_start = now
            if t_end is None and "\nend" in text:
                t_end = now
            time.sleep(SAMPLE_PERIOD_S)
    finally:
        for proc in reversed(list(procs.values())):
            stop_group(proc)
    pub = stats_line(logs["publisher"])
    wrote = stats_line(logs["writer"])
    published = {k: int(v) for k, v in pub["published"].items()}
    expected = {key: int(np.ceil(seconds * 1e9 / period)) for key, (_, period) in RAW_STREAMS.items()}
    keys, messages, payload, span = analyse_recording(out, published, expected)
    t_a, t_b = t_start or 0.0, t_end or time.monotonic()
    cpu = [(t.name, t.window_pct(t_a, t_b), t.total_s) for t in tracks]
    return RunResult("raw", load, keys, cpu, out.stat().st_size, messages, payload, span, t_b - t_a,
                     extra={"writer_max_backlog": wrote["max_backlog"], "publisher": pub})


# ------------------------------------------------------------------------------------------------
# Operator work, in-process.


def _per_call_us(fn: Callable[[], object], repeats: int) -> float:
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats * 1e6


def operator_work() -> list[tuple[str, float, float]]:
    """(what, us per message, % of one core at its rate) for the demo operators' own work."""
    from operators.butterworth import StreamingSos, design_butterworth
    from operators.demo import demo_frame, tone_sample

    rng = np.random.default_rng(1)
    index = iter(range(10**9))
    frame_us = _per_call_us(
        lambda: encode(image_from_array(demo_frame(next(index), width=800, height=600, rng=rng), stamp_ns=1)), 60
    )
    sample_us = _per_call_us(
        lambda: encode(Sample(header=header(1, "s"), value=tone_sample(1, tone_hz=2.0, noise_std=0.3, rng=rng))), 2000
    )
    sos = StreamingSos(design_butterworth(cutoff_hz=5.0, sample_rate_hz=1000.0, order=4))
    filter_us = _per_call_us(lambda: encode(Sample(header=header(1, "s"), value=sos.step(0.3))), 2000)
    img = image_from_array(demo_frame(0, width=800, height=600, rng=rng), stamp_ns=1)
    sink_us = _per_call_us(lambda: float(array_from_image(img).mean()), 200)
    return [
        ("source: demo_frame + encode, per frame (30 Hz)", frame_us, frame_us * 30 / 1e4),
        ("source: tone sample + encode, per sample (1 kHz)", sample_us, sample_us * 1000 / 1e4),
        ("filter: StreamingSos.step + encode (1 kHz)", filter_us, filter_us * 1000 / 1e4),
        ("sink: frame mean (30 Hz)", sink_us, sink_us * 30 / 1e4),
    ]


# ------------------------------------------------------------------------------------------------
# Report.


def _n(v: int | None) -> str:
    return "-" if v is None else str(v)


def print_report(seconds: float, results: list[RunResult], work: list[tuple[str, float, float]]) -> None:
    print(f"sustained load: 30 Hz 800x600 mono8 images + 1 kHz samples, {seconds:g} s per run, recorder on; "
          f"{os.cpu_count()} cores (shared)")
    for r in results:
        print(f"  {r.name:<9} load average at start {r.load[0]:.2f} {r.load[1]:.2f} {r.load[2]:.2f}; "
              f"steady window {r.steady_s:.1f} s")
    print()
    print("1. messages per key")
    head = (f"{'run':<9} {'key':<34} {'expected':>8} {'published':>9} {'recorded':>8} {'missed':>7}"
            f" {'gaps':>5} {'tail':>5}")
    print(head)
    print(f"{'':<9} {'':<34} {'':>8} {'':>9} {'':>8} {'(meta)':>7} {'(ours)':>5} {'lost':>5}")
    print("-" * len(head))
    for r in results:
        for k in r.keys:
            print(f"{r.name:<9} {k.key:<34} {k.expected:>8} {_n(k.published):>9} {k.recorded:>8}"
                  f" {_n(k.missed_meta):>7} {k.gaps:>5} {k.tail:>5}")
    for r in results:
        lost = sum(max(0, k.expected - k.recorded) for k in r.keys)
        meta = sum(k.missed_meta or 0 for k in r.keys)
        gaps = sum(k.gaps + k.tail for k in r.keys)
        drops = sum(int(st.get("dropped", 0) or 0) for st in r.nodes)
        print(f"{r.name}: {lost} messages short of expected in the recording; the recording's missed metadata says"
              f" {meta}, its sequence gaps {gaps}" + (f", node input queues dropped {drops}" if r.nodes else ""))
    print()
    print("2. nodes (final status)")
    for r in results:
        if r.nodes:
            print(f"{'operator':<10} {'state':<8} {'in':>7} {'out':>7} {'missed':>7} {'dropped':>8}  in/out by port")
            for st in r.nodes:
                ports = {**st.get("in_by_port", {}), **{f"->{k}": v for k, v in st.get("out_by_port", {}).items()}}
                print(f"{st.get('id', '?'):<10} {st.get('state', '?'):<8} {st.get('in', 0):>7} {st.get('out', 0):>7}"
                      f" {st.get('missed', 0):>7} {st.get('dropped', '-'):>8}  {ports if ports else ''}")
            print(f"recorder's largest backlog (queue) seen in its status: {r.extra.get('recorder_max_queue')}")
            print("launcher's final status block:")
            for line in r.status_lines:
                print(f"  |{line}")
        elif "writer_max_backlog" in r.extra:
            print(f"raw writer's largest backlog: {r.extra['writer_max_backlog']} samples")
    print()
    print("3. recording")
    head = (f"{'run':<9} {'file MB':>8} {'messages':>9} {'log span s':>10} {'msg/s':>8} {'payload MB/s':>12}"
            f" {'file MB/s':>9}")
    print(head)
    print("-" * len(head))
    for r in results:
        span = r.log_span_s or float("nan")
        print(f"{r.name:<9} {r.file_bytes / 1e6:>8.1f} {r.messages:>9} {r.log_span_s:>10.2f} {r.messages / span:>8.0f}"
              f" {r.payload_bytes / 1e6 / span:>12.2f} {r.file_bytes / 1e6 / span:>9.2f}")
    print()
    print("4. CPU per process (utime+stime from /proc, 10 ms ticks)")
    head = f"{'run':<9} {'process':<18} {'steady % of a core':>18} {'total CPU s':>12}"
    print(head)
    print("-" * len(head))
    for r in results:
        steady_sum = sum(p for _, p, _ in r.cpu if p == p)
        total_sum = sum(t for _, _, t in r.cpu if t == t)
        for name, pct, total in r.cpu:
            print(f"{r.name:<9} {name:<18} {pct:>18.1f} {total:>12.2f}")
        print(f"{r.name:<9} {'all':<18} {steady_sum:>18.1f} {total_sum:>12.2f}")
    print()
    print("5. real time: wall/logical = slope of recorder log time over stamp (1.0000 = real time);")
    print("   late = arrival at the recorder vs its tick's schedule, minus the smallest; gap = inter-arrival")
    head = (f"{'run':<9} {'key':<34} {'published':>9} {'of':>6} {'wall/logical':>12} {'late p50':>9}"
            f" {'p99':>6} {'max ms':>7} {'gap p50':>8} {'p99 ms':>7}")
    print(head)
    print("-" * len(head))
    for r in results:
        for k in r.keys:
            if k.expected <= 1:
                continue
            p50, p99, mx = k.lateness_ms
            print(f"{r.name:<9} {k.key:<34} {_n(k.published):>9} {k.expected:>6} {k.rate_ratio:>12.4f}"
                  f" {p50:>9.2f} {p99:>6.2f} {mx:>7.2f} {k.gap_ms[0]:>8.2f} {k.gap_ms[1]:>7.2f}")
        pub = r.extra.get("publisher")
        if pub:
            print(f"{'':<9} raw publisher's own view: {pub['wall_s']:.3f} s of wall time for {seconds:g} s of ticks;"
                  f" put lateness p50 {pub['late_p50_ms']:.2f} p99 {pub['late_p99_ms']:.2f}"
                  f" max {pub['late_max_ms']:.2f} ms")
    print()
    print("6. demo operators' own work, in-process (no runtime)")
    print(f"{'work':<50} {'us/msg':>8} {'% of a core at rate':>20}")
    for what, us, pct in work:
        print(f"{what:<50} {us:>8.1f} {pct:>20.1f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each run (default 20; issue: 60)")
    parser.add_argument("--keep", metavar="DIR", help="keep both recordings and the logs in DIR")
    parser.add_argument("--only", choices=["sonoflow", "raw"], help="run only one side")
    parser.add_argument("--role", choices=["router", "publisher", "writer"], help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "router":
        return role_router(args.endpoint)
    if args.role == "publisher":
        return role_publisher(args.endpoint, args.seconds)
    if args.role == "writer":
        return role_writer(args.endpoint, args.out, RAW_NS, {k: t for k, (t, _) in RAW_STREAMS.items()},
                           "bench_sustained raw baseline", _scheduled_ns)

    assert ATTACHMENT.size == 16
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run the finally blocks: stop the children
    with tempfile.TemporaryDirectory(prefix="bench-sustained-") as tmp:
        where = Path(args.keep) if args.keep else Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        results = []
        if args.only != "raw":
            print("... sonoflow run", file=sys.stderr, flush=True)
            results.append(run_sonoflow(args.seconds, where / "sonoflow.mcap", where))
        if args.only != "sonoflow":
            print("... raw zenoh + mcap Writer", file=sys.stderr, flush=True)
            results.append(run_raw(args.seconds, where / "raw.mcap", where))
        work = operator_work()
    print_report(args.seconds, results, work)
    return 0


if __name__ == "__main__":
    sys.exit(main())
