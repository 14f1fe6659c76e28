"""The spine cohort generator: reproducible bytes, labels that match the anatomy, the file format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from operators.levels.dataset import (
    DATASET_I,
    CohortPlan,
    DatasetError,
    GeneratorSettings,
    load_frames,
    load_manifest,
    load_subject,
    parse_sweeps,
    resize_frame,
    unique_sweeps,
    write_npz,
)

pytestmark = pytest.mark.slow  # runs the physics and the emulator

TINY = CohortPlan((1000,), (2000,), DATASET_I, DATASET_I, GeneratorSettings(size=64, max_length_m=0.040))


@pytest.fixture(scope="module")
def cohorts(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from operators.levels.dataset import generate_cohort

    a, b = tmp_path_factory.mktemp("a"), tmp_path_factory.mktemp("b")
    generate_cohort(a, TINY, jobs=2)
    generate_cohort(b, TINY, jobs=1)
    return a, b


def test_same_plan_gives_same_bytes_whatever_the_processes(cohorts: tuple[Path, Path]) -> None:
    a, b = cohorts
    names = sorted(p.name for p in a.iterdir())
    assert names == ["manifest.json", "subject-01000.npz", "subject-02000.npz"]
    assert names == sorted(p.name for p in b.iterdir())
    for name in names[1:]:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    # the manifest too, but for the git revision, which others' commits between the two runs move
    ma, mb = (json.loads((d / "manifest.json").read_text()) for d in (a, b))
    assert {**ma, "git_revision": ""} == {**mb, "git_revision": ""}


def test_manifest_lists_subjects_with_split_and_hash(cohorts: tuple[Path, Path]) -> None:
    import hashlib

    root = cohorts[0]
    manifest = load_manifest(root)
    assert [(s["seed"], s["split"]) for s in manifest["subjects"]] == [(1000, "train"), (2000, "test")]
    for entry in manifest["subjects"]:
        assert hashlib.sha256((root / entry["file"]).read_bytes()).hexdigest() == entry["sha256"]
        assert 1.3 < entry["height_m"] < 2.2 and 15 < entry["bmi"] < 45
    assert manifest["settings"]["size"] == 64 and manifest["settings"]["frame_hz"] == 13.0
    assert manifest["git_revision"]


def test_sweep_arrays_follow_the_probe_and_the_anatomy(cohorts: tuple[Path, Path]) -> None:
    from simrig.patient import Patient

    subject = load_subject(cohorts[0] / "subject-01000.npz")
    patient = Patient.from_seed(1000)
    assert subject.ground_truth == json.loads(json.dumps(patient.ground_truth(), sort_keys=True))
    sweep = subject.sweeps["I_2N_20mms"]
    n = len(sweep.frame_stamp_ns)
    assert sweep.frames.shape == (n, 64, 64) and sweep.frames.dtype == np.uint8
    # 13 Hz frames on the 1 ms physics grid; 100 Hz wrench
    assert np.all(np.abs(np.diff(sweep.frame_stamp_ns) - 1e9 / 13) <= 1e6)
    assert np.all(np.diff(sweep.wrench_stamp_ns) == 10_000_000)
    assert sweep.wrench_force_n.shape == (len(sweep.wrench_stamp_ns), 3)
    # the probe is placed at the subject's drawn start, not on S1, and ramps the force there
    start_m = patient.draw.sweep_start_offset_m
    assert abs(start_m) > 0.002
    assert sweep.wrench_position_m[0, 1] == pytest.approx(start_m, abs=0.001)
    before_move = sweep.wrench_stamp_ns <= sweep.info["move_start_ns"]
    assert np.ptp(sweep.wrench_position_m[before_move, 1]) < 0.002
    # the probe moves cranially about the sweep length and presses about 2 N once the ramp is over
    moving = sweep.frame_stamp_ns > sweep.info["move_start_ns"]
    assert sweep.frame_position_m[-1, 1] - sweep.frame_position_m[moving][0, 1] == pytest.approx(0.040, abs=0.006)
    late = sweep.wrench_stamp_ns > sweep.info["move_start_ns"]
    assert np.median(sweep.wrench_force_n[late, 2]) == pytest.approx(2.0, abs=0.5)
    # labels are the anatomy's at the stored probe position
    expected = [patient.vertebra_at(float(x), float(y)) for x, y, _ in sweep.frame_position_m]
    assert sweep.frame_label.tolist() == [int(p) for p, _ in expected]
    assert sweep.frame_level.tolist() == [lv or "" for _, lv in expected]
    assert 0 < sweep.frame_label.sum() < n  # the 40 mm from S1 cross the sacral crest and the L5-S1 gap


def test_load_frames_by_split(cohorts: tuple[Path, Path]) -> None:
    train = load_frames(cohorts[0], "train")
    test = load_frames(cohorts[0], "test")
    assert set(train.subjects.tolist()) == {1000} and set(test.subjects.tolist()) == {2000}
    assert train.frames.shape[1:] == (64, 64) and len(train.labels) == len(train.frames)
    with pytest.raises(DatasetError, match="no frames"):
        load_frames(cohorts[0], "train", sweep_prefixes=("II_",))


def test_write_npz_is_reproducible_and_readable(tmp_path: Path) -> None:
    arrays = {"x/a": np.arange(5, dtype=np.int64), "s": np.asarray(["L5", "S1"])}
    d1 = write_npz(tmp_path / "1.npz", arrays)
    d2 = write_npz(tmp_path / "2.npz", arrays)
    assert d1 == d2 and (tmp_path / "1.npz").read_bytes() == (tmp_path / "2.npz").read_bytes()
    with np.load(tmp_path / "1.npz") as data:
        assert data["x/a"].tolist() == [0, 1, 2, 3, 4] and data["s"].tolist() == ["L5", "S1"]


def test_bad_inputs_say_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="unknown sweep set 'III'"):
        parse_sweeps("I,III")
    with pytest.raises(DatasetError, match=r"no manifest\.json"):
        load_manifest(tmp_path)
    with pytest.raises(DatasetError, match="no such subject file"):
        load_subject(tmp_path / "missing.npz")
    write_npz(tmp_path / "other.npz", {"x": np.zeros(3)})
    with pytest.raises(DatasetError, match="missing array"):
        load_subject(tmp_path / "other.npz")
    with pytest.raises(DatasetError, match="both splits"):
        CohortPlan((1, 2), (2,), DATASET_I, DATASET_I)
    with pytest.raises(DatasetError, match="2-D"):
        resize_frame(np.zeros((4, 4, 3), np.uint8), 8)


def test_sweep_sets() -> None:
    grid = parse_sweeps("II")
    assert len(grid) == 9 and {s.force_n for s in grid} == {2.0, 10.0, 15.0}
    assert {s.speed_mps for s in grid} == {0.012, 0.020, 0.040}
    # the protocol sweep (15 N at BMI 30, 20 mm/s) is a cell of Dataset II: not simulated twice
    both = unique_sweeps(parse_sweeps("I,II,protocol"), bmi=30.0)
    assert len(both) == 9 and [s.name(30.0) for s in both][:2] == ["I_2N_20mms", "II_2N_12mms"]
    assert [s.name(20.0) for s in unique_sweeps(parse_sweeps("protocol"), bmi=20.0)] == ["protocol_10N_20mms"]
