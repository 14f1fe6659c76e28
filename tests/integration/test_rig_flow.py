"""The simulated rig as a flow: planner -> robot (PyBullet) -> ultrasound emulator, recorded."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sonoflow.mcapio import read_recording
from sonoflow.messages import array_from_image, decode
from tests.conftest import RIG_SWEEP_SHORT, run_cli

SHORT = RIG_SWEEP_SHORT


@pytest.fixture(scope="module")
def sweep(rig_sweep_recording: Path) -> Path:
    return rig_sweep_recording  # tests/conftest.py: recorded once, shared with the ROS 2 interop tests


def messages(rec: Path, key: str) -> list:
    recording = read_recording(rec)
    return [decode(m.payload, m.msgtype) for m in recording.messages(keys=[key])]


def test_the_sweep_records_frames_forces_and_ground_truth(sweep: Path) -> None:
    commands = messages(sweep, "rig/planner/command")
    wrenches = messages(sweep, "rig/robot/wrench")
    images = messages(sweep, "rig/us/image")
    labels = messages(sweep, "rig/us/label")
    truth = json.loads(messages(sweep, "rig/robot/ground_truth")[0].json)
    assert len(wrenches) == len(commands)  # one robot tick per planner tick
    clock = messages(sweep, "rig/robot/clock")
    assert [c.clock.sec * 10**9 + c.clock.nanosec for c in clock] == [
        w.header.stamp.sec * 10**9 + w.header.stamp.nanosec for w in wrenches
    ]
    assert len(images) == len(labels) == len(messages(sweep, "rig/us/image_info")) > 60
    assert array_from_image(images[0]).shape == (512, 256)
    setpoint_n = commands[-1].force_n
    held = np.array([w.wrench.force.z for w in wrenches[100:]])  # after the force ramp and settle
    assert abs(held.mean() - setpoint_n) < 0.3 and held.max() < 20.0
    assert truth["levels"][:6] == ["S1", "L5", "L4", "L3", "L2", "L1"]
    assert truth["spinous_y_m"]["S1"] < 0.030 < truth["spinous_y_m"]["L5"] + 0.015
    seen = [label.level for label in labels if label.present]
    assert seen[0] == "S1" and "L5" in seen  # the 30 mm sweep starts on the sacrum and reaches L5


def test_replaying_the_robot_and_emulator_reproduces_the_sweep(sweep: Path) -> None:
    result = run_cli("replay", str(sweep), "--flow", "flows/rig_sweep.yaml", *SHORT,
                     "--through", "robot,us", "--compare", timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    for key in ("rig/robot/wrench", "rig/robot/probe_pose", "rig/us/image", "rig/us/bone_mask"):
        assert any(line.startswith(key) and line.endswith("identical") for line in result.stdout.splitlines()), key


def test_simulate_frame_writes_an_image_and_its_bone_mask(tmp_path: Path) -> None:
    out, mask = tmp_path / "frame.png", tmp_path / "mask.png"
    result = run_cli("simulate", "frame", "--seed", "3", "--position-mm", "40", "--orientation", "transverse",
                     "--force-n", "10", "--out", str(out), "--mask-out", str(mask))
    assert result.returncode == 0, result.stderr
    image = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    bone = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE)
    assert image is not None and bone is not None and image.shape == bone.shape
    assert image.mean() > 5 and (bone > 0).any()
    sagittal = run_cli("simulate", "frame", "--seed", "3", "--position-mm", "40", "--orientation", "sagittal",
                       "--out", str(tmp_path / "sagittal.png"))
    assert sagittal.returncode == 0, sagittal.stderr
