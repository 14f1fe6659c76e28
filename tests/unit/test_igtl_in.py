"""OpenIGTLink in, without a network: framing, parsing and conversion against pyigtl's own packing."""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
import pyigtl
import pytest

from operators.bridges.openigtlink import (
    ConnectionClosed,
    IgtlFormatError,
    IgtlReader,
    image_messages,
    parse_header,
    parse_image,
    parse_transform,
    pose_message,
)
from sonoflow.messages import array_from_image, stamp_ns_of
from tests.integration.igtl_server import frame, ijk_to_world, malformed_image


def split(packed: bytes) -> tuple[object, bytes]:
    return parse_header(packed[:58]), packed[58:]


def test_header_fields_and_fixed_point_timestamp() -> None:
    msg = pyigtl.ImageMessage(frame(3, 8, 10)[np.newaxis], timestamp=1_700_000_000.25, device_name="Image_Ref")
    packed = msg.pack()
    head = parse_header(packed[:58])
    assert (head.message_type, head.device_name, head.version) == ("IMAGE", "Image_Ref", 1)
    assert head.body_size == len(packed) - 58
    assert abs(head.timestamp_ns - 1_700_000_000_250_000_000) < 1_000


def test_image_pixels_and_spacing_come_through() -> None:
    pixels = frame(7, 48, 64)
    head, body = split(pyigtl.ImageMessage(pixels[np.newaxis], ijk_to_world_matrix=ijk_to_world(),
                                           device_name="Image_Reference").pack())
    image = parse_image(head, body)
    assert np.array_equal(image.pixels, pixels)
    assert image.spacing_mm == pytest.approx((0.15, 0.2), rel=1e-6)
    img, info = image_messages(image, stamp_ns=5, frame_id="probe", geometry="linear", centre_frequency_hz=10e6)
    assert (img.height, img.width, img.encoding, stamp_ns_of(img)) == (48, 64, "mono8", 5)
    assert np.array_equal(array_from_image(img), pixels)
    assert info.axial_spacing_m == pytest.approx(0.2e-3, rel=1e-6)
    assert info.lateral_spacing_m == pytest.approx(0.15e-3, rel=1e-6)
    assert info.depth_m == pytest.approx(48 * 0.2e-3, rel=1e-6)


def test_version_2_header_with_metadata_and_mono16() -> None:
    pixels = (np.arange(12 * 9, dtype=np.uint16) * 300).reshape(12, 9)
    msg = pyigtl.ImageMessage(pixels[np.newaxis], device_name="Image_Reference")
    msg.header_version = 2
    msg.metadata = {"Probe": "L8-3"}
    head, body = split(msg.pack())
    image = parse_image(head, body)
    assert np.array_equal(image.pixels, pixels)
    img, _ = image_messages(image, stamp_ns=0, frame_id="probe", geometry="linear", centre_frequency_hz=0)
    assert img.encoding == "mono16"
    assert np.array_equal(array_from_image(img), pixels)


def test_big_endian_pixels_are_published_little_endian() -> None:
    pixels = (np.arange(6 * 5, dtype=np.uint16) * 1000).reshape(6, 5)
    head, body = split(pyigtl.ImageMessage(pixels[np.newaxis], device_name="d").pack())
    big = bytearray(body)
    big[4] = 1  # endianness: big
    big[72:] = pixels.astype(">u2").tobytes()
    image = parse_image(head, big)
    assert image.pixels.dtype == np.dtype("<u2")
    assert np.array_equal(image.pixels, pixels)


def test_an_image_shorter_than_its_dimensions_is_refused_with_both_sizes() -> None:
    packed = malformed_image(48, 64).pack()
    head, body = split(packed)
    with pytest.raises(IgtlFormatError, match=r"'Image_Reference': declares 64x48x1, 1 component\(s\) of uint8 "
                                              r"\(3072 bytes\) but carries 3062 bytes"):
        parse_image(head, body)


def test_unknown_scalar_type_and_volumes_are_refused() -> None:
    head, body = split(pyigtl.ImageMessage(frame(0, 4, 4)[np.newaxis], device_name="d").pack())
    bad = bytearray(body)
    bad[3] = 99  # scalar type byte
    with pytest.raises(IgtlFormatError, match="unknown scalar type 99"):
        parse_image(head, bad)
    head, body = split(pyigtl.ImageMessage(np.zeros((3, 4, 4), np.uint8), device_name="vol").pack())
    with pytest.raises(IgtlFormatError, match="a volume of 3 slices"):
        parse_image(head, body)


