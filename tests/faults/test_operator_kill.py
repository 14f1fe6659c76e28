"""SIGKILL an analysis operator at random messages: restarted per policy, the recording complete, no
stamp lost beyond the in-flight ones (sim time re-sends them). Timings go to the doctor's table."""

from __future__ import annotations

import pytest

from sonoflow.faults import operator_kill

pytestmark = pytest.mark.slow


def test_a_killed_filter_is_restarted_every_time_and_the_recording_keeps_its_stamps() -> None:
    result = operator_kill.run("quick", measure_torch=False, variants=False)  # variants: figures only
    assert result.ok, result.problems
    assert result.figures["kills"] == operator_kill.KILLS["quick"]
    assert result.figures["restarts logged"] == operator_kill.KILLS["quick"]
    assert result.figures["filter instances in recording"] == operator_kill.KILLS["quick"] + 1
    assert result.figures["recording complete"] == "yes"
    assert result.figures["lost stamps"] <= operator_kill.KILLS["quick"] * operator_kill.QUEUE_SIZE
