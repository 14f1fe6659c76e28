"""MCAP recordings: a crash-tolerant writer, a hostile-input-safe reader, recovery, summary.

The writer produces what ROS 2 tooling expects (profile ``ros2``, schema encoding
``ros2msg``, message encoding ``cdr``, one channel per Zenoh key) and bounds what a
``SIGKILL`` can lose by finishing a chunk once it is ``max_chunk_age_ns`` old. The recorder also
keeps a side :class:`Journal` (an unchunked MCAP stream, one write per message), which
:func:`recover` merges, so a kill loses neither the open chunk nor the writer's backlog
(docs/recording.md).

The reader is our own streaming parser of the MCAP record layout instead of the
``mcap`` library's readers: a recording may come from a killed recorder or from
anywhere, and every size in it is checked against the bytes that are really there
and against a cap before anything is allocated, so a bad file can only ever raise
:class:`~sonoflow.errors.RecordingError`.
"""

from __future__ import annotations

import os
import struct
import threading
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, NamedTuple, TypeVar

import zstandard
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from sonoflow.errors import RecordingError

__all__ = [
    "DEFAULT_CHUNK_SIZE",
    "DEFAULT_JOURNAL_ROTATE_BYTES",
    "DEFAULT_MAX_CHUNK_AGE_NS",
    "MAX_CHUNK_UNCOMPRESSED_BYTES",
    "MAX_RECORD_BYTES",
    "MISSED_METADATA",
    "RECOVERED_METADATA",
    "Journal",
    "KeyStats",
    "RecordedMessage",
    "Recording",
    "RecordingInfo",
    "RecordingWriter",
    "format_info",
    "journal_paths",
    "read_recording",
    "recover",
    "summarize",
]

MAGIC = b"\x89MCAP0\r\n"
MISSED_METADATA = "sonoflow.missed"
FLOW_METADATA = "sonoflow.flow"
"""The flow's name, namespace, seed, clock, rate, ``--set`` overrides and YAML text."""
BUILD_METADATA = "sonoflow.build"
VERSIONS_METADATA = "sonoflow.versions"
DROPPED_METADATA = "sonoflow.dropped"
"""Input-queue drops per operator and key (wall time only: sim time never drops)."""
REPLAY_METADATA = "sonoflow.replay"
ENDED_METADATA = "sonoflow.ended"
"""Key -> how many messages the file holds of each stream that ended (its end marker came): replay
ends a consumer's input after that many, as it ended live."""
"""Metadata record written at close: key -> str(messages missed, from sequence gaps)."""
RECOVERED_METADATA = "sonoflow.recovered"
"""Metadata record :func:`recover` adds: where the data came from and what was lost."""

MAX_RECORD_BYTES = 1 << 30
"""Largest record body the reader accepts; anything longer is treated as hostile."""
MAX_CHUNK_UNCOMPRESSED_BYTES = 1 << 30
"""Largest declared uncompressed chunk the reader will inflate."""

DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_MAX_CHUNK_AGE_NS = 50_000_000
"""A chunk is finished once its first message is this old: what a SIGKILL loses is the open chunk
plus what the writer had not reached yet. At 100 ms the fault suite's 20 recorder kills lost up to
176 ms (median 92) on a loaded machine, over the 100 ms a recording promises to keep; half the
age leaves the scheduling delay room (sonoflow/faults/recorder_kill.py). The worst kills since were
the writer's backlog, not the chunk (25 ms chunks still lost 128 ms): the recorder's journal
covers both (docs/recording.md)."""
_DECOMPRESS_STEP_BYTES = 16 << 20  # output bound per decompression call
_CRC_STEP_BYTES = 1 << 20

_OP_HEADER = 0x01
_OP_FOOTER = 0x02
_OP_SCHEMA = 0x03
_OP_CHANNEL = 0x04
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07
_OP_CHUNK_INDEX = 0x08
_OP_ATTACHMENT = 0x09
_OP_ATTACHMENT_INDEX = 0x0A
_OP_STATISTICS = 0x0B
_OP_METADATA = 0x0C
_OP_METADATA_INDEX = 0x0D
_OP_SUMMARY_OFFSET = 0x0E
_OP_DATA_END = 0x0F
_OP_NAMES = {
    _OP_HEADER: "Header",
    _OP_FOOTER: "Footer",
    _OP_SCHEMA: "Schema",
    _OP_CHANNEL: "Channel",
    _OP_MESSAGE: "Message",
    _OP_CHUNK: "Chunk",
    _OP_MESSAGE_INDEX: "MessageIndex",
    _OP_CHUNK_INDEX: "ChunkIndex",
    _OP_ATTACHMENT: "Attachment",
    _OP_ATTACHMENT_INDEX: "AttachmentIndex",
    _OP_STATISTICS: "Statistics",
    _OP_METADATA: "Metadata",
    _OP_METADATA_INDEX: "MetadataIndex",
    _OP_SUMMARY_OFFSET: "SummaryOffset",
    _OP_DATA_END: "DataEnd",
}
# Records that may follow DataEnd (the summary section).
_SUMMARY_OPS = frozenset(
    {
        _OP_SCHEMA,
        _OP_CHANNEL,
        _OP_CHUNK_INDEX,
        _OP_ATTACHMENT_INDEX,
        _OP_STATISTICS,
        _OP_METADATA_INDEX,
        _OP_SUMMARY_OFFSET,
    }
)

_REC_HEAD = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_U64_LIMIT = 1 << 64
_U32_MASK = 0xFFFFFFFF
_T = TypeVar("_T")

# Bytes a record adds to a chunk before compression, for the writer's size rule.
_MESSAGE_OVERHEAD_BYTES = _REC_HEAD.size + _MSG_HEAD.size

_COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
}


# --------------------------------------------------------------------------- writing


