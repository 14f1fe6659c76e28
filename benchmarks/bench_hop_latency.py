"""One hop of an 800x600 mono8 image between two processes: sonoflow vs raw zenoh-python, same run.

What is measured: the one-way latency (RTT/2) of a ``sensor_msgs/Image`` of 480,052 CDR bytes,
by ping-pong from this driver process (operators may not read the wall clock, so the driver does):

* ``sonoflow shm``: the driver encodes an image and publishes it with ``SequencedPublisher`` on
  ``bench_echo/driver/image``; ``sonoflow run benchmarks/flows/echo.yaml`` runs a real node process
  with ``tests.operators.bench:Echo`` behind the launcher's embedded router; the driver subscribes to the
  echo's output key, decodes with ``sonoflow.messages.decode`` (as a receiving operator would) and
  stamps the arrival with ``time.monotonic_ns`` in the subscriber callback. Each leg is a full
  operator-to-operator hop (encode, put, router, receive, decode), so RTT/2 is one hop.
* ``zenoh`` (the baseline): the same pattern with nothing but zenoh-python: a router process and an
  echo process (a client that ``declare_subscriber``s and ``put``s the bytes straight back from the
  callback), both with the configs of ``sonoflow/transport.py`` (same tx queue size, DROP), the
  driver putting the same pre-encoded CDR bytes and not decoding.
* the ladder in between (default; ``--no-ladder`` leaves only the two above) says where the time goes:
  ``zenoh+codec`` adds the driver's and the echo's encode/decode/``bytes()`` copy (echo: in the
  callback); ``zenoh+codec+handoff`` also hands each sample from Zenoh's thread to a main thread
  through a ``threading.Condition``, as ``sonoflow.node.Inbox`` does; ``node (traced)`` is the real
  ``sonoflow.node`` on its own router with timers around its stages (this process only, no file of
  sonoflow changed); ``node (fixed)`` is the same with the changes suggested below applied by
  monkeypatching (glibc malloc tuning, decode of a memoryview, no ``bytes()`` copy in put);
  ``sonoflow+malloc`` is an unmodified ``sonoflow run`` with only ``MALLOC_MMAP_THRESHOLD_`` and
  ``MALLOC_TRIM_THRESHOLD_`` in its environment; ``sonoflow sim`` is the same flow in sim time
  (acknowledgements, BLOCK, the node's main thread instead of Zenoh's). ``sonoflow shm`` itself runs
  the flow in wall time, as its file says: a driver outside the flow is a real-time source.
  ``--paths`` also offers ``node`` (untraced).

All paths are up at once and measured interleaved, so a neighbour's load on this shared machine
hits all of them alike: at 30 Hz (a frame grabber; one image in flight) every 33 ms period holds one
ping per path, spread evenly; back to back (closed loop) paths take turns in blocks of 25 pings.
Per path the table also gives the echo process's CPU time and minor page faults per ping, and the
router's (for ``sonoflow`` the launcher's) CPU per ping, from /proc (clock-tick resolution). Then
the traced stages inside the node, and in-process microbenchmarks of the suspects.

Shared memory (issue 15): ``zenoh`` runs with Zenoh's default config, which already moves payloads
above 3 KiB through an internal shared-memory pool (``transport_optimization``); ``zenoh tcp`` turns
shared memory off in router and clients (raw Zenoh over TCP, the baseline of the shm goal);
``zenoh shm`` puts from zenoh-python's ``ShmProvider`` in driver and echo; ``sonoflow shm`` is the
flow as it is (sonoflow/shm.py: a pool buffer for payloads >= 64 KiB, also from the driver);
``sonoflow copy`` the same flow with ``shm: {enabled: false}``. The default rows (``--no-ladder``)
are these five; the goal: sonoflow shm p50 below zenoh tcp p50, and its p99 <= 2x its p50.
``--shm-pool-mib N`` runs sonoflow shm (node and driver) with a pool of N MiB instead of the default.

How to read it: one-way latency in microseconds; ``vs zenoh`` is the p50 overhead over the raw
baseline at the same rate. The issue's goal is sonoflow p50 <= 1 ms and <= 20 % over raw Zenoh
(dora-rs reports 864 us for 400 KB Python to Python). Load average is in the header; numbers from a
loaded machine are upper bounds, compare rows of the same run only.

Run: ``python benchmarks/bench_hop_latency.py`` (300 images per row, about 40 s: 10 s at 30 Hz plus
start-up); ``--count 1000`` for tighter tails, ``--rates 30,0`` (0 = back to back), ``--no-ladder``.
"""

from __future__ import annotations

import argparse
import json
import mmap
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager, suppress
from dataclasses import dataclass, field
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from procfs import cpu_model, stop_group  # benchmarks/ is on sys.path: this file runs as a script

