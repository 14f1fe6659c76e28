"""OpenIGTLink in against pyigtl's own server in another process: order, pixels, pose, reconnection."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from operators.bridges.openigtlink import IgtlIn
from sonoflow.harness import run_source
from sonoflow.mcapio import read_recording
from sonoflow.messages import array_from_image, decode
from sonoflow.transport import free_loopback_port
from tests.conftest import REPO, run_cli, sonoflow_cmd
from tests.integration.igtl_server import SPACING_MM, frame, image_index

FLOW = "tests/flows/igtl-in.yaml"



@contextmanager
def igtl_server(port: int, *args: str) -> Iterator[subprocess.Popen[str]]:
    script = str(REPO / "tests/integration/igtl_server.py")
    proc = subprocess.Popen([sys.executable, script, "--port", str(port), *args], cwd=REPO,
                            stdout=subprocess.PIPE, text=True, env={"PYTHONPATH": str(REPO)})
    try:
        yield proc
    finally:
        proc.kill()
        proc.communicate()


def wait_line(proc: subprocess.Popen[str], prefix: str) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith(prefix):
            return
    raise AssertionError(f"server ended before printing {prefix!r}")


def test_images_and_poses_arrive_in_order_with_pixels_spacing_and_pose() -> None:
    port = free_loopback_port()
    with igtl_server(port, "--count", "15"):
        out = run_source(IgtlIn, config={"port": port, "max_images": 15}, timeout_s=30)
    images = [m for p, m in out if p == "image"]
    poses = [m for p, m in out if p == "probe_pose"]
    infos = [m for p, m in out if p == "image_info"]
    assert [image_index(array_from_image(m)) for m in images] == list(range(15))
    for i, img in enumerate(images):
        expected = frame(i, 48, 64)
        expected[0, :2] = array_from_image(img)[0, :2]
        assert np.array_equal(array_from_image(img), expected)
    assert infos[0].lateral_spacing_m == pytest.approx(SPACING_MM[0] / 1000, rel=1e-6)
    assert infos[0].axial_spacing_m == pytest.approx(SPACING_MM[1] / 1000, rel=1e-6)
    assert [m.pose.position.x for m in poses[:14]] == pytest.approx([i / 1000 for i in range(14)])
    assert [m.pose.position.z for m in poses[:14]] == pytest.approx([3 * i / 1000 for i in range(14)])
    states = [m.state for p, m in out if p == "status"]
    assert states[0] == "connecting" and "connected" in states


def test_the_bridge_reconnects_after_the_server_is_killed_and_nothing_recorded_is_lost(tmp_path: Path) -> None:
    port, rec = free_loopback_port(), tmp_path / "igtl.mcap"
    flow = subprocess.Popen(sonoflow_cmd("run", FLOW, "--record", str(rec), "--set", f"us.port={port}"), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with igtl_server(port, "--first", "0", "--count", "10") as first:
            wait_line(first, "sent")
        with igtl_server(port, "--first", "10", "--count", "10") as second:  # killed above, now a new one
            wait_line(second, "sent")
            _, stderr = flow.communicate(timeout=60)
    finally:
        flow.kill()
        flow.communicate()
    assert flow.returncode == 0, stderr
    recording = read_recording(rec)
    images = [decode(m.payload, m.msgtype) for m in recording.messages(keys=["plus/us/image"])]
    assert [image_index(array_from_image(m)) for m in images] == list(range(20))
    assert len(list(recording.messages(keys=["plus/us/probe_pose"]))) >= 19
    states = [decode(m.payload, m.msgtype).state for m in recording.messages(keys=["plus/us/status"])]
    assert "disconnected" in states and states.count("connected") >= 2
    summary = decode(next(iter(recording.messages(keys=["plus/sink/summary"]))).payload, "sonoflow_msgs/msg/Summary")
    assert summary.frames == 20
    assert "reconnecting" in stderr


def test_malformed_images_and_unsupported_types_are_named_skipped_and_the_stream_goes_on(tmp_path: Path) -> None:
    port, rec = free_loopback_port(), tmp_path / "igtl.mcap"
    flow = subprocess.Popen(sonoflow_cmd("run", FLOW, "--record", str(rec), "--set", f"us.port={port}",
                                         "--set", "us.max_images=8"),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        with igtl_server(port, "--count", "8", "--bad-after", "3"):
            _, stderr = flow.communicate(timeout=60)
    finally:
        flow.kill()
        flow.communicate()
    assert flow.returncode == 0, stderr
    assert "IMAGE from device 'Image_Reference': declares 64x48x1, 1 component(s) of uint8 (3072 bytes) " \
           "but carries 3062 bytes of pixels" in stderr
    assert "unsupported message type 'STRING' (device 'Greeting')" in stderr
    images = [decode(m.payload, m.msgtype) for m in read_recording(rec).messages(keys=["plus/us/image"])]
    assert [image_index(array_from_image(m)) for m in images] == list(range(8))


def test_a_port_nobody_listens_on_fails_the_flow_naming_host_and_port() -> None:
    port = free_loopback_port()
    result = run_cli("run", FLOW, "--no-record", "--set", f"us.port={port}", "--set", "us.give_up_after_s=1.0")
    assert result.returncode == 1
    assert f"OpenIGTLink server 127.0.0.1:{port} unreachable: [Errno 111] Connection refused" in result.stderr
    assert "[sink] --- traceback" not in result.stderr  # the downstream operator ended cleanly


def test_a_host_that_does_not_resolve_fails_the_start() -> None:
    result = run_cli("run", FLOW, "--no-record", "--set", "us.host=no-such-host.invalid")
    assert result.returncode == 1
    expected = "OpenIGTLink server no-such-host.invalid:18944: host 'no-such-host.invalid' does not resolve"
    assert expected in result.stderr


def test_rig_sweep_plus_runs_the_robot_with_images_from_the_server(tmp_path: Path) -> None:
    port, rec = free_loopback_port(), tmp_path / "plus.mcap"
    check = run_cli("check", "flows/rig_sweep_plus.yaml", "--against", "flows/rig_sweep.yaml")
    assert check.returncode == 0 and "contract: ok" in check.stdout, check.stdout + check.stderr
    with igtl_server(port, "--count", "12", "--rows", "600", "--cols", "800", "--rate-hz", "30"):
        result = run_cli("run", "flows/rig_sweep_plus.yaml", "--record", str(rec), "--set", "planner.length_mm=5",
                         "--set", f"us.port={port}", "--set", "us.max_images=12")
    assert result.returncode == 0, result.stderr
    recording = read_recording(rec)
    images = [decode(m.payload, m.msgtype) for m in recording.messages(keys=["rig/us/image"])]
    assert [image_index(array_from_image(m)) for m in images] == list(range(12))
    assert (images[0].width, images[0].height, images[0].encoding) == (800, 600, "mono8")
    assert len(list(recording.messages(keys=["rig/robot/wrench"]))) > 50


def test_a_wall_flow_merges_a_bridge_with_timer_driven_operators_and_records_both(tmp_path: Path) -> None:
    port = free_loopback_port()
    rec = tmp_path / "mixed.mcap"
    with igtl_server(port, "--count", "12", "--rate-hz", "15"):
        result = run_cli("run", "tests/flows/igtl-mixed.yaml", "--set", f"us.port={port}", "--record", str(rec))
    assert result.returncode == 0, result.stderr[-3000:]
    recording = read_recording(rec)
    assert recording.metadata["sonoflow.flow"]["clock"] == "wall"  # a device source makes it wall time
    images = list(recording.messages(keys=["mixed/us/image"]))
    tones = list(recording.messages(keys=["mixed/tone/signal"]))
    assert len(images) == 12 and len(tones) >= 100
    now_ns = time.time_ns()
    for stream in (images, tones):  # both in ns since the epoch, within the last minutes
        assert all(0 < now_ns - m.publish_time_ns < 600e9 for m in stream)
    summary = decode(next(recording.messages(keys=["mixed/sink/summary"])).payload, "sonoflow_msgs/msg/Summary")
    assert summary.frames == 12 and summary.samples == len(tones)
