"""The injection guidance as a flow (flows/injection_guidance.yaml) on a short profile: the stages in
order, the summary against the rig patient's ground truth, a bad target ending it with its reason,
and the planner and summary replayed from the recording bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sonoflow.mcapio import read_recording
from sonoflow.messages import decode
from tests.conftest import run_cli

pytestmark = pytest.mark.slow
# A sweep to just past L4 (seed 3: L4's tip at 77 mm) held 0.2 s, the L4-L5 joint, a servo dither at
# 15 mm/s (a 2.7 s period), 24 mm sagittal sweeps at 10 mm/s (over 30 frames a side at 13 Hz).
SHORT = ("--set", "planner.target=L4-L5", "--set", "planner.length_mm=110", "--set", "planner.hold_s=0.2",
         "--set", "planner.dither_speed_mm_s=15", "--set", "planner.sagittal_length_mm=24",
         "--set", "planner.sagittal_speed_mm_s=10", "--rate", "max")
ORDER = ["sweep", "count", "return", "servo", "lift_left", "transit_left", "descend_left", "contact_left",
         "sagittal_left", "lift_right", "transit_right", "descend_right", "contact_right", "sagittal_right",
         "retract", "done"]


@pytest.fixture(scope="module")
def guided(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, str]:
    out = tmp_path_factory.mktemp("guidance")
    rec, summary = out / "guidance.mcap", out / "summary.json"
    result = run_cli("run", "flows/injection_guidance.yaml", *SHORT, "--record", str(rec), "--summary", str(summary),
                     timeout=1500)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return rec, json.loads(summary.read_text()), result.stdout + result.stderr


def test_the_stages_come_in_order(guided: tuple[Path, dict, str]) -> None:
    rec, summary, _ = guided
    assert [s["stage"] for s in summary["stages"]] == ORDER
    starts = [s["start_s"] for s in summary["stages"]]
    assert starts == sorted(starts)
    stages = [decode(m.payload, m.msgtype) for m in read_recording(rec).messages(keys=["guidance/planner/stage"])]
    seen = [s.stage for k, s in enumerate(stages) if k == 0 or stages[k - 1].stage != s.stage]
    assert seen == ORDER
    assert json.loads(stages[-1].json)["outcome"] == "done"


def test_the_summary_is_right_against_the_ground_truth(guided: tuple[Path, dict, str]) -> None:
    _, summary, log = guided
    assert summary["outcome"] == "done" and summary["reasons"] == []
    assert summary["target"] == "L4-L5" and summary["joint"] == "L4-L5"
    levels = {row["level"]: row for row in summary["levels"]["levels"]}
    assert {"L5", "L4"} <= set(summary["levels_found"])
    for name in ("L5", "L4"):
        assert levels[name]["correct"] and levels[name]["error_mm"] < 10.0
    servo = summary["servo"]
    assert servo["outcome"] == "converged" and servo["updates"] >= 1
    assert abs(servo["along_error_mm"]) <= 2.0  # its own error, under the tolerance it converged on
    assert abs(servo["truth_error_mm"]["along"]) < 6.0 and abs(servo["truth_error_mm"]["lateral"]) < 3.0
    for side in ("left", "right"):
        facet = summary["facets"][side]
        assert facet["frames"] > 20 and facet["joint"] == "L4-L5"
        assert "error_mm" in facet or facet["reason"].startswith(f"no facet plane on the {side}")
    assert any("error_mm" in summary["facets"][s] for s in ("left", "right"))
    assert 10.0 < summary["sim_time_s"] < 120.0
    assert "guidance done" in log


def test_a_target_outside_l1_s1_ends_with_its_reason(tmp_path: Path) -> None:
    summary_path = tmp_path / "summary.json"
    result = run_cli("run", "flows/injection_guidance.yaml", "--set", "planner.target=T12-L1", "--rate", "max",
                     "--no-record", "--summary", str(summary_path), timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    summary = json.loads(summary_path.read_text())
    assert summary["outcome"] == "failed" and summary["servo"]["outcome"] == "not_run"
    assert len(summary["reasons"]) == 1 and "T12 is outside L1-S1" in summary["reasons"][0]
    assert [s["stage"] for s in summary["stages"]] == ["retract", "failed"]
    assert summary["sim_time_s"] < 3.0 and summary["levels"]["answered"] is False


def test_replaying_the_planner_and_summary_is_identical(guided: tuple[Path, dict, str]) -> None:
    rec, _, _ = guided
    result = run_cli("replay", str(rec), "--through", "planner,summary", "--compare", timeout=900)
    assert result.returncode == 0, result.stdout + result.stderr
    for key in ("guidance/planner/command", "guidance/planner/stage", "guidance/summary/summary"):
        assert any(line.startswith(key) and line.endswith("identical") for line in result.stdout.splitlines()), \
            result.stdout