from sonoflow.launcher import runtime_file
from sonoflow.messages import decode, encode, image_from_array, stamp_ns_of
from sonoflow.protocol import status_key
from sonoflow.shm import ShmPool, ShmSettings
from sonoflow.transport import (
    SequencedPublisher,
    encoding_for,
    free_loopback_endpoint,
    open_client,
    open_router,
    pack_attachment,
    unpack_attachment,
)

ROOT = Path(__file__).resolve().parents[1]
FLOW = ROOT / "benchmarks" / "flows" / "echo.yaml"
NAMESPACE = "bench_echo"
PING_KEY = f"{NAMESPACE}/driver/image"
PONG_KEY = f"{NAMESPACE}/echo/image"
IMAGE_TYPE = "sensor_msgs/msg/Image"
WIDTH, HEIGHT = 800, 600
WARMUP = 20
REPLY_TIMEOUT_S = 1.0
B2B_BLOCK = 25
NODE_PATHS = ("node", "node (traced)", "node (fixed)")
LAUNCHED_PATHS = ("sonoflow shm", "sonoflow copy", "sonoflow+malloc", "sonoflow sim")
RAW_PATHS = ("zenoh", "zenoh tcp", "zenoh shm")
SHM_ON = ShmSettings.model_validate({"enabled": True})
SHM_OFF = ShmSettings.model_validate({"enabled": False})
PATH_SHM: dict[str, ShmSettings | None] = {"zenoh": None, "zenoh+codec": None, "zenoh+codec+handoff": None,
                                           "zenoh tcp": SHM_OFF, "sonoflow copy": SHM_OFF}
"""Sessions' shared-memory settings per path (every other path: the flow's default, on); None:
Zenoh's own defaults, which already carry payloads above 3 KiB in an internal pool."""
RAW_SHM_POLICY = "BlockOn(GarbageCollect())"


def path_shm(path: str) -> ShmSettings | None:
    return PATH_SHM.get(path, SHM_ON)


def settings_arg(shm: ShmSettings | None) -> str:
    return "default" if shm is None else shm.model_dump_json()


def settings_from_arg(text: str) -> ShmSettings | None:
    return None if text == "default" else ShmSettings.model_validate_json(text)


class RawShm:
    """The raw baseline's shared memory: zenoh-python's own pool, as its examples use it."""

    def __init__(self, pool_bytes: int) -> None:
        import zenoh.shm as zshm

        self.provider = zshm.ShmProvider.default_backend(pool_bytes)
        self.policy = zshm.BlockOn(zshm.GarbageCollect())

    def wrap(self, data: bytes) -> zenoh.ZBytes:
        buf = self.provider.alloc(len(data), self.policy)
        buf[0 : len(data)] = data
        return zenoh.ZBytes(buf)
START_TIMEOUT_S = 60.0


def make_image(index: int) -> object:
    """A distinct 800x600 mono8 frame per index; the stamp (index * 1 ms) identifies the ping."""
    frame = np.full((HEIGHT, WIDTH), index % 251, dtype=np.uint8)
    return image_from_array(frame, stamp_ns=index * 1_000_000, frame_id="bench")


# ------------------------------------------------------------------------------------------------
# Child roles (this same file, started with a hidden --role).


def _wait_for_signal() -> None:
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    while not done.is_set():
        done.wait(0.5)


def role_router(listen: str, shm: ShmSettings | None) -> int:
    session = open_router(listen, shm=shm)
    print("ready", flush=True)
    _wait_for_signal()
    session.close()
    return 0


def role_echo(connect: str, variant: str, shm: ShmSettings | None) -> int:
    """The raw echo: ``plain`` puts the bytes back from the callback; ``codec`` decodes and encodes
    first; ``handoff`` queues the bytes to the main thread (like node.Inbox) which decodes, encodes
    and puts; ``shm`` puts them back from a buffer of its own zenoh shared-memory pool."""
    session = open_client(connect, shm=shm)
    raw_shm = RawShm(SHM_ON.pool_bytes) if variant == "shm" else None
    pub = session.declare_publisher(
        PONG_KEY, encoding=encoding_for(IMAGE_TYPE), congestion_control=zenoh.CongestionControl.DROP
    )
    cond = threading.Condition()
    pending: deque[tuple[bytes, bytes | None]] = deque()

    def codec_put(payload: bytes, att: bytes | None) -> None:
        msg = decode(payload, IMAGE_TYPE)
        pub.put(bytes(encode(msg)), attachment=att)

    def on_sample(sample: zenoh.Sample) -> None:
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        payload = sample.payload.to_bytes()
        if variant == "plain":
            pub.put(payload, attachment=att)
        elif raw_shm is not None:
            pub.put(raw_shm.wrap(payload), attachment=att)
        elif variant == "codec":
            codec_put(payload, att)
        else:
            with cond:
                pending.append((payload, att))
                cond.notify()

    sub = session.declare_subscriber(PING_KEY, on_sample)
    print("ready", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    while not stop.is_set():
        with cond:
            if not pending:
                cond.wait(0.5)
            items = list(pending)
            pending.clear()
        for payload, att in items:
            codec_put(payload, att)
    sub.undeclare()
    session.close()
    return 0


STAGES = ("callback", "handoff", "decode", "operator", "encode", "put", "publish")
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(16 << 20), "MALLOC_TRIM_THRESHOLD_": str(64 << 20)}
"""The same glibc tuning as environment variables, for an unmodified ``sonoflow run``."""


