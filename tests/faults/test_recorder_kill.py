"""SIGKILL the recorder: the run reports it, the cut file reads as truncated, and `sonoflow recover`
writes a complete file every time. How much was lost goes to the doctor's table."""

from __future__ import annotations

import pytest

from sonoflow.faults import recorder_kill

pytestmark = pytest.mark.slow


def test_every_killed_recording_is_recovered_complete() -> None:
    result = recorder_kill.run("quick")
    assert result.ok, result.problems
    assert result.figures["recovered complete"] == recorder_kill.KILLS["quick"]
    assert isinstance(result.figures["lost max (ms of stamps)"], float)
