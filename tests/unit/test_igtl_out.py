"""OpenIGTLink out: the conversions (checked by parsing the packed bytes back with pyigtl) and the
socket layer on real loopback sockets, driven in-process by the harness."""

from __future__ import annotations

import logging
import re
import socket
import struct
import threading
from typing import Any

import numpy as np
import pydantic
import pyigtl
import pytest
from pyigtl.messages import CRC64, _igtl_frac_to_nanosec
from scipy.spatial.transform import Rotation

from operators.bridges.igtl_out import (
    IgtlLink,
    IgtlLinkError,
    IgtlOut,
    igtl_timestamp,
    image_message,
    image_to_probe_mm,
    label_text,
    pack_stamped,
    points_message,
    pose_matrix_mm,
    spacing_mm,
    string_message,
    transform_message,
)
from sonoflow.harness import run_operator
from sonoflow.messages import (
    Point,
    Pose,
    PoseStamped,
    Quaternion,
    UsImageInfo,
    VertebraLabel,
    header,
    image_from_array,
)
from sonoflow.transport import free_loopback_port

HEADER = pyigtl.MessageBase.IGTL_HEADER_SIZE


def parse(packed: bytes) -> tuple[dict[str, Any], pyigtl.MessageBase, int]:
    """Header fields, the unpacked message and the exact header stamp (ns) of one packed message;
    checks the body size and the CRC as a receiver would."""
    fields = pyigtl.MessageBase.parse_header(packed[:HEADER])
    body = packed[HEADER:]
    assert fields["body_size"] == len(body)
    assert struct.unpack_from(">Q", packed, HEADER - 8)[0] == CRC64(body)
    message = pyigtl.MessageBase.create_message(fields["message_type"])
    message.unpack(fields, body)
    sec, frac = struct.unpack_from(">II", packed, 34)
    return fields, message, sec * 1_000_000_000 + _igtl_frac_to_nanosec(frac)


def pose_stamped(position_m: tuple[float, float, float], quat_xyzw: tuple[float, float, float, float],
                 stamp_ns: int = 0) -> Any:
    x, y, z, w = quat_xyzw
    return PoseStamped(header=header(stamp_ns, "patient"), pose=Pose(
        position=Point(x=position_m[0], y=position_m[1], z=position_m[2]), orientation=Quaternion(x=x, y=y, z=z, w=w)))


def info(stamp_ns: int, axial_m: float = 0.07 / 512, lateral_m: float = 0.038 / 256) -> Any:
    return UsImageInfo(header=header(stamp_ns, "probe"), geometry="linear", axial_spacing_m=axial_m,
                       lateral_spacing_m=lateral_m, depth_m=0.07, aperture_m=0.038, centre_frequency_hz=10e6,
                       steer_half_angle_deg=0.0)


def world_of(matrix: np.ndarray, i: float, j: float, k: float = 0.0) -> np.ndarray:
    return (np.asarray(matrix, dtype=np.float64) @ np.array([i, j, k, 1.0]))[:3]


# -- conversions ------------------------------------------------------------------------------------


@pytest.mark.parametrize("stamp_ns", [0, 1, 999_999_999, 33_333_333, 1_700_000_000_123_456_789])
def test_header_stamps_are_exact_to_the_nanosecond(stamp_ns: int) -> None:
    sec, frac = igtl_timestamp(stamp_ns)
    assert sec == stamp_ns // 10**9
    assert _igtl_frac_to_nanosec(frac) == stamp_ns % 10**9  # what OpenIGTLink's receivers compute
    packed = pack_stamped(pyigtl.StringMessage("x", device_name="d"), stamp_ns)
    assert parse(packed)[2] == stamp_ns