class RecordingWriter:
    """Write one recording; chunks are finished by size or by age so a crash loses little.

    Built on the public API of ``mcap.writer.Writer`` (1.6.0): ``register_schema``,
    ``register_channel``, ``add_message``, ``add_metadata``, ``flush`` and ``finish``.
    ``Writer.flush()`` finishes the open chunk, writes it with its message indexes and
    flushes the stream, which is exactly "finalize the chunk now". We hand the library
    an unreachable ``chunk_size`` and apply both rules (size and ``log_time`` age)
    ourselves, so every finished chunk goes through ``flush()`` and reaches the OS at
    once. This avoids the name-mangled ``_Writer__finalize_chunk`` and re-implementing
    the summary/index section, either of which would break silently on an mcap upgrade.

    Times are passed in (``log_time_ns`` is the receive time); the writer never reads
    a clock. :meth:`poll` lets the caller finish an old chunk during quiet periods.
    Not thread-safe: one recorder thread owns it.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        max_chunk_age_ns: int = DEFAULT_MAX_CHUNK_AGE_NS,
        compression: str = "zstd",
        profile: str = "ros2",
    ) -> None:
        if chunk_size <= 0:
            raise RecordingError(f"chunk_size must be positive, got {chunk_size}")
        if max_chunk_age_ns < 0:
            raise RecordingError(f"max_chunk_age_ns must be >= 0, got {max_chunk_age_ns}")
        if compression not in _COMPRESSIONS:
            raise RecordingError(f"unknown compression {compression!r}; use one of zstd, lz4, none")
        self.path = Path(path)
        self._chunk_size = chunk_size
        self._max_chunk_age_ns = max_chunk_age_ns
        try:
            self._file: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc.strerror}") from exc
        self._writer = Writer(
            self._file,
            chunk_size=1 << 62,  # we decide when a chunk ends, see the class docstring
            compression=_COMPRESSIONS[compression],
        )
        self._schema_ids: dict[str, int] = {}
        self._msgdefs: dict[str, str] = {}
        self._channels: dict[str, tuple[int, str]] = {}  # key -> (channel id, msgtype)
        self._last_sequence: dict[str, int] = {}
        self._gaps: dict[str, int] = {}
        self._chunk_bytes = 0
        self._chunk_messages = 0
        self._chunk_start_ns = 0
        self.chunks_written = 0
        self.messages_written = 0
        try:
            self._io(lambda: self._writer.start(profile=profile, library=_library()))
            self._sync()
        except BaseException:
            self._file.close()
            raise

    # context manager -------------------------------------------------------------
    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._file is None

    def add_channel(self, key: str, msgtype: str, msgdef: str) -> int:
        """Register ``key`` (idempotent); the schema is stored once per ``msgtype``."""
        self._check_open()
        known = self._channels.get(key)
        if known is not None:
            if known[1] != msgtype:
                raise RecordingError(f"{self.path}: key {key!r} is recorded as {known[1]}, not {msgtype}")
            return known[0]
        schema_id = self._schema_ids.get(msgtype)
        if schema_id is None:
            data = msgdef.encode("utf-8")
            schema_id = self._io(lambda: self._writer.register_schema(name=msgtype, encoding="ros2msg", data=data))
            self._schema_ids[msgtype] = schema_id
            self._msgdefs[msgtype] = msgdef
            self._chunk_bytes += 21 + len(msgtype) + len(data)
        elif self._msgdefs[msgtype] != msgdef:
            raise RecordingError(f"{self.path}: {msgtype} was registered with a different definition")
        channel_id: int = self._io(
            lambda: self._writer.register_channel(topic=key, message_encoding="cdr", schema_id=schema_id)
        )
        self._channels[key] = (channel_id, msgtype)
        self._chunk_bytes += 29 + len(key)
        return channel_id

    def write(
        self,
        key: str,
        payload: bytes | memoryview,
        *,
        log_time_ns: int,
        publish_time_ns: int,
        sequence: int,
    ) -> None:
        """Append one message; may finish (and flush) the open chunk.

        ``sequence`` is stored modulo 2**32 (MCAP's field is u32); gaps are counted on
        the full value and end up in the ``sonoflow.missed`` metadata at close.
        """
        self._check_open()
        known = self._channels.get(key)
        if known is None:
            raise RecordingError(f"{self.path}: no channel for key {key!r}; call add_channel")
        if not (0 <= log_time_ns < _U64_LIMIT and 0 <= publish_time_ns < _U64_LIMIT):
            raise RecordingError(
                f"{self.path}: times must fit in u64 ns, got log={log_time_ns} publish={publish_time_ns}"
            )
        if sequence < 0:
            raise RecordingError(f"{self.path}: negative sequence {sequence} on {key!r}")
        data = payload if isinstance(payload, bytes) else bytes(payload)
        last = self._last_sequence.get(key)
        if last is not None and sequence > last + 1:
            self._gaps[key] = self._gaps.get(key, 0) + sequence - last - 1
        self._last_sequence[key] = sequence
        self._io(
            lambda: self._writer.add_message(
                channel_id=known[0],
                log_time=log_time_ns,
                data=data,
                publish_time=publish_time_ns,
                sequence=sequence & _U32_MASK,
            )
        )
        self.messages_written += 1
        if self._chunk_messages == 0 or log_time_ns < self._chunk_start_ns:
            self._chunk_start_ns = log_time_ns
        self._chunk_messages += 1
        self._chunk_bytes += _MESSAGE_OVERHEAD_BYTES + len(data)
        if self._chunk_bytes >= self._chunk_size or log_time_ns - self._chunk_start_ns >= self._max_chunk_age_ns:
            self.flush()

    def poll(self, now_ns: int) -> bool:
        """Finish the open chunk if it is too old at ``now_ns`` (same clock as log times).

        Without this a chunk stays open until the next message arrives; a recorder that
        calls it every few tens of ms keeps the loss bound during quiet periods too.
        """
        self._check_open()
        if self._chunk_messages and now_ns - self._chunk_start_ns >= self._max_chunk_age_ns:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Finish the open chunk (if it holds messages) and hand it to the OS."""
        self._check_open()
        if self._chunk_messages:
            self._io(self._writer.flush)
            self.chunks_written += 1
        self._chunk_messages = 0
        self._chunk_bytes = 0

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record now (flow YAML, seed, revision...), flushed to the OS."""
        self._check_open()
        entries = {str(k): str(v) for k, v in data.items()}
        self._io(lambda: self._writer.add_metadata(name, entries))
        self._sync()

    def close(self, *, missed_per_key: dict[str, int] | None = None) -> None:
        """Finish the file: last chunk, ``sonoflow.missed``, summary, footer, fsync.

        ``missed_per_key`` overrides the writer's own count of sequence gaps (the
        recorder may know of drops that never reached :meth:`write`). Idempotent.
        """
        if self._file is None:
            return
        missed = dict.fromkeys(self._channels, 0)
        missed.update(self._gaps if missed_per_key is None else missed_per_key)
        try:
            self.flush()
            self._io(
                lambda: self._writer.add_metadata(MISSED_METADATA, {k: str(int(v)) for k, v in sorted(missed.items())})
            )
            self._io(self._writer.finish)
            self._sync()
            self._io(lambda: os.fsync(self._fileno()))
        finally:
            file, self._file = self._file, None
            file.close()

    # internals --------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._file is None:
            raise RecordingError(f"{self.path}: recording is already closed")

    def _fileno(self) -> int:
        assert self._file is not None
        return self._file.fileno()

    def _sync(self) -> None:
        if self._file is not None:
            self._io(self._file.flush)

    def _io(self, action: Callable[[], _T]) -> _T:
        try:
            return action()
        except OSError as exc:
            raise RecordingError(f"writing {self.path} failed: {exc}") from exc


JOURNAL_SUFFIX = ".journal-"
"""``REC.mcap.journal-N``: the side journals of a recording still being written (see :class:`Journal`)."""
DEFAULT_JOURNAL_ROTATE_BYTES = 4 << 20
"""A journal generation this big is closed at the next finished chunk, so it can go once the file has it."""
_JOURNAL_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # _REC_HEAD then _MSG_HEAD, packed at once


def _str(text: str) -> bytes:
    raw = text.encode("utf-8")
    return _U32.pack(len(raw)) + raw


def _record(opcode: int, body: bytes) -> bytes:
    return _REC_HEAD.pack(opcode, len(body)) + body


class Journal:
    """An append-only side file that a SIGKILL cannot empty: every message as it arrives.

    The recording proper keeps a message in memory until its chunk is finished (and behind that,
    the writer's queue); killed, the process loses both. The journal takes each message in one
    ``os.writev`` the moment it is received, and what reached the OS survives the process. It is an
    unchunked MCAP stream (magic, Header, Schema, Channel and Message records, no Footer), so
    :func:`recover` (and a stock MCAP stream reader) can read it.

    Each message gets an item index (:meth:`skip` counts one that is not recorded), so the writer
    can say how far the recording has them: :meth:`caught_up` after every finished chunk starts a
    new generation (``REC.mcap.journal-0``, ``-1``, ...) once the current one is ``rotate_bytes`` big, and
    deletes every generation the recording wholly holds, keeping the journal small. :meth:`discard`
    deletes them all after a clean close. Thread-safe: the recorder writes from Zenoh's callback
    threads and calls :meth:`caught_up` from its writer thread.
    """

    def __init__(self, recording: str | Path, *, profile: str = "ros2",
                 rotate_bytes: int = DEFAULT_JOURNAL_ROTATE_BYTES) -> None:
        if rotate_bytes <= 0:
            raise RecordingError(f"rotate_bytes must be positive, got {rotate_bytes}")
        self.recording = Path(recording)
        self._rotate_bytes = rotate_bytes
        self._generation_bytes = 0
        self._profile = profile
        self._lock = threading.Lock()
        self._schemas: dict[str, tuple[int, str]] = {}  # msgtype -> (id, definition)
        self._channels: dict[str, tuple[int, int]] = {}  # key -> (channel id, schema id)
        self._generations: list[tuple[int, int]] = []  # (generation, first item index)
        self._fd = -1
        self._items = 0
        self.bytes_written = 0
        for old in journal_paths(self.recording):  # a previous recording's, at the same path
            old.unlink()
        self._open(0)

    def _path(self, generation: int) -> Path:
        return self.recording.with_name(f"{self.recording.name}{JOURNAL_SUFFIX}{generation}")

    def _open(self, generation: int) -> None:
        path = self._path(generation)
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        except OSError as exc:
            raise RecordingError(f"cannot create the journal {path}: {exc.strerror}") from exc
        self._generations.append((generation, self._items))
        self._generation_bytes = 0
        head = [MAGIC, _record(_OP_HEADER, _str(self._profile) + _str(_library()))]
        for msgtype, (schema_id, definition) in self._schemas.items():
            head.append(self._schema_record(schema_id, msgtype, definition))
        for key, (channel_id, schema_id) in self._channels.items():
            head.append(self._channel_record(channel_id, schema_id, key))
        self._write(b"".join(head))

    @staticmethod
    def _schema_record(schema_id: int, msgtype: str, definition: str) -> bytes:
        data = definition.encode("utf-8")
        return _record(_OP_SCHEMA, _U16.pack(schema_id) + _str(msgtype) + _str("ros2msg") + _U32.pack(len(data)) + data)

    @staticmethod
    def _channel_record(channel_id: int, schema_id: int, key: str) -> bytes:
        body = _U16.pack(channel_id) + _U16.pack(schema_id) + _str(key) + _str("cdr") + _U32.pack(0)
        return _record(_OP_CHANNEL, body)

    def _write(self, *parts: bytes) -> None:
        """One ``writev``: the payload is not copied into a joined buffer first."""
        size = sum(len(p) for p in parts)
        try:
            written = os.writev(self._fd, parts)
            if written < size:  # a regular file takes it whole; a short write is rare
                rest = b"".join(parts)[written:]
                while rest:
                    rest = rest[os.write(self._fd, rest):]
        except OSError as exc:
            raise RecordingError(f"writing the journal of {self.recording} failed: {exc}") from exc
        self.bytes_written += size
        self._generation_bytes += size

    def write(self, key: str, msgtype: str, msgdef: Callable[[str], str], payload: bytes, *,
              log_time_ns: int, publish_time_ns: int, sequence: int) -> int:
        """Append one message (with its Schema and Channel the first time); returns its item index,
        the count :meth:`release` is given."""
        with self._lock:
            head = b""
            channel = self._channels.get(key)
            if channel is None:
                schema = self._schemas.get(msgtype)
                if schema is None:
                    schema = self._schemas[msgtype] = (len(self._schemas) + 1, msgdef(msgtype))
                    head += self._schema_record(schema[0], msgtype, schema[1])
                channel = self._channels[key] = (len(self._channels) + 1, schema[0])
                head += self._channel_record(channel[0], channel[1], key)
            record = _JOURNAL_MESSAGE_HEAD.pack(_OP_MESSAGE, _MSG_HEAD.size + len(payload), channel[0],
                                                sequence & _U32_MASK, log_time_ns, publish_time_ns)
            self._write(head + record, payload)
            self._items += 1
            return self._items

    def skip(self) -> int:
        """Count an item that is not journaled (not recorded either), keeping indexes in step."""
        with self._lock:
            self._items += 1
            return self._items

    def caught_up(self, saved_items: int) -> None:
        """The recording has handed its first ``saved_items`` items to the OS: rotate if the
        current generation is big, and delete every older generation those items cover."""
        with self._lock:
            if self._fd < 0:
                raise RecordingError(f"the journal of {self.recording} is already discarded")
            if self._generation_bytes >= self._rotate_bytes:
                os.close(self._fd)
                self._open(self._generations[-1][0] + 1)
            while len(self._generations) > 1 and self._generations[1][1] <= saved_items:
                generation, _ = self._generations.pop(0)
                self._path(generation).unlink(missing_ok=True)

    @property
    def generations(self) -> list[Path]:
        """The journal files alive now, oldest first."""
        with self._lock:
            return [self._path(g) for g, _ in self._generations]

    def discard(self) -> None:
        """After a clean close: the recording holds everything, the journal goes."""
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1
            for generation, _ in self._generations:
                self._path(generation).unlink(missing_ok=True)
            self._generations.clear()


def journal_paths(recording: str | Path) -> list[Path]:
    """The side journals a killed recorder left beside ``recording``, oldest first."""
    path = Path(recording)
    found = []
    for candidate in path.parent.glob(f"{path.name}{JOURNAL_SUFFIX}*"):
        number = candidate.name.removeprefix(path.name + JOURNAL_SUFFIX)
        if number.isdigit():
            found.append((int(number), candidate))
    return [p for _, p in sorted(found)]


def _library() -> str:
    return f"sonoflow recorder; {LIBRARY_IDENTIFIER}"


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class RecordedMessage:
    """One message as recorded; ``payload`` is the CDR bytes exactly as received."""

    key: str
    msgtype: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    payload: bytes


class _Header(NamedTuple):
    profile: str
    library: str


class _Schema(NamedTuple):
    id: int
    name: str
    encoding: str
    data: bytes


class _Channel(NamedTuple):
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


class _Message(NamedTuple):
    channel_id: int
    sequence: int
    log_time_ns: int
    publish_time_ns: int
    data: memoryview


class _Metadata(NamedTuple):
    name: str
    data: dict[str, str]


_Event = _Header | _Schema | _Channel | _Message | _Metadata


class _TooLong(Exception):
    """Decompressed output exceeded the size the chunk declared."""


def _where(opcode: int, offset: int, chunk_offset: int | None) -> str:
    name = _OP_NAMES.get(opcode, f"opcode 0x{opcode:02x}")
    if chunk_offset is None:
        return f"{name} record at byte {offset}"
    return f"{name} record at offset {offset} in the Chunk at byte {chunk_offset}"


class _Body:
    """Bounds-checked little-endian reads over one record body."""

    __slots__ = ("_path", "_pos", "_view", "where")

    def __init__(self, view: memoryview, path: Path, where: str) -> None:
        self._view = view
        self._pos = 0
        self._path = path
        self.where = where

    def fail(self, what: str) -> RecordingError:
        return RecordingError(f"{self._path}: {self.where}: {what}")

    @property
    def pos(self) -> int:
        return self._pos

    @property
    def left(self) -> int:
        return len(self._view) - self._pos

    def take(self, size: int, what: str) -> memoryview:
        left = len(self._view) - self._pos
        if size > left:
            raise self.fail(f"{what} needs {size} bytes but only {left} are left in the record")
        out = self._view[self._pos : self._pos + size]
        self._pos += size
        return out

    def u16(self, what: str) -> int:
        return int(_U16.unpack(self.take(2, what))[0])

    def u32(self, what: str) -> int:
        return int(_U32.unpack(self.take(4, what))[0])

    def u64(self, what: str) -> int:
        return int(_U64.unpack(self.take(8, what))[0])

    def bytes32(self, what: str) -> memoryview:
        return self.take(self.u32(f"{what} length"), what)

    def bytes64(self, what: str) -> memoryview:
        return self.take(self.u64(f"{what} length"), what)

    def string(self, what: str) -> str:
        raw = self.bytes32(what)
        try:
            return str(raw, "utf-8")
        except UnicodeDecodeError as exc:
            raise self.fail(f"{what} is not valid UTF-8 (string byte {exc.start})") from None

    def str_map(self, what: str) -> dict[str, str]:
        entries = _Body(self.bytes32(what), self._path, self.where)
        out: dict[str, str] = {}
        while entries.left:
            key = entries.string(f"{what} key")
            out[key] = entries.string(f"{what} value for {key!r}")
        return out

    def rest(self) -> memoryview:
        return self.take(self.left, "rest")

    def head(self, size: int) -> bytes:
        return bytes(self._view[:size])


def _inflate_zstd(data: memoryview, size: int) -> bytes:
    reader = zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True)
    parts: list[bytes] = []
    total = 0
    while True:
        piece = reader.read(min(_DECOMPRESS_STEP_BYTES, size - total + 1))
        if not piece:
            return b"".join(parts)
        total += len(piece)
        if total > size:
            raise _TooLong
        parts.append(piece)


def _inflate_lz4(data: memoryview, size: int) -> bytes:
    import lz4.frame  # only needed for lz4 files

    inflater = lz4.frame.LZ4FrameDecompressor()
    parts: list[bytes] = []
    total = 0
    pending: memoryview | bytes = data
    while True:
        piece: bytes = inflater.decompress(pending, max_length=min(_DECOMPRESS_STEP_BYTES, size - total + 1))
        pending = b""
        total += len(piece)
        if total > size:
            raise _TooLong
        parts.append(piece)
        if inflater.eof:
            if inflater.unused_data:
                raise ValueError("bytes follow the end of the lz4 frame")
            return b"".join(parts)
        if inflater.needs_input:
            raise ValueError("the lz4 frame is cut short")
        if not piece:
            raise ValueError("lz4 decompression made no progress")


class _Scanner:
    """One sequential pass over a file, yielding schemas, channels, messages, metadata.

    A record that runs past the end of the file ends the pass quietly (the file was cut:
    ``stopped_at``/``stop_reason``); anything inconsistent raises RecordingError.
    ``end_offset`` is the end of the last record fully read, so a second pass with
    ``stop_at=end_offset`` sees exactly the same data.
    """

    def __init__(self, path: Path, stop_at: int | None = None) -> None:
        self.path = path
        self._stop_at = stop_at
        self.schemas: dict[int, _Schema] = {}
        self.channels: dict[int, _Channel] = {}
        self.complete = False
        self.end_offset = 0
        self.stopped_at = -1
        self.stop_reason = ""
        self.chunk_count = 0
        self.message_count = 0

    def note(self) -> str:
        """A sentence for humans about what was read."""
        if self.complete:
            return f"complete: {self.message_count} messages in {self.chunk_count} chunks"
        unit = "chunks" if self.chunk_count else "records"
        return (
            f"truncated at byte {self.stopped_at} ({self.stop_reason}): "
            f"kept {self.message_count} messages from complete {unit}"
        )

    def events(self) -> Iterator[_Event]:
        try:
            file = open(self.path, "rb")  # noqa: SIM115
        except FileNotFoundError:
            raise RecordingError(f"recording not found: {self.path}") from None
        except OSError as exc:
            raise RecordingError(f"cannot open recording {self.path}: {exc}") from None
        with file:
            try:
                yield from self._records(file, os.fstat(file.fileno()).st_size)
            except OSError as exc:
                raise RecordingError(f"{self.path}: reading failed: {exc}") from exc

    def _cut(self, offset: int, reason: str) -> None:
        self.stopped_at = offset
        self.stop_reason = reason

    def _records(self, file: BinaryIO, size: int) -> Iterator[_Event]:
        if size == 0:
            raise RecordingError(f"{self.path}: empty file (0 bytes), not an MCAP recording")
        magic = file.read(len(MAGIC))
        if magic != MAGIC:
            raise RecordingError(f"{self.path}: byte 0: not an MCAP recording (no MCAP magic)")
        data_crc = zlib.crc32(magic)
        pos = self.end_offset = len(MAGIC)
        in_data = True
        while self._stop_at is None or pos < self._stop_at:
            head = file.read(_REC_HEAD.size)
            if len(head) < _REC_HEAD.size:
                self._cut(pos, "cut inside a record header" if head else "no Footer")
                return
            opcode, length = _REC_HEAD.unpack(head)
            where = _where(opcode, pos, None)
            if length > MAX_RECORD_BYTES:
                raise RecordingError(
                    f"{self.path}: {where}: claims a length of {length} bytes, over the {MAX_RECORD_BYTES}-byte cap"
                )
            left = size - pos - _REC_HEAD.size
            if length > left:
                self._cut(pos, f"{where} needs {length} bytes, {left} remain")
                return
            raw = file.read(length)
            if len(raw) < length:
                self._cut(pos, "the file shrank while being read")
                return
            body = _Body(memoryview(raw), self.path, where)
            if pos == len(MAGIC):
                if opcode != _OP_HEADER:
                    raise body.fail("the first record must be a Header")
                yield _Header(body.string("profile"), body.string("library"))
            elif opcode == _OP_FOOTER:
                self._footer(file, size, pos, head, body)
                return
            elif opcode in _OP_NAMES and not in_data and opcode not in _SUMMARY_OPS:
                raise body.fail("not allowed after DataEnd (in the summary section)")
            elif opcode == _OP_CHUNK:
                yield from self._chunk(body, pos)
                self.chunk_count += 1
            elif opcode == _OP_MESSAGE:
                yield self._message(body.rest(), pos, None)
            elif opcode == _OP_SCHEMA:
                yield self._schema(body)
            elif opcode == _OP_CHANNEL:
                yield self._channel(body)
            elif opcode == _OP_METADATA:
                yield _Metadata(body.string("name"), body.str_map("metadata"))
            elif opcode == _OP_ATTACHMENT:
                self._attachment(body, raw)
            elif opcode == _OP_HEADER:
                raise body.fail("a second Header")
            elif opcode == _OP_DATA_END:
                recorded = body.u32("data_section_crc")
                if recorded and recorded != data_crc:
                    raise body.fail(f"data section CRC is {data_crc:#010x}, the file says {recorded:#010x}")
                in_data = False
            # Indexes, statistics and unknown opcodes carry nothing we need: skipped.
            if in_data:
                data_crc = zlib.crc32(raw, zlib.crc32(head, data_crc))
            pos = self.end_offset = pos + _REC_HEAD.size + length

    def _footer(self, file: BinaryIO, size: int, pos: int, head: bytes, body: _Body) -> None:
        summary_start = body.u64("summary_start")
        body.u64("summary_offset_start")
        summary_crc = body.u32("summary_crc")
        end = pos + _REC_HEAD.size + body.pos + body.left
        tail = file.read(len(MAGIC))
        if len(tail) < len(MAGIC):
            self._cut(end, "the closing magic after the Footer is missing")
            return
        if tail != MAGIC:
            raise RecordingError(f"{self.path}: byte {end}: the Footer is not followed by MCAP magic")
        if size > end + len(MAGIC):
            raise RecordingError(
                f"{self.path}: byte {end + len(MAGIC)}: "
                f"{size - end - len(MAGIC)} unexpected bytes after the closing magic"
            )
        if summary_crc:
            if summary_start and not len(MAGIC) <= summary_start <= pos:
                raise body.fail(f"summary_start {summary_start} is not before the Footer")
            start = summary_start or pos
            file.seek(start)
            crc = 0
            remaining = pos - start
            while remaining:
                piece = file.read(min(_CRC_STEP_BYTES, remaining))
                if not piece:
                    raise body.fail("the file shrank while being read")
                crc = zlib.crc32(piece, crc)
                remaining -= len(piece)
            crc = zlib.crc32(head + body.head(16), crc)
            if crc != summary_crc:
                raise body.fail(f"summary CRC is {crc:#010x}, the Footer says {summary_crc:#010x}")
        self.complete = True

    def _chunk(self, body: _Body, offset: int) -> Iterator[_Event]:
        body.u64("message_start_time")
        body.u64("message_end_time")
        size = body.u64("uncompressed_size")
        recorded_crc = body.u32("uncompressed_crc")
        compression = body.string("compression")
        records = body.bytes64("records")
        if size > MAX_CHUNK_UNCOMPRESSED_BYTES:
            raise body.fail(f"uncompressed_size {size} is over the {MAX_CHUNK_UNCOMPRESSED_BYTES}-byte cap")
        data = self._inflate(body, compression, records, size)
        if recorded_crc:
            crc = zlib.crc32(data)
            if crc != recorded_crc:
                raise body.fail(f"uncompressed CRC is {crc:#010x}, the chunk says {recorded_crc:#010x}")
        view = memoryview(data)
        end = len(view)
        pos = 0
        while pos < end:
            if end - pos < _REC_HEAD.size:
                raise RecordingError(
                    f"{self.path}: offset {pos} in the Chunk at byte {offset}: "
                    "partial record header at the end of the chunk"
                )
            opcode, length = _REC_HEAD.unpack_from(view, pos)
            start = pos + _REC_HEAD.size
            if length > end - start:
                raise RecordingError(
                    f"{self.path}: {_where(opcode, pos, offset)}: needs {length} bytes, "
                    f"{end - start} remain in the chunk"
                )
            record = view[start : start + length]
            if opcode == _OP_MESSAGE:
                yield self._message(record, pos, offset)
            elif opcode in (_OP_SCHEMA, _OP_CHANNEL):
                inner = _Body(record, self.path, _where(opcode, pos, offset))
                yield self._schema(inner) if opcode == _OP_SCHEMA else self._channel(inner)
            elif opcode in _OP_NAMES:
                raise RecordingError(f"{self.path}: {_where(opcode, pos, offset)}: not allowed inside a chunk")
            pos = start + length

    def _inflate(self, body: _Body, compression: str, records: memoryview, size: int) -> bytes | memoryview:
        if compression == "":
            if len(records) != size:
                raise body.fail(f"uncompressed chunk holds {len(records)} bytes, uncompressed_size says {size}")
            return records
        if compression not in ("zstd", "lz4"):
            raise body.fail(f"unsupported chunk compression {compression!r}")
        try:
            out = _inflate_zstd(records, size) if compression == "zstd" else _inflate_lz4(records, size)
        except _TooLong:
            raise body.fail(f"records inflate to more than uncompressed_size={size} bytes") from None
        except Exception as exc:  # zstd/lz4 raise assorted types on bad input
            raise body.fail(f"{compression} data is corrupt ({type(exc).__name__}: {exc})") from None
        if len(out) != size:
            raise body.fail(f"records inflate to {len(out)} bytes, uncompressed_size says {size}")
        return out

    def _message(self, record: memoryview, pos: int, chunk_offset: int | None) -> _Message:
        if len(record) < _MSG_HEAD.size:
            raise RecordingError(
                f"{self.path}: {_where(_OP_MESSAGE, pos, chunk_offset)}: {len(record)} bytes is too short for a Message"
            )
        channel_id, sequence, log_time_ns, publish_time_ns = _MSG_HEAD.unpack_from(record)
        if channel_id not in self.channels:
            raise RecordingError(
                f"{self.path}: {_where(_OP_MESSAGE, pos, chunk_offset)}: unknown channel id {channel_id}"
            )
        self.message_count += 1
        return _Message(channel_id, sequence, log_time_ns, publish_time_ns, record[_MSG_HEAD.size :])

    def _schema(self, body: _Body) -> _Schema:
        schema = _Schema(
            body.u16("id"),
            body.string("name"),
            body.string("encoding"),
            bytes(body.bytes32("data")),
        )
        if schema.id == 0:
            raise body.fail("schema id 0 is reserved")
        if self.schemas.setdefault(schema.id, schema) != schema:
            raise body.fail(f"schema id {schema.id} is redefined differently")
        return schema

    def _channel(self, body: _Body) -> _Channel:
        channel = _Channel(
            body.u16("id"),
            body.u16("schema_id"),
            body.string("topic"),
            body.string("message_encoding"),
            body.str_map("metadata"),
        )
        if channel.schema_id and channel.schema_id not in self.schemas:
            raise body.fail(f"channel {channel.id} refers to unknown schema id {channel.schema_id}")
        if self.channels.setdefault(channel.id, channel) != channel:
            raise body.fail(f"channel id {channel.id} is redefined differently")
        return channel

    def _attachment(self, body: _Body, raw: bytes) -> None:
        body.u64("log_time")
        body.u64("create_time")
        body.string("name")
        body.string("media_type")
        body.bytes64("data")
        covered = body.pos
        recorded = body.u32("crc")
        if recorded and zlib.crc32(raw[:covered]) != recorded:
            raise body.fail("attachment CRC mismatch")


@dataclass
class _Tally:
    msgtype: str
    count: int = 0
    first_log_time_ns: int = 0
    last_log_time_ns: int = 0


@dataclass
class Recording:
    """What :func:`read_recording` found; :meth:`messages` streams the payloads."""

    path: Path
    channels: dict[str, str]  # key -> msgtype
    msgdefs: dict[str, str]  # msgtype -> definition text
    metadata: dict[str, dict[str, str]]
    complete: bool
    note: str
    message_count: int = 0
    _end_offset: int | None = field(default=None, repr=False, compare=False)

    def messages(self, keys: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
        """Messages in file order (log_time order for our writer), optionally for some keys.

        Reads the file again, up to where :func:`read_recording` stopped, so a file that
        is still growing gives the same messages the note counted.
        """
        wanted = None if keys is None else frozenset(keys)
        scanner = _Scanner(self.path, stop_at=self._end_offset)
        names: dict[int, tuple[str, str] | None] = {}
        for event in scanner.events():
            if type(event) is not _Message:
                continue
            try:
                name = names[event.channel_id]
            except KeyError:
                channel = scanner.channels[event.channel_id]
                schema = scanner.schemas.get(channel.schema_id)
                name = (channel.topic, schema.name if schema else "")
                if wanted is not None and channel.topic not in wanted:
                    name = None
                names[event.channel_id] = name
            if name is not None:
                yield RecordedMessage(
                    key=name[0],
                    msgtype=name[1],
                    log_time_ns=event.log_time_ns,
                    publish_time_ns=event.publish_time_ns,
                    sequence=event.sequence,
                    payload=bytes(event.data),
                )


def _read(path: str | Path) -> tuple[Recording, dict[str, _Tally]]:
    scanner = _Scanner(Path(path))
    metadata: dict[str, dict[str, str]] = {}
    by_channel: dict[int, list[int]] = {}  # channel id -> [count, first, last]
    for event in scanner.events():
        if type(event) is _Message:
            tally = by_channel.get(event.channel_id)
            if tally is None:
                by_channel[event.channel_id] = [1, event.log_time_ns, event.log_time_ns]
            else:
                tally[0] += 1
                tally[1] = min(tally[1], event.log_time_ns)
                tally[2] = max(tally[2], event.log_time_ns)
        elif isinstance(event, _Metadata):
            metadata[event.name] = event.data
    channels: dict[str, str] = {}
    tallies: dict[str, _Tally] = {}
    for channel in scanner.channels.values():
        schema = scanner.schemas.get(channel.schema_id)
        msgtype = schema.name if schema else ""
        channels.setdefault(channel.topic, msgtype)
        key_tally = tallies.setdefault(channel.topic, _Tally(msgtype))
        counted = by_channel.get(channel.id)
        if counted is None:
            continue
        if key_tally.count == 0:
            key_tally.first_log_time_ns, key_tally.last_log_time_ns = counted[1], counted[2]
        else:
            key_tally.first_log_time_ns = min(key_tally.first_log_time_ns, counted[1])
            key_tally.last_log_time_ns = max(key_tally.last_log_time_ns, counted[2])
        key_tally.count += counted[0]
    msgdefs: dict[str, str] = {}
    for schema in scanner.schemas.values():
        try:  # binary schemas (protobuf descriptors...) have no text form
            msgdefs.setdefault(schema.name, schema.data.decode("utf-8"))
        except UnicodeDecodeError:
            continue
    recording = Recording(
        path=scanner.path,
        channels=channels,
        msgdefs=msgdefs,
        metadata=metadata,
        complete=scanner.complete,
        note=scanner.note(),
        message_count=scanner.message_count,
        _end_offset=None if scanner.complete else scanner.end_offset,
    )
    return recording, tallies


def read_recording(path: str | Path) -> Recording:
    """Validate a recording in one pass and describe it; raises only RecordingError.

    A file cut short (killed recorder) is not an error: everything before the cut is
    kept, ``complete`` is False and ``note`` says where it was cut.
    """
    return _read(path)[0]


def recover(src: str | Path, dst: str | Path) -> int:
    """Rewrite a killed/truncated recording as a complete, indexed one; return messages kept.

    Keeps the header profile, schemas, channels (with encodings and metadata), metadata
    records and every message from complete chunks; attachments are not copied. Adds a
    ``sonoflow.recovered`` metadata record. Written to ``dst.partial`` then renamed, so
    ``dst`` is never half-written.
    """
    src_path, dst_path = Path(src), Path(dst)
    if not src_path.exists():
        raise RecordingError(f"recording not found: {src_path}")
    if dst_path.exists() and dst_path.resolve() == src_path.resolve():
        raise RecordingError(f"cannot recover {src_path} onto itself")
    scanner = _Scanner(src_path)
    tmp = dst_path.with_name(dst_path.name + ".partial")
    kept = 0
    try:
        with open(tmp, "wb") as out:
            writer = Writer(out, compression=CompressionType.ZSTD)
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            seen: set[tuple[str, int, int]] = set()  # (key, log time, sequence): what the journals may repeat
            for event in scanner.events():
                if type(event) is _Message:
                    writer.add_message(
                        channel_id=channel_ids[event.channel_id],
                        log_time=event.log_time_ns,
                        data=bytes(event.data),
                        publish_time=event.publish_time_ns,
                        sequence=event.sequence,
                    )
                    seen.add((scanner.channels[event.channel_id].topic, event.log_time_ns, event.sequence))
                    kept += 1
                elif isinstance(event, _Header):
                    writer.start(profile=event.profile, library=_library())
                elif isinstance(event, _Schema):
                    if event.id not in schema_ids:
                        schema_ids[event.id] = writer.register_schema(
                            name=event.name, encoding=event.encoding, data=event.data
                        )
                elif isinstance(event, _Channel):
                    if event.id not in channel_ids:
                        channel_ids[event.id] = writer.register_channel(
                            topic=event.topic,
                            message_encoding=event.message_encoding,
                            schema_id=schema_ids.get(event.schema_id, 0),
                            metadata=event.metadata,
                        )
                elif isinstance(event, _Metadata):
                    writer.add_metadata(event.name, event.data)
            journaled = 0
            if not scanner.complete:  # a clean close deletes them; any left belong to a killed run
                topics = {scanner.channels[c].topic: out_id for c, out_id in channel_ids.items()}
                for journal in journal_paths(src_path):
                    journaled += _merge_journal(journal, writer, topics, seen)
            kept += journaled
            writer.add_metadata(
                RECOVERED_METADATA,
                {
                    "source": str(src_path),
                    "source_complete": str(scanner.complete).lower(),
                    "note": scanner.note() + (f"; {journaled} more messages from its journal" if journaled else ""),
                },
            )
            writer.finish()
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, dst_path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise RecordingError(f"recovering {src_path} into {dst_path} failed: {exc}") from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return kept


def _merge_journal(path: Path, writer: Writer, topics: dict[str, int], seen: set[tuple[str, int, int]]) -> int:
    """Add a journal's messages that the recording lacks; ``topics`` (key -> channel id in
    ``writer``) gains the journal's new channels. A journal cut mid-record ends quietly."""
    scanner = _Scanner(path)
    schemas: dict[int, int] = {}  # journal schema id -> id in ``writer``, registered when a new channel needs it
    channels: dict[int, int] = {}
    added = 0
    for event in scanner.events():
        if isinstance(event, _Channel):
            if event.topic not in topics:
                schema = scanner.schemas.get(event.schema_id)
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(name=schema.name, encoding=schema.encoding,
                                                                data=schema.data)
                topics[event.topic] = writer.register_channel(
                    topic=event.topic, message_encoding=event.message_encoding,
                    schema_id=schemas.get(event.schema_id, 0), metadata=event.metadata)
            channels[event.id] = topics[event.topic]
        elif type(event) is _Message:
            ident = (scanner.channels[event.channel_id].topic, event.log_time_ns, event.sequence)
            if ident in seen:
                continue
            seen.add(ident)
            writer.add_message(channel_id=channels[event.channel_id], log_time=event.log_time_ns,
                               data=bytes(event.data), publish_time=event.publish_time_ns, sequence=event.sequence)
            added += 1
    return added


