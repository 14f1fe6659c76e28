"""Load and a stalled recorder: 1 kHz force, 100 Hz commands and 30 Hz 800x600 frames through a real
flow, a classifier slowed to 10 Hz that takes only the latest frame, and the recorder frozen for 3 s.

The flow (``flow_text``) runs in ``clock: wall``: a device-like source keeps real time and a slow
consumer drops by design, which is what a rig does; in sim time the whole flow would slow to the
classifier's pace instead. ``sonoflow run`` starts it as a user would; this process joins the
launcher's router as one more client, a *probe* outside the flow, and measures

* latency per key: header stamp (the tick's wall-clock time) to arrival in the probe's Zenoh
  callback, p50/p99/max, over the run and inside the recorder's stall;
* accounting per key and consumer: published (the publishers' final status) = received + dropped
  (node input queue) + missed (sequence gaps) at the classifier, at the probe and in the recording
  (recorded + its ``sonoflow.missed`` metadata);
* memory: the RSS of every process of the flow, sampled all along; the mean of the last third of
  the steady window against the first third (a queue that grows without bound shows here);
* what the classifier saw: frames handled, skipped between handled ones (from stamps), how many
  followed their predecessor directly, and the age of each label on arrival in frame periods.

``run(profile)`` is the scenario for the fault suite and ``sonoflow doctor``; ``run_load`` is the
measurement that ``benchmarks/bench_load.py`` prints.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from sonoflow.faults import ScenarioResult
from sonoflow.launcher import runtime_file
from sonoflow.mcapio import MISSED_METADATA, read_recording
from sonoflow.messages import stamp_ns_from_cdr
from sonoflow.procfs import cmdline, cpu_ns, cpu_pct, descendants, rss_bytes, stop_group
from sonoflow.protocol import RECORDER_ID, status_key
from sonoflow.transport import open_client, raw_attachment, unpack_attachment

FRAME_PERIOD_NS = 1_000_000_000 // 30
LATENCY_GOAL_MS = 5.0
ROBOT_KEYS = ("rig/wrench", "rig/command")
"""Operator/port of the keys the robot's safety depends on (under the flow's namespace)."""
PROFILES = {"quick": 10.0, "full": 60.0}
"""Seconds of load per profile."""
STALL_S = 3.0
WARMUP_S = 2.0
"""Latency is also given without the first seconds: every process of the flow starts at once and
the first ticks meet page faults, first-call allocations and the neighbours' start-up."""
START_TIMEOUT_S = 90.0
SAMPLE_PERIOD_S = 0.2
MEMORY_GROWTH_LIMIT_MB = 40.0
"""What counts as memory not flat: a 30 Hz queue of 480 KB frames that never drains grows by
9.6 MB/s at 10 Hz out, 40 MB in about 4 s."""


def flow_text(namespace: str, *, duration_s: float, work_ms: float = 100.0, queue_size: int | None = 1) -> str:
    """The scenario's flow: the robot-like rig and the camera are sources on wall-clock timers; the
    classifier's input keeps one frame (``queue_size: 1``: a newer frame replaces a waiting one;
    None leaves the input at the default queue, to compare)."""
    image_input = "camera/image" if queue_size is None else f"{{source: camera/image, queue_size: {queue_size}}}"
    return f"""\
# sonoflow/faults/load.py: 1 kHz force + 100 Hz commands + 30 Hz 800x600 mono8 frames, a 10 Hz consumer
flow: fault-load
namespace: {namespace}
seed: 7
clock: wall
operators:
  - id: rig
    use: sonoflow.faults.load_ops:LoadRig
    config: {{duration_s: {duration_s}}}
    inputs: {{force_tick: timer/ms/1, command_tick: timer/hz/100}}
  - id: camera
    use: sonoflow.faults.load_ops:LoadCamera
    config: {{duration_s: {duration_s}}}
    inputs: {{frame_tick: timer/hz/30}}
  - id: classifier
    use: sonoflow.faults.load_ops:SlowClassifier
    config: {{work_ms: {work_ms}}}
    inputs:
      image: {image_input}
"""


