"""Message types: ROS 2 definitions plus ours, CDR-encoded through rosbags' typestore.

ROS 2 types make recordings open in Foxglove and ``ros2 bag`` and let a ROS 2 driver bridged with
zenoh-bridge-ros2dds speak the same bytes. Our own ``.msg`` files live in ``sonoflow/msg``.
"""

from __future__ import annotations

import struct
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from sonoflow.errors import MessageError

MSG_DIR = Path(__file__).parent / "msg"
HEADER_TYPE = "std_msgs/msg/Header"


def _build_typestore() -> Typestore:
    store = get_typestore(Stores.ROS2_HUMBLE)
    for path in sorted(MSG_DIR.glob("*/msg/*.msg")):
        name = f"{path.parents[1].name}/msg/{path.stem}"
        store.register(get_types_from_msg(path.read_text(), name))
    return store


TYPESTORE = _build_typestore()
_T = TYPESTORE.types

Time: Any = _T["builtin_interfaces/msg/Time"]
Header: Any = _T["std_msgs/msg/Header"]
Image: Any = _T["sensor_msgs/msg/Image"]
JointState: Any = _T["sensor_msgs/msg/JointState"]
PoseStamped: Any = _T["geometry_msgs/msg/PoseStamped"]
WrenchStamped: Any = _T["geometry_msgs/msg/WrenchStamped"]
Sample: Any = _T["sonoflow_msgs/msg/Sample"]
Tick: Any = _T["sonoflow_msgs/msg/Tick"]
Summary: Any = _T["sonoflow_msgs/msg/Summary"]
ProbeCommand: Any = _T["sonoflow_msgs/msg/ProbeCommand"]
RigStatus: Any = _T["sonoflow_msgs/msg/RigStatus"]
UsImageInfo: Any = _T["sonoflow_msgs/msg/UsImageInfo"]
VertebraLabel: Any = _T["sonoflow_msgs/msg/VertebraLabel"]
GroundTruth: Any = _T["sonoflow_msgs/msg/GroundTruth"]
BridgeStatus: Any = _T["sonoflow_msgs/msg/BridgeStatus"]
Point: Any = _T["geometry_msgs/msg/Point"]
Quaternion: Any = _T["geometry_msgs/msg/Quaternion"]
Vector3: Any = _T["geometry_msgs/msg/Vector3"]
Pose: Any = _T["geometry_msgs/msg/Pose"]
Wrench: Any = _T["geometry_msgs/msg/Wrench"]
Clock: Any = _T["rosgraph_msgs/msg/Clock"]


def msgtype_of(obj: Any) -> str:
    """The ROS 2 type name (``sensor_msgs/msg/Image``) of a message class or instance."""
    name = getattr(obj, "__msgtype__", None)
    if not isinstance(name, str):
        raise MessageError(f"{obj!r} is not a message type (no __msgtype__)")
    return name


def message_class(msgtype: str) -> type:
    """The class of a registered type name; a clear error names unknown ones."""
    try:
        return _T[msgtype]
    except KeyError:
        raise MessageError(f"unknown message type {msgtype!r}") from None


def encode(msg: Any) -> memoryview:
    """CDR bytes of ``msg`` (little endian, as ROS 2 and rmw_zenoh write them)."""
    msgtype = msgtype_of(msg)
    try:
        return TYPESTORE.serialize_cdr(msg, msgtype)
    except Exception as exc:  # rosbags raises assorted errors for wrong field values
        raise MessageError(f"cannot encode {msgtype}: {type(exc).__name__}: {exc}") from exc


def decode(payload: bytes | memoryview, msgtype: str) -> Any:
    """Decode CDR bytes as ``msgtype``; arrays come back as zero-copy numpy views of ``payload``."""
    try:
        return TYPESTORE.deserialize_cdr(payload, msgtype)
    except Exception as exc:  # untrusted bytes: struct, index, unicode and value errors alike
        raise MessageError(
            f"payload of {len(payload)} bytes is not a valid {msgtype}: {type(exc).__name__}: {exc}"
        ) from exc


@cache
def msgdef(msgtype: str) -> str:
    """The ros2msg schema text MCAP stores for ``msgtype`` (with its dependencies), in ROS 2 syntax:
    rosbags' default is ROS 1's (``time stamp``), which ROS 2 readers such as mcap_ros2 refuse."""
    return TYPESTORE.generate_msgdef(msgtype, ros_version=2)[0]