def test_image_pixels_size_and_spacing_survive_the_round_trip() -> None:
    rng = np.random.default_rng(1)
    pixels = rng.integers(0, 256, size=(512, 256), dtype=np.uint8)
    image = image_from_array(pixels, stamp_ns=2_500_000_000, frame_id="probe")
    axial_mm, lateral_mm = spacing_mm(info(0))
    packed = pack_stamped(image_message(image, device="Image_Reference", axial_spacing_mm=axial_mm,
                                        lateral_spacing_mm=lateral_mm), 2_500_000_000)
    fields, msg, stamp_ns = parse(packed)
    assert (fields["message_type"], fields["device_name"], stamp_ns) == ("IMAGE", "Image_Reference", 2_500_000_000)
    assert msg.image.shape == (1, 512, 256)  # k, j (axial rows), i (scanline columns)
    assert np.array_equal(msg.image[0], pixels)
    matrix = msg.ijk_to_world_matrix
    assert np.linalg.norm(matrix[:3, 0]) == pytest.approx(0.038 / 256 * 1000, rel=1e-6)  # i: lateral
    assert np.linalg.norm(matrix[:3, 1]) == pytest.approx(0.07 / 512 * 1000, rel=1e-6)  # j: axial
    # Probe frame: scanlines centred on the array along x, first sample half a spacing into z.
    assert world_of(matrix, 0, 0) == pytest.approx([-255 / 2 * lateral_mm, 0, 0.5 * axial_mm], abs=1e-4)
    assert world_of(matrix, 255, 511) == pytest.approx([255 / 2 * lateral_mm, 0, 511.5 * axial_mm], abs=1e-4)
    assert msg.world_coordinate_system == "ras"


def test_mono16_images_keep_their_values() -> None:
    pixels = (np.arange(60 * 40, dtype=np.uint16).reshape(60, 40) * 17).astype(np.uint16)
    msg = parse(pack_stamped(image_message(image_from_array(pixels, stamp_ns=5), device="d", axial_spacing_mm=0.2,
                                           lateral_spacing_mm=0.3), 5))[1]
    assert msg.image.dtype.kind == "u" and msg.image.dtype.itemsize == 2
    assert np.array_equal(msg.image[0], pixels)


def test_reference_placement_composes_the_probe_pose() -> None:
    rotation = Rotation.from_euler("zx", [90, 30], degrees=True)
    pose = pose_stamped((0.1, -0.2, 0.3), tuple(rotation.as_quat()))  # type: ignore[arg-type]
    reference_from_probe = pose_matrix_mm(pose.pose)
    assert reference_from_probe is not None
    image = image_from_array(np.zeros((100, 50), np.uint8), stamp_ns=0)
    msg = parse(pack_stamped(image_message(image, device="d", axial_spacing_mm=0.5, lateral_spacing_mm=0.25,
                                           reference_from_probe_mm=reference_from_probe), 0))[1]
    for i, j in [(0, 0), (49, 0), (0, 99), (20, 70)]:
        in_probe_m = np.array([(i - 49 / 2) * 0.25, 0.0, (j + 0.5) * 0.5]) / 1000
        expected_mm = (rotation.apply(in_probe_m) + np.array([0.1, -0.2, 0.3])) * 1000
        assert world_of(msg.ijk_to_world_matrix, i, j) == pytest.approx(expected_mm, abs=1e-3)


def test_image_to_probe_is_right_handed() -> None:
    matrix = image_to_probe_mm(10, 20, axial_spacing_mm=1.0, lateral_spacing_mm=1.0)
    assert np.linalg.det(matrix[:3, :3]) == pytest.approx(1.0)


def test_poses_become_millimetre_matrices_like_scipy_says() -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        quat = rng.normal(size=4) * 3  # not normalised: the conversion normalises
        position = rng.uniform(-0.5, 0.5, size=3)
        matrix = pose_matrix_mm(pose_stamped(tuple(position), tuple(quat)).pose)  # type: ignore[arg-type]
        assert matrix is not None
        assert matrix[:3, :3] == pytest.approx(Rotation.from_quat(quat).as_matrix(), abs=1e-12)
        assert matrix[:3, 3] == pytest.approx(position * 1000)
        assert list(matrix[3]) == [0, 0, 0, 1]


