"""OpenIGTLink in: tracked ultrasound from a PLUS server (or any OpenIGTLink server) as the emulator's keys.

A lab streams its frame grabber and tracker through PLUS as OpenIGTLink IMAGE and TRANSFORM messages;
this bridge connects as a client and publishes them as the same ``image``, ``image_info`` and
``probe_pose`` the simulated rig publishes, so a flow swaps the emulator for a real scanner by editing
one operator. pyigtl parses the messages; the socket layer is ours, because pyigtl's client keeps only
the newest message per device and polls with sleeps, and a recording must keep every frame in order.
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pyigtl
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from sonoflow.errors import MessageError, OperatorError
from sonoflow.messages import (
    BridgeStatus,
    Image,
    Point,
    Pose,
    PoseStamped,
    Quaternion,
    UsImageInfo,
    header,
    image_from_array,
)
from sonoflow.operator import Context, Source, SourceIO

HEADER_SIZE = pyigtl.MessageBase.IGTL_HEADER_SIZE  # 58 bytes
_HEADER = struct.Struct("> H 12s 20s II Q Q")
_IMAGE_HEADER = struct.Struct("> H B B B B H H H 12f H H H H H H")  # 72 bytes, after any extended header
_EXTENDED_HEADER = struct.Struct("> H H I I")
_U16 = struct.Struct("> H")
MAX_BODY_BYTES = 256 * 1024 * 1024
_SCALAR_TYPES = {2: np.int8, 3: np.uint8, 4: np.int16, 5: np.uint16, 6: np.int32, 7: np.uint32,
                 10: np.float32, 11: np.float64}
PROBE_FRAME = "probe"
REFERENCE_FRAME = "patient"


class IgtlFormatError(OperatorError):
    """A message that cannot be what its header says (wrong size, unknown scalar type, bad header)."""


class ConnectionClosed(OSError):
    """The server closed the connection."""


@dataclass(frozen=True)
class IgtlHeader:
    version: int
    message_type: str
    device_name: str
    timestamp_ns: int
    body_size: int
    crc: int


def parse_header(raw: bytes | bytearray | memoryview) -> IgtlHeader:
    """The 58-byte OpenIGTLink header; timestamps are 32.32 fixed point seconds."""
    version, mtype, device, sec, frac, body_size, crc = _HEADER.unpack(raw)
    try:
        message_type = mtype.rstrip(b"\0 ").decode("ascii")
        device_name = device.rstrip(b"\0 ").decode("utf-8")
    except UnicodeDecodeError as exc:
        raise IgtlFormatError(f"header has undecodable type or device name ({mtype!r}, {device!r})") from exc
    if body_size > MAX_BODY_BYTES:
        raise IgtlFormatError(
            f"{message_type or '?'} message from device {device_name!r} declares a {body_size}-byte body "
            f"(over the {MAX_BODY_BYTES}-byte limit): not an OpenIGTLink stream, or a corrupt header"
        )
    timestamp_ns = sec * 1_000_000_000 + (frac * 1_000_000_000 >> 32)
    return IgtlHeader(version, message_type, device_name, timestamp_ns, body_size, crc)


class IgtlReader:
    """Reads whole messages from a socket whose timeout is short, keeping a partial message across
    timeouts, so the caller can check for a stop between reads without losing bytes.

    The body buffer grows with the bytes that arrive (doubling from ``FIRST_BODY_BYTES``), so a header
    that declares a huge body costs memory only once that many bytes really come."""

    FIRST_BODY_BYTES = 1 << 20

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._header = bytearray(HEADER_SIZE)
        self._have = 0
        self._parsed: IgtlHeader | None = None
        self._body = bytearray()

    def read(self) -> tuple[IgtlHeader, bytearray] | None:
        """The next complete (header, body), or None if the socket timed out first."""
        try:
            if self._parsed is None:
                self._fill_header()
                self._parsed = parse_header(self._header)
                self._body = bytearray(min(self._parsed.body_size, self.FIRST_BODY_BYTES))  # fresh: pixels view it
                self._have = 0
            self._fill_body(self._parsed.body_size)
        except TimeoutError:
            return None
        result = (self._parsed, self._body)
        self._parsed, self._have = None, 0
        return result

    def _recv_into(self, buf: bytearray) -> None:
        n = self.sock.recv_into(memoryview(buf)[self._have:])  # the view is gone before buf may grow
        if n == 0:
            raise ConnectionClosed("the server closed the connection")
        self._have += n

    def _fill_header(self) -> None:
        while self._have < HEADER_SIZE:
            self._recv_into(self._header)

    def _fill_body(self, size: int) -> None:
        while self._have < size:
            if self._have == len(self._body):
                self._body.extend(bytes(min(size, 2 * len(self._body)) - len(self._body)))
            self._recv_into(self._body)


@dataclass(frozen=True)
class IgtlImage:
    """A 2-D OpenIGTLink image: pixels (rows, cols[, components]) and its ijk->world matrix in mm."""

    device_name: str
    pixels: np.ndarray
    ijk_to_world_mm: np.ndarray

    @property
    def spacing_mm(self) -> tuple[float, float]:
        """(column i, row j) spacing: the lengths of the matrix's first two columns."""
        return (float(np.linalg.norm(self.ijk_to_world_mm[:3, 0])), float(np.linalg.norm(self.ijk_to_world_mm[:3, 1])))


