"""The PLUS sequence player: a real sweep streamed with the file's stamps, compounded downstream by
the compounding operator, agrees with the offline reconstruction of the same file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from operators.compounding import CompoundingOperator
from operators.compounding.nrrd import read_nrrd
from operators.compounding.plus import reconstruct
from operators.plus import read_config, read_sequence
from operators.plus.player import PlusSequencePlayer, check_round_trip
from sonoflow.harness import run_operator, run_source

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real_us"
SEQ = REAL / "SpinePhantomFreehand.igs.mha"
CONFIG = REAL / "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml"
pytestmark = pytest.mark.skipif(not SEQ.exists(), reason="shared data not present")


def test_rigid_pose_places_frames_within_the_calibrations_skew() -> None:
    seq, cfg = read_sequence(SEQ), read_config(CONFIG)
    p2r, _ = seq.probe_to_reference()
    worst = max(check_round_trip(p2r[i] @ cfg.image_to_probe, 616, 820) for i in range(21))
    assert worst < 1.5  # mm at the corners of a 69 x 52 mm frame; the calibration is 2.7 deg off square


def test_played_sweep_compounds_like_the_offline_reconstruction(tmp_path: Path) -> None:
    out = run_source(PlusSequencePlayer, config={"sequence": str(SEQ), "config": str(CONFIG)}, timeout_s=60)
    images = [m for p, m in out if p == "image"]
    poses = [m for p, m in out if p == "probe_pose"]
    assert len(images) == len(poses) == 21
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in images]
    assert stamps[0] == 215_102_186_000 and np.all(np.diff(stamps) > 0)  # the file's timestamps
    offline = reconstruct(read_sequence(SEQ), read_config(CONFIG), spacing_mm=1.0, method="voxel")
    grid = offline.grid
    cfg = {"origin_mm": grid.origin_mm, "spacing_mm": 1.0, "shape": grid.shape, "method": "voxel",
           "nrrd_path": str(tmp_path / "played.nrrd")}
    run_operator(CompoundingOperator, out, config=cfg)
    played, _, _ = read_nrrd(tmp_path / "played.nrrd")
    lit = offline.volume > 0  # a voxel of value 0 (black shadow) reads as empty in the NRRD
    both = (played > 0) & lit
    assert both.sum() > 0.9 * lit.sum()
    assert np.corrcoef(played[both], offline.volume[both])[0, 1] > 0.85