def tune_malloc() -> None:
    """Keep freed 480 KB buffers in the heap instead of returning them to the OS, so the next
    message reuses warm pages instead of faulting ~117 fresh 4 KiB pages per buffer back in."""
    import ctypes

    libc = ctypes.CDLL(None)
    libc.mallopt(M_MMAP_THRESHOLD, 16 << 20)
    libc.mallopt(M_TRIM_THRESHOLD, 64 << 20)


def role_node(connect: str, stats_path: str, *, fixed: bool) -> int:
    """``sonoflow.node`` itself, with timers wrapped around its stages (this process only).

    Stages per message: ``callback`` Inbox.on_sample (to_bytes copies, queue append, notify);
    ``handoff`` from the callback's entry to the main thread picking the item up in Node._on_raw;
    ``decode``; ``operator`` OperatorHost.push (stamp merge + Echo); ``encode`` the output;
    ``put`` SequencedPublisher.put (bytes() copy + zenoh put); ``publish`` all of Node._publish.

    ``fixed`` first applies the changes this benchmark suggests, to the same node code: glibc
    malloc tuning (:func:`tune_malloc`), ``decode`` of a memoryview (rosbags slices ``bytes``,
    which copies the pixels; a memoryview slice does not), and ``SequencedPublisher.put`` handing
    zenoh the encoder's bytearray instead of a ``bytes()`` copy of it (zenoh copies anyway).
    """
    import sonoflow.node as node_mod
    import sonoflow.transport as transport_mod
    from sonoflow.host import OperatorHost

    if fixed:
        tune_malloc()
        plain_decode = node_mod.decode

        def decode_view(payload: bytes | memoryview, msgtype: str) -> object:
            return plain_decode(memoryview(payload), msgtype)

        def put_no_copy(self: SequencedPublisher, payload: bytes | memoryview) -> None:
            self.sequence += 1
            data: Any = payload
            if isinstance(payload, memoryview):
                whole = isinstance(payload.obj, bytearray) and payload.nbytes == len(payload.obj)
                data = payload.obj if whole else bytes(payload)
            self._publisher.put(data, attachment=pack_attachment(self.sequence, instance=self._instance))

        node_mod.decode = decode_view
        SequencedPublisher.put = put_no_copy  # type: ignore[method-assign]

    times: dict[str, list[int]] = {k: [] for k in STAGES}
    arrivals: deque[int] = deque()

    def timed(name: str, fn: Callable[..., object]) -> Callable[..., object]:
        def wrapper(*a: object, **kw: object) -> object:
            t0 = time.monotonic_ns()
            try:
                return fn(*a, **kw)
            finally:
                times[name].append(time.monotonic_ns() - t0)

        return wrapper

    orig_on_sample = node_mod.Inbox.on_sample
    orig_on_raw = node_mod.Node._on_raw

    def on_sample(self: node_mod.Inbox, port: str, sample: zenoh.Sample, *, resent: bool = False) -> None:
        t0 = time.monotonic_ns()
        arrivals.append(t0)
        orig_on_sample(self, port, sample, resent=resent)
        times["callback"].append(time.monotonic_ns() - t0)

    def on_raw(self: node_mod.Node, port: str, payload: bytes, raw_att: bytes | None, *, resent: bool = False) -> None:
        if arrivals:
            times["handoff"].append(time.monotonic_ns() - arrivals.popleft())
        orig_on_raw(self, port, payload, raw_att, resent=resent)

    node_mod.Inbox.on_sample = on_sample  # type: ignore[method-assign]
    node_mod.Node._on_raw = on_raw  # type: ignore[method-assign]
    node_mod.decode = timed("decode", node_mod.decode)
    OperatorHost.push = timed("operator", OperatorHost.push)  # type: ignore[method-assign,assignment]
    transport_mod.encode = timed("encode", transport_mod.encode)  # type: ignore[assignment]
    SequencedPublisher.put = timed("put", SequencedPublisher.put)  # type: ignore[method-assign,assignment]
    node_mod.Node._publish = timed("publish", node_mod.Node._publish)  # type: ignore[method-assign,assignment]
    try:
        return node_mod.main([str(FLOW), "--operator", "echo", "--connect", connect, "--no-wait"])
    finally:
        Path(stats_path).write_text(json.dumps(times))


