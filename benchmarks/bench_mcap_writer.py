"""Write throughput and crash-loss window: sonoflow's RecordingWriter vs the plain mcap Writer.

Same synthetic data for both, in the same run: 30 Hz 800x600 (480 kB) B-mode-like images
plus 1 kHz 64-byte poses over a simulated 10 s of log time, written as fast as possible.
A second, small data set (the poses alone) shows what size-only chunking does to low-rate
streams: a 1 MiB chunk then spans seconds.

* throughput: payload MB/s and messages/s for the whole write including close/finish
  (best of ``--repeats`` runs, the box is shared).
* loss window: after every write we note the file size the OS has; afterwards the chunk
  index tells which chunks were complete on disk at that moment. The window is the log-time
  span of messages a SIGKILL right then would lose (newest written - oldest not on disk);
  we report the worst case and the mean over all writes. With the side journal
  (``mcapio.Journal``, what the recorder writes in its Zenoh callback) every message is in the
  OS once its write returns, so the window is 0 by construction; its cost is the extra write.

Rows: our writer at the default chunk age and at each ``--ages-ms``, our writer plus the journal
(as the recorder runs it), the journal's writes alone (its added cost, steadier than the
difference of two noisy rows), and the plain mcap Writer as the baseline.

Run: ``python benchmarks/bench_mcap_writer.py [--seconds 10] [--repeats 3] [--ages-ms 25]``.
"""

from __future__ import annotations

import argparse
import bisect
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from sonoflow.mcapio import DEFAULT_CHUNK_SIZE, DEFAULT_MAX_CHUNK_AGE_NS, Journal, RecordingWriter
from sonoflow.procfs import cpu_model

IMAGE_KEY, POSE_KEY = "rig/probe/image", "rig/robot/pose"
IMAGE_TYPE, POSE_TYPE = "sensor_msgs/msg/Image", "geometry_msgs/msg/Pose"
IMAGE_DEF = "uint32 height\nuint32 width\nuint8[] data\n"
POSE_DEF = "float64 x\nfloat64 y\nfloat64 z\nfloat64 qx\nfloat64 qy\nfloat64 qz\nfloat64 qw\n"
IMAGE_HZ, POSE_HZ = 30, 1000
IMAGE_SHAPE = (600, 800)  # 480,000 bytes
POSE_BYTES = 64

Event = tuple[int, str, int, bytes]  # log_time_ns, key, sequence, payload
Sink = Callable[[str, bytes, int, int], None]