def _content(head: IgtlHeader, body: bytes | bytearray | memoryview) -> memoryview:
    """The message content: the body less the extended header and metadata of version-2 headers."""
    view = memoryview(body)
    if head.version < 2:
        return view
    if len(view) < _EXTENDED_HEADER.size:
        raise IgtlFormatError(f"{head.message_type} from {head.device_name!r}: body shorter than its extended header")
    ext_size, meta_header_size, meta_size, _msg_id = _EXTENDED_HEADER.unpack_from(view)
    end = len(view) - meta_header_size - meta_size
    if ext_size < _EXTENDED_HEADER.size or end < ext_size:
        raise IgtlFormatError(f"{head.message_type} from {head.device_name!r}: inconsistent extended header")
    _check_metadata(head, view[end:], meta_header_size)
    return view[ext_size:end]


_TEXT_ENCODINGS = {3: "US-ASCII", 106: "UTF-8"}  # the IANA character sets pyigtl decodes


def _check_metadata(head: IgtlHeader, meta: memoryview, header_size: int) -> None:
    """Index count and value encodings of the metadata, which pyigtl would trip over with a TypeError."""
    if not header_size:
        return
    count = _U16.unpack_from(meta)[0] if header_size >= 2 else -1
    if count < 0 or header_size < 2 + 8 * count:
        raise IgtlFormatError(f"{head.message_type} from {head.device_name!r}: a {header_size}-byte metadata "
                              f"header cannot index {count} entries")
    for i in range(count):
        encoding = _U16.unpack_from(meta, 2 + 8 * i + 2)[0]
        if encoding not in _TEXT_ENCODINGS:
            raise IgtlFormatError(f"{head.message_type} from {head.device_name!r}: metadata entry {i} has text "
                                  f"encoding {encoding} (known: {_TEXT_ENCODINGS})")


def _unpack(msg: Any, head: IgtlHeader, body: bytes | memoryview, where: str) -> None:
    """pyigtl's unpack on untrusted bytes: it raises assorted types (a TypeError from its own
    ``raise "Unsupported encoding"`` on bad metadata), all of them a malformed message here."""
    try:
        msg.unpack(_pyigtl_fields(head), body)
    except MemoryError:
        raise
    except Exception as exc:
        raise IgtlFormatError(f"{where}: {exc if isinstance(exc, ValueError | struct.error) else repr(exc)}") from exc


def _pyigtl_fields(head: IgtlHeader) -> dict[str, Any]:
    return {"header_version": head.version, "message_type": head.message_type, "device_name": head.device_name,
            "timestamp": head.timestamp_ns / 1e9}