# ------------------------------------------------------------------------------------------------
# The driver.


CLOCK_TICK_NS = 1_000_000_000 // os.sysconf("SC_CLK_TCK")


def _stat_fields(pid: int) -> list[str]:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return []


def cpu_ns(pid: int) -> int:
    """utime + stime of ``pid`` (all threads, dead ones included), in ns; clock-tick resolution."""
    fields = _stat_fields(pid)
    return (int(fields[11]) + int(fields[12])) * CLOCK_TICK_NS if fields else 0


def minor_faults(pid: int) -> int:
    """Minor page faults of ``pid`` so far (field 10 of /proc/PID/stat)."""
    fields = _stat_fields(pid)
    return int(fields[7]) if fields else 0


def find_node_pid(launcher_pid: int, flow: Path = FLOW, timeout_s: float = START_TIMEOUT_S) -> int:
    """The ``python -m sonoflow.node ... --operator echo`` child of a launcher, found in /proc."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                argv = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").split()  # zygote titles too
            except OSError:
                continue
            if b"sonoflow.node" in argv and str(launcher_pid).encode() in argv and str(flow).encode() in argv:
                return int(entry)
        time.sleep(0.05)
    raise RuntimeError(f"no sonoflow.node child of launcher {launcher_pid}")


@dataclass
class Row:
    rate_hz: float
    one_way_us: list[float] = field(default_factory=list)
    lost: int = 0
    echo_cpu_ns: int = 0
    router_cpu_ns: int = 0
    echo_faults: int = 0

    def pct(self, q: float) -> float:
        return float(np.percentile(self.one_way_us, q)) if self.one_way_us else float("nan")

    def per_msg(self, total: int) -> float:
        n = len(self.one_way_us) + self.lost
        return total / n if n else float("nan")


class Pinger:
    """One path: sends pings and waits for their echo; the subscriber callback stamps the arrival."""

    def __init__(self, name: str, endpoint: str, *, codec: bool, echo_pid: int, router_pid: int) -> None:
        self.name = name
        shm = path_shm(name)
        self.session = open_client(endpoint, shm=shm)
        self.raw_shm = RawShm(SHM_ON.pool_bytes) if name == "zenoh shm" else None
        pool = ShmPool(shm) if codec and shm is not None and shm.enabled else None
        self.codec = codec
        self.echo_pid = echo_pid
        self.router_pid = router_pid
        self.cond = threading.Condition()
        self.arrived: dict[int, int] = {}
        self.index = 1
        self.rows: dict[float, Row] = {}
        self.status: dict[str, object] = {}
        self.raw_payload = bytes(encode(make_image(0)))
        self.seq_pub = SequencedPublisher(self.session, PING_KEY, IMAGE_TYPE, pool=pool) if codec else None
        self.raw_pub = (
            None
            if codec
            else self.session.declare_publisher(
                PING_KEY, encoding=encoding_for(IMAGE_TYPE), congestion_control=zenoh.CongestionControl.DROP
            )
        )
        self.sub = self.session.declare_subscriber(PONG_KEY, self._on_pong)
        self.status_sub = self.session.declare_subscriber(status_key(NAMESPACE, "echo"), self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        with suppress(ValueError):
            self.status = json.loads(sample.payload.to_bytes())

    def _on_pong(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if not payload:
            return  # the echo's end-of-stream marker, which can beat the undeclare in end()
        if self.codec:
            msg = decode(payload, IMAGE_TYPE)
            index = (stamp_ns_of(msg) or 0) // 1_000_000
            _ = msg.data[-1]  # touch the pixels, as a consumer would
        else:
            att = unpack_attachment(sample.attachment.to_bytes() if sample.attachment is not None else None)
            index = att.sequence if att else -1
        now = time.monotonic_ns()
        with self.cond:
            self.arrived[index] = now
            self.cond.notify_all()

    def ping(self, timeout_s: float = REPLY_TIMEOUT_S) -> int | None:
        """One round trip in ns, or None if no echo came back in time."""
        index, self.index = self.index, self.index + 1
        if self.codec:
            msg = make_image(index)  # built before the clock starts: a source has its frame already
            assert self.seq_pub is not None
            t0 = time.monotonic_ns()
            self.seq_pub.put_message(msg)  # encode + bytes() copy + put, as a node publishes
        else:
            assert self.raw_pub is not None
            t0 = time.monotonic_ns()
            data = self.raw_shm.wrap(self.raw_payload) if self.raw_shm is not None else self.raw_payload
            self.raw_pub.put(data, attachment=pack_attachment(index))
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while index not in self.arrived:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)
            rtt = self.arrived.pop(index) - t0
            self.arrived.clear()  # late echoes of earlier pings
            return rtt

    def wait_for_state(self, state: str, timeout_s: float = START_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while self.status.get("state") != state:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{self.name}: echo node never reported state {state!r} ({self.status})")
            time.sleep(0.01)

    def wait_until_echoing(self, *, node: bool) -> None:
        """For a node, wait until it reports ``running`` (a node discards what arrives before its
        start signal); then ping until an echo comes back, and warm up."""
        if node:
            self.wait_for_state("running")
        deadline = time.monotonic() + START_TIMEOUT_S
        while self.ping(0.2) is None:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{self.name}: the echo never answered")
        for _ in range(WARMUP):
            self.ping()

    def begin(self, rate_hz: float) -> None:
        row = self.rows.setdefault(rate_hz, Row(rate_hz))
        row.echo_cpu_ns -= cpu_ns(self.echo_pid)
        row.router_cpu_ns -= cpu_ns(self.router_pid)
        row.echo_faults -= minor_faults(self.echo_pid)

    def finish(self, rate_hz: float) -> None:
        row = self.rows[rate_hz]
        row.echo_cpu_ns += cpu_ns(self.echo_pid)
        row.router_cpu_ns += cpu_ns(self.router_pid)
        row.echo_faults += minor_faults(self.echo_pid)

    def record(self, rate_hz: float) -> None:
        rtt = self.ping()
        row = self.rows[rate_hz]
        if rtt is None:
            row.lost += 1
        else:
            row.one_way_us.append(rtt / 2 / 1000)

    def end(self) -> None:
        if self.seq_pub is not None:
            self.seq_pub.end()
        self.sub.undeclare()

    def close(self) -> None:
        self.status_sub.undeclare()
        self.session.close()


def measure(pingers: list[Pinger], rate_hz: float, count: int) -> None:
    """Interleaved, so every path sees the same load from the (shared) machine: at a rate, each
    period holds one ping per path, spread evenly over it; back to back, blocks of pings rotate."""
    for p in pingers:
        p.begin(rate_hz)
    if rate_hz > 0:
        period_s = 1.0 / rate_hz
        t0 = time.monotonic()
        for i in range(count):
            for k, p in enumerate(pingers):
                delay = t0 + i * period_s + k * period_s / len(pingers) - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                p.record(rate_hz)
    else:
        done = 0
        while done < count:
            block = min(B2B_BLOCK, count - done)
            for p in pingers:
                for _ in range(block):
                    p.record(rate_hz)
            done += block
    for p in pingers:
        p.finish(rate_hz)


def _spawn(argv: list[str], log: Path, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    with open(log, "ab") as out:
        return subprocess.Popen(
            argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=ROOT,
            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
        )


def _wait_line(log: Path, proc: subprocess.Popen[bytes], text: str, timeout_s: float = START_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args!r} exited with {proc.returncode}:\n{log.read_text(errors='replace')}")
        time.sleep(0.02)
    raise RuntimeError(f"{proc.args!r} did not print {text!r} within {timeout_s:.0f} s")


@dataclass
class Started:
    endpoint: str
    echo: subprocess.Popen[bytes] | None
    echo_pid: int
    router_pid: int
    waits: list[subprocess.Popen[bytes]] = field(default_factory=list)
    """Processes that end by themselves once the driver ends its stream."""


@contextmanager
def start_path(path: str, logdir: Path) -> Iterator[Started]:
    me = [sys.executable, str(Path(__file__).resolve())]
    slug = "".join(c if c.isalnum() else "-" for c in path)
    procs: list[subprocess.Popen[bytes]] = []
    started: Started | None = None
    try:
        if path in LAUNCHED_PATHS:
            marker = runtime_file(NAMESPACE)
            log = logdir / f"{slug}.log"
            env = MALLOC_ENV if path == "sonoflow+malloc" else {}
            clock = ["--clock", "sim"] if path == "sonoflow sim" else []  # the flow file says wall
            flow = FLOW
            if path == "sonoflow copy":  # the same flow with shared memory off
                flow = logdir / "echo-copy.yaml"
                flow.write_text(FLOW.read_text() + "shm: {enabled: false}\n")
            elif path == "sonoflow shm" and (chosen := PATH_SHM.get(path)) is not None:  # --shm-pool-mib
                flow = logdir / "echo-shm.yaml"
                flow.write_text(FLOW.read_text() + f"shm: {chosen.model_dump_json()}\n")
            launcher = _spawn([sys.executable, "-m", "sonoflow.cli", "run", str(flow), *clock], log, env)
            procs.append(launcher)
            deadline = time.monotonic() + START_TIMEOUT_S
            while True:
                with suppress(OSError, ValueError):
                    info = json.loads(marker.read_text())
                    if info.get("pid") == launcher.pid:
                        break
                if launcher.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"sonoflow run did not start:\n{log.read_text(errors='replace')}")
                time.sleep(0.02)
            started = Started(str(info["endpoint"]), None, find_node_pid(launcher.pid, flow), launcher.pid, [launcher])
        else:
            endpoint = free_loopback_endpoint()
            router_log = logdir / f"{slug}-router.log"
            shm_arg = ["--shm", settings_arg(path_shm(path))]
            router = _spawn([*me, "--role", "router", "--endpoint", endpoint, *shm_arg], router_log)
            procs.append(router)
            _wait_line(router_log, router, "ready")
            log = logdir / f"{slug}-echo.log"
            if path in NODE_PATHS:
                if path == "node":
                    argv = [sys.executable, "-m", "sonoflow.node", str(FLOW), "--operator", "echo",
                            "--connect", endpoint, "--no-wait"]
                else:
                    role = "traced-node" if path == "node (traced)" else "fixed-node"
                    stats = str(logdir / f"stages-{role}.json")
                    argv = [*me, "--role", role, "--endpoint", endpoint, "--stats", stats]
                echo = _spawn(argv, log)
                procs.append(echo)
                started = Started(endpoint, echo, echo.pid, router.pid, [echo])
            else:
                variant = {"zenoh": "plain", "zenoh tcp": "plain", "zenoh shm": "shm", "zenoh+codec": "codec",
                           "zenoh+codec+handoff": "handoff"}[path]
                echo = _spawn([*me, "--role", "echo", "--endpoint", endpoint, "--variant", variant, *shm_arg], log)
                procs.append(echo)
                _wait_line(log, echo, "ready")
                started = Started(endpoint, echo, echo.pid, router.pid)
        yield started
        for proc in started.waits:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                print(f"{path}: {proc.args!r} did not end by itself", file=sys.stderr)
    finally:
        for proc in reversed(procs):
            stop_group(proc)


# ------------------------------------------------------------------------------------------------
# In-process microbenchmarks of the suspects.


def _time_us(fn: Callable[[], object], repeats: int = 300) -> tuple[float, float]:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        samples.append((time.perf_counter_ns() - t0) / 1000)
    return float(np.percentile(samples, 50)), float(np.percentile(samples, 99))


def handoff_us(repeats: int = 300) -> tuple[float, float]:
    """One-way Condition hand-off between two threads (ping-pong / 2), as node.Inbox does it."""
    cond = threading.Condition()
    box: deque[int] = deque()
    back: deque[int] = deque()
    stop = False

    def worker() -> None:
        while True:
            with cond:
                while not box and not stop:
                    cond.wait(0.5)
                if stop:
                    return
                box.popleft()
                back.append(1)
                cond.notify_all()

    th = threading.Thread(target=worker, daemon=True)
    th.start()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        with cond:
            box.append(1)
            cond.notify_all()
            while not back:
                cond.wait(1.0)
            back.popleft()
        samples.append((time.perf_counter_ns() - t0) / 2000)
    with cond:
        stop = True
        cond.notify_all()
    th.join()
    return float(np.percentile(samples, 50)), float(np.percentile(samples, 99))


def _copy_into_fresh_pages(src: bytes) -> None:
    """A copy into pages the OS must fault in, as when malloc returns mmap'd or trimmed memory."""
    with mmap.mmap(-1, len(src)) as buf:
        buf.write(src)


