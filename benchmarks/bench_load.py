"""Load and a stalled recorder: sonoflow (sonoflow/faults/load.py) against raw zenoh-python, same run.

What is measured, both sides with the same probe (a Zenoh client outside the flow, callbacks on
Zenoh's thread, arrival wall ns minus header stamp):

* ``sonoflow``: ``sonoflow run`` of ``load.flow_text`` in ``clock: wall``: ``rig`` publishes a
  WrenchStamped at 1 kHz and a ProbeCommand at 100 Hz, ``camera`` an 800x600 mono8 Image at 30 Hz,
  ``classifier`` takes 100 ms per frame with ``queue_size: 1`` (latest only), the recorder writes
  every key. With ``--stall`` (default) the recorder is SIGSTOPped for 3 s once the load has run
  ``load.stall_at_s(seconds)`` (the second half; memory is judged on the load before it).
* ``raw`` (the baseline): a zenoh router, two publisher processes (``rig``: wrench + command,
  ``camera``: image) putting pre-encoded CDR of the same types and sizes, stamp patched in, paced on
  the same wall-clock period boundaries, congestion control DROP; a slow consumer taking frames from
  a ``RingChannel(1)`` and sleeping 100 ms each; a recorder stand-in (callback -> queue -> writer
  thread -> plain ``mcap.writer.Writer``), stopped at the same moment for as long. Same Zenoh
  configs (``sonoflow.transport``). The difference is the runtime's cost: its per-message encoding,
  status, stamp merge, shared-memory pool and Python loops.

Tables: per key (published, received by the probe, missed by it, recorded, missed by the recorder,
latency after the first 2 s outside the stall p50/p99/max, p99 during the stall and the second after,
p99 over the whole run); the classifier (received, dropped by its queue, missed in transport, frames
handled, handled right after their predecessor, label age in frame periods); RSS of every process
(mean of the first and the last third of the load before the stall, and max). The machine is shared:
the load average of each run is in the header.

Run: ``python benchmarks/bench_load.py`` (60 s per side, about 3 min in all); ``--seconds 10`` for a
quick look; ``--no-stall`` for the load alone; ``--only sonoflow|raw``; ``--keep DIR``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh
from procfs import cpu_model, stop_group
from raw_zenoh import START_TIMEOUT_S, role_router, role_writer, spawn, stats_line, wait_matched, wait_text

from sonoflow.faults import load
from sonoflow.messages import Point as PointMsg
from sonoflow.messages import (
    Pose,
    ProbeCommand,
    Quaternion,
    Vector3,
    Wrench,
    WrenchStamped,
    encode,
    header,
    image_from_array,
)
from sonoflow.transport import (
    FLAG_END_OF_STREAM,
    encoding_for,
    free_loopback_endpoint,
    open_client,
    pack_attachment,
    raw_attachment,
    unpack_attachment,
)

RAW_NS = "bench_load_raw"
WRENCH, COMMAND, IMAGE = "geometry_msgs/msg/WrenchStamped", "sonoflow_msgs/msg/ProbeCommand", "sensor_msgs/msg/Image"
LABEL = "sonoflow_msgs/msg/VertebraLabel"
STREAMS = {  # role -> key -> (msgtype, period ns)
    "rig": {f"{RAW_NS}/rig/wrench": (WRENCH, 1_000_000), f"{RAW_NS}/rig/command": (COMMAND, 10_000_000)},
    "camera": {f"{RAW_NS}/camera/image": (IMAGE, load.FRAME_PERIOD_NS)},
}
KEYS = {k: t for streams in STREAMS.values() for k, (t, _) in streams.items()}
_STAMP = struct.Struct("<iI")


# ------------------------------------------------------------------------------------------------
# Raw roles (this file with a hidden --role).


def _templates(role: str) -> dict[str, list[bytearray]]:
    """CDR payloads per key to patch stamps into (8 noise frames for the camera, like LoadCamera)."""
    if role == "camera":
        rng = np.random.default_rng(7)
        frames = [bytearray(encode(image_from_array(rng.integers(0, 256, size=(600, 800), dtype=np.uint8),
                                                    stamp_ns=0, frame_id="load_camera"))) for _ in range(8)]
        return {f"{RAW_NS}/camera/image": frames}
    wrench = WrenchStamped(header=header(0, "probe"), wrench=Wrench(force=Vector3(x=0.0, y=0.0, z=5.0),
                                                                    torque=Vector3(x=0.0, y=0.0, z=0.0)))
    target = Pose(position=PointMsg(x=0.0, y=0.0, z=0.1), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
    command = ProbeCommand(header=header(0, "patient"), target=target, force_n=5.0)
    return {f"{RAW_NS}/rig/wrench": [bytearray(encode(wrench))], f"{RAW_NS}/rig/command": [bytearray(encode(command))]}


def role_source(endpoint: str, role: str, seconds: float) -> int:
    """Publish the role's keys on wall-clock period boundaries (as sonoflow.timers does) for ``seconds``."""
    session = open_client(endpoint)
    streams = STREAMS[role]
    templates = _templates(role)
    drop = zenoh.CongestionControl.DROP
    pubs = {key: session.declare_publisher(key, encoding=encoding_for(t), congestion_control=drop)
            for key, (t, _) in streams.items()}
    if not wait_matched(pubs.values()):
        print("no subscriber matched", flush=True)
        return 1
    time.sleep(0.5)  # every subscriber (probe, recorder, consumer) declared: matching says one is
    now_ns = time.time_ns()
    next_index = {key: -(-now_ns // period) for key, (_, period) in streams.items()}
    end_ns = now_ns + int(seconds * 1e9)
    sent = dict.fromkeys(streams, 0)
    print("start", flush=True)
    while True:
        now_ns = time.time_ns()
        for key, (_, period) in streams.items():
            while next_index[key] * period <= now_ns and next_index[key] * period < end_ns:
                stamp = next_index[key] * period
                payload = templates[key][next_index[key] % len(templates[key])]
                _STAMP.pack_into(payload, 4, stamp // 1_000_000_000, stamp % 1_000_000_000)
                sent[key] += 1
                pubs[key].put(payload, attachment=pack_attachment(sent[key]))
                next_index[key] += 1
        if all(next_index[k] * p >= end_ns for k, (_, p) in streams.items()):
            break
        nxt = min(next_index[k] * p for k, (_, p) in streams.items())
        delay = (nxt - time.time_ns()) / 1e9
        if delay > 0:
            time.sleep(delay)
    for key, (msgtype, _) in streams.items():
        session.put(key, b"", encoding=encoding_for(msgtype), congestion_control=zenoh.CongestionControl.BLOCK,
                    attachment=pack_attachment(sent[key], flags=FLAG_END_OF_STREAM))
    print("stats " + json.dumps({"published": sent}), flush=True)
    time.sleep(0.5)
    session.close()
    return 0


def _stamp_ns(key: str, payload: bytes, sequence: int) -> int:
    """The header stamp patched into a payload: the record's publish time, as the recorder's."""
    stamp_sec, stamp_nsec = _STAMP.unpack_from(payload, 4)
    return int(stamp_sec) * 1_000_000_000 + int(stamp_nsec)


def role_consumer(endpoint: str, work_ms: float) -> int:
    """The slow classifier's raw twin: the latest frame from a RingChannel(1), ``work_ms`` each."""
    session = open_client(endpoint)
    key = f"{RAW_NS}/camera/image"
    sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))
    print("ready", flush=True)
    handled, back_to_back, previous = 0, 0, None
    while True:
        sample = sub.recv()
        att = unpack_attachment(raw_attachment(sample))
        if att is not None and att.end_of_stream:
            break
        seq = att.sequence if att else 0
        back_to_back += previous is not None and seq == previous + 1
        previous = seq
        handled += 1
        time.sleep(work_ms / 1000)
    print("stats " + json.dumps({"handled": handled, "back_to_back": back_to_back}), flush=True)
    session.close()
    return 0


# ------------------------------------------------------------------------------------------------
# The raw run, measured as load.run_load measures sonoflow.


def run_raw(seconds: float, stall_at_s: float | None, where: Path, work_ms: float = 100.0) -> load.LoadRun:
    load_average = os.getloadavg()
    me = [sys.executable, str(Path(__file__).resolve())]
    endpoint = free_loopback_endpoint()
    logs = {n: where / f"raw-{n}.log" for n in ("router", "recorder", "consumer", "rig", "camera")}
    for log in logs.values():
        log.unlink(missing_ok=True)
    procs: dict[str, subprocess.Popen[bytes]] = {}
    tracks = {}
    session = None
    probe = None
    stall: tuple[float, float] | None = None
    stopped = False
    t_start: float | None = None
    try:
        procs["router"] = spawn([*me, "--role", "router", "--endpoint", endpoint], logs["router"])
        wait_text(logs["router"], procs["router"], "ready")
        session = open_client(endpoint)
        probe = load.Probe(session, RAW_NS, KEYS)
        procs["recorder"] = spawn([*me, "--role", "recorder", "--endpoint", endpoint,
                                    "--out", str(where / "raw.mcap")], logs["recorder"])
        procs["consumer"] = spawn([*me, "--role", "consumer", "--endpoint", endpoint,
                                    "--work-ms", str(work_ms)], logs["consumer"])
        for name in ("recorder", "consumer"):
            wait_text(logs[name], procs[name], "ready")
        for role in ("rig", "camera"):
            procs[role] = spawn([*me, "--role", "source", "--source", role, "--endpoint", endpoint,
                                  "--seconds", str(seconds)], logs[role])
        tracks = {name: load.ProcessTrack(name, p.pid) for name, p in procs.items()}
        while any(procs[n].poll() is None for n in ("rig", "camera", "consumer", "recorder")):
            now = time.monotonic()
            if t_start is None and "start" in logs["rig"].read_text(errors="replace"):
                t_start = now
            for name, track in tracks.items():
                if name == "recorder" and stopped:
                    continue
                track.sample(now)
            if stall_at_s is not None and t_start is not None and stall is None and now - t_start >= stall_at_s:
                os.kill(procs["recorder"].pid, signal.SIGSTOP)
                stopped, stall = True, (time.time(), float("nan"))
            if stopped and stall is not None and time.time() - stall[0] >= load.STALL_S:
                os.kill(procs["recorder"].pid, signal.SIGCONT)
                stopped, stall = False, (stall[0], time.time())
            if now - (t_start or now) > seconds + START_TIMEOUT_S:
                raise RuntimeError("the raw run did not end")
            time.sleep(0.1)
        time.sleep(0.3)
    finally:
        if stopped:
            os.kill(procs["recorder"].pid, signal.SIGCONT)
        if probe is not None:
            probe.close()
        if session is not None:
            session.close()
        for proc in reversed(list(procs.values())):
            stop_group(proc)
    assert probe is not None
    published = {**stats_line(logs["rig"])["published"], **stats_line(logs["camera"])["published"]}
    recorded = stats_line(logs["recorder"])
    consumer = stats_line(logs["consumer"])
    t_a = t_start or 0.0
    t_b = t_a + (stall_at_s if stall_at_s is not None else seconds)
    keys = []
    for key, trace in probe.traces.items():
        pub = int(published[key])
        fig = load.key_latency(key, pub, trace, stall)
        fig.recorded = int(recorded["written"][key])
        fig.recorder_missed_meta = int(recorded["missed"].get(key, 0))
        fig.recorder_gaps = fig.recorder_missed_meta
        keys.append(fig)
    processes = []
    cpu = {}
    for name, track in tracks.items():
        first, last = load.thirds_mb(track.rss, t_a, t_b)
        processes.append((f"{name} ({track.pid})", first, last, max((r for _, r in track.rss), default=0) / 1e6))
        cpu[f"{name} ({track.pid})"] = track.cpu_pct(t_a, t_b)
    image = int(published[f"{RAW_NS}/camera/image"])
    classifier = {"in_by_port": {"image": consumer["handled"]},
                  "dropped_by_key": {f"{RAW_NS}/camera/image": image - consumer["handled"]},
                  "missed": 0, "fields": {"handled": consumer["handled"], "back_to_back": consumer["back_to_back"]}}
    return load.LoadRun(seconds=seconds, stall_s=load.STALL_S if stall else 0.0, load_average=load_average,
                        keys=keys, processes=processes, cpu_pct=cpu, classifier=classifier,
                        label_lag_frames=(float("nan"),) * 3, label_lag_thirds=(float("nan"),) * 2,
                        recorder_queue_max=0, stall_window_s=stall, exit_code=0, statuses={})


# ------------------------------------------------------------------------------------------------
# Report.


def _f(v: float) -> str:
    return "-" if v != v else f"{v:.2f}"


def print_report(results: list[tuple[str, load.LoadRun]]) -> None:
    print(f"load: 1 kHz WrenchStamped + 100 Hz ProbeCommand + 30 Hz 800x600 mono8 Image, a 10 Hz latest-only"
          f" consumer, recorder on; CPU: {cpu_model()} (shared)")
    for name, r in results:
        stall = "no stall" if r.stall_window_s is None else f"recorder SIGSTOPped {r.stall_s:g} s"
        print(f"  {name:<9} {r.seconds:g} s, {stall}; load average at start {r.load_average[0]:.2f}"
              f" {r.load_average[1]:.2f} {r.load_average[2]:.2f}")
    print()
    print("1. per key: latency = header stamp -> arrival at a probe outside the flow (ms); 'steady' = after the"
          f" first {load.WARMUP_S:g} s, outside the stall")
    head = (f"{'run':<9} {'key':<18} {'published':>9} {'received':>8} {'missed':>6} {'recorded':>8} {'rec miss':>8}"
            f" {'p50':>6} {'p99':>7} {'max':>7} {'p99 stall':>9} {'p99 all':>8} {'max all':>8}")
    print(head)
    print("-" * len(head))
    for name, r in results:
        for k in r.keys:
            short = "/".join(k.key.split("/")[1:])
            print(f"{name:<9} {short:<18} {k.published:>9} {k.probe_received:>8} {k.probe_missed:>6} {k.recorded:>8}"
                  f" {k.recorder_missed_meta!s:>8} {_f(k.steady_latency_ms[0]):>6} {_f(k.steady_latency_ms[1]):>7}"
                  f" {_f(k.steady_latency_ms[2]):>7} {_f(k.stall_latency_ms[1]):>9} {_f(k.latency_ms[1]):>8}"
                  f" {_f(k.latency_ms[2]):>8}")
    print()
    print("2. the slow consumer (frames)")
    for name, r in results:
        c = r.classifier
        fields = c.get("fields", {})
        print(f"{name:<9} received {c.get('in_by_port', {}).get('image')}, dropped by its queue"
              f" {sum(c.get('dropped_by_key', {}).values())}, missed in transport {c.get('missed')}, handled right"
              f" after the one before {fields.get('back_to_back')}; label age on arrival p50/p99/max"
              f" {' / '.join(_f(v) for v in r.label_lag_frames)} frames")
    print()
    print("3. per process: RSS (MB) mean of the first and the last third of the load before the stall, max;")
    print("   CPU % of one core over the same window (utime+stime, 10 ms ticks)")
    head = f"{'run':<9} {'process':<28} {'first':>8} {'last':>8} {'max':>8} {'growth':>7} {'CPU %':>6}"
    print(head)
    print("-" * len(head))
    for name, r in results:
        for proc, first, last, peak in r.processes:
            print(f"{name:<9} {proc:<28} {_f(first):>8} {_f(last):>8} {_f(peak):>8} {_f(last - first):>7}"
                  f" {_f(r.cpu_pct.get(proc, float('nan'))):>6}")
        print(f"{name:<9} {'all':<28} {'':>8} {'':>8} {'':>8} {'':>7}"
              f" {_f(sum(v for v in r.cpu_pct.values() if v == v)):>6}")
    work = rig_work_us()
    print(f"\n4. the rig's own work in-process (operator + stamp merge + encode, no transport): {work:.0f} us per"
          f" 1 kHz tick = {work / 10:.1f} % of a core")
    for name, r in results:
        if r.statuses:
            problems = load.accounting_problems(r) + load.memory_problems(r) + load.latest_only_problems(r)
            print(f"\n{name}: accounting, memory and latest-only checks: {'; '.join(problems) or 'all hold'};"
                  f" recorder's largest backlog {r.recorder_queue_max}")


def rig_work_us(ticks: int = 5000) -> float:
    """The rig's own work per 1 kHz tick in-process, no transport: operator, stamp merge, encode."""
    from sonoflow.flow import parse_flow
    from sonoflow.host import host_for
    from sonoflow.timers import tick

    host = host_for(parse_flow(load.flow_text("x", duration_s=1e6)).operators["rig"], seed=7)
    host.setup()
    first = time.time_ns() // 1_000_000
    t0 = time.perf_counter()
    for i in range(ticks):
        outputs = host.push("force_tick", tick(first + i, 1_000_000))
        outputs += host.advance("command_tick", (first + i) * 1_000_000 + 500_000)
        for _, msg in outputs:
            encode(msg)
    return (time.perf_counter() - t0) / ticks * 1e6


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="load per side (default 60)")
    parser.add_argument("--no-stall", action="store_true", help="do not stop the recorder")
    parser.add_argument("--only", choices=["sonoflow", "raw"])
    parser.add_argument("--keep", metavar="DIR", help="keep recordings and logs in DIR")
    parser.add_argument("--default-queue", action="store_true",
                        help="sonoflow: leave the classifier's input at the default queue (not queue_size: 1)")
    parser.add_argument("--role", choices=["router", "source", "consumer", "recorder"], help=argparse.SUPPRESS)
    parser.add_argument("--source", choices=list(STREAMS), help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    parser.add_argument("--work-ms", type=float, default=100.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "router":
        return role_router(args.endpoint)
    if args.role == "source":
        return role_source(args.endpoint, args.source, args.seconds)
    if args.role == "consumer":
        return role_consumer(args.endpoint, args.work_ms)
    if args.role == "recorder":
        return role_writer(args.endpoint, args.out, RAW_NS, KEYS, "bench_load raw recorder", _stamp_ns)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    stall_at = None if args.no_stall else load.stall_at_s(args.seconds)
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-load-") as tmp:
        where = Path(args.keep) if args.keep else Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        if args.only != "raw":
            print("... sonoflow", file=sys.stderr, flush=True)
            results.append(("sonoflow", load.run_load(args.seconds, stall_at_s=stall_at, workdir=where / "sonoflow",
                                                      queue_size=None if args.default_queue else 1)))
        if args.only != "sonoflow":
            print("... raw zenoh", file=sys.stderr, flush=True)
            results.append(("raw", run_raw(args.seconds, stall_at, where)))
    print_report(results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
