"""A source operator in a live flow: its device thread publishes, the flow ends or fails with it."""

from __future__ import annotations

from pathlib import Path

from sonoflow.mcapio import read_recording
from tests.conftest import run_cli


def test_a_source_that_runs_out_ends_the_flow_and_everything_is_recorded(tmp_path: Path) -> None:
    rec = tmp_path / "source.mcap"
    result = run_cli("run", "tests/flows/source.yaml", "--record", str(rec))
    assert result.returncode == 0, result.stderr
    recording = read_recording(rec)
    device = list(recording.messages(keys=["source/device/signal"]))
    filtered = list(recording.messages(keys=["source/filter/filtered"]))
    assert [m.sequence for m in device] == list(range(1, 41))
    assert len(filtered) == 40
    assert [m.publish_time_ns for m in filtered] == [m.publish_time_ns for m in device]


def test_a_failing_device_fails_the_flow_with_its_error_and_keeps_what_came_before(tmp_path: Path) -> None:
    rec = tmp_path / "source.mcap"
    result = run_cli("run", "tests/flows/source.yaml", "--record", str(rec), "--set", "device.then=fail")
    assert result.returncode == 1
    assert "InjectedFault: device of 'device' fails after 40 samples as configured" in result.stderr
    assert len(list(read_recording(rec).messages(keys=["source/device/signal"]))) == 40


def test_replay_through_a_source_is_refused_with_the_reason(tmp_path: Path) -> None:
    rec = tmp_path / "source.mcap"
    assert run_cli("run", "tests/flows/source.yaml", "--record", str(rec)).returncode == 0
    result = run_cli("replay", str(rec), "--flow", "tests/flows/source.yaml", "--through", "device",
                     "--out", str(tmp_path / "again.mcap"))
    assert result.returncode != 0
    assert "'device' (tests.operators.faults:CountingSource) is a source that reads a device" in result.stderr
