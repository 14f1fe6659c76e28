"""SIGKILL the recorder: the run reports it, the cut file reads as truncated, and `sonoflow recover`
writes a complete file every time. How much was lost goes to the doctor's table."""

from __future__ import annotations

from pathlib import Path

import pytest

from sonoflow.faults import recorder_kill

pytestmark = pytest.mark.slow


def test_every_killed_recording_is_recovered_complete() -> None:
    result = recorder_kill.run("quick")
    assert result.ok, result.problems
    assert result.figures["recovered complete"] == recorder_kill.KILLS["quick"]
    assert isinstance(result.figures["lost max (ms of stamps)"], float)
    assert isinstance(result.figures["from the journal median (messages on the 250 Hz key)"], float)


def test_a_clean_run_leaves_a_complete_file_and_no_journal(tmp_path: Path) -> None:
    """The journal goes once the file is finished and synced; a killed run's stays (above)."""
    from sonoflow.mcapio import journal_paths, read_recording
    from tests.conftest import run_cli

    rec = tmp_path / "clean.mcap"
    result = run_cli("run", "tests/flows/secure-rig.yaml", "--record", str(rec), "--rate", "max", timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    recording = read_recording(rec)
    assert recording.complete
    assert sum(1 for _ in recording.messages(keys=["secure/us/filtered"])) == 50
    assert journal_paths(rec) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clean.mcap"]