def micro_rows() -> list[tuple[str, float, float]]:
    msg = make_image(7)
    cdr = encode(msg)
    raw = bytes(cdr)
    zb = zenoh.ZBytes(raw)
    return [
        ("encode(Image) (rosbags serialize_cdr)", *_time_us(lambda: encode(msg))),
        ("bytes(memoryview) in SequencedPublisher.put", *_time_us(lambda: bytes(cdr))),
        ("zenoh.ZBytes(bytes) (the copy inside put)", *_time_us(lambda: zenoh.ZBytes(raw))),
        ("sample.payload.to_bytes() (ZBytes -> bytes)", *_time_us(zb.to_bytes)),
        ("decode(bytes, Image) (copies the pixels)", *_time_us(lambda: decode(raw, IMAGE_TYPE))),
        ("decode(memoryview(bytes), Image) (zero-copy)", *_time_us(lambda: decode(memoryview(raw), IMAGE_TYPE))),
        ("Condition hand-off, one way (node.Inbox)", *handoff_us()),
        ("the same copy into fresh pages (118 faults)", *_time_us(lambda: _copy_into_fresh_pages(raw))),
    ]


# ------------------------------------------------------------------------------------------------


def _fmt(v: float) -> str:
    return f"{v:>7.0f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--count", type=int, default=300, help="images per row (default 300)")
    parser.add_argument("--rates", default="30,0", help="comma-separated Hz; 0 = back to back (default 30,0)")
    parser.add_argument("--no-ladder", dest="ladder", action="store_false",
                        help="only the zenoh baseline and sonoflow, not the rungs in between")
    parser.add_argument("--paths", help="comma-separated subset of the paths (zenoh is always run)")
    parser.add_argument("--role", choices=["router", "echo", "traced-node", "fixed-node"], help=argparse.SUPPRESS)
    parser.add_argument("--stats", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--variant", default="plain", help=argparse.SUPPRESS)
    parser.add_argument("--shm", default="default", help=argparse.SUPPRESS)
    parser.add_argument("--shm-pool-mib", type=int, help="pool size of the sonoflow shm path (default: the flow's)")
    args = parser.parse_args(argv)
    if args.shm_pool_mib:
        PATH_SHM["sonoflow shm"] = ShmSettings.model_validate({"enabled": True, "pool_bytes": args.shm_pool_mib << 20})
    if args.role == "router":
        return role_router(args.endpoint, settings_from_arg(args.shm))
    if args.role == "echo":
        return role_echo(args.endpoint, args.variant, settings_from_arg(args.shm))
    if args.role in ("traced-node", "fixed-node"):
        return role_node(args.endpoint, args.stats, fixed=args.role == "fixed-node")

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # run the finally blocks: stop the children
    rates = [float(r) for r in args.rates.split(",") if r.strip()]
    ladder = ["zenoh+codec", "zenoh+codec+handoff", "node (traced)", "node (fixed)"]
    everything = [*RAW_PATHS, *ladder, "node", *LAUNCHED_PATHS]
    main_paths = ["zenoh", "zenoh tcp", "zenoh shm", "sonoflow copy", "sonoflow shm"]
    paths = [*RAW_PATHS, *ladder, *LAUNCHED_PATHS] if args.ladder else main_paths
    if args.paths:
        wanted = [p.strip() for p in args.paths.split(",")]
        unknown = [p for p in wanted if p not in everything]
        if unknown:
            parser.error(f"unknown path(s) {unknown}; choose from {everything}")
        paths = ["zenoh", *[p for p in wanted if p != "zenoh"]]
    load_before = os.getloadavg()
    t_start = time.monotonic()
    stages: dict[str, dict[str, list[int]]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-hop-") as tmp, ExitStack() as stack:
        pingers: list[Pinger] = []
        for path in paths:
            print(f"... starting {path}", file=sys.stderr, flush=True)
            st = stack.enter_context(start_path(path, Path(tmp)))
            pinger = Pinger(path, st.endpoint, codec=path not in RAW_PATHS, echo_pid=st.echo_pid,
                            router_pid=st.router_pid)
            stack.callback(pinger.close)
            pinger.wait_until_echoing(node=path in NODE_PATHS + LAUNCHED_PATHS)
            pingers.append(pinger)
        for rate in rates:
            what = f"at {rate:g} Hz" if rate else "back to back"
            print(f"... measuring {what}", file=sys.stderr, flush=True)
            measure(pingers, rate, args.count)
        for p in pingers:
            p.end()
        for p in pingers:
            if p.name in NODE_PATHS + LAUNCHED_PATHS:
                with suppress(RuntimeError):
                    p.wait_for_state("done", 10.0)
        stack.close()
        for role in ("traced-node", "fixed-node"):
            stats = Path(tmp) / f"stages-{role}.json"
            if stats.exists():
                stages[role] = json.loads(stats.read_text())
    micro = micro_rows()
    load_after = os.getloadavg()
    wall_s = time.monotonic() - t_start

    size = len(encode(make_image(0)))
    print(
        f"hop latency, one way = RTT/2 in us: {WIDTH}x{HEIGHT} mono8 {IMAGE_TYPE} ({size:,} B CDR), "
        f"{args.count} images per row, paths interleaved, after {WARMUP} warm-up pings each"
    )
    print(
        f"load average {load_before[0]:.2f} {load_before[1]:.2f} {load_before[2]:.2f} before, "
        f"{load_after[0]:.2f} {load_after[1]:.2f} {load_after[2]:.2f} after; "
        f"{os.cpu_count()} cores (shared); eclipse-zenoh {version('eclipse-zenoh')}; run took {wall_s:.0f} s"
    )
    print(f"CPU: {cpu_model()}; sonoflow shm settings: {path_shm('sonoflow shm')}")
    print()
    names = [p.name for p in pingers]
    base_name = "zenoh tcp" if "zenoh tcp" in names else "zenoh"
    head = (
        f"{'path':<20} {'rate':>5} {'n':>4} {'lost':>4} {'p50':>6} {'p90':>6} {'p99':>6} {'max':>6}"
        f" {'p99/p50':>7}  {'p50 vs ' + base_name:<24} {'echo CPU':>8} {'faults':>6} {'router':>6}"
    )
    print(head)
    print(f"{'':<20} {'':>5} {'':>4} {'':>4} {'us':>6} {'us':>6} {'us':>6} {'us':>6} {'':>7}  {'':<24} "
          f"{'us/msg':>8} {'/msg':>6} {'us/msg':>6}")
    print("-" * len(head))
    by_name = {p.name: p for p in pingers}
    for rate in rates:
        base = by_name[base_name].rows[rate].pct(50)
        for p in pingers:
            row = p.rows[rate]
            p50 = row.pct(50)
            vs = "baseline" if p.name == base_name else f"{(p50 - base) / base * 100:+.0f} % ({p50 - base:+.0f} us)"
            label = f"{rate:g} Hz" if rate > 0 else "b2b"
            print(
                f"{p.name:<20} {label:>5} {len(row.one_way_us):>4} {row.lost:>4} {row.pct(50):>6.0f}"
                f" {row.pct(90):>6.0f} {row.pct(99):>6.0f} {max(row.one_way_us, default=float('nan')):>6.0f}"
                f" {row.pct(99) / p50:>7.1f}  {vs:<24} {row.per_msg(row.echo_cpu_ns) / 1000:>8.0f}"
                f" {row.per_msg(row.echo_faults):>6.0f}"
                f" {row.per_msg(row.router_cpu_ns) / 1000:>6.0f}"
            )
        print()
    print("echo CPU / router: CPU time of the echo process / of the router's process (for sonoflow: the")
    print("launcher) per ping, all threads, over the whole phase; faults: the echo's minor page faults per ping.")
    print("zenoh: Zenoh's default config, which already moves payloads above 3 KiB through an internal shared-")
    print("memory pool (transport_optimization, one extra copy); zenoh tcp: shared memory off in router and")
    print(f"clients; zenoh shm: zenoh-python's ShmProvider with {RAW_SHM_POLICY} in driver and echo;")
    print("sonoflow shm: the flow's default shm settings (pool buffers at >= 64 KiB); sonoflow copy: 'shm:")
    print("{enabled: false}' (pure TCP). Both sonoflow rows put from the driver as a node would.")
    for p in pingers:
        if p.status:
            got = p.status
            print(f"{p.name} final status: state {got.get('state')}, in {got.get('in')}, out {got.get('out')}, "
                  f"missed {got.get('missed')}, dropped {got.get('dropped')}, shm {got.get('shm')}")
    for rate in rates:
        if "sonoflow shm" not in by_name or "zenoh tcp" not in by_name:
            break
        row = by_name["sonoflow shm"].rows[rate]
        p50, p99 = row.pct(50), row.pct(99)
        tcp = by_name["zenoh tcp"].rows[rate].pct(50)
        label = f"{rate:g} Hz" if rate > 0 else "back to back"
        fast, tame = ("meets" if p50 < tcp else "misses"), ("meets" if p99 <= 2 * p50 else "misses")
        print(f"shm goal at {label}: sonoflow shm p50 {p50:.0f} us {fast} < raw zenoh tcp p50 {tcp:.0f} us; "
              f"p99 {p99:.0f} us = {p99 / p50:.1f}x p50 {tame} <= 2x")
    for rate in rates:
        if "sonoflow shm" not in by_name:
            break
        p50 = by_name["sonoflow shm"].rows[rate].pct(50)
        base = by_name["zenoh"].rows[rate].pct(50)
        label = f"{rate:g} Hz" if rate > 0 else "back to back"
        verdict_abs = "meets" if p50 <= 1000 else "misses"
        verdict_rel = "meets" if p50 <= 1.2 * base else "misses"
        print(
            f"earlier goal at {label}: sonoflow shm p50 {p50:.0f} us {verdict_abs} <= 1000 us; "
            f"{(p50 - base) / base * 100:+.0f} % over raw Zenoh (defaults) {verdict_rel} <= 20 %"
        )
    if stages:
        print()
        print("inside the echo node, per message, both rates pooled (one hop = callback..decode on the")
        print("receiving node + encode..put on the sending one); wall time, so it includes page faults:")
        roles = [r for r in ("traced-node", "fixed-node") if r in stages]
        print(f"{'stage':<12}" + "".join(f" {'node (' + r.split('-')[0] + ') p50':>20} {'p99':>7}" for r in roles))
        for name in STAGES:
            cells = ""
            for r in roles:
                values = np.asarray(stages[r].get(name, []), dtype=float) / 1000
                s50 = np.percentile(values, 50) if len(values) else float("nan")
                s99 = np.percentile(values, 99) if len(values) else float("nan")
                cells += f" {s50:>20.1f} {s99:>7.1f}"
            print(f"{name:<12}{cells}")
    print()
    print(f"{'in-process suspect (one 480 KB image)':<46} {'p50 us':>7} {'p99 us':>7}")
    for name, p50, p99 in micro:
        print(f"{name:<46} {p50:>7.1f} {p99:>7.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
