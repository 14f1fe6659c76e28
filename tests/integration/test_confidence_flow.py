"""A real PLUS sweep through confidence maps into confidence-weighted compounding, as a live flow."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from operators.compounding.nrrd import read_nrrd
from sonoflow.mcapio import read_recording
from sonoflow.messages import array_from_image, decode
from tests.conftest import REPO, run_cli

FLOW = "tests/flows/plus-confidence-compound.yaml"
pytestmark = pytest.mark.skipif(not (REPO.parent / "shared" / "data" / "real_us").exists(),
                                reason="shared data not present")


def test_plus_sweep_flows_through_confidence_into_a_volume(tmp_path: Path) -> None:
    rec, vol = tmp_path / "run.mcap", tmp_path / "vol.nrrd"
    result = run_cli("run", FLOW, "--record", str(rec), "--set", f"compound.nrrd_path={vol}", timeout=180)
    assert result.returncode == 0, result.stderr
    recording = read_recording(rec)
    images = list(recording.messages(keys=["pluscc/plus/image"]))
    maps = list(recording.messages(keys=["pluscc/confidence/confidence"]))
    assert len(images) == len(maps) == 21
    assert [m.publish_time_ns for m in maps] == [m.publish_time_ns for m in images]  # the file's stamps
    conf = array_from_image(decode(maps[10].payload, "sensor_msgs/msg/Image"))
    assert conf.shape == (154, 205) and conf.dtype == np.float32 and conf[0].min() == 1.0
    volume, grid, space = read_nrrd(vol)
    assert grid.shape == (76, 55, 54) and space == "left-posterior-superior"
    assert (volume > 0).mean() > 0.2