def parse_image(head: IgtlHeader, body: bytes | bytearray | memoryview) -> IgtlImage:
    """An IMAGE message, checked against its declared size and type before pyigtl reads it."""
    content = _content(head, body)
    where = f"IMAGE from device {head.device_name!r}"
    if len(content) < _IMAGE_HEADER.size:
        raise IgtlFormatError(f"{where}: {len(content)} bytes, shorter than the {_IMAGE_HEADER.size}-byte image header")
    fields = _IMAGE_HEADER.unpack_from(content)
    components, scalar_type = fields[1], fields[2]
    size_i, size_j, size_k = fields[5:8]
    dtype = _SCALAR_TYPES.get(scalar_type)
    if dtype is None:
        raise IgtlFormatError(f"{where}: unknown scalar type {scalar_type} (known: {sorted(_SCALAR_TYPES)})")
    if size_k != 1:
        raise IgtlFormatError(f"{where}: a volume of {size_k} slices; this bridge takes 2-D images")
    if not np.all(np.isfinite(fields[8:20])):  # pyigtl would carry them into the matrix (and the spacing)
        raise IgtlFormatError(f"{where}: the axes, spacing or centre hold NaN or infinity")
    expected = size_i * size_j * size_k * max(components, 1) * np.dtype(dtype).itemsize
    carried = len(content) - _IMAGE_HEADER.size
    if carried != expected:
        raise IgtlFormatError(
            f"{where}: declares {size_i}x{size_j}x{size_k}, {components} component(s) of {np.dtype(dtype).name} "
            f"({expected} bytes) but carries {carried} bytes of pixels"
        )
    msg = pyigtl.ImageMessage()
    # A view keeps the pixels uncopied; pyigtl decodes version-2 metadata only from bytes.
    _unpack(msg, head, memoryview(body) if head.version < 2 else bytes(body), where)
    pixels = msg.image[0]  # (k, j, i[, c]) -> (rows j, cols i[, c])
    if pixels.dtype.byteorder == ">":
        pixels = pixels.astype(pixels.dtype.newbyteorder("<"))
    return IgtlImage(head.device_name, pixels, np.asarray(msg.ijk_to_world_matrix, dtype=np.float64))


def parse_transform(head: IgtlHeader, body: bytes | bytearray | memoryview) -> np.ndarray:
    """A TRANSFORM message as a 4x4 matrix (translation in mm)."""
    content = _content(head, body)
    if len(content) != 48:
        raise IgtlFormatError(f"TRANSFORM from device {head.device_name!r}: {len(content)} bytes, expected 48")
    msg = pyigtl.TransformMessage()
    _unpack(msg, head, bytes(body), f"TRANSFORM from device {head.device_name!r}")
    return np.asarray(msg.matrix, dtype=np.float64)


def image_messages(image: IgtlImage, *, stamp_ns: int, frame_id: str, geometry: str,
                   centre_frequency_hz: float) -> tuple[Any, Any]:
    """``sensor_msgs/Image`` and ``UsImageInfo`` of an IGTL image (rows axial, columns lateral)."""
    try:
        img = image_from_array(image.pixels, stamp_ns=stamp_ns, frame_id=frame_id)
    except MessageError as exc:
        raise IgtlFormatError(f"IMAGE from device {image.device_name!r}: {exc}") from exc
    rows, cols = image.pixels.shape[:2]
    lateral_mm, axial_mm = image.spacing_mm
    info = UsImageInfo(header=header(stamp_ns, frame_id), geometry=geometry, axial_spacing_m=axial_mm / 1000,
                       lateral_spacing_m=lateral_mm / 1000, depth_m=rows * axial_mm / 1000,
                       aperture_m=cols * lateral_mm / 1000, centre_frequency_hz=centre_frequency_hz,
                       steer_half_angle_deg=0.0)
    return img, info


