"""OpenIGTLink out: images, the probe pose and the vertebra level to 3D Slicer's OpenIGTLinkIF.

pyigtl packs the messages; the socket layer is ours, because pyigtl's server and client keep only
the newest message per device and poll with sleeps, while Slicer should get every message, in
order, with bounded memory. One I/O thread (started in setup) accepts or connects with backoff and
writes each peer's bounded queue; ``on_input`` only converts, packs and enqueues, so it never waits
on the network. When a slow peer's queue is full the oldest message is dropped; with no peer at
all messages are dropped. Both are counted and logged at the stop.

Geometry, as Slicer reads it (OpenIGTLinkIO treats every matrix as RAS, millimetres): the image's
columns are scanlines (i, along the probe's x), its rows axial samples (j, along the probe's z, into
the patient), spacing from the UsImageInfo published beside it. ``image_placement: reference``
composes that with the newest probe pose so the image lands in the patient frame (PLUS's
``Image_Reference``); ``probe`` leaves it in the probe frame, for use under ``ProbeToReference`` in
Slicer. Patient-frame coordinates go through unchanged (no LPS/RAS flips), so the image, the
transform and the points stay consistent with each other. Message timestamps are the header
stamps, never the wall clock.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import selectors
import socket
import struct
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from logging import Logger
from typing import Any, Literal

import numpy as np
import pyigtl
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.spatial.transform import Rotation

from sonoflow.errors import SonoflowError
from sonoflow.messages import Image, PoseStamped, UsImageInfo, VertebraLabel, array_from_image, stamp_ns_of
from sonoflow.operator import Context, Emitted, Operator

DEVICE_NAME_BYTES = 20  # the header's device name field
_TIMESTAMP_OFFSET = 2 + 12 + 20  # version, type, device name: then seconds and fraction (big endian)
_TIMESTAMP = struct.Struct(">II")


class IgtlLinkError(SonoflowError):
    """The OpenIGTLink link could not be opened or failed: says which host:port and why."""


class IgtlInputError(SonoflowError, ValueError):
    """A message this bridge was fed cannot be sent: says which (its stamp) and why."""


# -- pure conversions ------------------------------------------------------------------------------


def igtl_timestamp(stamp_ns: int) -> tuple[int, int]:
    """(seconds, 2^-32 s fraction) of a header stamp, as OpenIGTLink's 64-bit timestamp holds it.

    The fraction is built bit by bit as OpenIGTLink's ``igtl_nanosec_to_frac`` does, so its
    ``igtl_frac_to_nanosec`` (Slicer's side) gives the nanoseconds back exactly.
    """
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    base, mask, frac = 1_000_000_000, 0x80000000, 0
    while mask:
        base = (base + 1) >> 1
        if nanosec >= base:
            frac |= mask
            nanosec -= base
        mask >>= 1
    return sec, frac


def pack_stamped(message: pyigtl.MessageBase, stamp_ns: int) -> bytes:
    """``message.pack()`` with the exact header stamp: pyigtl goes through float seconds, which
    loses ~0.2 us at epoch stamps. The CRC covers the body only, so the header may be rewritten."""
    message.timestamp = stamp_ns / 1e9
    packed = bytearray(message.pack())
    _TIMESTAMP.pack_into(packed, _TIMESTAMP_OFFSET, *igtl_timestamp(stamp_ns))
    return bytes(packed)


def image_to_probe_mm(rows: int, cols: int, *, axial_spacing_mm: float, lateral_spacing_mm: float) -> np.ndarray:
    """IGTL ijk -> probe frame (mm): i = scanline (column) along x, centred on the array as the
    emulator lays lines out; j = axial sample (row) along z, sample centres at (j + 0.5) spacings;
    k = -y, which makes i, j, k right-handed."""
    matrix = np.eye(4)
    matrix[:3, 0] = (lateral_spacing_mm, 0.0, 0.0)
    matrix[:3, 1] = (0.0, 0.0, axial_spacing_mm)
    matrix[:3, 2] = (0.0, -1.0, 0.0)
    matrix[:3, 3] = (-(cols - 1) / 2.0 * lateral_spacing_mm, 0.0, 0.5 * axial_spacing_mm)
    return matrix


def pose_matrix_mm(pose: Any) -> np.ndarray | None:
    """A ``geometry_msgs/Pose`` (metres, quaternion xyzw) as a 4x4 with millimetre translation;
    None when the pose is not valid (NaN position, zero quaternion: the rig's "no pose")."""
    p, o = pose.position, pose.orientation
    quat = np.array([o.x, o.y, o.z, o.w], dtype=np.float64)
    position_mm = np.array([p.x, p.y, p.z], dtype=np.float64) * 1000.0
    if not (np.all(np.isfinite(quat)) and np.linalg.norm(quat) > 1e-9 and np.all(np.isfinite(position_mm))):
        return None
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat(quat).as_matrix()  # normalises the quaternion
    matrix[:3, 3] = position_mm
    return matrix


def transform_message(reference_from_probe_mm: np.ndarray, *, stamp_ns: int, device: str) -> pyigtl.TransformMessage:
    """TRANSFORM of a pose matrix (probe to reference, mm; float32 on the wire)."""
    return pyigtl.TransformMessage(reference_from_probe_mm, timestamp=stamp_ns / 1e9, device_name=device)


def image_message(
    image: Any, *, device: str, axial_spacing_mm: float, lateral_spacing_mm: float,
    reference_from_probe_mm: np.ndarray | None = None,
) -> pyigtl.ImageMessage:
    """IMAGE of a mono8/mono16 ``sensor_msgs/Image``: one slice (k), rows j, columns i, placed in
    the probe frame, or in the reference frame when ``reference_from_probe_mm`` is given."""
    pixels = array_from_image(image)
    rows, cols = pixels.shape
    matrix = image_to_probe_mm(rows, cols, axial_spacing_mm=axial_spacing_mm, lateral_spacing_mm=lateral_spacing_mm)
    if reference_from_probe_mm is not None:
        matrix = reference_from_probe_mm @ matrix
    voxels = np.ascontiguousarray(pixels).reshape(1, rows, cols)  # pyigtl's (k, j, i) axes
    return pyigtl.ImageMessage(voxels, ijk_to_world_matrix=matrix, world_coordinate_system="ras",
                               timestamp=_seconds(image), device_name=device)


def spacing_mm(info: Any) -> tuple[float, float]:
    """(axial, lateral) pixel spacing in mm of a UsImageInfo; a clear error for a bad one."""
    axial_mm, lateral_mm = float(info.axial_spacing_m) * 1000.0, float(info.lateral_spacing_m) * 1000.0
    if not (math.isfinite(axial_mm) and math.isfinite(lateral_mm) and axial_mm > 0 and lateral_mm > 0):
        raise IgtlInputError(
            f"UsImageInfo stamped {stamp_ns_of(info)} ns has spacing axial {info.axial_spacing_m} m, "
            f"lateral {info.lateral_spacing_m} m: both must be positive"
        )
    return axial_mm, lateral_mm


def label_text(label: Any) -> str:
    """What Slicer shows for a VertebraLabel: the level ("L3"), "none" out of view, "unknown" for
    a vertebra in view without a level."""
    if not label.present:
        return "none"
    return str(label.level) or "unknown"


def string_message(label: Any, *, device: str) -> pyigtl.StringMessage:
    return pyigtl.StringMessage(label_text(label), timestamp=_seconds(label), device_name=device)


def points_message(points_mm: dict[str, np.ndarray], *, stamp_ns: int, device: str) -> pyigtl.PointMessage:
    """POINT with one named point per level: where the probe was when that level came into view."""
    names = list(points_mm)
    positions = np.array([points_mm[name] for name in names], dtype=np.float32).reshape(-1, 3)
    return pyigtl.PointMessage(positions, names=names, groups="VertebraLevels", timestamp=stamp_ns / 1e9,
                               device_name=device)


def _seconds(msg: Any) -> float:
    return (stamp_ns_of(msg) or 0) / 1e9


# -- the socket layer ------------------------------------------------------------------------------


@dataclass
class LinkCounts:
    """Messages per fate. ``sent`` counts deliveries (one per peer); a message dropped for want of
    a peer counts once."""

    sent: int = 0
    bytes_sent: int = 0
    dropped_no_peer: int = 0
    dropped_full: int = 0
    dropped_unsent: int = 0  # queued when its peer left, or still queued at the close
    connections: int = 0
    bytes_received: int = 0  # what peers sent us (Slicer may push nodes): read and discarded


class _Peer:
    def __init__(self, sock: socket.socket, address: str) -> None:
        self.sock = sock
        self.address = address
        self.queue: deque[bytes] = deque()
        self.current: memoryview | None = None  # the message being written: never dropped midway
        self.events = selectors.EVENT_READ
        self.warned_full = False

    @property
    def busy(self) -> bool:
        return self.current is not None or bool(self.queue)


class IgtlLink:
    """TCP for OpenIGTLink: listen (server) or connect with backoff (client), on one I/O thread.

    ``send`` never blocks: it appends the packed bytes to each connected peer's bounded queue (the
    oldest goes when it is full) or counts the message dropped when there is no peer.
    """

    def __init__(self, *, mode: Literal["server", "client"], host: str, port: int, queue_size: int, log: Logger,
                 max_peers: int = 4, connect_timeout_s: float = 2.0, reconnect_max_s: float = 2.0) -> None:
        self.mode = mode
        self.host = host
        self.port = port
        self.queue_size = queue_size
        self.max_peers = max_peers
        self.connect_timeout_s = connect_timeout_s
        self.reconnect_max_s = reconnect_max_s
        self.log = log
        self.counts = LinkCounts()
        self.error: BaseException | None = None
        self.last_connect_error = ""
        self._cond = threading.Condition()
        self._peers: dict[int, _Peer] = {}
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._listener: socket.socket | None = None
        self._address: Any = None
        self._family = socket.AF_INET
        self._connecting: tuple[socket.socket, float] | None = None
        self._next_attempt_s = 0.0
        self._backoff_s = 0.1
        self._warned_connect = False
        self._warned_no_peer = False
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._main, name=f"igtl-{mode}-{host}:{port}", daemon=True)

    @property
    def endpoint(self) -> str:
        return f"{self.host}:{self.port}"

    # -- called by the operator ---------------------------------------------------------------------
    def open(self) -> None:
        """Resolve, and in server mode bind and listen (so a port in use fails here), then start."""
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM)
        except socket.gaierror as exc:
            self._close_wake()
            raise IgtlLinkError(f"OpenIGTLink {self.mode} {self.endpoint}: cannot resolve host {self.host!r}: "
                                f"{exc.strerror}") from exc
        self._family, _, _, _, self._address = infos[0]
        if self.mode == "server":
            sock = socket.socket(self._family, socket.SOCK_STREAM)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind(self._address)
                sock.listen(self.max_peers)
            except OSError as exc:
                sock.close()
                self._close_wake()
                hint = {
                    errno.EADDRINUSE: " (another OpenIGTLink server, or a Slicer connector in server mode, holds "
                                      "it: pick another port or run this bridge in client mode)",
                    errno.EADDRNOTAVAIL: " (no interface of this machine has that address)",
                }.get(exc.errno or 0, "")
                raise IgtlLinkError(f"OpenIGTLink server cannot listen on {self.endpoint}: "
                                    f"{exc.strerror or exc}{hint}") from exc
            sock.setblocking(False)
            self._listener = sock
            self._sel.register(sock, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread.start()

    def has_peer(self) -> bool:
        with self._cond:
            return bool(self._peers)

    def wait_for_peer(self, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: bool(self._peers) or self.error is not None, timeout_s)

    def count_no_peer(self) -> None:
        """Count one message dropped because no peer is connected (logged once per such spell)."""
        with self._cond:
            self.counts.dropped_no_peer += 1
            if self._peers or self._warned_no_peer:
                return
            self._warned_no_peer = True
        where = "listening on" if self.mode == "server" else "connecting to"
        self.log.warning("no OpenIGTLink peer yet (%s %s): dropping messages until one connects; counted",
                         where, self.endpoint)

    def send(self, data: bytes) -> None:
        """Queue ``data`` (one packed message) for every connected peer."""
        with self._cond:
            peers = list(self._peers.values())
            for peer in peers:
                if len(peer.queue) >= self.queue_size:
                    peer.queue.popleft()
                    self.counts.dropped_full += 1
                    if not peer.warned_full:
                        peer.warned_full = True
                        self.log.warning("OpenIGTLink peer %s reads slower than the stream: its queue of %d is "
                                         "full, dropping the oldest messages; counted", peer.address, self.queue_size)
                peer.queue.append(data)
        if peers:
            self._wake()
        else:
            self.count_no_peer()

    def close(self, flush_timeout_s: float) -> LinkCounts:
        """Wait up to ``flush_timeout_s`` for the queues to drain, then close every socket."""
        if self._thread.is_alive():
            with self._cond:
                self._cond.wait_for(
                    lambda: self.error is not None or not any(p.busy for p in self._peers.values()), flush_timeout_s)
            self._stop.set()
            self._wake()
            self._thread.join(5.0)
        self._close_wake()
        return self.counts

    # -- the I/O thread -----------------------------------------------------------------------------
    def _wake(self) -> None:
        with contextlib.suppress(BlockingIOError, OSError):  # a wake already pending, or closed
            self._wake_w.send(b"\0")

    def _close_wake(self) -> None:
        if not self._closed:
            self._closed = True
            self._wake_r.close()
            self._wake_w.close()

    def _main(self) -> None:
        try:
            while not self._stop.is_set():
                self._maybe_connect()
                self._update_interest()
                for key, events in self._sel.select(self._select_timeout()):
                    self._dispatch(key, events)
                self._check_connect_deadline()
        except Exception as exc:  # raised again on the operator's thread, which fails the operator
            self.error = exc
            self.log.error("OpenIGTLink I/O on %s failed: %s: %s", self.endpoint, type(exc).__name__, exc)
        finally:
            self._close_all()

    def _dispatch(self, key: selectors.SelectorKey, events: int) -> None:
        tag = key.data
        if tag == "wake":
            with contextlib.suppress(BlockingIOError):
                while self._wake_r.recv(4096):
                    pass
        elif tag == "listen":
            self._accept()
        elif tag == "connect":
            self._finish_connect()
        elif isinstance(tag, _Peer):
            if events & selectors.EVENT_READ:
                self._read(tag)
            if events & selectors.EVENT_WRITE and tag.sock.fileno() in self._peers:
                self._write(tag)

    def _select_timeout(self) -> float:
        if self.mode != "client":
            return 1.0
        now = time.monotonic()
        if self._connecting is not None:
            return max(0.0, min(1.0, self._connecting[1] - now))
        if not self._peers:
            return max(0.0, min(1.0, self._next_attempt_s - now))
        return 1.0

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            sock, address = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        name = _address_text(address)
        if len(self._peers) >= self.max_peers:
            self.log.warning("OpenIGTLink peer %s refused: %d peers already connected to %s",
                             name, self.max_peers, self.endpoint)
            sock.close()
            return
        self._add_peer(sock, name)
        self.log.info("OpenIGTLink peer %s connected to %s", name, self.endpoint)

    def _add_peer(self, sock: socket.socket, name: str) -> None:
        sock.setblocking(False)
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        peer = _Peer(sock, name)
        self._sel.register(sock, selectors.EVENT_READ, peer)
        with self._cond:
            self._peers[sock.fileno()] = peer
            self.counts.connections += 1
            self._warned_no_peer = False
            self._cond.notify_all()

    def _maybe_connect(self) -> None:
        if self.mode != "client" or self._peers or self._connecting is not None:
            return
        now = time.monotonic()
        if now < self._next_attempt_s:
            return
        sock = socket.socket(self._family, socket.SOCK_STREAM)
        sock.setblocking(False)
        code = sock.connect_ex(self._address)
        if code in (0, errno.EINPROGRESS, errno.EWOULDBLOCK, errno.EALREADY):
            self._connecting = (sock, now + self.connect_timeout_s)
            self._sel.register(sock, selectors.EVENT_WRITE, "connect")
        else:
            self._connect_failed(sock, _strerror(code))

    def _finish_connect(self) -> None:
        assert self._connecting is not None
        sock = self._connecting[0]
        self._connecting = None
        self._sel.unregister(sock)
        code = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if code != 0:
            self._connect_failed(sock, _strerror(code))
            return
        self._backoff_s = 0.1
        self._warned_connect = False
        self._add_peer(sock, self.endpoint)
        self.log.info("connected to the OpenIGTLink server at %s", self.endpoint)

    def _check_connect_deadline(self) -> None:
        if self._connecting is not None and time.monotonic() >= self._connecting[1]:
            sock = self._connecting[0]
            self._connecting = None
            self._sel.unregister(sock)
            self._connect_failed(sock, f"no answer within {self.connect_timeout_s:g} s")

    def _connect_failed(self, sock: socket.socket, reason: str) -> None:
        sock.close()
        self.last_connect_error = reason
        if not self._warned_connect:
            self._warned_connect = True
            self.log.warning("cannot connect to an OpenIGTLink server at %s (%s); retrying, backing off to %g s",
                             self.endpoint, reason, self.reconnect_max_s)
        self._next_attempt_s = time.monotonic() + self._backoff_s
        self._backoff_s = min(self._backoff_s * 2, self.reconnect_max_s)

    def _read(self, peer: _Peer) -> None:
        try:
            data = peer.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop_peer(peer, f"failed ({exc.strerror or exc})")
            return
        if not data:
            self._drop_peer(peer, "closed the connection")
            return
        self.counts.bytes_received += len(data)

    def _write(self, peer: _Peer) -> None:
        while True:
            if peer.current is None:
                with self._cond:
                    if not peer.queue:
                        self._cond.notify_all()  # drained: a flush may be waiting
                        return
                    peer.current = memoryview(peer.queue.popleft())
            try:
                n = peer.sock.send(peer.current)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._drop_peer(peer, f"failed ({exc.strerror or exc})")
                return
            self.counts.bytes_sent += n
            if n == len(peer.current):
                peer.current = None
                with self._cond:
                    self.counts.sent += 1
            else:
                peer.current = peer.current[n:]

    def _update_interest(self) -> None:
        with self._cond:
            for peer in self._peers.values():
                wanted = selectors.EVENT_READ | (selectors.EVENT_WRITE if peer.busy else 0)
                if wanted != peer.events:
                    peer.events = wanted
                    self._sel.modify(peer.sock, wanted, peer)

    def _drop_peer(self, peer: _Peer, why: str) -> None:
        self._sel.unregister(peer.sock)
        with self._cond:
            self._peers.pop(peer.sock.fileno(), None)
            lost = len(peer.queue) + (peer.current is not None)
            self.counts.dropped_unsent += lost
            self._cond.notify_all()
        peer.sock.close()
        self.log.warning("OpenIGTLink peer %s %s; %d queued message(s) lost", peer.address, why, lost)
        if self.mode == "client":
            self._next_attempt_s = time.monotonic() + self._backoff_s

    def _close_all(self) -> None:
        with self._cond:
            peers = list(self._peers.values())
            self._peers.clear()
            for peer in peers:
                self.counts.dropped_unsent += len(peer.queue) + (peer.current is not None)
            self._cond.notify_all()
        for peer in peers:
            with contextlib.suppress(OSError):
                peer.sock.shutdown(socket.SHUT_WR)  # an orderly end after what was written
            peer.sock.close()
        if self._connecting is not None:
            self._connecting[0].close()
        if self._listener is not None:
            self._listener.close()
        self._sel.close()


def _address_text(address: Any) -> str:
    if isinstance(address, tuple) and len(address) >= 2:
        return f"{address[0]}:{address[1]}"
    return str(address)


def _strerror(code: int) -> str:
    return os.strerror(code)


# -- the operator ----------------------------------------------------------------------------------


class IgtlOut(Operator):
    """Streams what it is fed to OpenIGTLink peers (3D Slicer): IMAGE, TRANSFORM, STRING, POINT."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        mode: Literal["server", "client"] = Field(
            "server", description="server: listen on host:port for Slicer; client: connect to Slicer's server")
        host: str = Field("127.0.0.1", min_length=1, description="server: address to listen on; client: Slicer's")
        port: int = Field(18944, ge=1, le=65535)
        image_device: str = "Image_Reference"
        mask_device: str = "BoneMask_Reference"
        pose_device: str = "ProbeToReference"
        target_device: str = Field("TargetToReference", description="TRANSFORM of the target input (a planned "
                                   "point, e.g. a facet joint): sent beside the images, never placing them")
        label_device: str = "VertebraLevel"
        label_points_device: str | None = Field(
            None, description="POINT device with the probe position where each level came into view; None: off")
        image_placement: Literal["reference", "probe"] = Field(
            "reference", description="reference: compose the newest probe pose (probe frame until one came)")
        default_axial_spacing_mm: float = Field(1.0, gt=0, description="until an image_info arrives")
        default_lateral_spacing_mm: float = Field(1.0, gt=0, description="until an image_info arrives")
        queue_size: int = Field(32, ge=1, description="messages queued per peer; when full the oldest goes")
        max_peers: int = Field(4, ge=1)
        wait_for_peer_s: float = Field(
            0.0, ge=0, description="setup waits this long for a peer and fails without one; 0: start at once")
        flush_timeout_s: float = Field(2.0, ge=0, description="how long the stop waits for queued messages")
        connect_timeout_s: float = Field(2.0, gt=0)
        reconnect_max_s: float = Field(2.0, gt=0, description="client: longest wait between connection attempts")

        @field_validator("image_device", "mask_device", "pose_device", "target_device", "label_device",
                         "label_points_device")
        @classmethod
        def _device_name_fits(cls, name: str | None) -> str | None:
            if name is not None and not (0 < len(name.encode()) <= DEVICE_NAME_BYTES):
                raise ValueError(f"device name {name!r} must be 1 to {DEVICE_NAME_BYTES} bytes (the OpenIGTLink "
                                 "header's field)")
            return name

    # Each image is placed with the newest pose and info at or before its stamp: at equal stamps
    # the runtime hands inputs over in this order, so the ones published beside it come first.
    inputs = {"probe_pose": PoseStamped, "image_info": UsImageInfo, "image": Image, "mask": Image,
              "label": VertebraLabel, "target": PoseStamped}
    outputs = {}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.link = IgtlLink(mode=cfg.mode, host=cfg.host, port=cfg.port, queue_size=cfg.queue_size, log=ctx.log,
                             max_peers=cfg.max_peers, connect_timeout_s=cfg.connect_timeout_s,
                             reconnect_max_s=cfg.reconnect_max_s)
        self.link.open()
        self._info: Any = None
        self._reference_from_probe: np.ndarray | None = None
        self._probe_mm: np.ndarray | None = None
        self._last_level = ""
        self._points_mm: dict[str, np.ndarray] = {}
        self._offered: Counter[str] = Counter()
        self._invalid_poses = 0
        if cfg.wait_for_peer_s > 0 and not self.link.wait_for_peer(cfg.wait_for_peer_s):
            self.link.close(0.0)
            why = f" (last attempt: {self.link.last_connect_error})" if self.link.last_connect_error else ""
            raise IgtlLinkError(f"no OpenIGTLink peer connected ({cfg.mode} mode, {self.link.endpoint}) within "
                                f"wait_for_peer_s={cfg.wait_for_peer_s:g} s{why}")
        ctx.log.info("OpenIGTLink %s on %s", cfg.mode, self.link.endpoint)

    def on_input(self, port: str, msg: Any, ctx: Context) -> Emitted:
        if self.link.error is not None:
            raise IgtlLinkError(f"OpenIGTLink link {self.link.endpoint} failed: {self.link.error}") from self.link.error
        cfg = ctx.config
        if port in ("image", "mask"):
            self._send_image(port, msg, ctx)
        elif port == "image_info":
            spacing_mm(msg)  # a bad info fails here, naming its stamp
            self._info = msg
        elif port in ("probe_pose", "target"):
            matrix = pose_matrix_mm(msg.pose)
            if matrix is None:
                self._invalid_poses += 1
                if self._invalid_poses == 1:
                    ctx.log.warning("%s stamped %d ns is not valid (NaN or zero quaternion): not sent; such poses "
                                    "are counted", port.replace("_", " "), stamp_ns_of(msg) or 0)
                return None
            if port == "probe_pose":
                self._reference_from_probe = matrix
                self._probe_mm = matrix[:3, 3].copy()
            device = cfg.pose_device if port == "probe_pose" else cfg.target_device
            stamp_ns = stamp_ns_of(msg) or 0
            self._offer(device, transform_message(matrix, stamp_ns=stamp_ns, device=device), stamp_ns)
        elif port == "label":
            self._on_label(msg, ctx)
        return None

    def _send_image(self, port: str, image: Any, ctx: Context) -> None:
        cfg = ctx.config
        if self._info is not None:
            axial_mm, lateral_mm = spacing_mm(self._info)
        else:
            axial_mm, lateral_mm = cfg.default_axial_spacing_mm, cfg.default_lateral_spacing_mm
        device = cfg.image_device if port == "image" else cfg.mask_device
        placement = self._reference_from_probe if cfg.image_placement == "reference" else None
        if not self.link.has_peer():  # no one to send to: skip the packing
            self._offered[device] += 1
            self.link.count_no_peer()
            return
        message = image_message(image, device=device, axial_spacing_mm=axial_mm, lateral_spacing_mm=lateral_mm,
                                reference_from_probe_mm=placement)
        self._offer(device, message, stamp_ns_of(image) or 0)

    def _on_label(self, label: Any, ctx: Context) -> None:
        cfg = ctx.config
        stamp_ns = stamp_ns_of(label) or 0
        self._offer(cfg.label_device, string_message(label, device=cfg.label_device), stamp_ns)
        level = str(label.level) if label.present else ""
        entered = bool(level) and level != self._last_level
        self._last_level = level
        if cfg.label_points_device is None or not entered or self._probe_mm is None:
            return
        self._points_mm[level] = self._probe_mm
        self._offer(cfg.label_points_device,
                    points_message(self._points_mm, stamp_ns=stamp_ns, device=cfg.label_points_device), stamp_ns)

    def _offer(self, device: str, message: pyigtl.MessageBase, stamp_ns: int) -> None:
        self._offered[device] += 1
        if self.link.has_peer():
            self.link.send(pack_stamped(message, stamp_ns))
        else:
            self.link.count_no_peer()

    def on_stop(self, ctx: Context) -> Emitted:
        counts = self.link.close(ctx.config.flush_timeout_s)
        offered = ", ".join(f"{n} {device}" for device, n in sorted(self._offered.items())) or "nothing"
        ctx.log.info(
            "OpenIGTLink %s %s: offered %s; sent %d (%d bytes, %d connection(s)); dropped %d with no peer, "
            "%d from full queues, %d unsent at a disconnect or the close; %d invalid pose(s) skipped",
            ctx.config.mode, self.link.endpoint, offered, counts.sent, counts.bytes_sent, counts.connections,
            counts.dropped_no_peer, counts.dropped_full, counts.dropped_unsent, self._invalid_poses,
        )
        return None