def test_transform_becomes_a_pose_in_metres() -> None:
    matrix = np.eye(4)
    matrix[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    matrix[:3, 3] = (10.0, -20.0, 30.0)
    head, body = split(pyigtl.TransformMessage(matrix, device_name="ProbeToReference").pack())
    pose = pose_message(parse_transform(head, body), stamp_ns=9, frame_id="patient")
    p, q = pose.pose.position, pose.pose.orientation
    assert (p.x, p.y, p.z) == pytest.approx((0.01, -0.02, 0.03))
    assert (q.x, q.y, q.z, q.w) == pytest.approx((0, 0, np.sqrt(0.5), np.sqrt(0.5)))
    with pytest.raises(IgtlFormatError, match="NaN"):
        pose_message(np.full((4, 4), np.nan), stamp_ns=0, frame_id="patient")


def test_an_absurd_body_size_is_refused_before_allocating() -> None:
    raw = struct.pack("> H 12s 20s II Q Q", 1, b"IMAGE", b"dev", 0, 0, 2**40, 0)
    with pytest.raises(IgtlFormatError, match="declares a 1099511627776-byte body"):
        parse_header(raw)


def test_reader_keeps_partial_messages_across_timeouts_and_sees_the_close() -> None:
    first = pyigtl.ImageMessage(frame(1, 30, 40)[np.newaxis], device_name="a").pack()
    second = pyigtl.TransformMessage(np.eye(4), device_name="b").pack()
    ours, theirs = socket.socketpair()
    ours.settimeout(0.02)
    reader = IgtlReader(ours)

    def trickle() -> None:
        data = first + second
        for start in range(0, len(data), 500):
            theirs.sendall(data[start:start + 500])
            time.sleep(0.005)
        time.sleep(0.1)
        theirs.close()

    writer = threading.Thread(target=trickle)
    writer.start()
    got, timeouts = [], 0
    with pytest.raises(ConnectionClosed):
        while True:
            item = reader.read()
            if item is None:
                timeouts += 1
            else:
                got.append(item)
    writer.join()
    ours.close()
    assert [head.message_type for head, _ in got] == ["IMAGE", "TRANSFORM"]
    assert np.array_equal(parse_image(*got[0]).pixels, frame(1, 30, 40))
    assert timeouts > 0  # the pauses were seen, and nothing was lost across them


def test_a_huge_declared_body_costs_memory_only_for_the_bytes_that_come() -> None:
    import tracemalloc

    declared = 200 * 1024 * 1024
    raw = struct.pack("> H 12s 20s II Q Q", 1, b"IMAGE", b"dev", 0, 0, declared, 0)
    ours, theirs = socket.socketpair()
    ours.settimeout(5)
    reader = IgtlReader(ours)
    writer = threading.Thread(target=lambda: (theirs.sendall(raw + bytes(3_000_000)), theirs.close()))
    tracemalloc.start()
    try:
        writer.start()
        with pytest.raises(ConnectionClosed):
            reader.read()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
        writer.join()
        ours.close()
    assert reader._have == 3_000_000  # every byte that came was kept
    assert peak < 16 * 1024 * 1024, peak  # not the 200 MiB the header declared


def test_a_body_larger_than_the_first_buffer_arrives_whole() -> None:
    pixels = (np.arange(3 * 1024 * 700) % 251).astype(np.uint8).reshape(1, 1024, 2100)
    packed = pyigtl.ImageMessage(pixels, device_name="big").pack()
    ours, theirs = socket.socketpair()
    ours.settimeout(5)
    writer = threading.Thread(target=lambda: (theirs.sendall(packed), theirs.close()))
    writer.start()
    head, body = IgtlReader(ours).read() or (None, b"")
    writer.join()
    ours.close()
    assert head is not None and head.body_size == len(body) == len(packed) - 58 > IgtlReader.FIRST_BODY_BYTES
    assert np.array_equal(parse_image(head, body).pixels, pixels[0])
