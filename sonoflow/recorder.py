"""The recorder process: every key of a flow into one MCAP file.

Zenoh's callback appends each sample to the side journal (one ``os.write``: a SIGKILL then loses
only what had not reached the callback, not the open chunk or the writer's backlog) and to an
unbounded queue (never blocking Zenoh's threads, so the recorder keeps up with bursts); a writer
thread turns samples into MCAP messages and tells the journal how far the file has them
(mcapio.Journal, docs/recording.md), which deletes what it no longer needs and is gone after a
clean close. Sequence gaps are counted per key and written when the file closes. End-of-stream
markers are not recorded: they tell the recorder when every stream is complete so it can close
without losing a tail.
"""

from __future__ import annotations

import importlib.metadata
import json
import logging
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from sonoflow import __version__
from sonoflow.errors import RecordingError, SonoflowError
from sonoflow.flow import Flow, load_flow
from sonoflow.mcapio import (
    BUILD_METADATA,
    DROPPED_METADATA,
    ENDED_METADATA,
    FLOW_METADATA,
    VERSIONS_METADATA,
    Journal,
    RecordingWriter,
)
from sonoflow.messages import message_class, msgdef, stamp_ns_from_cdr
from sonoflow.node import prepare_process, process_parser
from sonoflow.protocol import RECORDER_ID, Ack, Status, ack_key, alive_key, control_key, status_key
from sonoflow.shm import SHM_METADATA
from sonoflow.shm import metadata as shm_metadata
from sonoflow.transport import GapCounter, msgtype_from_encoding, open_client, raw_attachment, unpack_attachment

log = logging.getLogger("sonoflow.recorder")
END_WAIT_S = 2.0
ACK_EVERY = 32
"""Sim time: acknowledge a key at least every this many written messages (and whenever idle)."""
_STOP = object()
OPERATOR_FIELDS_METADATA = "sonoflow.operator_fields"
"""``operator:field`` -> JSON of each operator's last own status fields (e.g. the robot's refusals)."""



