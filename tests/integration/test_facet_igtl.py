"""flows/facet_igtl.yaml: the enhanced facet image and the facet target reach OpenIGTLink peers in other
processes (raw-socket readers, every message parsed by pyigtl with its CRC checked), with the pixels,
the placement in the patient frame and the target's position checked against the flow's recording,
an independent geometry and the simulated patient's joint."""

from __future__ import annotations

import math
import re
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sonoflow.messages import array_from_image, stamp_ns_of
from sonoflow.transport import free_loopback_port
from tests.conftest import run_cli
from tests.integration.test_igtl_out_flow import connect_retrying, quat_matrix_mm, read_messages, recorded

pytestmark = pytest.mark.slow
FLOW = "flows/facet_igtl.yaml"
# 12 mm of the sweep over the seed-3 L5-S1 right joint: 2.4 s at 5 mm/s. The joint lies 14.7 mm from the S1
# tubercle and 35 mm deep; the beam, normal to the lordotic skin, has it under its centre with the probe
# at 18-25 mm.
SHORT = ("--set", "planner.length_mm=12", "--set", "planner.start_offset_mm=15", "--rate", "max")


class Reader(threading.Thread):
    """A raw-socket OpenIGTLink client (pyigtl parses, CRC checked): connects, retrying until the
    bridge listens, and reads every message until the bridge closes. No read timeout: on a loaded
    machine the first facet target can come minutes after the connection."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.messages: list[dict[str, Any]] = []
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            read_messages(connect_retrying(self.port, 300, None), self.messages)
        except BaseException as exc:  # reported by the fixture
            self.error = exc


@pytest.fixture(scope="module")
def streamed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, Any]], str]:
    """The flow's recording, what its one OpenIGTLink connection carried, and its output."""
    tmp = tmp_path_factory.mktemp("facet_igtl")
    port = free_loopback_port()
    rec = tmp / "flow.mcap"
    reader = Reader(port)
    reader.start()
    result = run_cli("run", FLOW, *SHORT, "--record", str(rec), "--set", f"slicer.port={port}", timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    reader.join(60)
    assert not reader.is_alive() and reader.error is None, reader.error
    return rec, reader.messages, result.stdout + result.stderr


def test_every_enhanced_image_arrives_placed_where_its_frame_was_taken(streamed: tuple) -> None:
    rec, got, output = streamed
    assert all(m["crc_ok"] for m in got)
    images = recorded(rec, "facet/enhancer/image")
    infos = {stamp_ns_of(i): i for i in recorded(rec, "facet/enhancer/image_info")}
    poses = {stamp_ns_of(p): p for p in recorded(rec, "facet/enhancer/frame_pose")}
    robot = recorded(rec, "facet/robot/probe_pose")
    received = [m for m in got if m["device"] == "FacetImage"]
    assert len(images) >= 20 and len(received) == len(images)
    transforms = [m for m in got if m["device"] == "ProbeToReference"]
    assert [m["stamp_ns"] for m in transforms] == sorted(poses)
    for image, m in zip(images, received, strict=True):
        stamp_ns = stamp_ns_of(image)
        assert m["stamp_ns"] == stamp_ns
        pixels = array_from_image(image)
        assert m["pixels"].shape == (1, *pixels.shape) and np.array_equal(m["pixels"][0], pixels)
        # The frame's pose is the robot's newest at or before the frame (what the emulator rendered from)
        newest = max((p for p in robot if stamp_ns_of(p) <= stamp_ns), key=stamp_ns_of)
        assert poses[stamp_ns].pose == newest.pose
        # Placement, computed here: pixel (i, j) of the Cartesian grid at x = (i - (W-1)/2) dx, z = (j + 0.5) dz
        # in the probe frame, then through the pose.
        spacing_mm = infos[stamp_ns].axial_spacing_m * 1000
        rows, cols = pixels.shape
        world = quat_matrix_mm(newest.pose)
        for i, j in [(0, 0), (cols - 1, rows - 1), (cols // 3, rows // 2)]:
            expected = world @ np.array([(i - (cols - 1) / 2) * spacing_mm, 0.0, (j + 0.5) * spacing_mm, 1.0])
            assert m["matrix"] @ np.array([i, j, 0, 1.0]) == pytest.approx(expected, abs=1e-2)
    assert re.search(r"offered \d+ FacetImage, \d+ FacetToReference, \d+ ProbeToReference; sent (\d+)", output)


def test_the_facet_target_arrives_and_marks_the_joint_in_its_image(streamed: tuple) -> None:
    from operators.facets.dataset import joint_centres
    from simrig.patient import Patient

    rec, got, _ = streamed
    targets = recorded(rec, "facet/enhancer/target")
    received = [m for m in got if m["device"] == "FacetToReference"]
    assert all(m["crc_ok"] for m in got) and len(targets) >= 5
    assert [m["stamp_ns"] for m in received] == [stamp_ns_of(t) for t in targets]
    truth_mm = 1000 * next(j.position_m for j in joint_centres(Patient.from_seed(3))
                           if j.name == "L5-S1" and j.side == "right")
    images = {m["stamp_ns"]: m for m in got if m["device"] == "FacetImage"}
    errors = []
    for target, m in zip(targets, received, strict=True):
        position_mm = m["matrix"][:3, 3]
        p = target.pose.position
        assert position_mm == pytest.approx(np.array([p.x, p.y, p.z]) * 1000, abs=1e-3)
        errors.append(float(np.linalg.norm(position_mm - truth_mm)))
        # The target lies in its image's plane and the enhanced image rings it (3 mm: 10 pixels of 0.3 mm)
        image = images[m["stamp_ns"]]
        i, j, k, _ = np.linalg.solve(image["matrix"], np.r_[position_mm, 1.0])
        assert abs(k) < 1e-3
        pixels = image["pixels"][0]
        angles = np.linspace(0, 2 * math.pi, 48, endpoint=False)
        on_ring = []
        for a in angles:  # a ring pixel within one pixel of each point of the circle
            r, c = round(j + 10 * math.sin(a)), round(i + 10 * math.cos(a))
            on_ring.append(bool((pixels[max(0, r - 1):r + 2, max(0, c - 1):c + 2] == 255).any()))
        assert np.mean(on_ring) > 0.9
    # The localiser on this sweep's facet frames (the flow's classifier picks them): most within 3 mm of the joint
    assert float(np.median(errors)) < 3.0, errors


def test_the_sweep_moves_only_once_the_probe_has_turned_sagittal(streamed: tuple) -> None:
    """The rig rests transverse and turns at most 0.5 rad/s: the planner holds the start until the
    quarter turn is done, so every frame taken while the probe moves along the spine is sagittal."""
    from scipy.spatial.transform import Rotation

    rec, _, _ = streamed

    def rotation(q: Any) -> Rotation:
        return Rotation.from_quat([q.x, q.y, q.z, q.w])

    commands = recorded(rec, "facet/planner/command")
    start_y = commands[0].target.position.y
    moving = min(stamp_ns_of(c) for c in commands if c.target.position.y > start_y + 1e-4)
    angles, stamps = [], []
    for pose in recorded(rec, "facet/enhancer/frame_pose"):  # against the newest command at the frame
        stamp_ns = stamp_ns_of(pose)
        command = max((c for c in commands if stamp_ns_of(c) <= stamp_ns), key=stamp_ns_of)
        angles.append(math.degrees((rotation(pose.pose.orientation) * rotation(command.target.orientation).inv())
                                   .magnitude()))
        stamps.append(stamp_ns)
    during = [a for a, s in zip(angles, stamps, strict=True) if s >= moving]
    assert len(during) >= 20 and max(during) < 1.0, max(during)
    assert max(angles) > 45  # the frames before the move saw the turn: the check can fail
