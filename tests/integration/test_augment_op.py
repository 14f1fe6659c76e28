"""The augmentation operator downstream of the rig's US emulator, and in a live flow on a real PLUS
stream (renders frames, starts processes: seconds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from operators.augment.ops import AugmentOperator
from simrig.controller import Pose
from simrig.ops.common import SubjectConfig, pose_msg
from simrig.ops.us_emulator import UsEmulator
from simrig.ultrasound import probe_pose
from sonoflow.harness import run_operator
from sonoflow.messages import Vector3, Wrench, WrenchStamped, array_from_image, header, stamp_ns_of
from tests.conftest import REPO, payloads_by_key, run_cli

pytestmark = pytest.mark.slow


def test_downstream_of_the_rig_emulator() -> None:
    """The emulator's us/image and us/bone_mask, as a flow wires them, through the operator."""
    patient = SubjectConfig().build(5)
    m = probe_pose(patient, patient.ground_truth()["spinous_y_m"]["L3"])
    wrench = WrenchStamped(header=header(0, "probe"), wrench=Wrench(force=Vector3(x=0.0, y=0.0, z=5.0),
                                                                  torque=Vector3(x=0.0, y=0.0, z=0.0)))
    tick = 33_333_333
    emitted = run_operator(UsEmulator, [("probe_pose", pose_msg(Pose(m[:3, 3], m[:3, :3]), stamp_ns=0)),
                                        ("wrench", wrench)],
                           config={"n_lines": 64, "n_samples": 256}, seed=5, timers={"frame_tick": tick},
                           until_ns=2 * tick)
    frames = {port: [msg for p, msg in emitted if p == port] for port in ("image", "bone_mask")}
    assert len(frames["image"]) == len(frames["bone_mask"]) >= 1
    assert all(array_from_image(msk).any() for msk in frames["bone_mask"])  # over L3: bone in view
    config = {"transforms": [{"name": "deformation", "p": 1.0, "params": {"d_probe_px": 10}},
                             {"name": "reverberation", "p": 1.0}]}
    out = run_operator(AugmentOperator, frames, config=config, seed=2)
    images = [msg for port, msg in out if port == "image"]
    masks = [msg for port, msg in out if port == "bone_mask"]
    assert len(images) == len(masks) == len(frames["image"])
    for src, msk, img, got in zip(frames["image"], frames["bone_mask"], images, masks, strict=True):
        assert stamp_ns_of(img) == stamp_ns_of(src) == stamp_ns_of(got)
        src_bone = array_from_image(msk) > 0
        d = round(min(10.0, 0.8 * float(np.argmax(src_bone, axis=0)[src_bone.any(axis=0)].min())))
        assert np.array_equal(array_from_image(got) > 0, np.roll(src_bone, -d, axis=0))
        assert not np.array_equal(array_from_image(img), array_from_image(src))


def test_a_live_flow_augments_a_real_plus_stream_identically_twice(tmp_path: Path) -> None:
    """PLUS player -> augment in real processes: every frame out, and the same bytes for the same seed.
    In sim time: a flow with a device source defaults to wall time, where a slow consumer drops frames
    by design, so under load two runs differed (CI: 19 of 21 frames in the second run)."""
    real = REPO.parent / "shared" / "data" / "real_us"
    if not real.exists():
        pytest.skip("shared real data not present")
    flow = tmp_path / "plus-augment.yaml"
    flow.write_text(f"""flow: plus-augment
namespace: plusaug
seed: 4
clock: sim
operators:
  - id: plus
    use: operators.plus.player:PlusSequencePlayer
    config:
      sequence: {real / "SpinePhantomFreehand.igs.mha"}
      config: {real / "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml"}
      bin_px: 4
  - id: augment
    use: operators.augment.ops:AugmentOperator
    config:
      with_mask: false
      transforms: [{{name: snr}}, {{name: rotation}}, {{name: brightness}}]
    inputs: {{image: plus/image}}
""")
    runs = []
    for i in range(2):
        rec = tmp_path / f"r{i}.mcap"
        result = run_cli("run", str(flow), "--record", str(rec), timeout=180)
        assert result.returncode == 0, result.stderr[-2000:]
        runs.append(payloads_by_key(rec))
    frames, augmented = runs[0]["plusaug/plus/image"], runs[0]["plusaug/augment/image"]
    assert len(augmented) == len(frames) == 21
    assert augmented != frames
    assert runs[1]["plusaug/augment/image"] == augmented