# ------------------------------------------------------------------------------------------------
# Pure figures.


def percentiles_ms(latency_ns: np.ndarray) -> tuple[float, float, float]:
    """p50, p99 and max of latencies in ns, in ms (NaN when there are none)."""
    if latency_ns.size == 0:
        return (float("nan"),) * 3
    ms = latency_ns.astype(float) / 1e6
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99)), float(ms.max())


def thirds_mb(samples: list[tuple[float, int]], t_a: float, t_b: float) -> tuple[float, float]:
    """Mean RSS (MB) in the first and the last third of the window [t_a, t_b]."""
    inside = [(t, rss) for t, rss in samples if t_a <= t <= t_b]
    if len(inside) < 3:
        return float("nan"), float("nan")
    third = (t_b - t_a) / 3
    first = [rss for t, rss in inside if t <= t_a + third]
    last = [rss for t, rss in inside if t >= t_b - third]
    if not first or not last:
        return float("nan"), float("nan")
    return float(np.mean(first)) / 1e6, float(np.mean(last)) / 1e6


def sequence_gaps(sequences: list[int], published: int | None) -> int:
    """Messages missing from a run of sequence numbers 1..published (the lost tail included)."""
    seen = set(sequences)
    top = published if published is not None else (max(seen) if seen else 0)
    return sum(1 for s in range(1, top + 1) if s not in seen)


# ------------------------------------------------------------------------------------------------
# The probe: a subscriber outside the flow.


@dataclass
class KeyTrace:
    """Every arrival of one key at the probe: wall ns, header stamp ns, sequence."""

    arrival_ns: list[int] = field(default_factory=list)
    stamp_ns: list[int] = field(default_factory=list)
    sequence: list[int] = field(default_factory=list)
    ended_at: int | None = None
    """The end marker's sequence: how many the publisher put."""


class Probe:
    """Subscribes to the flow's data keys and its status keys from outside the flow.

    Callbacks run on Zenoh's receiving thread (``indirect=False``), so an arrival is stamped before
    any Python thread hand-off: the latency measured is the transport's, not the probe's queue."""

    def __init__(self, session: zenoh.Session, namespace: str, keys: dict[str, str]) -> None:
        self.traces = {key: KeyTrace() for key in keys}
        self.statuses: dict[str, dict[str, Any]] = {}
        self.recorder_queue_max = 0
        self._lock = threading.Lock()
        self._subs = [
            session.declare_subscriber(key, zenoh.handlers.Callback(self._on_data(key, msgtype), indirect=False))
            for key, msgtype in keys.items()
        ]
        self._subs.append(session.declare_subscriber(status_key(namespace), self._on_status))

    def _on_data(self, key: str, msgtype: str) -> Any:
        trace = self.traces[key]

        def on_sample(sample: zenoh.Sample) -> None:
            now_ns = time.time_ns()
            att = unpack_attachment(raw_attachment(sample))
            payload = sample.payload.to_bytes()
            if att is not None and att.end_of_stream:
                trace.ended_at = att.sequence
                return
            stamp_ns = stamp_ns_from_cdr(payload, msgtype)
            trace.arrival_ns.append(now_ns)
            trace.stamp_ns.append(stamp_ns if stamp_ns is not None else now_ns)
            trace.sequence.append(att.sequence if att is not None else 0)

        return on_sample

    def _on_status(self, sample: zenoh.Sample) -> None:
        with suppress(ValueError):
            st = json.loads(sample.payload.to_bytes())
            with self._lock:
                self.statuses[str(st.get("id"))] = st
                if st.get("id") == RECORDER_ID:
                    self.recorder_queue_max = max(self.recorder_queue_max, int(st.get("queue", 0) or 0))

    def status(self, op: str) -> dict[str, Any]:
        with self._lock:
            return dict(self.statuses.get(op, {}))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


# ------------------------------------------------------------------------------------------------
# Processes.