# --------------------------------------------------------------------------- summary


@dataclass(frozen=True)
class KeyStats:
    """Per-key numbers for ``sonoflow info``; times are log (receive) times."""

    key: str
    msgtype: str
    count: int
    first_log_time_ns: int
    last_log_time_ns: int
    rate_hz: float
    missed: int


@dataclass
class RecordingInfo:
    """Summary of one recording, see :func:`summarize`."""

    path: Path
    complete: bool
    note: str
    duration_s: float
    start_ns: int
    end_ns: int
    keys: list[KeyStats]
    metadata: dict[str, dict[str, str]]

    @property
    def message_count(self) -> int:
        return sum(k.count for k in self.keys)


def summarize(path: str | Path) -> RecordingInfo:
    """Counts, rates and duration per key, from the messages actually in the file.

    Reads every message rather than trusting the Statistics record, which a killed
    recorder never wrote. ``rate_hz`` is (count - 1) / (last - first).
    """
    recording, tallies = _read(path)
    missed: dict[str, int] = {}
    for key, value in recording.metadata.get(MISSED_METADATA, {}).items():
        try:
            missed[key] = int(value)
        except ValueError:
            raise RecordingError(
                f"{recording.path}: metadata {MISSED_METADATA}: {key!r} -> {value!r} is not a count"
            ) from None
    keys: list[KeyStats] = []
    for key, tally in tallies.items():
        span_ns = tally.last_log_time_ns - tally.first_log_time_ns
        rate_hz = (tally.count - 1) * 1e9 / span_ns if tally.count > 1 and span_ns > 0 else 0.0
        keys.append(
            KeyStats(
                key=key,
                msgtype=tally.msgtype,
                count=tally.count,
                first_log_time_ns=tally.first_log_time_ns,
                last_log_time_ns=tally.last_log_time_ns,
                rate_hz=rate_hz,
                missed=missed.get(key, 0),
            )
        )
    for key, count in missed.items():
        if key not in tallies:
            keys.append(KeyStats(key, "", 0, 0, 0, 0.0, count))
    counted = [k for k in keys if k.count]
    start_ns = min((k.first_log_time_ns for k in counted), default=0)
    end_ns = max((k.last_log_time_ns for k in counted), default=0)
    return RecordingInfo(
        path=recording.path,
        complete=recording.complete,
        note=recording.note,
        duration_s=(end_ns - start_ns) / 1e9,
        start_ns=start_ns,
        end_ns=end_ns,
        keys=keys,
        metadata=recording.metadata,
    )