def test_invalid_poses_are_refused() -> None:
    assert pose_matrix_mm(pose_stamped((0, 0, 0), (0, 0, 0, 0)).pose) is None
    assert pose_matrix_mm(pose_stamped((float("nan"), 0, 0), (0, 0, 0, 1)).pose) is None
    assert pose_matrix_mm(pose_stamped((0, 0, 0), (float("nan"), 0, 0, 1)).pose) is None


def test_transform_round_trip() -> None:
    pose = pose_stamped((0.012, 0.34, -0.056), (0.1, 0.2, 0.3, 0.9), stamp_ns=1_234_567_890)
    expected = pose_matrix_mm(pose.pose)
    assert expected is not None
    transform = transform_message(expected, stamp_ns=1_234_567_890, device="ProbeToReference")
    fields, msg, stamp_ns = parse(pack_stamped(transform, 1_234_567_890))
    assert (fields["message_type"], fields["device_name"], stamp_ns) == ("TRANSFORM", "ProbeToReference",
                                                                         1_234_567_890)
    assert np.asarray(msg.matrix) == pytest.approx(expected, abs=1e-4)
    assert expected[:3, 3] == pytest.approx([12, 340, -56])


def test_labels_become_text() -> None:
    def label(present: bool, level: str) -> Any:
        return VertebraLabel(header=header(7, "probe"), present=present, level=level)

    assert [label_text(label(True, "L3")), label_text(label(False, "L3")), label_text(label(True, ""))] == [
        "L3", "none", "unknown"]
    fields, msg, stamp_ns = parse(pack_stamped(string_message(label(True, "S1"), device="VertebraLevel"), 7))
    assert (fields["message_type"], msg.string, stamp_ns) == ("STRING", "S1", 7)


def test_points_round_trip() -> None:
    points = {"S1": np.array([1.0, 2.0, 3.0]), "L5": np.array([-4.5, 0.0, 30.25])}
    msg = parse(pack_stamped(points_message(points, stamp_ns=9, device="VertebraLevels"), 9))[1]
    assert msg.names == ["S1", "L5"]
    assert np.array_equal(np.array(msg.positions), [[1, 2, 3], [-4.5, 0, 30.25]])


def test_bad_spacing_and_device_names_are_refused_with_what_was_wrong() -> None:
    with pytest.raises(ValueError, match=r"UsImageInfo stamped 5 ns has spacing axial 0\.0 m"):
        spacing_mm(info(5, axial_m=0.0))
    with pytest.raises(pydantic.ValidationError, match="'ImageOfTheProbeInTheReference' must be 1 to 20 bytes"):
        IgtlOut.Config(image_device="ImageOfTheProbeInTheReference")


# -- the socket layer, in-process -------------------------------------------------------------------



