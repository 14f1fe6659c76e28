"""The ch. 8 experiment on a tiny profile: the tables, CSV and PNG, and what the protocol guarantees."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import pytest

from operators.planning.evaluate import QUICK, run

pytestmark = pytest.mark.slow  # renders ~150 frames with their confidence maps


def test_the_experiment_writes_its_tables_with_the_baseline_beside(tmp_path: Path) -> None:
    profile = replace(QUICK, random_seeds=1, perpendicular_poses=20, random_poses=20, max_iter=60)
    rows, text = run(profile, tmp_path, log=lambda _: None)
    assert [r.method for r in rows] == ["perpendicular", "perpendicular + ASR", "random", "random + ASR", "vc",
                                        "vc + ASR"]
    by = {r.method: r for r in rows}
    for base in ("perpendicular", "random", "vc"):
        # the shadow pass adds frames: coverage cannot fall, poses and time grow by the pass
        assert by[base + " + ASR"].coverage >= by[base].coverage
        assert by[base + " + ASR"].poses >= by[base].poses
    assert by["perpendicular"].poses == 20 and by["perpendicular"].coverage < 1.0  # the square shadows
    assert by["perpendicular + ASR"].coverage > by["perpendicular"].coverage
    assert all(0 <= r.confidence <= 1 and 0 <= r.intensity <= 255 for r in rows)
    with (tmp_path / "shadow.csv").open() as handle:
        table = list(csv.DictReader(handle))
    assert len(table) == 6 and table[0]["method"] == "perpendicular"
    assert "| square | soft_tissue | perpendicular |" in (tmp_path / "shadow.md").read_text()
    assert (tmp_path / "shadow.png").stat().st_size > 1000
    assert "perpendicular" in text


@pytest.mark.parametrize("phantom", ["two_plates", "parallel_beams"])
def test_plates_and_beams_shadow_and_the_shadow_pass_uncovers_them(tmp_path: Path, phantom: str) -> None:
    """Before, their confidence maps marked no shadow (coverage 1.000), so the pass planned nothing."""
    profile = replace(QUICK, phantoms=(phantom,), media=("water",), random_seeds=1, perpendicular_poses=20,
                      random_poses=20, max_iter=60)
    rows, _ = run(profile, tmp_path, log=lambda _: None)
    by = {r.method: r for r in rows}
    assert by["perpendicular"].coverage < 0.95  # voxels under the structure are occluded
    assert by["perpendicular + ASR"].coverage > by["perpendicular"].coverage + 0.03
    assert by["perpendicular + ASR"].poses > by["perpendicular"].poses
