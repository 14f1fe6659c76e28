"""A PLUS stand-in: pyigtl's own OpenIGTLink server, in its own process, streaming numbered frames.

Frame ``i`` is a (rows, cols) uint8 image whose first row holds ``i`` in its first two bytes
(little endian) and whose pixels are ``(i + row + col) % 256`` elsewhere; it comes with a
ProbeToReference TRANSFORM translated by (i, 2i, 3i) mm. Prints ``ready`` once a client connected
and ``sent N`` when done, then keeps serving until killed (or exits with --exit).
"""

from __future__ import annotations

import argparse
import struct
import sys
import time

import numpy as np
import pyigtl

SPACING_MM = (0.15, 0.2)  # (lateral i, axial j)


def frame(index: int, rows: int, cols: int) -> np.ndarray:
    r, c = np.mgrid[0:rows, 0:cols]
    image = ((index + r + c) % 256).astype(np.uint8)
    image[0, :2] = np.frombuffer(struct.pack("<H", index), dtype=np.uint8)
    return image


def image_index(pixels: np.ndarray) -> int:
    return int(struct.unpack("<H", pixels[0, :2].tobytes())[0])


def ijk_to_world() -> np.ndarray:
    matrix = np.eye(4)
    matrix[0, 0], matrix[1, 1] = SPACING_MM
    matrix[:3, 3] = (10.0, 20.0, 30.0)
    return matrix


def pose_matrix(index: int) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, 3] = (index, 2 * index, 3 * index)
    return matrix


class Raw(pyigtl.MessageBase):
    """Bytes sent as they are: a malformed message pyigtl itself would refuse to build."""

    def __init__(self, data: bytes) -> None:
        super().__init__(timestamp=0.0, device_name="raw")
        self._data = data
        self._valid_message = True

    def pack(self) -> bytes:
        return self._data


def malformed_image(rows: int, cols: int) -> Raw:
    """An IMAGE whose pixel data is 10 bytes short of its declared size (header fixed up to match)."""
    packed = bytearray(pyigtl.ImageMessage(frame(0, rows, cols)[np.newaxis], device_name="Image_Reference").pack())
    body_size = struct.unpack_from("> Q", packed, 42)[0] - 10
    struct.pack_into("> Q", packed, 42, body_size)
    return Raw(bytes(packed[: 58 + body_size]))


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--first", type=int, default=0)
    parser.add_argument("--count", type=int, default=10)
    parser.add_argument("--rows", type=int, default=48)
    parser.add_argument("--cols", type=int, default=64)
    parser.add_argument("--rate-hz", type=float, default=100.0)
    parser.add_argument("--bad-after", type=int, default=-1, help="after this many frames send a malformed "
                        "IMAGE and a STRING, which the bridge does not take")
    parser.add_argument("--exit", action="store_true")
    args = parser.parse_args()
    server = pyigtl.OpenIGTLinkServer(port=args.port, local_server=True)
    while not server.is_connected():
        time.sleep(0.01)
    print("ready", flush=True)
    for n, index in enumerate(range(args.first, args.first + args.count)):
        if n == args.bad_after:
            server.send_message(malformed_image(args.rows, args.cols), wait=True)
            server.send_message(pyigtl.StringMessage("hello", device_name="Greeting"), wait=True)
        stamp_s = 1_700_000_000 + index / args.rate_hz
        server.send_message(pyigtl.ImageMessage(frame(index, args.rows, args.cols)[np.newaxis],
                                                ijk_to_world_matrix=ijk_to_world(), timestamp=stamp_s,
                                                device_name="Image_Reference"), wait=True)
        server.send_message(pyigtl.TransformMessage(pose_matrix(index), timestamp=stamp_s,
                                                    device_name="ProbeToReference"), wait=True)
        time.sleep(1 / args.rate_hz)
    time.sleep(0.3)  # pyigtl's wait returns once a message left the queue, not once it was written
    print(f"sent {args.count}", flush=True)
    if args.exit:
        server.stop()
        return 0
    while True:
        time.sleep(1)


if __name__ == "__main__":
    sys.exit(main())