def make_events(seconds: float, *, images: bool = True) -> list[Event]:
    """Speckle-like frames (compress a little, like real ultrasound) and small poses, in log order."""
    rng = np.random.default_rng(7)
    depth_gain = np.linspace(1.0, 0.3, IMAGE_SHAPE[0])[:, None]
    frames = [
        np.clip(rng.rayleigh(40.0, IMAGE_SHAPE) * depth_gain, 0, 255).astype(np.uint8).tobytes() for _ in range(8)
    ]
    poses = [rng.bytes(POSE_BYTES) for _ in range(64)]
    start_ns = 1_000_000_000
    events: list[Event] = []
    for i in range(int(seconds * IMAGE_HZ) if images else 0):
        events.append((start_ns + i * 1_000_000_000 // IMAGE_HZ, IMAGE_KEY, i, frames[i % len(frames)]))
    for i in range(int(seconds * POSE_HZ)):
        events.append((start_ns + i * 1_000_000_000 // POSE_HZ, POSE_KEY, i, poses[i % len(poses)]))
    events.sort(key=lambda e: (e[0], e[1]))
    return events


def ours(path: Path, *, max_chunk_age_ns: int = DEFAULT_MAX_CHUNK_AGE_NS, journal: bool = False) -> Iterator[Sink]:
    writer = RecordingWriter(path, max_chunk_age_ns=max_chunk_age_ns)
    writer.add_channel(IMAGE_KEY, IMAGE_TYPE, IMAGE_DEF)
    writer.add_channel(POSE_KEY, POSE_TYPE, POSE_DEF)
    side = Journal(path) if journal else None
    types = {IMAGE_KEY: (IMAGE_TYPE, IMAGE_DEF), POSE_KEY: (POSE_TYPE, POSE_DEF)}
    saved = 0

    def sink(key: str, payload: bytes, log_time_ns: int, sequence: int) -> None:
        nonlocal saved
        if side is not None:  # as sonoflow/recorder.py: the journal first, the chunk after
            msgtype, definition = types[key]
            side.write(key, msgtype, lambda _: definition, payload, log_time_ns=log_time_ns,
                       publish_time_ns=log_time_ns, sequence=sequence)
        chunks = writer.chunks_written
        writer.write(key, payload, log_time_ns=log_time_ns, publish_time_ns=log_time_ns, sequence=sequence)
        saved += 1
        if side is not None and writer.chunks_written != chunks:
            side.caught_up(saved)

    yield sink
    writer.close()
    if side is not None:
        side.discard()


def journal_only(path: Path) -> Iterator[Sink]:
    """The journal's writes alone: what it adds to a recorder, without the chunk writer's noise."""
    side = Journal(path)
    types = {IMAGE_KEY: (IMAGE_TYPE, IMAGE_DEF), POSE_KEY: (POSE_TYPE, POSE_DEF)}

    def sink(key: str, payload: bytes, log_time_ns: int, sequence: int) -> None:
        msgtype, definition = types[key]
        side.write(key, msgtype, lambda _: definition, payload, log_time_ns=log_time_ns,
                   publish_time_ns=log_time_ns, sequence=sequence)

    yield sink
    side.discard()
    path.write_bytes(b"")  # nothing recorded: the table's file and loss columns say so


def plain(path: Path) -> Iterator[Sink]:
    writer = Writer(str(path), compression=CompressionType.ZSTD)  # default 1 MiB chunks
    writer.start(profile="ros2", library="bench")
    ids = {}
    for key, msgtype, msgdef in ((IMAGE_KEY, IMAGE_TYPE, IMAGE_DEF), (POSE_KEY, POSE_TYPE, POSE_DEF)):
        schema_id = writer.register_schema(msgtype, "ros2msg", msgdef.encode())
        ids[key] = writer.register_channel(key, "cdr", schema_id)

    def sink(key: str, payload: bytes, log_time_ns: int, sequence: int) -> None:
        writer.add_message(ids[key], log_time_ns, payload, log_time_ns, sequence)

    yield sink
    writer.finish()


def throughput(factory: Callable[[Path], Iterator[Sink]], path: Path, events: list[Event]) -> tuple[float, float]:
    """(wall s, CPU s of this process): CPU time is what a shared box does not inflate."""
    start, start_cpu = time.perf_counter(), time.process_time()
    steps = factory(path)
    sink = next(steps)
    for log_time_ns, key, sequence, payload in events:
        sink(key, payload, log_time_ns, sequence)
    next(steps, None)
    return time.perf_counter() - start, time.process_time() - start_cpu


def loss_windows_ms(
    factory: Callable[[Path], Iterator[Sink]], path: Path, events: list[Event]
) -> tuple[float, float, int]:
    """(worst, mean) log-time span a SIGKILL after any write would lose, and the chunk count."""
    on_disk: list[int] = []
    steps = factory(path)
    sink = next(steps)
    for log_time_ns, key, sequence, payload in events:
        sink(key, payload, log_time_ns, sequence)
        on_disk.append(os.stat(path).st_size)
    next(steps, None)
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    ends = [c.chunk_start_offset + c.chunk_length for c in chunks]
    windows = []
    for (log_time_ns, *_), size in zip(events, on_disk, strict=True):
        first_missing = bisect.bisect_right(ends, size)  # first chunk not fully on disk
        oldest_lost_ns = chunks[first_missing].message_start_time if first_missing < len(chunks) else None
        lost = log_time_ns - oldest_lost_ns if oldest_lost_ns is not None else 0
        windows.append(max(lost, 0) / 1e6)
    return max(windows), sum(windows) / len(windows), len(chunks)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated log time")
    parser.add_argument("--repeats", type=int, default=3, help="throughput runs per writer (best kept)")
    parser.add_argument("--ages-ms", type=float, nargs="*", default=[25.0],
                        help="further chunk ages to compare with the default")
    args = parser.parse_args()
    data_sets = (
        (f"{IMAGE_HZ} Hz images + {POSE_HZ} Hz poses", make_events(args.seconds)),
        (f"{POSE_HZ} Hz poses only", make_events(args.seconds, images=False)),
    )
    kib, age_ms = DEFAULT_CHUNK_SIZE // 1024, DEFAULT_MAX_CHUNK_AGE_NS / 1e6
    writers: list[tuple[str, Callable[[Path], Iterator[Sink]]]] = [(f"ours ({kib} KiB / {age_ms:g} ms)", ours)]
    for age in args.ages_ms:
        writers.append((f"ours ({kib} KiB / {age:g} ms)", partial(ours, max_chunk_age_ns=int(age * 1e6))))
    writers.append((f"ours ({kib} KiB / {age_ms:g} ms) + journal", partial(ours, journal=True)))
    writers.append(("journal alone (its added cost)", journal_only))
    writers.append(("mcap Writer (1 MiB chunks)", plain))
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_mcap_") as tmp:
        path = Path(tmp) / "out.mcap"
        for data_name, events in data_sets:
            payload_mb = sum(len(e[3]) for e in events) / 1e6
            for name, factory in writers:
                runs = [throughput(factory, path, events) for _ in range(args.repeats)]
                best_s, best_cpu_s = min(r[0] for r in runs), min(r[1] for r in runs)
                file_mb = path.stat().st_size / 1e6
                if factory is journal_only:
                    worst_ms = mean_ms = float("nan")
                    chunks = 0
                else:
                    worst_ms, mean_ms, chunks = loss_windows_ms(factory, path, events)
                if name.endswith("+ journal"):  # every message reached the OS in the journal first
                    worst_ms = mean_ms = 0.0
                rows.append(
                    (
                        data_name,
                        name,
                        str(chunks),
                        f"{file_mb:.1f}",
                        f"{payload_mb / best_s:.0f}",
                        f"{len(events) / best_s:.0f}",
                        f"{best_cpu_s * 1e3:.0f}",
                        f"{worst_ms:.1f}",
                        f"{mean_ms:.1f}",
                    )
                )
    print(f"CPU: {cpu_model()}")
    print(
        f"{args.seconds:g} s of log time; images {IMAGE_SHAPE[0] * IMAGE_SHAPE[1]} B, poses {POSE_BYTES} B;"
        " zstd; MB/s counts payload; ours includes fsync at close; CPU ms: user+system time of the"
        " whole write (best of the repeats)"
    )
    header = ("data", "writer", "chunks", "file MB", "MB/s", "msg/s", "CPU ms", "worst loss ms", "mean loss ms")
    table = [header, *rows]
    widths = [max(len(r[i]) for r in table) for i in range(len(header))]
    for row in table:
        cells = [c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))]
        print("  ".join(cells))


if __name__ == "__main__":
    main()
