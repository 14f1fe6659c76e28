"""The simulated Dataset III: same seed -> same bytes, and a frame labelled facet really has a joint
in its slice (checked against the anatomy's solids, not the labelling rule's own geometry)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from operators.facets.dataset import (
    FacetDatasetError,
    FacetJoint,
    FacetSettings,
    frame_labels,
    generate_dataset,
    joint_centres,
    load_frames,
    load_manifest,
    load_subject,
    quick_settings,
    split_counts,
    subject_seeds,
)

pytestmark = pytest.mark.slow  # renders a few hundred frames


def tiny_settings() -> FacetSettings:
    return replace(quick_settings(), joints=("L4-L5",), sides=("left",), sweep_length_m=0.030)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("facets")
    generate_dataset(out, 3, 7, tiny_settings())
    return out


def test_same_seed_gives_the_same_bytes(dataset: Path, tmp_path: Path) -> None:
    generate_dataset(tmp_path, 3, 7, tiny_settings())
    for entry in load_manifest(dataset)["subjects"]:
        assert (tmp_path / entry["file"]).read_bytes() == (dataset / entry["file"]).read_bytes()
    other = tmp_path / "other"
    generate_dataset(other, 3, 8, tiny_settings())
    first = load_manifest(other)["subjects"][0]
    assert first["seed"] == 8000
    assert first["sha256"] != load_manifest(dataset)["subjects"][0]["sha256"]


def test_manifest_splits_and_contents(dataset: Path) -> None:
    manifest = load_manifest(dataset)
    assert [(e["seed"], e["split"]) for e in manifest["subjects"]] == [(7000, "train"), (7001, "val"), (7002, "test")]
    subject = load_subject(dataset / manifest["subjects"][0]["file"])
    sweep = subject.sweeps["L4-L5_left"]
    n = len(sweep.frames)
    assert sweep.frames.shape == (n, 64, 64) and sweep.bone_mask.shape == (n, 64, 64)
    assert sweep.frame_pose.shape == (n, 4, 4)
    assert np.all(np.diff(sweep.frame_stamp_ns) > 0)
    # 5 mm/s: the probe moves 5 mm per second of stamps along the spine
    dy = sweep.frame_pose[-1, 1, 3] - sweep.frame_pose[0, 1, 3]
    dt = (sweep.frame_stamp_ns[-1] - sweep.frame_stamp_ns[0]) * 1e-9
    assert dy / dt == pytest.approx(0.005, rel=1e-6)
    assert sweep.bone_mask.any() and set(np.unique(sweep.bone_mask)) <= {0, 1}
    assert subject.ground_truth["facet_centres"][0]["position_m"][2] < 0  # below the skin
    assert sweep.info["side"] == "left" and sweep.info["plane_x_m"] < 0
    frames = load_frames(dataset, "train")
    assert len(frames.labels) == n and frames.labels.sum() == sweep.frame_label.sum()


def test_facet_frames_have_the_joint_in_their_slice(dataset: Path) -> None:
    """Every facet frame's image plane meets an articular process of its joint within 4 mm of the
    central beam (the central beam itself may pass through the cleft), the joint lies within 5 mm
    along the array, and frames far from the joint are not labelled facet."""
    from simrig.patient import Patient

    checked = 0
    for entry in load_manifest(dataset)["subjects"]:
        subject = load_subject(dataset / entry["file"])
        patient = Patient.from_seed(subject.seed)
        for sweep in subject.sweeps.values():
            labels = sweep.frame_label
            assert labels.any(), f"subject {subject.seed} {sweep.name}: no facet frame"
            upper, lower = sweep.info["joint"].split("-")
            for k in np.flatnonzero(labels)[::3]:
                pose = sweep.frame_pose[k]
                # beams parallel to the central one, 4 mm either side of it in the image plane
                depth, along = np.meshgrid(np.arange(0.0, 0.07, 0.0005), np.arange(-0.004, 0.0041, 0.002))
                points = pose[:3, 3] + depth.reshape(-1, 1) * pose[:3, 2] + along.reshape(-1, 1) * pose[:3, 0]
                names = set(patient.part_names(points))
                assert {f"{upper} inferior articular", f"{lower} superior articular"} & names, \
                    f"subject {subject.seed} {sweep.name} frame {k}: the plane meets {sorted(n for n in names if n)}"
                assert abs(sweep.frame_offset_m[k]) <= 0.005
                checked += 1
            assert not np.any(labels[np.abs(sweep.frame_offset_m) > 0.010])
    assert checked >= 6


def test_label_rule_on_a_hand_made_pose() -> None:
    settings = FacetSettings()
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # array along y, beam down
    pose[:3, 3] = (0.015, 0.100, 0.0)
    poses = np.stack([pose] * 4)
    joints = [FacetJoint("L3-L4", "right", np.array([0.015, 0.104, -0.040])),
              FacetJoint("L4-L5", "right", np.array([0.015, 0.060, -0.040]))]
    labels, names = frame_labels(poses, joints, settings)
    assert labels.tolist() == [1, 1, 1, 1] and names.tolist() == ["L3-L4"] * 4
    far = [FacetJoint("L3-L4", "right", np.array([0.015, 0.106, -0.040])),  # 6 mm along the array
           FacetJoint("L3-L4", "left", np.array([-0.015, 0.100, -0.040])),  # the other side: out of the slice
           FacetJoint("L2-L3", "right", np.array([0.015, 0.100, 0.010]))]  # above the face
    assert frame_labels(poses[:1], far, settings)[0].tolist() == [0]


def test_joint_centres_sit_between_the_articular_processes() -> None:
    from simrig.patient import Patient

    patient = Patient.from_seed(3)
    joints = joint_centres(patient)
    assert len(joints) == 12  # 6 joints (L5-S1 .. T12-L1) x 2 sides
    truth = {j["name"]: j for j in patient.ground_truth()["facet_joints"]}
    for joint in joints:
        assert np.sign(joint.position_m[0]) == (1 if joint.side == "right" else -1)
        assert abs(abs(joint.position_m[0]) - truth[joint.name]["x_m"][0]) < 0.005
        assert abs(joint.position_m[1] - truth[joint.name]["y_m"]) < 0.012


def test_split_and_seed_checks() -> None:
    assert split_counts(19) == (12, 3, 4)
    assert split_counts(3) == (1, 1, 1)
    with pytest.raises(FacetDatasetError, match="at least 3"):
        split_counts(2)
    assert [s for s, _ in subject_seeds(4, 2)] == [2000, 2001, 2002, 2003]
    with pytest.raises(FacetDatasetError, match="reference population"):
        subject_seeds(5, 990)
    with pytest.raises(FacetDatasetError, match="unknown joints"):
        FacetSettings(joints=("L9-L10",))


def test_missing_or_foreign_directories_are_named(tmp_path: Path) -> None:
    with pytest.raises(FacetDatasetError, match=r"no manifest\.json"):
        load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "sonoflow-spine-1"}))
    with pytest.raises(FacetDatasetError, match="expected 'sonoflow-facets-1'"):
        load_manifest(tmp_path)
    with pytest.raises(FacetDatasetError, match="no such subject file"):
        load_subject(tmp_path / "subject-0000001.npz")