def process_name(argv: list[str]) -> str:
    """Which part of the flow a process is, from its argv (a zygote fork shows it as its title)."""
    if "sonoflow.recorder" in argv:
        return "recorder"
    if "--operator" in argv and argv.index("--operator") + 1 < len(argv):
        return argv[argv.index("--operator") + 1]
    if "sonoflow.zygote" in argv or "zygote" in " ".join(argv):
        return "zygote"
    module = next((a for a in argv if a.startswith("sonoflow.")), "")
    return f"process {module}".rstrip()


@dataclass
class ProcessTrack:
    name: str
    pid: int
    rss: list[tuple[float, int]] = field(default_factory=list)
    cpu: list[tuple[float, int]] = field(default_factory=list)

    def sample(self, now: float) -> None:
        rss, cpu = rss_bytes(self.pid), cpu_ns(self.pid)
        if rss is not None:
            self.rss.append((now, rss))
        if cpu is not None:
            self.cpu.append((now, cpu))

    def cpu_pct(self, t_a: float, t_b: float) -> float:
        """% of one core between t_a and t_b."""
        return cpu_pct(self.cpu, t_a, t_b)


# ------------------------------------------------------------------------------------------------
# The run.


@dataclass
class KeyFigures:
    key: str
    published: int
    probe_received: int
    probe_missed: int
    latency_ms: tuple[float, float, float]
    """Stamp to arrival at the probe over the whole run: p50, p99, max."""
    steady_latency_ms: tuple[float, float, float]
    """The same after the first WARMUP_S and outside the stall (and the second after it)."""
    stall_latency_ms: tuple[float, float, float]
    """Messages stamped while the recorder was stopped or in the second after."""
    recorded: int = 0
    recorder_missed_meta: int | None = None
    recorder_gaps: int = 0
    record_latency_ms: tuple[float, float, float] = (float("nan"),) * 3
    """Stamp to the recorder's receive time (MCAP log time)."""


@dataclass
class LoadRun:
    seconds: float
    stall_s: float
    load_average: tuple[float, float, float]
    keys: list[KeyFigures]
    processes: list[tuple[str, float, float, float]]
    """(process, RSS MB first third, last third, max)."""
    cpu_pct: dict[str, float]
    """Process -> % of one core over the load (before the stall)."""
    classifier: dict[str, Any]
    """Its final status: in, dropped, missed, and its own fields."""
    label_lag_frames: tuple[float, float, float]
    """Age of each label on arrival at the probe in camera frame periods: p50, p99, max."""
    label_lag_thirds: tuple[float, float]
    """Median label age (frames) in the first and the last third of the run."""
    recorder_queue_max: int
    stall_window_s: tuple[float, float] | None
    exit_code: int
    statuses: dict[str, dict[str, Any]]
    log_tail: str = ""
    traces: dict[str, KeyTrace] = field(default_factory=dict)
    """The probe's arrivals per key, for a closer look."""
    rss_series: dict[str, list[tuple[float, int]]] = field(default_factory=dict)
    """Process -> (seconds since the load started, RSS bytes) over the whole run."""

    def key(self, suffix: str) -> KeyFigures:
        return next(k for k in self.keys if k.key.endswith(suffix))


def _spawn_flow(flow_path: Path, record: Path, log: Path) -> subprocess.Popen[bytes]:
    with open(log, "ab") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "sonoflow.cli", "run", str(flow_path), "--record", str(record)],
            stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )


def _endpoint(namespace: str, launcher: subprocess.Popen[bytes], log: Path) -> str:
    marker = runtime_file(namespace)
    deadline = time.monotonic() + START_TIMEOUT_S
    while True:
        with suppress(OSError, ValueError):
            info = json.loads(marker.read_text())
            if info.get("pid") == launcher.pid:
                return str(info["endpoint"])
        if launcher.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"sonoflow run did not start:\n{log.read_text(errors='replace')[-4000:]}")
        time.sleep(0.02)


