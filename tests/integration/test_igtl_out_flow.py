"""OpenIGTLink out in live flows, read back by OpenIGTLink peers in other processes.

Server mode: the rig sweep streams to a raw-socket client (every message, parsed with pyigtl, CRC
checked), compared with the flow's recording. Client mode: the demo flow connects to pyigtl's own
OpenIGTLinkServer. Run as a script, this module is those peers:
``python -m tests.integration.test_igtl_out_flow read|serve PORT OUT.pkl``.
"""

from __future__ import annotations

import os
import pickle
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sonoflow.mcapio import read_recording
from sonoflow.messages import array_from_image, decode, stamp_ns_of
from sonoflow.transport import free_loopback_port
from tests.conftest import REPO, run_cli

HEADER = 58
RIG_FLOW = "tests/flows/igtl-out.yaml"


# -- the peers (run in their own processes) ---------------------------------------------------------


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            if buf:
                raise EOFError(f"stream ended {n - len(buf)} bytes into a message")
            return b""
        buf += chunk
    return bytes(buf)


def _record(message: Any, stamp_ns: int, crc_ok: bool) -> dict[str, Any]:
    out: dict[str, Any] = {"type": message.message_type, "device": message.device_name, "stamp_ns": stamp_ns,
                           "crc_ok": crc_ok}
    if message.message_type == "IMAGE":
        out["pixels"] = np.array(message.image)
        out["matrix"] = np.array(message.ijk_to_world_matrix, dtype=np.float64)
    elif message.message_type == "TRANSFORM":
        out["matrix"] = np.array(message.matrix, dtype=np.float64)
    elif message.message_type == "STRING":
        out["text"] = message.string
    elif message.message_type == "POINT":
        out["names"] = list(message.names)
        out["positions"] = np.array(message.positions, dtype=np.float64)
    return out


def connect_retrying(port: int, wait_s: float, read_timeout_s: float | None) -> socket.socket:
    """A TCP connection to the bridge on loopback, retried until it listens (at most ``wait_s``)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            sock = socket.create_connection(("127.0.0.1", port), timeout=5)
            sock.settimeout(read_timeout_s)
            return sock
        except ConnectionRefusedError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.02)


def read_messages(sock: socket.socket, messages: list[dict[str, Any]]) -> None:
    """Every message on ``sock`` (pyigtl parses, CRC checked) into ``messages`` until the bridge closes."""
    import pyigtl
    from pyigtl.messages import CRC64, _igtl_frac_to_nanosec

    with sock:
        while head := _recv_exact(sock, HEADER):
            fields = pyigtl.MessageBase.parse_header(head)
            body = _recv_exact(sock, fields["body_size"])
            message = pyigtl.MessageBase.create_message(fields["message_type"])
            message.unpack(fields, body)
            sec, frac = struct.unpack_from(">II", head, 34)
            crc_ok = struct.unpack_from(">Q", head, 50)[0] == CRC64(body)
            messages.append(_record(message, sec * 1_000_000_000 + _igtl_frac_to_nanosec(frac), crc_ok))


def read_peer(port: int, out_path: Path) -> None:
    """A raw-socket OpenIGTLink client: connect (retrying until the bridge listens), read every
    message until the bridge closes, write them to ``out_path``."""
    messages: list[dict[str, Any]] = []
    read_messages(connect_retrying(port, 60, 60), messages)
    out_path.write_bytes(pickle.dumps(messages))


def serve_peer(port: int, out_path: Path) -> None:
    """pyigtl's OpenIGTLinkServer (it keeps the newest message per device): poll it until stdin
    closes, then write what was seen to ``out_path``."""
    import pyigtl

    server = pyigtl.OpenIGTLinkServer(port=port, local_server=True)
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    print("listening", flush=True)
    seen = []
    while not done.is_set():
        for message in server.get_latest_messages():
            seen.append(_record(message, round(message.timestamp * 1e9), True))
        time.sleep(0.002)
    for message in server.get_latest_messages():
        seen.append(_record(message, round(message.timestamp * 1e9), True))
    out_path.write_bytes(pickle.dumps(seen))
    sys.stdout.flush()
    os._exit(0)  # pyigtl's server threads do not end by themselves


# -- helpers ----------------------------------------------------------------------------------------



def start_peer(role: str, port: int, out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "tests.integration.test_igtl_out_flow", role, str(port), str(out)],
        cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def recorded(rec: Path, key: str) -> list[Any]:
    return [decode(m.payload, m.msgtype) for m in read_recording(rec).messages(keys=[key])]


def quat_matrix_mm(pose: Any) -> np.ndarray:
    """The pose as a 4x4 (mm), by scipy: a second opinion on the bridge's own conversion."""
    from scipy.spatial.transform import Rotation

    o, p = pose.orientation, pose.position
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat([o.x, o.y, o.z, o.w]).as_matrix()
    matrix[:3, 3] = np.array([p.x, p.y, p.z]) * 1000
    return matrix


