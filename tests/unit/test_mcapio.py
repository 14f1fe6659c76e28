"""MCAP recording: round trips, interop with the official mcap library, crash loss, hostile files."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import zstandard
from mcap.reader import SeekingReader, make_reader
from mcap.writer import CompressionType, Writer

from sonoflow.errors import RecordingError
from sonoflow.mcapio import (
    DEFAULT_MAX_CHUNK_AGE_NS,
    MAX_CHUNK_UNCOMPRESSED_BYTES,
    MISSED_METADATA,
    Journal,
    RecordedMessage,
    RecordingWriter,
    format_info,
    journal_paths,
    read_recording,
    recover,
    summarize,
)

REPO_ROOT = Path(__file__).resolve().parents[2]
MAGIC = b"\x89MCAP0\r\n"
POSE_DEF = "float64 x\nfloat64 y\nfloat64 z\n"
IMAGE_DEF = "uint32 height\nuint32 width\nuint8[] data\n"
T0_NS = 1_000_000_000


def _write_sample(
    path: Path, count: int = 40, chunk_size: int = 256 * 1024, compression: str = "zstd"
) -> list[RecordedMessage]:
    """A small multi-chunk file with two keys, two types and metadata; returns what went in."""
    expected = []
    with RecordingWriter(path, chunk_size=chunk_size, compression=compression) as writer:
        writer.add_metadata("sonoflow.flow", {"yaml": "nodes:\n  - probe\n", "seed": "7"})
        writer.add_channel("rig/probe/image", "sensor_msgs/msg/Image", IMAGE_DEF)
        writer.add_channel("rig/robot/pose", "geometry_msgs/msg/Pose", POSE_DEF)
        for i in range(count):
            key, msgtype = (
                ("rig/probe/image", "sensor_msgs/msg/Image") if i % 2 else ("rig/robot/pose", "geometry_msgs/msg/Pose")
            )
            payload = bytes([i % 251]) * (10 + i)
            message = RecordedMessage(key, msgtype, T0_NS + i * 10_000_000, T0_NS + i, i // 2, payload)
            writer.write(
                key,
                memoryview(payload),
                log_time_ns=message.log_time_ns,
                publish_time_ns=message.publish_time_ns,
                sequence=message.sequence,
            )
            expected.append(message)
    return expected


def _top_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of every top-level record of a well-formed file."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(data) - len(MAGIC):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, opcode, length))
        pos += 9 + length
    return out


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _string(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


HANDMADE_CHUNK_AT = len(MAGIC) + 9 + 8 + 8  # after the Header of _handmade


def _handmade(chunk_records: bytes, declared_size: int, compression: str = "zstd") -> bytes:
    """Magic, Header, one Chunk whose compressed records and declared size we choose."""
    header = _record(0x01, _string("ros2") + _string("test"))
    chunk = _record(
        0x06,
        struct.pack("<QQQI", 0, 0, declared_size, 0)
        + _string(compression)
        + struct.pack("<Q", len(chunk_records))
        + chunk_records,
    )
    return MAGIC + header + chunk


def _read_all(path: Path) -> tuple[bool, list[RecordedMessage]]:
    recording = read_recording(path)
    messages = list(recording.messages())
    assert len(messages) == recording.message_count
    return recording.complete, messages


# --------------------------------------------------------------------------- round trips


def test_round_trip_keeps_everything(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    expected = _write_sample(path, chunk_size=512)
    recording = read_recording(path)
    assert recording.complete
    assert recording.note.startswith("complete: 40 messages in ")
    assert recording.channels == {
        "rig/probe/image": "sensor_msgs/msg/Image",
        "rig/robot/pose": "geometry_msgs/msg/Pose",
    }
    assert recording.msgdefs == {"sensor_msgs/msg/Image": IMAGE_DEF, "geometry_msgs/msg/Pose": POSE_DEF}
    assert recording.metadata["sonoflow.flow"] == {"yaml": "nodes:\n  - probe\n", "seed": "7"}
    assert recording.metadata[MISSED_METADATA] == {"rig/probe/image": "0", "rig/robot/pose": "0"}
    assert list(recording.messages()) == expected
    assert list(recording.messages(["rig/robot/pose"])) == [m for m in expected if m.key == "rig/robot/pose"]
    assert list(recording.messages([])) == []


def test_missed_counts_from_gaps_or_caller(tmp_path: Path) -> None:
    def record(path: Path, missed: dict[str, int] | None) -> dict[str, str]:
        writer = RecordingWriter(path)
        assert writer.add_channel("a", "std_msgs/msg/Empty", "") == writer.add_channel("a", "std_msgs/msg/Empty", "")
        writer.add_channel("b", "std_msgs/msg/Empty", "")
        for t, seq in enumerate([0, 1, 4, 5, 9]):  # 2 + 3 missing
            writer.write("a", b"", log_time_ns=t, publish_time_ns=t, sequence=seq)
        writer.write("b", b"", log_time_ns=9, publish_time_ns=9, sequence=2**32 + 3)
        writer.close(missed_per_key=missed)
        writer.close()  # idempotent
        return read_recording(path).metadata[MISSED_METADATA]

    assert record(tmp_path / "gaps.mcap", None) == {"a": "5", "b": "0"}
    assert record(tmp_path / "given.mcap", {"a": 1, "c": 2}) == {"a": "1", "b": "0", "c": "2"}
    (last,) = read_recording(tmp_path / "gaps.mcap").messages(["b"])
    assert last.sequence == 3  # u32 in the file


def test_writer_misuse_raises_recording_error(tmp_path: Path) -> None:
    writer = RecordingWriter(tmp_path / "m.mcap")
    writer.add_channel("a", "std_msgs/msg/String", "string data\n")
    with pytest.raises(RecordingError, match="no channel"):
        writer.write("b", b"", log_time_ns=0, publish_time_ns=0, sequence=0)
    with pytest.raises(RecordingError, match="recorded as"):
        writer.add_channel("a", "std_msgs/msg/Int32", "int32 data\n")
    with pytest.raises(RecordingError, match="different definition"):
        writer.add_channel("c", "std_msgs/msg/String", "string other\n")
    with pytest.raises(RecordingError, match="u64"):
        writer.write("a", b"", log_time_ns=-1, publish_time_ns=0, sequence=0)
    writer.close()
    with pytest.raises(RecordingError, match="closed"):
        writer.write("a", b"", log_time_ns=0, publish_time_ns=0, sequence=0)
    with pytest.raises(RecordingError, match="cannot create"):
        RecordingWriter(tmp_path / "no" / "such" / "dir.mcap")
    with pytest.raises(RecordingError, match="compression"):
        RecordingWriter(tmp_path / "x.mcap", compression="brotli")


# --------------------------------------------------------------------------- interop


def test_official_seeking_reader_reads_our_files(tmp_path: Path) -> None:
    path = tmp_path / "ours.mcap"
    expected = _write_sample(path, chunk_size=512)
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        assert isinstance(reader, SeekingReader)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(expected)
        topics = {c.id: c.topic for c in summary.channels.values()}
        counts = {topics[cid]: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert counts == {"rig/probe/image": 20, "rig/robot/pose": 20}
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        assert len(summary.chunk_indexes) > 3
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert metadata[MISSED_METADATA] == {"rig/probe/image": "0", "rig/robot/pose": "0"}
        assert metadata["sonoflow.flow"]["seed"] == "7"
        got = [
            (ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, ch, m in reader.iter_messages(log_time_order=False)
        ]
    assert got == [(m.key, m.log_time_ns, m.publish_time_ns, m.sequence, m.payload) for m in expected]


@pytest.mark.parametrize(
    ("compression", "chunked"),
    [
        (CompressionType.ZSTD, True),
        (CompressionType.LZ4, True),
        (CompressionType.NONE, True),
        (CompressionType.NONE, False),
    ],
)
def test_we_read_files_of_the_official_writer(tmp_path: Path, compression: CompressionType, chunked: bool) -> None:
    path = tmp_path / "theirs.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=300, compression=compression, use_chunking=chunked, enable_data_crcs=True)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        binary = writer.register_schema("pkg.Msg", "protobuf", b"\xff\xfe\x00")
        a = writer.register_channel("a", "cdr", schema, {"qos": "reliable"})
        b = writer.register_channel("b", "protobuf", binary)
        writer.add_metadata("m", {"k": "v"})
        writer.add_attachment(1, 2, "calib.yaml", "text/yaml", b"fx: 1\n")
        for i in range(50):
            writer.add_message(a if i % 3 else b, T0_NS + i, bytes([i]) * i, T0_NS - i, i)
        writer.finish()
    recording = read_recording(path)
    assert recording.complete
    assert recording.channels == {"a": "std_msgs/msg/String", "b": "pkg.Msg"}
    assert recording.msgdefs == {"std_msgs/msg/String": "string data\n"}  # binary schema has no text
    assert recording.metadata == {"m": {"k": "v"}}
    got = [(m.key, m.log_time_ns, m.publish_time_ns, m.sequence, m.payload) for m in recording.messages()]
    assert got == [("a" if i % 3 else "b", T0_NS + i, T0_NS - i, i, bytes([i]) * i) for i in range(50)]


# --------------------------------------------------------------------------- chunk rules


def test_chunks_finish_by_age_and_reach_the_os(tmp_path: Path) -> None:
    path = tmp_path / "age.mcap"
    writer = RecordingWriter(path)
    writer.add_channel("k", "std_msgs/msg/String", "string data\n")
    payload = bytes(range(256)) * 4  # 1 kB, far below the 256 KiB size rule
    for i in range(100):  # 10 ms apart: 1 s of log time
        writer.write("k", payload, log_time_ns=T0_NS + i * 10_000_000, publish_time_ns=0, sequence=i)
        if i == 49:
            live = read_recording(path)  # the writer is still open: no footer yet
            assert not live.complete and "truncated at byte" in live.note
            assert live.message_count >= 49 - 11
    writer.close()
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    spans = [ci.message_end_time - ci.message_start_time for ci in summary.chunk_indexes]
    per_chunk = DEFAULT_MAX_CHUNK_AGE_NS // 10_000_000 + 1  # messages 10 ms apart, the first and last included
    assert len(spans) == writer.chunks_written == -(-100 // per_chunk)
    assert max(spans) <= DEFAULT_MAX_CHUNK_AGE_NS


def test_chunks_finish_by_size(tmp_path: Path) -> None:
    path = tmp_path / "size.mcap"
    with RecordingWriter(path, chunk_size=4096, max_chunk_age_ns=10**18) as writer:
        writer.add_channel("k", "std_msgs/msg/String", "string data\n")
        for i in range(50):
            writer.write("k", b"z" * 1000, log_time_ns=T0_NS + i, publish_time_ns=0, sequence=i)
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    sizes = [ci.uncompressed_size for ci in summary.chunk_indexes]
    assert len(sizes) >= 12 and max(sizes) <= 4096 + 1100


def test_poll_finishes_an_old_chunk_in_quiet_periods(tmp_path: Path) -> None:
    with RecordingWriter(tmp_path / "p.mcap") as writer:
        writer.add_channel("k", "std_msgs/msg/String", "string data\n")
        writer.write("k", b"x", log_time_ns=T0_NS, publish_time_ns=0, sequence=0)
        assert not writer.poll(T0_NS + DEFAULT_MAX_CHUNK_AGE_NS - 1)
        assert writer.poll(T0_NS + DEFAULT_MAX_CHUNK_AGE_NS)
        assert not writer.poll(T0_NS + 900_000_000)  # nothing open
        assert read_recording(tmp_path / "p.mcap").message_count == 1


CHILD = textwrap.dedent(
    """
    import os, sys, time
    from sonoflow.mcapio import RecordingWriter

    writer = RecordingWriter(sys.argv[1])
    progress = os.open(sys.argv[2], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    writer.add_metadata("sonoflow.flow", {"yaml": "nodes: []\\n"})
    writer.add_channel("rig/robot/pose", "geometry_msgs/msg/Pose", "float64 x\\n")
    seq = 0
    while True:
        now_ns = time.monotonic_ns()
        writer.write("rig/robot/pose", seq.to_bytes(8, "little") * 6,
                     log_time_ns=now_ns, publish_time_ns=now_ns, sequence=seq)
        os.write(progress, f"{seq} {now_ns}\\n".encode())
        seq += 1
        time.sleep(1 / 450)
    """
)


def test_sigkill_loses_at_most_about_100_ms(tmp_path: Path) -> None:
    path, progress = tmp_path / "killed.mcap", tmp_path / "progress.txt"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(progress)], env=env, cwd=REPO_ROOT)
    try:
        deadline = time.monotonic() + 30
        while not (progress.exists() and progress.stat().st_size > 0):
            assert child.poll() is None, "writer child died"
            assert time.monotonic() < deadline, "writer child never started"
            time.sleep(0.02)
        time.sleep(1.0)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    lines = progress.read_text().split("\n")[:-1]  # a cut last line has no newline
    written = {int(seq): int(t) for seq, t in (line.split() for line in lines)}
    last_written = max(written)
    assert last_written > 50  # a loaded box may run the child slower than 450 Hz

    recording = read_recording(path)
    assert not recording.complete
    assert "truncated at byte" in recording.note
    assert recording.metadata["sonoflow.flow"] == {"yaml": "nodes: []\n"}
    kept = list(recording.messages())
    assert [m.sequence for m in kept] == list(range(len(kept)))
    last_kept = kept[-1].sequence
    lost = last_written - last_kept
    assert lost <= 0.150 * 450
    if lost:
        assert written[last_written] - written[last_kept + 1] <= 150_000_000

    fixed = tmp_path / "fixed.mcap"
    assert recover(path, fixed) == len(kept)
    with open(fixed, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(kept)
        assert sum(1 for _ in reader.iter_messages()) == len(kept)
        names = {m.name for m in reader.iter_metadata()}
    assert names == {"sonoflow.flow", "sonoflow.recovered"}
    again = read_recording(fixed)
    assert again.complete and list(again.messages()) == kept


def test_recover_rejects_missing_and_self(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="recording not found"):
        recover(tmp_path / "none.mcap", tmp_path / "out.mcap")
    path = tmp_path / "r.mcap"
    _write_sample(path)
    with pytest.raises(RecordingError, match="onto itself"):
        recover(path, path)


# --------------------------------------------------------------------------- hostile input


def test_truncation_at_every_offset_keeps_a_prefix(tmp_path: Path) -> None:
    original = tmp_path / "whole.mcap"
    expected = _write_sample(original, count=24, chunk_size=200)
    data = original.read_bytes()
    cut = tmp_path / "cut.mcap"
    kept_counts = set()
    for size in range(len(data)):
        cut.write_bytes(data[:size])
        if size < len(MAGIC):
            with pytest.raises(RecordingError):
                read_recording(cut)
            continue
        complete, messages = _read_all(cut)
        assert not complete
        assert messages == expected[: len(messages)]
        kept_counts.add(len(messages))
    assert len(kept_counts) > 5  # several chunk boundaries were crossed
    assert max(kept_counts) == len(expected)  # cut in the summary keeps everything
    mid = tmp_path / "mid.mcap"
    mid.write_bytes(data[: len(data) // 2])
    fixed = tmp_path / "fixed.mcap"
    kept = recover(mid, fixed)
    assert 0 < kept < len(expected)
    assert _read_all(fixed) == (True, expected[:kept])


def test_random_byte_flips_raise_only_recording_error(tmp_path: Path) -> None:
    original = tmp_path / "whole.mcap"
    _write_sample(original, count=24, chunk_size=200)
    data = np.frombuffer(original.read_bytes(), dtype=np.uint8)
    rng = np.random.default_rng(20240611)
    bad = tmp_path / "bad.mcap"
    outcomes = {"error": 0, "ok": 0}
    for _ in range(400):
        damaged = data.copy()
        for position in rng.integers(0, len(data), size=int(rng.integers(1, 4))):
            damaged[position] ^= int(rng.integers(1, 256))
        bad.write_bytes(damaged.tobytes())
        try:
            _read_all(bad)
            summarize(bad)
        except RecordingError as exc:
            assert str(bad) in str(exc)
            outcomes["error"] += 1
        else:
            outcomes["ok"] += 1
    assert outcomes["error"] > 200  # CRCs catch most damage


def test_hostile_record_length(tmp_path: Path) -> None:
    path = tmp_path / "h.mcap"
    _write_sample(path)
    data = bytearray(path.read_bytes())
    offset = next(off for off, op, _ in _top_records(bytes(data)) if op == 0x06)
    data[offset + 1 : offset + 9] = struct.pack("<Q", 2**63)
    path.write_bytes(data)
    with pytest.raises(RecordingError, match=rf"Chunk record at byte {offset}: claims a length of {2**63}"):
        read_recording(path)


def test_hostile_uncompressed_size(tmp_path: Path) -> None:
    path = tmp_path / "h.mcap"
    _write_sample(path)
    good = path.read_bytes()
    offset = next(off for off, op, _ in _top_records(good) if op == 0x06)
    size_at = offset + 9 + 16
    for declared, message in [
        (2**63, "over the"),
        (MAX_CHUNK_UNCOMPRESSED_BYTES, "inflate to"),  # allowed size, but the data is small
        (1, "inflate to more than"),
    ]:
        data = bytearray(good)
        data[size_at : size_at + 8] = struct.pack("<Q", declared)
        path.write_bytes(data)
        with pytest.raises(RecordingError, match=rf"Chunk record at byte {offset}: .*{message}"):
            read_recording(path)


def test_zip_bomb_is_stopped_at_the_declared_size(tmp_path: Path) -> None:
    path = tmp_path / "bomb.mcap"
    path.write_bytes(_handmade(zstandard.compress(b"\0" * (64 << 20)), declared_size=1000))
    with pytest.raises(
        RecordingError, match=rf"Chunk record at byte {HANDMADE_CHUNK_AT}: .*more than uncompressed_size=1000"
    ):
        read_recording(path)
    path.write_bytes(_handmade(b"not zstd at all", declared_size=10))
    with pytest.raises(RecordingError, match="zstd data is corrupt"):
        read_recording(path)
    path.write_bytes(_handmade(b"\x04\x22\x4d\x18garbage", declared_size=10, compression="lz4"))
    with pytest.raises(RecordingError, match="lz4 data is corrupt"):
        read_recording(path)
    path.write_bytes(_handmade(b"", declared_size=0, compression="brotli"))
    with pytest.raises(RecordingError, match="unsupported chunk compression 'brotli'"):
        read_recording(path)
    inner = _record(0x05, struct.pack("<HIQQ", 9, 0, 0, 0))  # a message on an unknown channel
    path.write_bytes(_handmade(inner, declared_size=len(inner), compression=""))
    with pytest.raises(
        RecordingError, match=rf"offset 0 in the Chunk at byte {HANDMADE_CHUNK_AT}: unknown channel id 9"
    ):
        read_recording(path)


def test_hostile_strings_and_crcs(tmp_path: Path) -> None:
    path = tmp_path / "flat.mcap"
    with open(path, "wb") as stream:  # unchunked: the Channel record sits at top level
        writer = Writer(stream, use_chunking=False)
        writer.start("ros2", "test")
        writer.register_channel("topic", "cdr", 0)
        writer.add_message(1, 5, b"payload", 5, 0)
        writer.finish()
    good = path.read_bytes()
    offset = next(off for off, op, _ in _top_records(good) if op == 0x04)
    topic_len_at = offset + 9 + 4
    data = bytearray(good)
    data[topic_len_at : topic_len_at + 4] = struct.pack("<I", 0xFFFFFFFF)
    path.write_bytes(data)
    with pytest.raises(RecordingError, match=rf"Channel record at byte {offset}: topic needs 4294967295 bytes"):
        read_recording(path)
    data = bytearray(good)
    data[topic_len_at + 4] = 0xFF  # first byte of "topic"
    path.write_bytes(data)
    with pytest.raises(RecordingError, match=rf"Channel record at byte {offset}: topic is not valid UTF-8"):
        read_recording(path)
    data = bytearray(good)
    data[-len(MAGIC) - 1] ^= 0xFF  # the Footer's summary CRC
    path.write_bytes(data)
    with pytest.raises(RecordingError, match="summary CRC"):
        read_recording(path)

    chunked = tmp_path / "plain.mcap"
    _write_sample(chunked, compression="none")
    data = bytearray(chunked.read_bytes())
    offset = next(off for off, op, _ in _top_records(bytes(data)) if op == 0x06)
    records_at = offset + 9 + 8 + 8 + 8 + 4 + 4 + 8  # times, size, crc, "" compression, length
    data[records_at + 30] ^= 0x01
    chunked.write_bytes(data)
    with pytest.raises(RecordingError, match=rf"Chunk record at byte {offset}: uncompressed CRC"):
        read_recording(chunked)


def test_missing_empty_and_foreign_files(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=f"recording not found: {tmp_path / 'nope.mcap'}"):
        read_recording(tmp_path / "nope.mcap")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match="empty file"):
        read_recording(empty)
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"#ROSBAG V2.0\n" + bytes(100))
    with pytest.raises(RecordingError, match="not an MCAP recording"):
        summarize(foreign)
    with pytest.raises(RecordingError, match="cannot open"):
        read_recording(tmp_path)
    headless = tmp_path / "headless.mcap"
    headless.write_bytes(MAGIC + _record(0x0C, _string("m") + struct.pack("<I", 0)))
    with pytest.raises(RecordingError, match="byte 8: the first record must be a Header"):
        read_recording(headless)
    extra = tmp_path / "extra.mcap"
    _write_sample(extra)
    extra.write_bytes(extra.read_bytes() + b"junk")
    with pytest.raises(RecordingError, match="4 unexpected bytes after the closing magic"):
        read_recording(extra)


def test_unknown_opcodes_are_skipped(tmp_path: Path) -> None:
    path = tmp_path / "u.mcap"
    expected = _write_sample(path)
    data = path.read_bytes()
    offset = next(off for off, op, _ in _top_records(data) if op == 0x06)
    data_end = next(off for off, op, _ in _top_records(data) if op == 0x0F)
    private = _record(0x80, b"vendor data") + _record(0x42, b"")
    path.write_bytes(data[:offset] + private + data[offset:data_end])
    recording = read_recording(path)
    assert not recording.complete and "no Footer" in recording.note
    assert list(recording.messages()) == expected


# --------------------------------------------------------------------------- summary


def test_summarize_and_format_info(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with RecordingWriter(path) as writer:
        writer.add_metadata("sonoflow.run", {"git": "abc123", "seed": "42"})
        writer.add_channel("rig/probe/image", "sensor_msgs/msg/Image", IMAGE_DEF)
        writer.add_channel("rig/robot/pose", "geometry_msgs/msg/Pose", POSE_DEF)
        events = [(T0_NS + i * 1_000_000_000 // 30, "rig/probe/image", i) for i in range(300)]
        events += [(T0_NS + 500_000_000 + i * 10_000_000, "rig/robot/pose", i) for i in range(200)]
        for log_ns, key, seq in sorted(events):
            writer.write(key, b"\0" * 64, log_time_ns=log_ns, publish_time_ns=log_ns, sequence=seq)
        writer.close(missed_per_key={"rig/probe/image": 3, "rig/robot/pose": 0})
    info = summarize(path)
    assert info.complete and info.message_count == 500
    assert info.start_ns == T0_NS
    assert info.end_ns == T0_NS + 299 * 1_000_000_000 // 30
    assert info.duration_s == pytest.approx(9.9667, abs=1e-3)
    stats = {k.key: k for k in info.keys}
    image, pose = stats["rig/probe/image"], stats["rig/robot/pose"]
    assert (image.count, image.missed, image.msgtype) == (300, 3, "sensor_msgs/msg/Image")
    assert image.rate_hz == pytest.approx(30.0, rel=1e-6)
    assert (pose.count, pose.missed) == (200, 0)
    assert pose.rate_hz == pytest.approx(100.0, rel=1e-9)
    assert pose.first_log_time_ns == T0_NS + 500_000_000
    assert info.metadata["sonoflow.run"]["git"] == "abc123"
    text = format_info(info)
    assert "complete: 500 messages" in text
    assert "9.967 s" in text
    image_row = next(line for line in text.splitlines() if line.startswith("rig/probe/image"))
    assert image_row.split() == ["rig/probe/image", "sensor_msgs/msg/Image", "300", "30.00", "3", "0.000", "9.967"]
    assert "sonoflow.run: git=abc123, seed=42" in text


def test_summarize_a_killed_file(tmp_path: Path) -> None:
    path = tmp_path / "k.mcap"
    _write_sample(path, count=40, chunk_size=300)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    info = summarize(path)
    assert not info.complete
    assert "INCOMPLETE, truncated at byte" in format_info(info)
    assert 0 < info.message_count < 40
    assert all(k.missed == 0 for k in info.keys)  # no sonoflow.missed in a killed file


def test_data_section_crc_is_checked(tmp_path: Path) -> None:
    path = tmp_path / "crc.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, use_chunking=False, enable_data_crcs=True)
        writer.start("ros2", "test")
        writer.register_channel("topic", "cdr", 0)
        writer.add_message(1, 5, b"payload", 5, 0)
        writer.finish()
    data = bytearray(path.read_bytes())
    data_end = next(off for off, op, _ in _top_records(bytes(data)) if op == 0x0F)
    assert struct.unpack_from("<I", data, data_end + 9)[0] == zlib.crc32(bytes(data[:data_end]))
    assert read_recording(path).complete
    data[data_end - 2] ^= 0x20  # last payload byte of the unchunked message
    path.write_bytes(data)
    with pytest.raises(RecordingError, match=rf"DataEnd record at byte {data_end}: data section CRC"):
        read_recording(path)


# -- the side journal (what the recorder writes in Zenoh's callback, so a SIGKILL loses less) -----
JOURNAL_CHILD = textwrap.dedent(
    """
    import os, sys, time
    from sonoflow.mcapio import Journal, RecordingWriter

    writer = RecordingWriter(sys.argv[1], chunk_size=2000, max_chunk_age_ns=10**12)  # ~25 messages a chunk
    journal = Journal(sys.argv[1], rotate_bytes=1500)
    writer.add_channel("rig/robot/pose", "geometry_msgs/msg/Pose", "float64 x\\n")
    for seq in range(int(sys.argv[3])):  # as sonoflow/recorder.py: the journal first, the chunk after
        log_ns = 10**9 + seq * 10**6
        payload = seq.to_bytes(8, "little") * 6
        journal.write("rig/robot/pose", "geometry_msgs/msg/Pose", lambda _: "float64 x\\n", payload,
                      log_time_ns=log_ns, publish_time_ns=log_ns, sequence=seq)
        chunks = writer.chunks_written
        writer.write("rig/robot/pose", payload, log_time_ns=log_ns, publish_time_ns=log_ns, sequence=seq)
        if writer.chunks_written != chunks:
            journal.caught_up(seq + 1)
    open(sys.argv[2], "w").write("written")
    time.sleep(600)  # the open chunk stays in memory until the SIGKILL
    """
)


def test_sigkill_with_the_journal_loses_nothing_that_was_written(tmp_path: Path) -> None:
    """The open chunk dies with the process; the journal gives it back, and old generations were
    deleted on the way."""
    path, ready, count = tmp_path / "killed.mcap", tmp_path / "ready", 140
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    child = subprocess.Popen([sys.executable, "-c", JOURNAL_CHILD, str(path), str(ready), str(count)], env=env,
                             cwd=REPO_ROOT)
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            assert child.poll() is None, "writer child died"
            assert time.monotonic() < deadline, "writer child did not finish writing"
            time.sleep(0.02)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    journals = journal_paths(path)
    assert journals and journals[0].name != f"{path.name}.journal-0"  # rotated, and the first one released
    in_chunks = len(list(read_recording(path).messages()))
    assert 0 < in_chunks < count  # some chunks were finished, the last one was open
    fixed = tmp_path / "fixed.mcap"
    assert recover(path, fixed) == count
    again = read_recording(fixed)
    assert again.complete
    assert [m.sequence for m in again.messages()] == list(range(count))  # no gap, no duplicate
    assert f"{count - in_chunks} more messages from its journal" in again.metadata["sonoflow.recovered"]["note"]
    with open(fixed, "rb") as stream:  # the recovered file is a plain indexed MCAP
        reader = make_reader(stream, validate_crcs=True)
        assert sum(1 for _ in reader.iter_messages()) == count


def _journal_with(path: Path, count: int, **kwargs: int) -> Journal:
    journal = Journal(path, **kwargs)
    for i in range(count):
        journal.write("rig/probe/image" if i % 3 else "rig/robot/pose",
                      "sensor_msgs/msg/Image" if i % 3 else "geometry_msgs/msg/Pose",
                      lambda t: IMAGE_DEF if t == "sensor_msgs/msg/Image" else POSE_DEF, bytes([i]) * 100,
                      log_time_ns=T0_NS + i, publish_time_ns=T0_NS + i, sequence=i)
    return journal


def test_journal_generations_go_only_once_the_recording_holds_them(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    stale = tmp_path / "rec.mcap.journal-7"
    stale.write_bytes(b"a previous run's")
    journal = _journal_with(path, 10, rotate_bytes=500)
    assert not stale.exists()  # a new recording at the path is not mixed with an old journal
    journal.caught_up(3)  # rotates (over 500 bytes); generation 0 still holds items 4..10
    assert [p.name for p in journal.generations] == ["rec.mcap.journal-0", "rec.mcap.journal-1"]
    journal.caught_up(9)
    assert [p.name for p in journal.generations] == ["rec.mcap.journal-0", "rec.mcap.journal-1"]
    journal.caught_up(10)  # everything of generation 0 is in the recording now
    assert [p.name for p in journal.generations] == ["rec.mcap.journal-1"] == [p.name for p in journal_paths(path)]
    journal.discard()
    assert journal_paths(path) == []
    with pytest.raises(RecordingError, match="already discarded"):
        journal.caught_up(10)


def test_a_journal_is_an_mcap_stream_and_a_cut_one_is_read_up_to_the_cut(tmp_path: Path) -> None:
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Header, Message, Schema
    from mcap.stream_reader import StreamReader

    path = tmp_path / "rec.mcap"
    _journal_with(path, 10)
    (journal,) = journal_paths(path)
    kinds = []
    with open(journal, "rb") as stream, pytest.raises(EndOfFile):  # no Footer: the recorder was killed
        for record in StreamReader(stream, skip_magic=False).records:
            kinds.append(type(record))
    assert kinds[0] is Header and kinds.count(Schema) == 2 and kinds.count(Channel) == 2
    assert kinds.count(Message) == 10
    data = journal.read_bytes()
    journal.write_bytes(data[: len(data) - 50])  # cut inside the last Message
    with RecordingWriter(path) as writer:  # a recording that died before its first chunk...
        writer.add_channel("rig/robot/pose", "geometry_msgs/msg/Pose", POSE_DEF)
    data = path.read_bytes()
    path.write_bytes(data[: data.index(b"\x0f")])  # ...cut before DataEnd: no chunk, no footer
    fixed = tmp_path / "fixed.mcap"
    assert recover(path, fixed) == 9
    got = read_recording(fixed)
    assert sorted(m.sequence for m in got.messages()) == list(range(9))
    assert got.channels == {"rig/robot/pose": "geometry_msgs/msg/Pose", "rig/probe/image": "sensor_msgs/msg/Image"}


def test_a_complete_recording_ignores_a_stray_journal(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    expected = _write_sample(path, count=6)
    _journal_with(path, 4)
    assert recover(path, tmp_path / "fixed.mcap") == len(expected)
