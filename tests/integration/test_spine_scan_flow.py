"""The main job as a flow: a (short) sweep, levels counted live and at the end, the summary written,
and the recording replayed through the fusion bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sonoflow.mcapio import read_recording
from sonoflow.messages import decode
from tests.conftest import run_cli

pytestmark = pytest.mark.slow
SHORT = ("--set", "planner.length_mm=90", "--set", "planner.speed_mm_s=40", "--rate", "max")


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    out = tmp_path_factory.mktemp("spine")
    rec, summary = out / "scan.mcap", out / "summary.json"
    result = run_cli("run", "flows/spine_scan.yaml", *SHORT, "--set", f"summary.plot={out / 'levels.png'}",
                     "--record", str(rec), "--summary", str(summary), timeout=420)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return rec, summary, result.stdout + result.stderr


def test_the_summary_reports_every_level_against_the_ground_truth(scan: tuple[Path, Path, str]) -> None:
    rec, summary, log = scan
    report = json.loads(summary.read_text())
    assert report["answered"] and report["method"] == "cpd" and report["signals"] == "fusion"
    assert [row["level"] for row in report["levels"]] == ["L5", "L4", "L3", "L2", "L1"]
    assert all(row["truth_mm"] > 0 for row in report["levels"])
    assert 0.0 <= report["fraction_correct"] <= 1.0
    assert "of the levels correct" in log  # the table is printed
    recorded = [decode(m.payload, m.msgtype) for m in read_recording(rec).messages(keys=["spine/summary/report"])]
    assert len(recorded) == 1 and json.loads(recorded[0].json) == report
    assert (summary.parent / "levels.png").stat().st_size > 1000
    finals = [decode(m.payload, m.msgtype) for m in read_recording(rec).messages(keys=["spine/fusion/levels"])]
    assert finals[-1].final and not finals[0].final  # live estimates first, the final one last


def test_replaying_through_the_fusion_is_identical(scan: tuple[Path, Path, str]) -> None:
    rec, _, _ = scan
    result = run_cli("replay", str(rec), "--through", "fusion", "--compare", timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert any(line.startswith("spine/fusion/levels") and line.endswith("identical")
               for line in result.stdout.splitlines()), result.stdout
