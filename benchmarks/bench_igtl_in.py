"""OpenIGTLink in: 800x600 mono8 images at 30 Hz, the bridge beside pyigtl's own client, same run.

A server process (``--serve``, plain sockets, messages packed by pyigtl once) sends numbered IMAGE
messages at a fixed rate; right before each ``sendall`` it writes the wall clock into the message's
header timestamp, so every receiver's latency is its arrival time minus that stamp (one machine,
one clock). Three receivers, each with a fresh server:

* ``pyigtl client``: ``pyigtl.OpenIGTLinkClient`` and ``wait_for_message`` as its docs show (it
  keeps the newest message per device and polls every 10 ms; the baseline the issue names);
* ``socket + parse``: the bridge's own reader and parser (``IgtlReader``, ``parse_image``,
  ``image_messages``) in this process, no Zenoh: the floor of the bridge;
* ``bridge -> zenoh``: ``sonoflow run benchmarks/flows/igtl_in.yaml`` (``IgtlIn`` with
  ``stamp: device``) on a router of this process; a subscriber here decodes each image, as a
  downstream operator would, and stamps its arrival in the callback.

``added`` is the p50 over the pyigtl client and ``over floor`` over the bridge's own reader; the
issue's goal is at most 2 ms added per frame. Images/s
and lost frames count what arrived of what was sent.

Run: ``python benchmarks/bench_igtl_in.py`` (10 s per receiver, about 45 s) [--seconds S --rate-hz R].
"""

from __future__ import annotations

import argparse
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyigtl

from operators.bridges.openigtlink import IgtlReader, image_messages, parse_image
from sonoflow.messages import array_from_image, decode, stamp_ns_of
from sonoflow.transport import free_loopback_endpoint, free_loopback_port, open_client, open_router

ROOT = Path(__file__).resolve().parents[1]
FLOW = ROOT / "benchmarks" / "flows" / "igtl_in.yaml"
KEY = "bench_igtl/us/image"
WIDTH, HEIGHT = 800, 600
_STAMP = struct.Struct("> II")


def serve(port: int, count: int, rate_hz: float) -> None:
    """Accept one client and send ``count`` images, the index in the first pixels, stamped at send."""
    with socket.create_server(("127.0.0.1", port)) as server:
        print("listening", flush=True)
        conn, _ = server.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    base = np.random.default_rng(0).integers(0, 255, size=(HEIGHT, WIDTH), dtype=np.uint8)
    packed = []
    for index in range(count):
        image = base.copy()
        image[0, :4] = np.frombuffer(struct.pack("<I", index), np.uint8)
        packed.append(bytearray(pyigtl.ImageMessage(image[np.newaxis], device_name="Image_Reference").pack()))
    t0 = time.monotonic() + 0.5
    for index, message in enumerate(packed):
        delay = t0 + index / rate_hz - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now_ns = time.time_ns()
        sec, nsec = divmod(now_ns, 1_000_000_000)
        _STAMP.pack_into(message, 34, sec, (nsec << 32) // 1_000_000_000)
        conn.sendall(message)
    time.sleep(1.0)
    conn.close()


def start_server(port: int, count: int, rate_hz: float) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, __file__, "--serve", str(port), "--count", str(count),
                             "--rate-hz", str(rate_hz)], stdout=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.stdout is not None and proc.stdout.readline().strip() == "listening"
    return proc



def index_of(pixels: np.ndarray) -> int:
    return int(struct.unpack("<I", pixels[0, :4].tobytes())[0])


def run_pyigtl(count: int, rate_hz: float) -> tuple[list[float], set[int]]:
    port = free_loopback_port()
    server = start_server(port, count, rate_hz)
    client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
    latencies, seen = [], set()
    deadline = time.monotonic() + count / rate_hz + 5
    while time.monotonic() < deadline and len(seen) < count:
        message = client.wait_for_message("Image_Reference", timeout=0.5)
        if message is None:
            continue
        latencies.append((time.time() - message.timestamp) * 1e3)
        seen.add(index_of(message.image[0]))
    client.stop()
    server.wait()
    return latencies, seen