def stop_counts(output: str) -> dict[str, int]:
    found = re.search(r"sent (\d+) \(\d+ bytes, (\d+) connection\(s\)\); dropped (\d+) with no peer, "
                      r"(\d+) from full queues, (\d+) unsent", output)
    assert found is not None, output[-3000:]
    return dict(zip(["sent", "connections", "no_peer", "full", "unsent"], map(int, found.groups()), strict=True))


# -- the tests --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, Any]], str]:
    """The rig sweep with IgtlOut serving a raw-socket reader in another process."""
    tmp = tmp_path_factory.mktemp("igtl")
    port, rec, out = free_loopback_port(), tmp / "sweep.mcap", tmp / "received.pkl"
    peer = start_peer("read", port, out)
    try:
        result = run_cli("run", RIG_FLOW, "--record", str(rec), "--set", f"slicer.port={port}", timeout=300)
        assert result.returncode == 0, result.stderr
        _, err = peer.communicate(timeout=60)
        assert peer.returncode == 0, err
    finally:
        if peer.poll() is None:
            peer.kill()
            peer.wait()
    return rec, pickle.loads(out.read_bytes()), result.stdout + result.stderr


def test_every_frame_pose_and_label_reaches_the_peer_in_stamp_order(sweep: tuple[Path, list, str]) -> None:
    rec, got, output = sweep
    assert all(m["crc_ok"] for m in got)
    images, masks = recorded(rec, "igtl/us/image"), recorded(rec, "igtl/us/bone_mask")
    poses, labels = recorded(rec, "igtl/robot/probe_pose"), recorded(rec, "igtl/us/label")
    assert len(images) > 60
    by_device: dict[str, list[dict[str, Any]]] = {}
    for m in got:
        by_device.setdefault(m["device"], []).append(m)
    assert [m["stamp_ns"] for m in by_device["Image_Reference"]] == [stamp_ns_of(i) for i in images]
    assert [m["stamp_ns"] for m in by_device["BoneMask_Reference"]] == [stamp_ns_of(i) for i in masks]
    assert [m["stamp_ns"] for m in by_device["ProbeToReference"]] == [stamp_ns_of(p) for p in poses]
    assert [m["text"] for m in by_device["VertebraLevel"]] == [
        (label.level or "unknown") if label.present else "none" for label in labels]
    stamps = [m["stamp_ns"] for m in got]
    assert stamps == sorted(stamps)  # one stream, in the flow's stamp order
    counts = stop_counts(output)
    assert counts == {"sent": len(got), "connections": 1, "no_peer": 0, "full": 0, "unsent": 0}


