"""Mutation fuzzing of the two readers that take bytes from outside: MCAP recordings and OpenIGTLink streams.

Issue 13, "Bad input": for ``--seconds`` per target, real inputs are truncated, bit-flipped, have bytes
inserted or deleted, or get a declared size (MCAP record/chunk lengths, IGTL body sizes, extended-header
and image sizes) rewritten to 2**63-ish or to past the end of the data.  Each target runs in one child
process with its address space capped (``RLIMIT_AS``) and every case under an alarm, so a hang, a
MemoryError (a huge declared size allocated) or a crash of the child is a finding, like any exception
that is not ours.  Case ``i`` of ``--seed s`` is mutated by ``default_rng([s, target, i])`` alone, so
``--replay mcap:123`` reproduces it with its traceback.

    .venv/bin/python -m benchmarks.fuzz_readers --seconds 60 --seed 0 --out /tmp/fuzz
"""

from __future__ import annotations

import argparse
import atexit
import io
import multiprocessing as mp
import resource
import shutil
import signal
import struct
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.procfs import cpu_model
from sonoflow.errors import SonoflowError

REPO = Path(__file__).resolve().parents[1]
REFERENCE = REPO / "recordings" / "reference-demo.mcap"
TARGETS = ("mcap", "igtl")
MUTATIONS = ("truncate", "flip", "insert", "delete", "huge")
MAX_REPRODUCERS = 5


class Hang(BaseException):
    """The per-case alarm fired; a BaseException so no reader's ``except Exception`` can swallow it."""


def _alarm(signum: int, frame: Any) -> None:
    raise Hang


# --------------------------------------------------------------------------- mutations


def huge_values(width: int, data_len: int, rng: np.random.Generator) -> int:
    """A declared size that must not be believed: near 2**63, all ones, or just past the end of the data."""
    top = (1 << (8 * width)) - 1
    choices = [top, top >> 1, (top >> 1) + 1, data_len + int(rng.integers(1, 4096)), data_len * 4 + 7]
    return int(choices[int(rng.integers(len(choices)))]) & top