def pose_message(matrix_mm: np.ndarray, *, stamp_ns: int, frame_id: str) -> Any:
    """``geometry_msgs/PoseStamped`` (metres, quaternion xyzw) of a rigid 4x4 transform in mm."""
    if not np.all(np.isfinite(matrix_mm)):
        raise IgtlFormatError("TRANSFORM holds NaN or infinity")
    try:
        x, y, z, w = Rotation.from_matrix(matrix_mm[:3, :3]).as_quat()  # nearest rotation, if not orthonormal
    except ValueError as exc:  # a reflection or a singular matrix has no nearest rotation
        det = float(np.linalg.det(matrix_mm[:3, :3]))
        raise IgtlFormatError(f"TRANSFORM rotation part is not a rotation (determinant {det:.3g})") from exc
    t = matrix_mm[:3, 3] / 1000
    return PoseStamped(header=header(stamp_ns, frame_id),
                       pose=Pose(position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                                 orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))))


class IgtlIn(Source):
    """Images and probe poses from an OpenIGTLink server (PLUS), published as the emulator's keys.

    Connects as a client and reconnects with exponential backoff; a server that cannot be reached
    before the first connection within ``give_up_after_s`` fails the operator with the host and port.
    A malformed image or an unsupported message type is logged (once per kind), counted and skipped:
    the stream goes on. ``status`` reports connecting, connected, stalled (no message for
    ``stall_after_s``) and disconnected.
    """

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        host: str = "127.0.0.1"
        port: int = Field(18944, ge=1, le=65535)
        image_device: str = Field("", description="only images from this device; '' takes any")
        pose_device: str = Field("ProbeToReference", description="the TRANSFORM published as probe_pose")
        stamp: Literal["receipt", "device"] = "receipt"
        frame_id: str = PROBE_FRAME
        reference_frame_id: str = REFERENCE_FRAME
        geometry: str = "linear"
        centre_frequency_hz: float = Field(0.0, ge=0, description="the scanner's, for image_info; 0 if unknown")
        check_crc: bool = Field(False, description="CRC-64 of each body; about 1.2 ms per 800x600 frame here")
        connect_timeout_s: float = Field(2.0, gt=0)
        give_up_after_s: float = Field(10.0, gt=0, description="before the first connection only")
        backoff_s: float = Field(0.1, gt=0)
        max_backoff_s: float = Field(2.0, gt=0)
        stall_after_s: float = Field(1.0, gt=0)
        max_images: int | None = Field(None, ge=1, description="end after this many images (None: run until stopped)")

    outputs = {"image": Image, "image_info": UsImageInfo, "probe_pose": PoseStamped, "status": BridgeStatus}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.peer = f"{cfg.host}:{cfg.port}"
        try:
            socket.getaddrinfo(cfg.host, cfg.port, type=socket.SOCK_STREAM)
        except socket.gaierror as exc:
            raise OperatorError(f"OpenIGTLink server {self.peer}: host {cfg.host!r} does not resolve ({exc})") from exc
        self.received = 0
        self.images = 0
        self.skipped: dict[str, int] = {}
        self._state = ""
        self._last_ns = 0

    # -- status -----------------------------------------------------------------------------------
    def _status(self, io: SourceIO, state: str, detail: str = "") -> None:
        if state == self._state:
            return
        self._state = state
        now_ns = io.receive_stamp_ns()
        idle_s = (now_ns - self._last_ns) / 1e9 if self._last_ns else 0.0
        io.emit("status", BridgeStatus(header=header(now_ns, "igtl"), state=state, peer=self.peer, detail=detail,
                                       received=self.received, idle_s=idle_s))

    def _skip(self, ctx: Context, kind: str, why: str) -> None:
        count = self.skipped.get(kind, 0) + 1
        self.skipped[kind] = count
        if count == 1:
            ctx.log.error("OpenIGTLink server %s: %s; skipping such messages (counted)", self.peer, why)

    # -- the device thread --------------------------------------------------------------------------
    def run_source(self, ctx: Context, io: SourceIO) -> None:
        cfg = ctx.config
        started_ns = io.receive_stamp_ns()
        connected_once = False
        backoff_s = cfg.backoff_s
        attempts = 0
        while not io.stopping():
            self._status(io, "connecting", f"attempt {attempts + 1}")
            attempts += 1
            try:
                sock = socket.create_connection((cfg.host, cfg.port), timeout=cfg.connect_timeout_s)
            except OSError as exc:
                waited_s = (io.receive_stamp_ns() - started_ns) / 1e9
                if not connected_once and waited_s >= cfg.give_up_after_s:
                    self._status(io, "failed", str(exc))
                    raise OperatorError(
                        f"OpenIGTLink server {self.peer} unreachable: {exc} "
                        f"({attempts} attempts over {waited_s:.1f} s; is PLUS running, and is the port right?)"
                    ) from exc
                self._status(io, "disconnected", str(exc))
                if io.wait(backoff_s):
                    return
                backoff_s = min(backoff_s * 2, cfg.max_backoff_s)
                continue
            connected_once, backoff_s, attempts = True, cfg.backoff_s, 0
            with sock:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.settimeout(0.1)  # how often a stop or a stall is noticed
                self._status(io, "connected")
                ctx.log.info("connected to OpenIGTLink server %s", self.peer)
                try:
                    if self._stream(ctx, io, IgtlReader(sock)):
                        return
                except (ConnectionClosed, ConnectionError, OSError) as exc:
                    self._status(io, "disconnected", str(exc))
                    ctx.log.warning("OpenIGTLink server %s: %s; reconnecting", self.peer, exc)

    def _stream(self, ctx: Context, io: SourceIO, reader: IgtlReader) -> bool:
        """Read until the connection drops (raises) or the operator should end (True)."""
        cfg = ctx.config
        while not io.stopping():
            try:
                got = reader.read()
            except IgtlFormatError as exc:  # the stream can no longer be framed: drop the connection
                self._skip(ctx, "header", str(exc))
                raise ConnectionClosed(f"unframeable stream: {exc}") from exc
            now_ns = io.receive_stamp_ns()
            if got is None:
                if self._last_ns and (now_ns - self._last_ns) / 1e9 > cfg.stall_after_s:
                    self._status(io, "stalled", f"no message for more than {cfg.stall_after_s:g} s")
                continue
            head, body = got
            self.received += 1
            self._last_ns = now_ns
            self._status(io, "connected")
            if cfg.check_crc and pyigtl.messages.CRC64(body) != head.crc:
                self._skip(ctx, "crc", f"{head.message_type} from {head.device_name!r} fails its CRC-64")
                continue
            stamp_ns = now_ns if cfg.stamp == "receipt" else head.timestamp_ns
            try:
                self._handle(ctx, io, head, body, stamp_ns)
            except IgtlFormatError as exc:
                self._skip(ctx, f"malformed {head.message_type}", str(exc))
            if cfg.max_images is not None and self.images >= cfg.max_images:
                return True
        return True

    def _handle(self, ctx: Context, io: SourceIO, head: IgtlHeader, body: bytearray, stamp_ns: int) -> None:
        cfg = ctx.config
        if head.message_type == "IMAGE":
            if cfg.image_device and head.device_name != cfg.image_device:
                return
            image, info = image_messages(parse_image(head, body), stamp_ns=stamp_ns, frame_id=cfg.frame_id,
                                         geometry=cfg.geometry, centre_frequency_hz=cfg.centre_frequency_hz)
            io.emit("image", image)
            io.emit("image_info", info)
            self.images += 1
        elif head.message_type == "TRANSFORM":
            if head.device_name == cfg.pose_device:
                io.emit("probe_pose", pose_message(parse_transform(head, body), stamp_ns=stamp_ns,
                                                   frame_id=cfg.reference_frame_id))
        else:
            self._skip(ctx, f"type {head.message_type}",
                       f"unsupported message type {head.message_type!r} (device {head.device_name!r}); "
                       "this bridge takes IMAGE and TRANSFORM")

    def on_stop(self, ctx: Context) -> None:
        skipped = ", ".join(f"{n} {kind}" for kind, n in sorted(self.skipped.items())) or "none"
        ctx.log.info("OpenIGTLink server %s: %d messages, %d images; skipped: %s",
                     self.peer, self.received, self.images, skipped)