@cache
def has_header(msgtype: str) -> bool:
    """Whether the type's first field is a std_msgs/Header (so its stamp sits at a fixed offset)."""
    fields = TYPESTORE.fielddefs[msgtype][1]
    if not fields:
        return False
    name, (_kind, spec) = fields[0]
    return name == "header" and spec == HEADER_TYPE


def header(stamp_ns: int, frame_id: str = "") -> Any:
    return Header(stamp=time_from_ns(stamp_ns), frame_id=frame_id)


def time_from_ns(stamp_ns: int) -> Any:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def stamp_ns_of(msg: Any) -> int | None:
    """Header stamp in ns, or None for a type without a header."""
    hdr = getattr(msg, "header", None)
    if hdr is None:
        return None
    return int(hdr.stamp.sec) * 1_000_000_000 + int(hdr.stamp.nanosec)


_CDR_STAMP = struct.Struct("<iI")


def stamp_ns_from_cdr(payload: bytes | memoryview, msgtype: str) -> int | None:
    """Header stamp read straight from CDR bytes (4-byte encapsulation header, then sec, nanosec).

    The recorder uses this to set MCAP publish_time without decoding whole images.
    """
    if not has_header(msgtype) or len(payload) < 12:
        return None
    sec, nanosec = _CDR_STAMP.unpack_from(payload, 4)
    return sec * 1_000_000_000 + nanosec


_PIXEL_LAYOUTS = {"mono8": (np.uint8, 1), "mono16": (np.uint16, 1), "8UC1": (np.uint8, 1), "16UC1": (np.uint16, 1),
                  "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "16SC1": (np.int16, 1),
                  "32FC1": (np.float32, 1)}
"""sensor_msgs/Image encoding -> (pixel dtype, channels) of the encodings read and written here."""
_ENCODING_OF = {(np.dtype(dtype), channels): encoding
                for encoding, (dtype, channels) in reversed(_PIXEL_LAYOUTS.items())}
"""(dtype, channels) -> the encoding written for it (the first listed: mono8, not 8UC1; rgb8, not bgr8)."""


def image_from_array(array: np.ndarray, *, stamp_ns: int, frame_id: str = "") -> Any:
    """A ``sensor_msgs/Image`` holding ``array``: (rows, cols) uint8/uint16/int16/float32, or
    (rows, cols, 3 or 4) uint8 as rgb8/rgba8; little endian."""
    channels = 1 if array.ndim == 2 else array.shape[2] if array.ndim == 3 else 0
    encoding = _ENCODING_OF.get((array.dtype.newbyteorder("="), channels))
    if encoding is None:
        raise MessageError(
            f"image array {array.dtype} {array.shape} has no sensor_msgs/Image encoding here (known: "
            + ", ".join(f"{np.dtype(d).name} x{c} -> {e}" for (d, c), e in _ENCODING_OF.items()) + ")"
        )
    pixels = np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))
    rows, cols = array.shape[:2]
    return Image(
        header=header(stamp_ns, frame_id),
        height=rows,
        width=cols,
        encoding=encoding,
        is_bigendian=0,
        step=cols * channels * array.dtype.itemsize,
        data=pixels.reshape(-1).view(np.uint8),
    )


def array_from_image(msg: Any) -> np.ndarray:
    """The pixels of a ``sensor_msgs/Image`` as a view: (height, width), or (height, width, channels)."""
    layout = _PIXEL_LAYOUTS.get(msg.encoding)
    if layout is None:
        raise MessageError(f"image encoding {msg.encoding!r} is not supported ({', '.join(_PIXEL_LAYOUTS)})")
    dtype, channels = layout
    row_bytes = msg.width * channels * np.dtype(dtype).itemsize
    expected = msg.height * row_bytes
    if len(msg.data) != expected or msg.step != row_bytes:
        raise MessageError(
            f"image data has {len(msg.data)} bytes, step {msg.step}; "
            f"{msg.width}x{msg.height} {msg.encoding} needs {expected}"
        )
    shape = (msg.height, msg.width) if channels == 1 else (msg.height, msg.width, channels)
    return np.asarray(msg.data).view(dtype).reshape(shape)