def mutate(data: bytes, sizes: list[tuple[int, int, str]], rng: np.random.Generator) -> tuple[str, bytes]:
    """One mutation of ``data``; ``sizes`` are the (offset, width, byte order) of its declared-size fields."""
    how = MUTATIONS[int(rng.integers(len(MUTATIONS)))]
    out = bytearray(data)
    if how == "truncate":
        return how, bytes(out[: int(rng.integers(0, len(out)))])
    if how == "flip":
        for bit in rng.integers(0, len(out) * 8, size=int(rng.integers(1, 17))):
            out[int(bit) // 8] ^= 1 << int(bit % 8)
    elif how == "insert":
        for _ in range(int(rng.integers(1, 5))):
            at = int(rng.integers(0, len(out) + 1))
            out[at:at] = rng.integers(0, 256, size=int(rng.integers(1, 65)), dtype=np.uint8).tobytes()
    elif how == "delete":
        for _ in range(int(rng.integers(1, 5))):
            at = int(rng.integers(0, len(out)))
            del out[at : at + int(rng.integers(1, 65))]
    else:
        for _ in range(int(rng.integers(1, 3))):
            if sizes and rng.random() < 0.85:
                offset, width, order = sizes[int(rng.integers(len(sizes)))]
            else:  # an arbitrary aligned word: a length field the map does not know about
                width, order = 8, "little"
                offset = int(rng.integers(0, max(1, len(out) - 8)))
            value = huge_values(width, len(out), rng)
            out[offset : offset + width] = value.to_bytes(width, order)  # type: ignore[arg-type]
    return how, bytes(out)


# --------------------------------------------------------------------------- MCAP seeds


_REC = struct.Struct("<BQ")


def mcap_records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, offset, length) of the top-level records of a well-formed file."""
    out, pos = [], 8
    while pos + _REC.size <= len(data) - 8:
        opcode, length = _REC.unpack_from(data, pos)
        out.append((opcode, pos, length))
        pos += _REC.size + length
    return out


def mcap_sizes(data: bytes) -> list[tuple[int, int, str]]:
    """Declared sizes: every record length, a chunk's uncompressed_size and records length, and the
    record lengths inside an uncompressed chunk."""
    sizes: list[tuple[int, int, str]] = []
    for opcode, pos, _length in mcap_records(data):
        sizes.append((pos + 1, 8, "little"))
        if opcode != 0x06:
            continue
        body = pos + _REC.size
        sizes.append((body + 16, 8, "little"))  # uncompressed_size
        (clen,) = struct.unpack_from("<I", data, body + 28)
        compression = data[body + 32 : body + 32 + clen]
        records_at = body + 32 + clen
        sizes.append((records_at, 8, "little"))
        if compression == b"":
            (rlen,) = struct.unpack_from("<Q", data, records_at)
            inner, end = records_at + 8, records_at + 8 + rlen
            while inner + _REC.size <= end:
                sizes.append((inner + 1, 8, "little"))
                inner += _REC.size + _REC.unpack_from(data, inner)[1]
    return sizes


def without_crcs(data: bytes) -> bytes:
    """The same file with its CRCs zeroed (MCAP: 0 means "not computed"), so mutations reach the
    record parsing instead of stopping at the first checksum."""
    out = bytearray(data)
    for opcode, pos, _length in mcap_records(data):
        body = pos + _REC.size
        if opcode == 0x06:
            out[body + 24 : body + 28] = bytes(4)
        elif opcode == 0x0F:
            out[body : body + 4] = bytes(4)
        elif opcode == 0x02:
            out[body + 16 : body + 20] = bytes(4)
    return bytes(out)


def small_recording(path: Path) -> bytes:
    """A small uncompressed recording (images, poses, metadata) made here, so flips hit records directly."""
    from sonoflow.mcapio import RecordingWriter
    from sonoflow.messages import Point, Pose, PoseStamped, Quaternion, encode, header, image_from_array, msgdef

    with RecordingWriter(path, compression="none", chunk_size=2048) as writer:
        writer.add_channel("image", "sensor_msgs/msg/Image", msgdef("sensor_msgs/msg/Image"))
        writer.add_channel("probe_pose", "geometry_msgs/msg/PoseStamped", msgdef("geometry_msgs/msg/PoseStamped"))
        writer.add_metadata("fuzz", {"what": "seed recording", "frames": "6"})
        for i in range(6):
            stamp_ns = 1_000_000 * (i + 1)
            pixels = (np.arange(12 * 16, dtype=np.uint16).reshape(12, 16) * (i + 1)).astype(np.uint8)
            writer.write("image", bytes(encode(image_from_array(pixels, stamp_ns=stamp_ns, frame_id="probe"))),
                         log_time_ns=stamp_ns, publish_time_ns=stamp_ns, sequence=i)
            pose = PoseStamped(header=header(stamp_ns, "patient"),
                               pose=Pose(position=Point(x=0.01 * i, y=0.0, z=0.1),
                                         orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))
            writer.write("probe_pose", bytes(encode(pose)), log_time_ns=stamp_ns, publish_time_ns=stamp_ns,
                         sequence=i)
    return path.read_bytes()


def read_all(path: Path) -> int:
    """What a consumer does with a recording: open it, stream every message, decode it (and its pixels)."""
    from sonoflow.mcapio import read_recording
    from sonoflow.messages import array_from_image, decode

    recording = read_recording(path)
    count = 0
    for message in recording.messages():
        msg = decode(message.payload, message.msgtype)
        if message.msgtype == "sensor_msgs/msg/Image":
            array_from_image(msg)
        count += 1
    return count


# --------------------------------------------------------------------------- OpenIGTLink seeds


def igtl_stream() -> tuple[bytes, list[tuple[int, int, str]]]:
    """Real messages packed by pyigtl (v1 and v2 headers, IMAGE, TRANSFORM, STRING) and their size fields."""
    import pyigtl

    messages: list[Any] = []
    pixels = (np.arange(24 * 32) % 251).astype(np.uint8).reshape(1, 24, 32)
    messages.append(pyigtl.ImageMessage(pixels, device_name="Image_Reference", timestamp=1.5))
    wide = (np.arange(10 * 9, dtype=np.uint16) * 300).reshape(1, 10, 9)
    v2 = pyigtl.ImageMessage(wide, device_name="Image_Reference", timestamp=1.6)
    v2.header_version = 2
    v2.metadata = {"Probe": "L8-3", "DepthMm": "40"}
    messages.append(v2)
    matrix = np.eye(4)
    matrix[:3, 3] = (10.0, -5.0, 120.0)
    messages.append(pyigtl.TransformMessage(matrix, device_name="ProbeToReference", timestamp=1.7))
    t2 = pyigtl.TransformMessage(matrix, device_name="ProbeToReference", timestamp=1.8)
    t2.header_version = 2
    t2.metadata = {"Status": "OK"}
    messages.append(t2)
    messages.append(pyigtl.StringMessage("hello", device_name="Text"))
    stream, sizes = b"", []
    for msg in messages:
        packed = msg.pack()
        at = len(stream)
        sizes.append((at + 42, 8, "big"))  # body_size
        content = at + 58
        if msg.header_version >= 2:
            sizes += [(at + 58, 2, "big"), (at + 60, 2, "big"), (at + 62, 4, "big")]
            content += struct.unpack_from(">H", packed, 58)[0]
        if msg.message_type == "IMAGE":
            sizes += [(content + off, 2, "big") for off in (6, 8, 10, 66, 68, 70)]  # size ijk, subvolume
        stream += packed
    return stream, sizes


class ByteSocket:
    """The socket the reader expects, over bytes: pieces of varying size, then a closed connection."""

    def __init__(self, data: bytes, rng: np.random.Generator) -> None:
        self._data = io.BytesIO(data)
        self._rng = rng

    def recv_into(self, buf: memoryview) -> int:
        piece = self._data.read(min(len(buf), int(self._rng.integers(1, 8192))))
        buf[: len(piece)] = piece
        return len(piece)


def read_igtl(data: bytes, rng: np.random.Generator) -> int:
    """What the inbound bridge does with a stream (CRC check off, as by default): frame every message,
    parse IMAGE and TRANSFORM into the published messages.  A malformed message is skipped (counted, as
    the operator does); an unframeable header ends the stream with our error."""
    from operators.bridges.openigtlink import (
        ConnectionClosed,
        IgtlFormatError,
        IgtlReader,
        image_messages,
        parse_image,
        parse_transform,
        pose_message,
    )

    reader = IgtlReader(ByteSocket(data, rng))  # type: ignore[arg-type]
    count, skipped = 0, None
    while True:
        try:
            got = reader.read()
        except ConnectionClosed:
            break
        assert got is not None, "a socket that never times out gave no message"
        head, body = got
        count += 1
        try:
            if head.message_type == "IMAGE":
                image_messages(parse_image(head, body), stamp_ns=head.timestamp_ns, frame_id="probe",
                               geometry="linear", centre_frequency_hz=7.5e6)
            elif head.message_type == "TRANSFORM":
                pose_message(parse_transform(head, body), stamp_ns=head.timestamp_ns, frame_id="patient")
        except IgtlFormatError as exc:
            skipped = exc
    if skipped is not None:
        raise skipped
    return count


# --------------------------------------------------------------------------- cases


@dataclass
class Target:
    name: str
    seeds: list[bytes]
    sizes: list[list[tuple[int, int, str]]]
    run: Callable[[bytes, np.random.Generator], int]


@cache
def target(name: str) -> Target:
    """Seeds and reader of one target (built once per process)."""
    if name == "mcap":
        work = Path(tempfile.mkdtemp(prefix="fuzz-readers-"))
        atexit.register(shutil.rmtree, work, ignore_errors=True)  # forked children leave via os._exit
        reference = REFERENCE.read_bytes()
        small = small_recording(work / "small.mcap")
        seeds = [reference, without_crcs(reference), small, without_crcs(small)]
        case_path = work / "case.mcap"

        def run(data: bytes, rng: np.random.Generator) -> int:
            case_path.write_bytes(data)
            return read_all(case_path)

        return Target(name, seeds, [mcap_sizes(seed) for seed in seeds], run)
    stream, sizes = igtl_stream()
    return Target(name, [stream], [sizes], read_igtl)


def case_input(t: Target, seed: int, index: int) -> tuple[np.random.Generator, str, bytes]:
    rng = np.random.default_rng([seed, TARGETS.index(t.name), index])
    which = int(rng.integers(len(t.seeds)))
    how, data = mutate(t.seeds[which], t.sizes[which], rng)
    return rng, f"seed file {which}, {how}", data


@dataclass
class Tally:
    target: str
    cases: int = 0
    ok: int = 0
    ours: Counter[str] = field(default_factory=Counter)
    foreign: int = 0
    findings: list[str] = field(default_factory=list)
    hangs: int = 0
    memory: int = 0
    crashed: str = ""
    rss_growth_mib: float = 0.0
    seconds: float = 0.0

    @property
    def failures(self) -> int:
        return self.foreign + self.hangs + self.memory + bool(self.crashed)


def _vm_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


def fuzz(name: str, seed: int, seconds: float, case_s: float, memory_mib: int, out: Path | None,
         progress: Any = None) -> Tally:
    """Run cases of one target until ``seconds`` pass; in the calling process (a child of :func:`main`)."""
    t = target(name)
    tally = Tally(name)
    if memory_mib:
        limit = _vm_bytes() + memory_mib * 1024 * 1024
        resource.setrlimit(resource.RLIMIT_AS, (limit, resource.getrlimit(resource.RLIMIT_AS)[1]))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    previous = signal.signal(signal.SIGALRM, _alarm)
    start = time.monotonic()
    try:
        while time.monotonic() - start < seconds:
            index = tally.cases
            if progress is not None:
                progress.value = index
            rng, what, data = case_input(t, seed, index)
            tally.cases += 1
            finding = ""
            signal.setitimer(signal.ITIMER_REAL, case_s)
            try:
                t.run(data, rng)
                tally.ok += 1
            except SonoflowError as exc:
                tally.ours[type(exc).__name__] += 1
            except Hang:
                tally.hangs += 1
                finding = f"hang (no answer in {case_s:g} s)"
            except MemoryError:
                tally.memory += 1
                finding = "MemoryError (allocated past the address-space cap)"
            except Exception as exc:  # the finding itself: anything that is not ours
                tally.foreign += 1
                finding = f"{type(exc).__name__}: {exc}"
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            if finding and len(tally.findings) < MAX_REPRODUCERS:
                line = f"{name} case {index} (--seed {seed} --replay {name}:{index}; {what}): {finding}"
                tally.findings.append(line)
                print(line, file=sys.stderr, flush=True)
                if out is not None:
                    out.mkdir(parents=True, exist_ok=True)
                    (out / f"{name}-seed{seed}-case{index}.bin").write_bytes(data)
    finally:
        signal.signal(signal.SIGALRM, previous)
    tally.seconds = time.monotonic() - start
    tally.rss_growth_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    return tally


def _child(name: str, args: argparse.Namespace, progress: Any, conn: Any) -> None:
    warnings.simplefilter("error")  # as under pytest: a reader warning on hostile input is a finding too
    conn.send(fuzz(name, args.seed, args.seconds, args.case_s, args.memory_mib, args.out, progress))
    conn.close()


def run_target(name: str, args: argparse.Namespace) -> Tally:
    """One target in a forked child, so the address-space cap and a crash stay there."""
    ctx = mp.get_context("fork")
    progress = ctx.Value("q", -1)
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_child, args=(name, args, progress, send))
    child.start()
    send.close()
    try:
        tally: Tally = receive.recv()
    except EOFError:
        tally = Tally(name, cases=progress.value + 1)
    child.join()
    if child.exitcode:
        tally.crashed = f"child exited with {child.exitcode} during case {progress.value}"
    return tally


def replay(spec: str, seed: int) -> None:
    """Run one case in this process and let whatever it raises through, traceback and all."""
    name, index = spec.split(":")
    t = target(name)
    rng, what, data = case_input(t, seed, int(index))
    print(f"{name} case {index}, {what}, {len(data)} bytes")
    try:
        print(f"read {t.run(data, rng)} messages")
    except SonoflowError as exc:
        print(f"our error: {type(exc).__name__}: {exc}")
    except Exception:
        traceback.print_exc()
        raise SystemExit(1) from None


ALLOWED = {"mcap": "RecordingError, MessageError", "igtl": "IgtlFormatError (an OperatorError); end of stream"}


def print_table(tallies: list[Tally], args: argparse.Namespace) -> None:
    print(f"CPU: {cpu_model()}")
    print(f"mutation fuzzing, seed {args.seed}, {args.seconds:g} s per target, {args.case_s:g} s per case, "
          f"address space capped at +{args.memory_mib} MiB")
    print(f"{'target':7s} {'cases':>7s} {'ok':>6s} {'ours':>6s} {'foreign':>7s} {'hangs':>5s} {'memory':>6s} "
          f"{'crash':>5s} {'cases/s':>8s} {'peak RSS +MiB':>13s}  our errors seen")
    for t in tallies:
        ours = ", ".join(f"{k} {v}" for k, v in t.ours.most_common()) or "-"
        print(f"{t.target:7s} {t.cases:7d} {t.ok:6d} {sum(t.ours.values()):6d} {t.foreign:7d} {t.hangs:5d} "
              f"{t.memory:6d} {'yes' if t.crashed else 'no':>5s} {t.cases / max(t.seconds, 1e-9):8.1f} "
              f"{t.rss_growth_mib:13.1f}  {ours}")
    print("allowed: " + "; ".join(f"{k}: {v}" for k, v in ALLOWED.items()))
    print("baseline: the unmutated seeds read with no error (ok) in every target")
    for t in tallies:
        for line in t.findings:
            print(f"  {line}")
        if t.crashed:
            print(f"  {t.target}: {t.crashed}")


def check_seeds() -> None:
    """The trivial baseline: every unmutated seed reads cleanly, so a finding is the mutation's doing."""
    for name in TARGETS:
        t = target(name)
        for i, data in enumerate(t.seeds):
            if t.run(data, np.random.default_rng(0)) == 0:
                raise SystemExit(f"{name} seed {i} holds no messages: nothing to fuzz")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="per target")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--targets", nargs="+", choices=TARGETS, default=list(TARGETS))
    parser.add_argument("--case-s", type=float, default=10.0, help="alarm per case: longer is a hang")
    parser.add_argument("--memory-mib", type=int, default=1024, help="address space a case may add (0: no cap)")
    parser.add_argument("--out", type=Path, help="save the mutated bytes of the first findings here")
    parser.add_argument("--replay", metavar="TARGET:CASE", help="run one case here, with its traceback")
    args = parser.parse_args(argv)
    if args.replay:
        replay(args.replay, args.seed)
        return 0
    check_seeds()
    tallies = [run_target(name, args) for name in args.targets]
    print_table(tallies, args)
    return 1 if any(t.failures for t in tallies) else 0


if __name__ == "__main__":
    raise SystemExit(main())