def _short(text: str, width: int) -> str:
    flat = " ".join(text.split())
    return flat if len(flat) <= width else flat[: width - 3] + "..."


def format_info(info: RecordingInfo) -> str:
    """A plain-text report: header lines, one table row per key, then metadata."""
    status = info.note if info.complete else f"INCOMPLETE, {info.note}"
    lines = [
        f"file      {info.path}",
        f"status    {status}",
        f"duration  {info.duration_s:.3f} s (log time {info.start_ns} .. {info.end_ns} ns)",
        f"messages  {info.message_count} on {len(info.keys)} keys",
        "",
    ]
    header = ("key", "type", "count", "rate_hz", "missed", "first_s", "last_s")
    rows = [
        (
            k.key,
            k.msgtype or "-",
            str(k.count),
            f"{k.rate_hz:.2f}",
            str(k.missed),
            f"{(k.first_log_time_ns - info.start_ns) / 1e9:.3f}" if k.count else "-",
            f"{(k.last_log_time_ns - info.start_ns) / 1e9:.3f}" if k.count else "-",
        )
        for k in info.keys
    ]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for row in [header, *rows]:
        cells = [cell.ljust(w) if i < 2 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths, strict=True))]
        lines.append("  ".join(cells).rstrip())
    shown = {n: d for n, d in info.metadata.items() if n != MISSED_METADATA}
    if shown:
        lines.append("")
        lines.append("metadata")
        for name, data in shown.items():
            entries = ", ".join(f"{k}={_short(v, 40)}" for k, v in data.items())
            lines.append(f"  {name}: {_short(entries, 100)}")
    return "\n".join(lines) + "\n"