def run_load(seconds: float, *, stall_at_s: float | None, stall_s: float = STALL_S,
             workdir: Path | None = None, work_ms: float = 100.0, queue_size: int | None = 1) -> LoadRun:
    """Run the flow for ``seconds`` of load; from ``stall_at_s`` after the sources start, freeze
    the recorder (SIGSTOP) for ``stall_s`` (None: no stall). Returns every figure."""
    load_average = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="sonoflow-load-") as tmp:
        where = workdir or Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        namespace = f"fault_load_{os.getpid()}"
        flow_path = where / "load.yaml"
        flow_path.write_text(flow_text(namespace, duration_s=seconds, work_ms=work_ms, queue_size=queue_size))
        record = where / "load.mcap"
        record.unlink(missing_ok=True)
        log = where / "run.log"
        data_keys = {
            f"{namespace}/rig/wrench": "geometry_msgs/msg/WrenchStamped",
            f"{namespace}/rig/command": "sonoflow_msgs/msg/ProbeCommand",
            f"{namespace}/camera/image": "sensor_msgs/msg/Image",
            f"{namespace}/classifier/label": "sonoflow_msgs/msg/VertebraLabel",
        }
        launcher = _spawn_flow(flow_path, record, log)
        tracks: dict[int, ProcessTrack] = {launcher.pid: ProcessTrack("launcher + router", launcher.pid)}
        session: zenoh.Session | None = None
        probe: Probe | None = None
        t_running: float | None = None
        t_done: float | None = None
        stall: tuple[float, float] | None = None
        stopped_pid: int | None = None
        try:
            session = open_client(_endpoint(namespace, launcher, log))
            probe = Probe(session, namespace, data_keys)
            deadline = time.monotonic() + seconds + START_TIMEOUT_S
            while launcher.poll() is None:
                now = time.monotonic()
                if now > deadline:
                    raise RuntimeError(f"the load flow ran past {seconds + START_TIMEOUT_S:.0f} s:\n"
                                       f"{log.read_text(errors='replace')[-4000:]}")
                for pid in descendants(launcher.pid):
                    if pid not in tracks:
                        tracks[pid] = ProcessTrack(process_name(cmdline(pid)), pid)
                    elif tracks[pid].name.startswith(("zygote", "process")):  # a fork takes its title later
                        tracks[pid].name = process_name(cmdline(pid))
                for track in tracks.values():
                    if track.pid == stopped_pid:
                        continue  # /proc of a stopped process still reads, but keep the samples honest
                    track.sample(now)
                states = {op: probe.status(op).get("state") for op in ("rig", "camera")}
                if t_running is None and all(s == "running" for s in states.values()):
                    t_running = now
                if t_running is not None and t_done is None and any(s in ("stopping", "done") for s in states.values()):
                    t_done = now
                if stall_at_s is not None and t_running is not None and stall is None and now - t_running >= stall_at_s:
                    stopped_pid = next((t.pid for t in tracks.values() if t.name == "recorder"), None)
                    if stopped_pid is not None:
                        os.kill(stopped_pid, signal.SIGSTOP)
                        stall = (time.time(), float("nan"))
                if stopped_pid is not None and stall is not None and time.time() - stall[0] >= stall_s:
                    os.kill(stopped_pid, signal.SIGCONT)
                    stall = (stall[0], time.time())
                    stopped_pid = None
                time.sleep(min(SAMPLE_PERIOD_S, stall_s / 10))
            time.sleep(0.3)  # the last status and end markers
        finally:
            if stopped_pid is not None:  # never leave the recorder frozen
                with suppress(ProcessLookupError):
                    os.kill(stopped_pid, signal.SIGCONT)
                stall = (stall[0], time.time()) if stall is not None else None
            if probe is not None:
                probe.close()
            if session is not None:
                session.close()
            stop_group(launcher, timeout_s=15)
        assert probe is not None
        t_a = t_running or 0.0
        t_b = t_done or time.monotonic()
        if stall_at_s is not None:  # memory is judged on the load alone; the stall's backlog is bounded by its length
            t_b = min(t_b, t_a + stall_at_s)
        return _figures(seconds, stall_s, load_average, probe, tracks, record, namespace, (t_a, t_b), stall,
                        launcher.returncode,
                        log.read_text(errors="replace")[-3000:])


