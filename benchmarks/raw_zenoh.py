"""The raw zenoh-python baselines' shared parts (bench_load.py, bench_sustained.py): the router role,
the recorder stand-in (subscriber -> queue -> writer thread -> plain ``mcap.writer.Writer``), waiting
for a subscriber to match, and the plumbing of their child processes (spawn with a log, wait for a
line in it, read its ``stats`` line). Stopping one is ``sonoflow.procfs.stop_group``."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import zenoh
from mcap.writer import CompressionType, Writer

from sonoflow.mcapio import DEFAULT_CHUNK_SIZE
from sonoflow.messages import msgdef
from sonoflow.transport import GapCounter, open_client, open_router, raw_attachment, unpack_attachment

START_TIMEOUT_S = 60.0


def role_router(endpoint: str) -> int:
    """A zenoh router on ``endpoint`` until SIGTERM; prints ``ready`` once it listens."""
    session = open_router(endpoint)
    print("ready", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    while not done.wait(0.5):
        pass
    session.close()
    return 0


def role_writer(endpoint: str, out: str, namespace: str, keys: Mapping[str, str], library: str,
                publish_time_ns: Callable[[str, bytes, int], int]) -> int:
    """The recorder's raw twin: a subscriber to ``namespace/**`` -> unbounded queue -> writer thread ->
    plain mcap ``Writer`` (zstd, the recorder's chunk size), one channel per key of ``keys`` (key ->
    msgtype); ``publish_time_ns(key, payload, sequence)`` gives each record's publish time. Ends once
    every key's end marker came (or on SIGTERM), then prints ``stats``: written and missed (sequence
    gaps, a lost tail included) per key, and the queue's largest backlog. A sample without our
    attachment is not one of ours and is skipped."""
    session = open_client(endpoint)
    samples: queue.SimpleQueue[tuple[str, bytes, bytes | None, int] | None] = queue.SimpleQueue()
    gaps = GapCounter()
    written = dict.fromkeys(keys, 0)
    ended: set[str] = set()
    all_ended = threading.Event()
    max_backlog = 0
    stream = open(out, "wb")  # noqa: SIM115 - closed after finish below
    writer = Writer(stream, chunk_size=DEFAULT_CHUNK_SIZE, compression=CompressionType.ZSTD)
    writer.start(profile="ros2", library=library)
    channels = {}
    for key, msgtype in keys.items():
        schema = writer.register_schema(name=msgtype, encoding="ros2msg", data=msgdef(msgtype).encode())
        channels[key] = writer.register_channel(topic=key, message_encoding="cdr", schema_id=schema)

    def on_sample(sample: zenoh.Sample) -> None:
        samples.put((str(sample.key_expr), sample.payload.to_bytes(), raw_attachment(sample), time.time_ns()))

    def write_loop() -> None:
        nonlocal max_backlog
        while (item := samples.get()) is not None:
            max_backlog = max(max_backlog, samples.qsize())
            key, payload, raw_att, log_ns = item
            att = unpack_attachment(raw_att)
            if att is None:
                continue
            gaps.observe(key, att)
            if att.end_of_stream:
                ended.add(key)
                if ended >= set(keys):
                    all_ended.set()
                continue
            writer.add_message(channels[key], log_time=log_ns, data=payload, sequence=att.sequence,
                               publish_time=publish_time_ns(key, payload, att.sequence))
            written[key] += 1

    thread = threading.Thread(target=write_loop, daemon=True)
    thread.start()
    sub = session.declare_subscriber(f"{namespace}/**", on_sample)
    print("ready", flush=True)
    terminated = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: terminated.set())
    while not (all_ended.is_set() or terminated.is_set()):
        all_ended.wait(0.2)
    sub.undeclare()
    samples.put(None)
    thread.join()
    writer.finish()
    stream.close()
    print("stats " + json.dumps({"written": written, "missed": dict(gaps.missed), "max_backlog": max_backlog}),
          flush=True)
    session.close()
    return 0


def wait_matched(pubs: Iterable[zenoh.Publisher], timeout_s: float = START_TIMEOUT_S) -> bool:
    """Whether every publisher matched a subscriber within ``timeout_s``."""
    pubs = list(pubs)
    deadline = time.monotonic() + timeout_s
    # zenoh 1.10's stub says bool; at run time it is a MatchingStatus with .matching
    while not all(getattr(p.matching_status, "matching", p.matching_status) for p in pubs):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def spawn(argv: list[str], log: Path, cwd: Path | None = None) -> subprocess.Popen[bytes]:
    """Start ``argv`` in its own process group, stdout and stderr appended to ``log``, unbuffered."""
    with open(log, "ab") as out:
        return subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=cwd,
                                start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def wait_text(log: Path, proc: subprocess.Popen[bytes], text: str, timeout_s: float = START_TIMEOUT_S) -> None:
    """Block until ``text`` is in ``log``; a clear error with the log if ``proc`` ends or time runs out."""
    deadline = time.monotonic() + timeout_s
    while text not in log.read_text(errors="replace"):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{proc.args!r} did not print {text!r}:\n{log.read_text(errors='replace')}")
        time.sleep(0.02)


def stats_line(log: Path) -> dict[str, Any]:
    """The JSON a role printed after ``stats `` in ``log``."""
    for line in log.read_text(errors="replace").splitlines():
        if line.startswith("stats "):
            return dict(json.loads(line[6:]))
    raise RuntimeError(f"no stats in {log}:\n{log.read_text(errors='replace')}")