def recv_exact(sock: socket.socket, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        chunk = sock.recv(min(n - got, 1 << 20))
        if not chunk:
            if got == 0:
                return b""
            raise EOFError(f"stream ended {n - got} bytes into a message")
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def read_all(sock: socket.socket) -> list[tuple[dict[str, Any], pyigtl.MessageBase, int]]:
    """Every whole message until the bridge closes the connection (a stop that runs out of time
    cuts the message in flight: that one is left out)."""
    out = []
    try:
        while head := recv_exact(sock, HEADER):
            size = pyigtl.MessageBase.parse_header(head)["body_size"]
            out.append(parse(head + recv_exact(sock, size)))
    except EOFError:
        pass
    return out


class Reader(threading.Thread):
    """A peer on its own thread: connects (retrying until the bridge listens), then reads."""

    def __init__(self, port: int, *, read: bool = True) -> None:
        super().__init__(daemon=True)
        self.port, self.read = port, read
        self.messages: list[tuple[dict[str, Any], pyigtl.MessageBase, int]] = []
        self.connected = threading.Event()
        self.go = threading.Event()
        if read:
            self.go.set()

    def run(self) -> None:
        for _ in range(500):
            try:
                sock = socket.create_connection(("127.0.0.1", self.port), timeout=30)
                break
            except ConnectionRefusedError:
                threading.Event().wait(0.01)
        else:
            return
        with sock:
            self.connected.set()
            self.go.wait(60)
            self.messages = read_all(sock)


def test_every_message_arrives_in_order_with_images_placed_by_pose_and_info(caplog: pytest.LogCaptureFixture) -> None:
    port = free_loopback_port()
    reader = Reader(port)
    reader.start()
    frames = [np.full((64, 32), i, np.uint8) for i in range(5)]
    inputs = []
    for i, frame in enumerate(frames):
        stamp_ns = (i + 1) * 10_000_000
        inputs += [("probe_pose", pose_stamped((0.0, 0.001 * i, 0.0), (0, 0, 0, 1), stamp_ns)),
                   ("image", image_from_array(frame, stamp_ns=stamp_ns)),  # before its info: the merge reorders
                   ("image_info", info(stamp_ns, axial_m=0.0001 * (i + 1))),
                   ("label", VertebraLabel(header=header(stamp_ns, "probe"), present=i > 1, level="L4"))]
    config = {"port": port, "wait_for_peer_s": 10, "label_points_device": "VertebraLevels"}
    with caplog.at_level("INFO"):
        run_operator(IgtlOut, inputs, config=config)
    reader.join(30)
    got = [(fields["device_name"], stamp_ns) for fields, _, stamp_ns in reader.messages]
    assert [stamp for _, stamp in got] == sorted(stamp for _, stamp in got)
    images = [msg for fields, msg, _ in reader.messages if fields["message_type"] == "IMAGE"]
    assert [int(m.image[0, 0, 0]) for m in images] == [0, 1, 2, 3, 4]
    assert [round(float(np.linalg.norm(m.ijk_to_world_matrix[:3, 1])), 4) for m in images] == [
        0.1, 0.2, 0.3, 0.4, 0.5]
    origins_y_mm = [float(m.ijk_to_world_matrix[1, 3]) for m in images]  # the pose of the same stamp
    assert origins_y_mm == pytest.approx([0, 1, 2, 3, 4])
    poses = [msg for fields, msg, _ in reader.messages if fields["device_name"] == "ProbeToReference"]
    assert [round(float(m.matrix[1][3]), 3) for m in poses] == [0, 1, 2, 3, 4]
    labels = [msg.string for fields, msg, _ in reader.messages if fields["device_name"] == "VertebraLevel"]
    assert labels == ["none", "none", "L4", "L4", "L4"]
    points = [msg for fields, msg, _ in reader.messages if fields["device_name"] == "VertebraLevels"]
    assert len(points) == 1 and points[0].names == ["L4"] and points[0].positions[0][1] == pytest.approx(2.0)
    assert len(reader.messages) == 5 * 3 + 1
    assert f"sent {len(reader.messages)} " in caplog.text
    assert "dropped 0 with no peer, 0 from full queues, 0 unsent" in caplog.text


def test_a_target_goes_out_as_its_own_transform_and_never_places_an_image(caplog: pytest.LogCaptureFixture) -> None:
    port = free_loopback_port()
    reader = Reader(port)
    reader.start()
    inputs = [("probe_pose", pose_stamped((0.0, 0.010, 0.0), (0, 0, 0, 1), 10_000_000)),
              ("target", pose_stamped((0.0, 0.050, 0.020), (0, 0, 0, 1), 10_000_000)),
              ("image", image_from_array(np.zeros((8, 4), np.uint8), stamp_ns=10_000_000)),
              ("target", pose_stamped((float("nan"), 0.0, 0.0), (0, 0, 0, 1), 20_000_000))]
    with caplog.at_level("INFO"):
        run_operator(IgtlOut, inputs, config={"port": port, "wait_for_peer_s": 10, "target_device": "FacetToReference"})
    reader.join(30)
    by_device = {fields["device_name"]: msg for fields, msg, _ in reader.messages}
    assert sorted(by_device) == ["FacetToReference", "Image_Reference", "ProbeToReference"]
    assert [round(float(v), 3) for v in np.asarray(by_device["FacetToReference"].matrix)[:3, 3]] == [0, 50, 20]
    assert float(by_device["Image_Reference"].ijk_to_world_matrix[1, 3]) == pytest.approx(10.0)  # the probe's
    assert "target stamped 20000000 ns is not valid" in caplog.text and "1 invalid pose(s) skipped" in caplog.text


def test_a_peer_that_does_not_read_costs_the_oldest_messages_not_memory(caplog: pytest.LogCaptureFixture) -> None:
    port = free_loopback_port()
    reader = Reader(port, read=False)
    reader.start()
    count = 200  # 200 x 480 kB: far more than loopback socket buffers hold
    images = [("image", image_from_array(np.full((600, 800), i % 256, np.uint8), stamp_ns=i)) for i in range(count)]
    config = {"port": port, "wait_for_peer_s": 10, "queue_size": 4, "flush_timeout_s": 0.2}
    with caplog.at_level("INFO"):
        run_operator(IgtlOut, images, config=config)
    reader.go.set()
    reader.join(30)
    stamps = [stamp for _, _, stamp in reader.messages]
    assert stamps == sorted(stamps) and len(stamps) < count
    line = next(r.getMessage() for r in caplog.records if "offered" in r.getMessage())
    found = re.search(r"sent (\d+) .* (\d+) from full queues, (\d+) unsent at", line)
    assert found is not None, line
    sent, full, unsent = map(int, found.groups())
    assert sent == len(stamps) and full > 0
    assert sent + full + unsent == count
    assert "reads slower than the stream" in caplog.text


def test_with_no_peer_messages_are_dropped_and_counted(caplog: pytest.LogCaptureFixture) -> None:
    images = [("image", image_from_array(np.zeros((8, 8), np.uint8), stamp_ns=i)) for i in range(7)]
    with caplog.at_level("INFO"):
        run_operator(IgtlOut, images, config={"port": free_loopback_port()})
    assert "dropped 7 with no peer" in caplog.text
    assert caplog.text.count("no OpenIGTLink peer yet") == 1


def test_a_port_in_use_is_refused_naming_it() -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        with pytest.raises(IgtlLinkError, match=rf"cannot listen on 127\.0\.0\.1:{port}: Address already in use"):
            run_operator(IgtlOut, [], config={"port": port})


def test_an_unknown_host_is_refused_naming_it() -> None:
    with pytest.raises(IgtlLinkError, match=r"client no-such-host\.invalid:18944: cannot resolve host"):
        run_operator(IgtlOut, [], config={"mode": "client", "host": "no-such-host.invalid"})


def test_a_server_that_is_not_there_fails_a_client_that_must_wait_for_it() -> None:
    port = free_loopback_port()
    with pytest.raises(IgtlLinkError, match=rf"\(client mode, 127\.0\.0\.1:{port}\) within wait_for_peer_s=0\.5 s "
                                            r"\(last attempt: Connection refused\)"):
        run_operator(IgtlOut, [], config={"mode": "client", "port": port, "wait_for_peer_s": 0.5})


def test_a_client_reconnects_when_the_server_comes_back() -> None:
    port = free_loopback_port()
    with socket.socket() as server:
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind(("127.0.0.1", port))
        server.listen()
        result: list[list[tuple[dict[str, Any], pyigtl.MessageBase, int]]] = []

        def serve() -> None:
            first, _ = server.accept()
            first.close()  # the first connection is dropped at once: the bridge must come back
            second, _ = server.accept()
            with second:
                result.append(read_all(second))

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        labels = [("label", VertebraLabel(header=header(i, "probe"), present=True, level=f"L{i}")) for i in
                  range(1, 4)]
        link = IgtlLink(mode="client", host="127.0.0.1", port=port, queue_size=8, log=logging.getLogger("t"),
                        reconnect_max_s=0.2)
        link.open()
        connections = 0
        while connections < 2:
            assert link.wait_for_peer(10)
            connections = link.counts.connections
            if connections < 2:
                threading.Event().wait(0.01)
        for _, label in labels:
            link.send(pack_stamped(string_message(label, device="VertebraLevel"), label.header.stamp.nanosec))
        counts = link.close(5.0)
        thread.join(10)
    assert [msg.string for _, msg, _ in result[0]] == ["L1", "L2", "L3"]
    assert counts.sent == 3 and counts.connections == 2