def build_metadata(flow: Flow, *, rate: str = "1") -> dict[str, dict[str, str]]:
    """What a recording needs to be understood later: the flow itself, seed, code revision, versions."""
    try:
        revision = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=False
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, check=False,
        ).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        revision, dirty = "", ""
    versions = {"sonoflow": __version__, "python": sys.version.split()[0]}
    for dist in ("eclipse-zenoh", "mcap", "rosbags", "numpy", "scipy", "pydantic", "torch", "pybullet"):
        try:
            versions[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return {
        FLOW_METADATA: {
            "name": flow.name,
            "namespace": flow.namespace,
            "seed": str(flow.seed),
            "path": str(flow.path or ""),
            "yaml": flow.text,
            "clock": flow.clock,
            "rate": rate,
            "overrides": json.dumps(list(flow.overrides)),
        },
        BUILD_METADATA: {"git_revision": (revision or "unknown") + ("-dirty" if dirty else "")},
        VERSIONS_METADATA: versions,
    }


class Recorder:
    def __init__(self, flow: Flow, session: zenoh.Session, out_path: Path, *, chunk_size: int | None = None,
                 rate: str = "1", journal: bool = True):
        self.flow = flow
        self._acks: dict[str, tuple[int, int, int]] = {}
        """Sim time: key -> (producer instance, sequence written, messages since the last ack)."""
        self.session = session
        self.out_path = out_path
        self.key_types = flow.output_types()
        for spec in flow.operators.values():
            for inp in spec.inputs.values():
                if inp.kind == "key" and inp.key:
                    self.key_types.setdefault(inp.key, inp.msgtype)
        kwargs: dict[str, Any] = {"chunk_size": chunk_size} if chunk_size else {}
        out_path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = RecordingWriter(out_path, **kwargs)
        for name, data in build_metadata(flow, rate=rate).items():
            self.writer.add_metadata(name, data)
        self.samples: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._journal = Journal(out_path) if journal else None
        self.journal = self._journal
        """The journal while it works (None after a write error, or when off)."""
        self._journal_order = threading.Lock()
        """Journal and queue take samples in the same order, so the writer's count is the journal's."""
        self._processed = 0
        self._types_ok: dict[str, bool] = {}
        self._msgdefs: dict[str, str] = {}
        self.gaps = GapCounter()
        self.ended: set[str] = set()
        self.written = 0
        self.written_by_key: dict[str, int] = {}
        self.received = 0
        self.unknown_type: dict[str, int] = {}
        self.stop_requested = threading.Event()
        exprs = {f"{flow.namespace}/**"} | {k for k in self.key_types if not k.startswith(flow.namespace + "/")}
        self._subs = [session.declare_subscriber(expr, self._on_sample) for expr in sorted(exprs)]
        self._subs.append(
            session.declare_subscriber(control_key(flow.namespace, RECORDER_ID), lambda s: self.stop_requested.set())
        )
        self.dropped_by_operator: dict[str, dict[str, int]] = {}
        self.shm_by_operator: dict[str, dict[str, int]] = {}
        self.fields_by_operator: dict[str, dict[str, Any]] = {}
        self._subs.append(session.declare_subscriber(status_key(flow.namespace), self._on_status))
        self._status = session.declare_publisher(status_key(flow.namespace, RECORDER_ID))
        self._thread = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._thread.start()
        self._token = session.liveliness().declare_token(alive_key(flow.namespace, RECORDER_ID))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # to_bytes is the one copy, also from a shared-memory buffer, which goes back to its
        # publisher's pool when the sample is dropped here rather than after the file write.
        item = (str(sample.key_expr), sample.payload.to_bytes(), raw_attachment(sample), str(sample.encoding),
                time.time_ns())
        if self.journal is None:
            self.samples.put(item)
            return
        with self._journal_order:
            try:
                self._journal_sample(*item)
            except RecordingError as exc:  # e.g. a full disk: record on, only without the journal
                log.error("%s; the journal is off, so a kill now loses the open chunk", exc)
                self.journal = None
            self.samples.put(item)

    def _journal_sample(self, key: str, payload: bytes, raw_att: bytes | None, encoding: str,
                        log_time_ns: int) -> None:
        """Into the journal now, what :meth:`_write` will record (its filters, without its counting)."""
        assert self.journal is not None
        att = unpack_attachment(raw_att)
        msgtype = msgtype_from_encoding(encoding) or self.key_types.get(key)
        if ((att is not None and att.end_of_stream) or not self.flow.records(key)
                or msgtype is None or not self._type_ok(msgtype)):
            self.journal.skip()
            return
        stamp_ns = stamp_ns_from_cdr(payload, msgtype)
        self.journal.write(key, msgtype, self._msgdef, payload, log_time_ns=log_time_ns,
                           publish_time_ns=stamp_ns if stamp_ns is not None else log_time_ns,
                           sequence=att.sequence if att else 0)

    def _type_ok(self, msgtype: str) -> bool:
        known = self._types_ok.get(msgtype)
        if known is None:
            try:
                message_class(msgtype)
                known = True
            except SonoflowError:
                known = False
            self._types_ok[msgtype] = known
        return known

    def _msgdef(self, msgtype: str) -> str:
        if msgtype not in self._msgdefs:
            self._msgdefs[msgtype] = msgdef(msgtype)
        return self._msgdefs[msgtype]

    def _on_status(self, sample: zenoh.Sample) -> None:
        """Keep each operator's input-queue drops: they happen after the recorder saw the message,
        so sequence gaps cannot show them, yet a replay of such a run will not match it."""
        status = Status.decode(sample.payload.to_bytes())
        if status is not None and status.dropped_by_key:
            self.dropped_by_operator[status.id] = dict(status.dropped_by_key)
        if status is not None and status.shm:  # pool exhaustion belongs in the file too
            self.shm_by_operator[status.id] = dict(status.shm)
        if status is not None and status.fields:
            self.fields_by_operator[status.id] = dict(status.fields)

    def _write_loop(self) -> None:
        while True:
            try:
                item = self.samples.get(timeout=0.02)
            except queue.Empty:
                self._send_acks(force=True)
                # A quiet key must not keep a chunk open for long.
                if self.writer.poll(time.time_ns()):
                    self._caught_up()
                continue
            if item is _STOP:
                self._send_acks(force=True)
                return
            chunks = self.writer.chunks_written
            self._write(*item)
            self._processed += 1
            if self.writer.chunks_written != chunks:
                self._caught_up()
            if self.samples.empty():
                self._send_acks(force=True)

    def _caught_up(self) -> None:
        """A chunk reached the OS: every item handled so far is in the file."""
        journal = self.journal  # the callback may switch it off meanwhile
        if journal is not None:
            journal.caught_up(self._processed)

    def _note_written(self, key: str, instance: int, sequence: int) -> None:
        if self.flow.clock != "sim":
            return
        _, _, since = self._acks.get(key, (instance, 0, 0))
        self._acks[key] = (instance, sequence, since + 1)
        if since + 1 >= ACK_EVERY:
            self._send_acks(force=False)

    def _send_acks(self, *, force: bool) -> None:
        """Tell the publishers how far the file has them (sim time: they wait for it)."""
        for key, (instance, sequence, since) in self._acks.items():
            if since and (force or since >= ACK_EVERY):
                self.session.put(ack_key(self.flow.namespace, RECORDER_ID, key), Ack(instance, sequence, 0).encode())
                self._acks[key] = (instance, sequence, 0)

    def _write(self, key: str, payload: bytes, raw_att: bytes | None, encoding: str, log_time_ns: int) -> None:
        self.received += 1
        att = unpack_attachment(raw_att)
        if att is not None:
            self.gaps.observe(key, att)
            if att.end_of_stream:
                self.ended.add(key)
                return
            self._note_written(key, att.instance, att.sequence)  # even when not kept: nothing to wait for
        if not self.flow.records(key):
            return
        msgtype = msgtype_from_encoding(encoding) or self.key_types.get(key)
        if msgtype is None:
            self.unknown_type[key] = self.unknown_type.get(key, 0) + 1
            if self.unknown_type[key] == 1:
                log.warning("key %r: payload with no message type (encoding %r); not recorded", key, encoding)
            return
        try:
            message_class(msgtype)
        except SonoflowError:
            self.unknown_type[key] = self.unknown_type.get(key, 0) + 1
            if self.unknown_type[key] == 1:
                log.warning("key %r: unknown message type %r; not recorded", key, msgtype)
            return
        self.writer.add_channel(key, msgtype, msgdef(msgtype))
        stamp_ns = stamp_ns_from_cdr(payload, msgtype)
        self.writer.write(
            key,
            payload,
            log_time_ns=log_time_ns,
            publish_time_ns=stamp_ns if stamp_ns is not None else log_time_ns,
            sequence=att.sequence if att else 0,
        )
        self.written += 1
        self.written_by_key[key] = self.written_by_key.get(key, 0) + 1

    def publish_status(self, state: str) -> None:
        status = Status(id=RECORDER_ID, state=state, received=self.received, emitted=self.written,
                        missed=sum(self.gaps.missed.values()), queue=self.samples.qsize())
        self._status.put(status.encode())

    def wait_for_streams_to_end(self, timeout_s: float) -> None:
        """Give in-flight messages time to arrive: until every seen flow key ended, or the timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            seen = set(self.gaps.last)
            if seen and seen <= self.ended:
                return
            time.sleep(0.02)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.samples.put(_STOP)
        self._thread.join()
        dropped = {f"{op}:{key}": str(n) for op, keys in sorted(self.dropped_by_operator.items())
                   for key, n in sorted(keys.items())}
        self.writer.add_metadata(DROPPED_METADATA, dropped)
        self.writer.add_metadata(SHM_METADATA, shm_metadata(self.flow.shm, self.shm_by_operator))
        self.writer.add_metadata(OPERATOR_FIELDS_METADATA, operator_fields_metadata(self.fields_by_operator))
        self.writer.add_metadata(ENDED_METADATA, {k: str(self.written_by_key.get(k, 0)) for k in sorted(self.ended)})
        self.writer.close(missed_per_key=dict(self.gaps.missed))
        if self._journal is not None:  # the file is finished and synced: it holds everything
            self._journal.discard()  # (also a journal switched off after an error: its files are there)
        self._token.undeclare()


def operator_fields_metadata(by_operator: dict[str, dict[str, Any]]) -> dict[str, str]:
    """The ``OPERATOR_FIELDS_METADATA`` record: ``operator:field`` -> the field's last value as JSON."""
    return {f"{op}:{name}": json.dumps(value, sort_keys=True)
            for op, fields in sorted(by_operator.items()) for name, value in sorted(fields.items())}


def main(argv: list[str] | None = None) -> int:
    parser = process_parser("python -m sonoflow.recorder")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    if not prepare_process(args):
        return 1
    flow = load_flow(args.flow, seed=args.seed, overrides=args.overrides, clock=args.clock)
    session = open_client(args.connect, shm=flow.shm, lossless=flow.clock == "sim")
    chunk_size = flow.record.chunk_size if flow.record else None
    recorder = Recorder(flow, session, Path(args.out), chunk_size=chunk_size, rate=args.rate)
    terminated = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: terminated.set())
    signal.signal(signal.SIGINT, lambda *_: terminated.set())
    try:
        while not (recorder.stop_requested.is_set() or terminated.is_set()):
            recorder.publish_status("running")
            recorder.stop_requested.wait(0.5)
        if recorder.stop_requested.is_set():
            recorder.wait_for_streams_to_end(END_WAIT_S)
    finally:
        recorder.close()
        recorder.publish_status("done")
        session.close()
    missed = sum(recorder.gaps.missed.values())
    log.info("recorded %d messages to %s (%d missed)", recorder.written, args.out, missed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