def key_latency(key: str, published: int, trace: KeyTrace, stall: tuple[float, float] | None) -> KeyFigures:
    """The probe's figures of one key: counts, and latency over the run, steady and in the stall
    (messages stamped from the stop to a second after the resume)."""
    stamps = np.asarray(trace.stamp_ns, dtype=np.int64)
    latency = np.asarray(trace.arrival_ns, dtype=np.int64) - stamps
    if stall is None:
        stalled = np.zeros(len(stamps), dtype=bool)
    else:
        stalled = (stamps >= int(stall[0] * 1e9)) & (stamps <= int((stall[1] + 1.0) * 1e9))
    warm = stamps >= (int(stamps[0]) if stamps.size else 0) + int(WARMUP_S * 1e9)
    return KeyFigures(key=key, published=published, probe_received=len(trace.sequence),
                      probe_missed=sequence_gaps(trace.sequence, published), latency_ms=percentiles_ms(latency),
                      steady_latency_ms=percentiles_ms(latency[warm & ~stalled]),
                      stall_latency_ms=percentiles_ms(latency[stalled]))


def _figures(seconds: float, stall_s: float, load_average: tuple[float, float, float], probe: Probe,
             tracks: dict[int, ProcessTrack], record: Path, namespace: str, window: tuple[float, float],
             stall: tuple[float, float] | None, exit_code: int, log_tail: str) -> LoadRun:
    statuses = {op: probe.status(op) for op in ("rig", "camera", "classifier", RECORDER_ID)}
    published: dict[str, int] = {}
    for op in ("rig", "camera", "classifier"):
        for port, n in statuses[op].get("out_by_port", {}).items():
            published[f"{namespace}/{op}/{port}"] = int(n)
    rec = read_recording(record)
    missed_meta = {k: int(v) for k, v in rec.metadata.get(MISSED_METADATA, {}).items()}
    rec_seq: dict[str, list[int]] = {}
    rec_late: dict[str, list[int]] = {}
    for m in rec.messages(published):
        rec_seq.setdefault(m.key, []).append(m.sequence)
        rec_late.setdefault(m.key, []).append(m.log_time_ns - m.publish_time_ns)
    keys = []
    for key, trace in probe.traces.items():
        pub = published.get(key, trace.ended_at or 0)
        fig = key_latency(key, pub, trace, stall)
        fig.recorded = len(rec_seq.get(key, []))
        fig.recorder_missed_meta = missed_meta.get(key)
        fig.recorder_gaps = sequence_gaps(rec_seq.get(key, []), pub)
        fig.record_latency_ms = percentiles_ms(np.asarray(rec_late.get(key, []), dtype=np.int64))
        keys.append(fig)
    t_a, t_b = window
    processes = []
    cpu = {}
    for track in tracks.values():
        first, last = thirds_mb(track.rss, t_a, t_b)
        peak = max((r for _, r in track.rss), default=0) / 1e6
        processes.append((f"{track.name} ({track.pid})", first, last, peak))
        cpu[f"{track.name} ({track.pid})"] = track.cpu_pct(t_a, t_b)
    label = probe.traces[f"{namespace}/classifier/label"]
    lag = (np.asarray(label.arrival_ns, dtype=float) - np.asarray(label.stamp_ns, dtype=float)) / FRAME_PERIOD_NS
    lag_p = (float(np.percentile(lag, 50)), float(np.percentile(lag, 99)), float(lag.max())) if lag.size else (
        float("nan"),) * 3
    third = max(1, lag.size // 3)
    thirds = (float(np.median(lag[:third])), float(np.median(lag[-third:]))) if lag.size >= 3 else (
        float("nan"),) * 2
    return LoadRun(seconds=seconds, stall_s=stall_s if stall else 0.0, load_average=load_average, keys=keys,
                   processes=processes, cpu_pct=cpu, classifier=statuses["classifier"], label_lag_frames=lag_p,
                   label_lag_thirds=thirds, recorder_queue_max=probe.recorder_queue_max,
                   stall_window_s=stall, exit_code=exit_code, statuses=statuses, log_tail=log_tail,
                   traces=probe.traces,
                   rss_series={f"{t.name} ({t.pid})": [(when - t_a, rss) for when, rss in t.rss]
                               for t in tracks.values()})


# ------------------------------------------------------------------------------------------------
# Checks: what the scenario promises.


def _short(key: str) -> str:
    """``operator/port`` of a key, without the run's namespace."""
    return key.split("/", 1)[-1]


def accounting_problems(run: LoadRun) -> list[str]:
    """Every message published is received, dropped or missed, per key and consumer, exactly."""
    problems = []
    for k in run.keys:
        if k.probe_received + k.probe_missed != k.published:
            problems.append(f"{_short(k.key)}: probe received {k.probe_received} + missed {k.probe_missed}"
                            f" != published {k.published}")
        meta = k.recorder_missed_meta or 0
        if k.recorded + meta != k.published:
            problems.append(f"{_short(k.key)}: recorded {k.recorded} + recorder's missed {meta}"
                            f" != published {k.published}")
        if meta != k.recorder_gaps:
            problems.append(f"{_short(k.key)}: the recorder says it missed {meta},"
                            f" its sequence gaps are {k.recorder_gaps}")
    image = run.key("/camera/image")
    c = run.classifier
    c_in = int(c.get("in_by_port", {}).get("image", 0))
    c_dropped = int(sum(c.get("dropped_by_key", {}).values()))
    c_missed = int(c.get("missed", 0))
    if c_in + c_dropped + c_missed != image.published:
        problems.append(f"classifier: received {c_in} + dropped {c_dropped} + missed {c_missed}"
                        f" != published {image.published} frames")
    return problems


def memory_problems(run: LoadRun, limit_mb: float = MEMORY_GROWTH_LIMIT_MB) -> list[str]:
    return [f"{name}: RSS grew from {first:.1f} MB to {last:.1f} MB (first vs last third)"
            for name, first, last, _ in run.processes if last - first > limit_mb]


def latest_only_problems(run: LoadRun) -> list[str]:
    """The classifier took the newest frame each time: it dropped the rest and rarely handled two
    frames in a row (a queue-draining consumer handles every frame back to back)."""
    fields = run.classifier.get("fields", {})
    handled, back_to_back = int(fields.get("handled", 0)), int(fields.get("back_to_back", 0))
    dropped = int(sum(run.classifier.get("dropped_by_key", {}).values()))
    image = run.key("/camera/image").published
    problems = []
    if handled == 0:
        problems.append("the classifier handled no frame")
    if dropped == 0:
        problems.append(f"the classifier dropped no frame of {image} (it handled {handled}): not latest-only")
    if handled and back_to_back > handled // 4:
        problems.append(f"{back_to_back} of {handled} frames the classifier handled directly followed the one "
                        "before: it worked through a queue")
    return problems


def latency_problems(run: LoadRun, goal_ms: float = LATENCY_GOAL_MS) -> list[str]:
    """The robot's keys within the goal at p99, after the warm-up and in the stall, and none missed."""
    problems = []
    for k in run.keys:
        if not k.key.endswith(ROBOT_KEYS):
            continue
        if k.steady_latency_ms[1] > goal_ms:
            problems.append(f"{_short(k.key)}: p99 latency {k.steady_latency_ms[1]:.2f} ms > {goal_ms:g} ms"
                            f" (after the first {WARMUP_S:g} s, outside the stall)")
        if run.stall_window_s and k.stall_latency_ms[1] > goal_ms:
            problems.append(f"{_short(k.key)}: p99 latency {k.stall_latency_ms[1]:.2f} ms during the recorder's stall"
                            f" > {goal_ms:g} ms")
        if k.probe_missed:
            problems.append(f"{_short(k.key)}: the probe missed {k.probe_missed} of {k.published}")
    return problems


def stall_at_s(seconds: float) -> float:
    """Where the stall starts: after at least half the load (memory is judged before it), with the
    last 10 s (or the second half of a short run) left to catch up and end."""
    return max(seconds / 2, seconds - 10.0)


def run(profile: str) -> ScenarioResult:
    """The scenario: load for the profile's length ("quick" 10 s, "full" 60 s), the recorder
    stalled 3 s in the second half; ok when the accounting is exact, memory flat and the classifier
    latest-only; the robot's keys against the latency goal are its targets."""
    if profile not in PROFILES:
        raise ValueError(f"profile {profile!r}: expected one of {sorted(PROFILES)}")
    seconds = PROFILES[profile]
    result = run_load(seconds, stall_at_s=stall_at_s(seconds))
    return scenario_result(result)


def scenario_result(result: LoadRun) -> ScenarioResult:
    """The doctor's row for one run: ``ok`` is the behaviour (exact accounting, flat memory, a
    latest-only classifier, a clean exit); the latency goal is a ``target`` of this machine."""
    problems = accounting_problems(result) + memory_problems(result) + latest_only_problems(result)
    if result.exit_code != 0:
        problems.append(f"sonoflow run exited {result.exit_code}")
    if result.stall_window_s is None:
        problems.append("the recorder was never stalled (not found among the flow's processes)")
    wrench, command = result.key("/rig/wrench"), result.key("/rig/command")
    rec_missed = {k.key.split("/", 1)[1]: k.recorder_missed_meta or 0 for k in result.keys}
    fields = result.classifier.get("fields", {})
    growth = [last - first for _, first, last, _ in result.processes if last == last and first == first]
    figures: dict[str, float | int | str] = {
        "seconds": result.seconds,
        "load_average_1m": round(result.load_average[0], 2),
        "force_p50_ms": round(wrench.steady_latency_ms[0], 3),
        "force_p99_ms": round(wrench.steady_latency_ms[1], 3),
        "force_p99_whole_run_ms": round(wrench.latency_ms[1], 3),
        "force_max_ms": round(wrench.latency_ms[2], 3),
        "force_p99_in_stall_ms": round(wrench.stall_latency_ms[1], 3),
        "command_p99_ms": round(command.steady_latency_ms[1], 3),
        "command_p99_in_stall_ms": round(command.stall_latency_ms[1], 3),
        "force_published": wrench.published,
        "force_missed_by_probe": wrench.probe_missed,
        "frames_published": result.key("/camera/image").published,
        "classifier_handled": int(fields.get("handled", 0)),
        "classifier_dropped": int(sum(result.classifier.get("dropped_by_key", {}).values())),
        "recorder_missed": ", ".join(f"{k} {n}" for k, n in rec_missed.items()),
        "max_rss_growth_mb": round(max(growth, default=0.0), 1),
    }
    latency = latency_problems(result)
    for k in (wrench, command):
        name = k.key.rsplit("/", 1)[1]
        worst = max(k.steady_latency_ms[1], k.stall_latency_ms[1] if result.stall_window_s else 0.0)
        figures[f"target {name} p99 ≤ {LATENCY_GOAL_MS:g} ms"] = (
            f"{'pass' if worst <= LATENCY_GOAL_MS and not k.probe_missed else 'FAIL'}"
            f" ({k.steady_latency_ms[1]:.2f} ms, {k.stall_latency_ms[1]:.2f} ms in the stall, {k.probe_missed} missed)")
    return ScenarioResult(
        scenario="load + recorder stall",
        injected=f"{result.seconds:g} s of 1 kHz force, 100 Hz commands, 30 Hz 800x600 frames; a 10 Hz "
                 f"latest-only classifier; recorder SIGSTOPped {result.stall_s:g} s",
        reaction=f"force p99 {wrench.steady_latency_ms[1]:.2f} ms ({wrench.stall_latency_ms[1]:.2f} ms in the stall);"
                 f" recorder missed {sum(rec_missed.values())}, and says so per key"
                 + (f"; latency: {'; '.join(latency)}" if latency else ""),
        figures=figures,
        ok=not problems,
        problems=problems,
    )