def test_images_arrive_with_their_pixels_spacing_and_place(sweep: tuple[Path, list, str]) -> None:
    rec, got, _ = sweep
    images = recorded(rec, "igtl/us/image")
    infos = {stamp_ns_of(i): i for i in recorded(rec, "igtl/us/image_info")}
    poses = recorded(rec, "igtl/robot/probe_pose")
    received = [m for m in got if m["device"] == "Image_Reference"]
    for image, m in zip(images, received, strict=True):
        stamp_ns = stamp_ns_of(image)
        pixels = array_from_image(image)
        assert m["pixels"].shape == (1, *pixels.shape) and np.array_equal(m["pixels"][0], pixels)
        info = infos[stamp_ns]
        matrix = m["matrix"]
        assert np.linalg.norm(matrix[:3, 0]) == pytest.approx(info.lateral_spacing_m * 1000, rel=1e-5)  # i
        assert np.linalg.norm(matrix[:3, 1]) == pytest.approx(info.axial_spacing_m * 1000, rel=1e-5)  # j
        # Placed by the newest pose at or before the frame: pixel (i, j) sits at probe x, z.
        pose = [p for p in poses if stamp_ns_of(p) <= stamp_ns][-1]
        reference_from_probe = quat_matrix_mm(pose.pose)
        rows, cols = pixels.shape
        for i, j in [(0, 0), (cols - 1, rows - 1), (cols // 3, rows // 2)]:
            in_probe_mm = [(i - (cols - 1) / 2) * info.lateral_spacing_m * 1000, 0.0,
                           (j + 0.5) * info.axial_spacing_m * 1000, 1.0]
            expected = (reference_from_probe @ in_probe_mm)[:3]
            assert (matrix @ [i, j, 0, 1])[:3] == pytest.approx(expected, abs=0.01)  # float32 on the wire


def test_poses_arrive_as_millimetre_transforms_and_levels_as_points(sweep: tuple[Path, list, str]) -> None:
    rec, got, _ = sweep
    poses = recorded(rec, "igtl/robot/probe_pose")
    received = [m for m in got if m["device"] == "ProbeToReference"]
    for pose, m in zip(poses, received, strict=True):
        assert m["type"] == "TRANSFORM"
        assert m["matrix"] == pytest.approx(quat_matrix_mm(pose.pose), abs=1e-3)
    labels = recorded(rec, "igtl/us/label")
    levels_in_order = []
    for label in labels:
        if label.present and label.level and (not levels_in_order or levels_in_order[-1] != label.level):
            levels_in_order.append(label.level)
    points = [m for m in got if m["device"] == "VertebraLevels"]
    assert len(points) == len(levels_in_order) >= 2  # the sweep starts on S1 and reaches L5
    assert points[-1]["names"] == list(dict.fromkeys(levels_in_order))


def demo_flow(tmp: Path, port: int, *, mode: str, extra: str = "") -> Path:
    flow = tmp / "demo-igtl.yaml"
    flow.write_text(f"""\
flow: demo-igtl
namespace: demoigtl
seed: 7
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {{duration_s: 1.0}}
    inputs:
      frame_tick: timer/hz/30
      sample_tick: timer/hz/10
  - id: slicer
    use: operators.bridges.igtl_out:IgtlOut
    config: {{mode: {mode}, port: {port}, image_placement: probe{extra}}}
    inputs:
      image: source/image
record:
  path: {tmp / "demo.mcap"}
""")
    return flow


def test_client_mode_streams_to_pyigtls_own_server(tmp_path: Path) -> None:
    port, out = free_loopback_port(), tmp_path / "served.pkl"
    server = start_peer("serve", port, out)
    try:
        assert server.stdout is not None and server.stdout.readline().strip() == "listening"
        flow = demo_flow(tmp_path, port, mode="client", extra=", wait_for_peer_s: 30")
        result = run_cli("run", str(flow), timeout=120)
        assert result.returncode == 0, result.stderr
        _, err = server.communicate("", timeout=60)
        assert server.returncode == 0, err
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
    images = {stamp_ns_of(i): array_from_image(i) for i in recorded(tmp_path / "demo.mcap", "demoigtl/source/image")}
    seen = pickle.loads(out.read_bytes())
    assert seen and all(m["device"] == "Image_Reference" for m in seen)
    stamps = [m["stamp_ns"] for m in seen]
    assert stamps == sorted(set(stamps))
    for m in seen:  # pyigtl keeps only the newest per device: whatever it kept must be exact
        assert np.array_equal(m["pixels"][0], images[m["stamp_ns"]])
        assert np.linalg.norm(m["matrix"][:3, 0]) == pytest.approx(1.0)  # no image_info: the default spacing
    counts = stop_counts(result.stdout + result.stderr)
    assert counts["sent"] == len(images) and counts["connections"] == 1
    assert counts["no_peer"] == counts["full"] == counts["unsent"] == 0


def test_a_port_in_use_fails_the_start_naming_host_and_port(tmp_path: Path) -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        result = run_cli("run", str(demo_flow(tmp_path, port, mode="server")), "--no-record", timeout=120)
    assert result.returncode != 0
    assert f"OpenIGTLink server cannot listen on 127.0.0.1:{port}: Address already in use" in result.stderr


def test_a_server_that_never_answers_fails_a_waiting_client_naming_host_and_port(tmp_path: Path) -> None:
    port = free_loopback_port()
    result = run_cli("run", str(demo_flow(tmp_path, port, mode="client", extra=", wait_for_peer_s: 1")),
                     "--no-record", timeout=120)
    assert result.returncode != 0
    assert f"no OpenIGTLink peer connected (client mode, 127.0.0.1:{port}) within wait_for_peer_s=1 s" in result.stderr
    assert "Connection refused" in result.stderr


if __name__ == "__main__":
    role, port_arg, out_arg = sys.argv[1:4]
    {"read": read_peer, "serve": serve_peer}[role](int(port_arg), Path(out_arg))