def run_reader(count: int, rate_hz: float) -> tuple[list[float], set[int]]:
    port = free_loopback_port()
    server = start_server(port, count, rate_hz)
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.settimeout(0.1)
    reader = IgtlReader(sock)
    latencies, seen = [], set()
    deadline = time.monotonic() + count / rate_hz + 5
    while time.monotonic() < deadline and len(seen) < count:
        got = reader.read()
        if got is None:
            continue
        head, body = got
        image, _ = image_messages(parse_image(head, body), stamp_ns=head.timestamp_ns, frame_id="probe",
                                  geometry="linear", centre_frequency_hz=0)
        latencies.append((time.time_ns() - head.timestamp_ns) / 1e6)
        seen.add(index_of(array_from_image(image)))
    sock.close()
    server.wait()
    return latencies, seen


def run_bridge(count: int, rate_hz: float) -> tuple[list[float], set[int]]:
    port = free_loopback_port()
    server = start_server(port, count, rate_hz)
    endpoint = free_loopback_endpoint()
    router = open_router(endpoint)
    session = open_client(endpoint)
    latencies, seen = [], set()
    lock = threading.Lock()

    def on_sample(sample: object) -> None:
        payload = sample.payload.to_bytes()  # type: ignore[attr-defined]
        arrived_ns = time.time_ns()
        if not payload:
            return  # the end-of-stream marker
        image = decode(memoryview(payload), "sensor_msgs/msg/Image")
        with lock:
            latencies.append((arrived_ns - (stamp_ns_of(image) or 0)) / 1e6)
            seen.add(index_of(array_from_image(image)))

    sub = session.declare_subscriber(KEY, on_sample)
    flow = subprocess.run([sys.executable, "-m", "sonoflow.cli", "run", str(FLOW), "--no-record", "--connect",
                           endpoint, "--set", f"us.port={port}", "--set", f"us.max_images={count}"],
                          cwd=ROOT, capture_output=True, text=True, timeout=count / rate_hz + 60, check=False)
    time.sleep(0.2)
    sub.undeclare()
    session.close()
    router.close()
    server.wait()
    if flow.returncode != 0:
        raise SystemExit(f"bridge flow failed:\n{flow.stderr[-2000:]}")
    return latencies, seen


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate-hz", type=float, default=30.0)
    parser.add_argument("--serve", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--count", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve:
        serve(args.serve, args.count, args.rate_hz)
        return 0
    count = int(args.seconds * args.rate_hz)
    print(f"OpenIGTLink in: {count} IMAGE messages of {WIDTH}x{HEIGHT} mono8 at {args.rate_hz:g} Hz per receiver; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    rows: list[tuple[str, list[float], set[int]]] = []
    receivers: list[tuple[str, Callable[[int, float], tuple[list[float], set[int]]]]] = [
        ("pyigtl client", run_pyigtl), ("socket + parse", run_reader), ("bridge -> zenoh", run_bridge)]
    for name, fn in receivers:
        latencies, seen = fn(count, args.rate_hz)
        rows.append((name, latencies, seen))
    base_p50, floor_p50 = (float(np.percentile(r[1], 50)) if r[1] else float("nan") for r in rows[:2])
    print(f"{'receiver':<16} {'images':>7} {'lost':>5} {'img/s':>6} {'p50 ms':>7} {'p95 ms':>7} {'max ms':>7} "
          f"{'added p50':>9} {'over floor':>10}")
    for name, latencies, seen in rows:
        lat = np.asarray(latencies)
        p50, p95, worst = (np.percentile(lat, 50), np.percentile(lat, 95), lat.max()) if len(lat) else (np.nan,) * 3
        print(f"{name:<16} {len(lat):>7} {count - len(seen):>5} {len(seen) / args.seconds:>6.1f} {p50:>7.2f} "
              f"{p95:>7.2f} {worst:>7.2f} {p50 - base_p50:>+9.2f} {p50 - floor_p50:>+10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
