"""Bad input of every kind gets a clear, located message and the right exit code."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

from sonoflow.launcher import runtime_file
from sonoflow.mcapio import read_recording
from sonoflow.messages import Sample, encode, header
from sonoflow.transport import SequencedPublisher, open_client
from tests.conftest import REPO, run_cli, sonoflow_cmd


def test_a_flow_error_is_reported_with_file_line_and_suggestion() -> None:
    result = run_cli("run", "tests/flows/golden/invalid-misspelt-port.yaml")
    expected = (REPO / "tests/flows/golden/invalid-misspelt-port.expected").read_text().strip()
    assert result.returncode == 2
    assert expected in result.stderr
    assert "did you mean" in result.stderr


def test_malformed_yaml_is_located() -> None:
    result = run_cli("check", "tests/flows/golden/invalid-malformed-yaml.yaml")
    assert result.returncode == 2
    assert "tests/flows/golden/invalid-malformed-yaml.yaml:" in result.stderr


def test_an_operator_failing_in_setup_stops_the_flow_with_its_traceback() -> None:
    result = run_cli("run", "tests/flows/fault-setup.yaml", "--no-record")
    assert result.returncode == 1
    banner = "[faulty] --- traceback of operator 'faulty' (tests.operators.faults:FaultyPassThrough) failed in setup"
    assert banner in result.stderr
    assert "InjectedFault: setup of 'faulty' fails as configured" in result.stderr
    assert "[faulty] failed to start" in result.stderr


def test_failing_on_a_message_restarts_per_policy_and_the_recording_keeps_everything(tmp_path: Path) -> None:
    rec = tmp_path / "faults.mcap"
    result = run_cli("run", "tests/flows/fault-restart.yaml", "--record", str(rec))
    assert result.returncode == 1, result.stderr
    log = result.stderr
    assert log.count("Traceback (most recent call last)") == 1  # shown once, then named
    assert log.count(
        "[faulty] failed again with the same error: "
        "tests.operators.faults.InjectedFault: message 11 makes 'faulty' fail"
    ) == 2
    assert "[faulty] restarting (restart 2 of 2)" in log
    assert "restart policy exhausted, stopping the flow" in log
    recording = read_recording(rec)
    assert recording.complete
    passed = list(recording.messages(keys=["faults/faulty/signal"]))
    assert len(passed) == 30  # 10 per instance, three instances
    assert [m.sequence for m in passed] == list(range(1, 11)) * 3


def test_an_undecodable_payload_is_counted_once_and_the_operator_keeps_running(tmp_path: Path) -> None:
    rec = tmp_path / "external.mcap"
    proc = subprocess.Popen(
        sonoflow_cmd("run", "tests/flows/external-input.yaml", "--record", str(rec)),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        marker = runtime_file("external")
        deadline = time.monotonic() + 60
        while not (marker.exists() and json.loads(marker.read_text())["pid"] == proc.pid):
            assert time.monotonic() < deadline, "the flow did not start"
            time.sleep(0.05)
        session = open_client(json.loads(marker.read_text())["endpoint"])
        alive: list[str] = []
        token_sub = session.liveliness().declare_subscriber(
            "external/@alive/*", lambda s: alive.append(str(s.key_expr)), history=True
        )
        while "external/@alive/filter" not in alive and time.monotonic() < deadline:
            time.sleep(0.05)
        # Its subscription exists once its token does; what arrives before the start waits in its inbox.
        pub = SequencedPublisher(session, "ext/raw", "sonoflow_msgs/msg/Sample")
        for i in range(3):
            pub.put(b"\x00\x01 not cdr at all")
            pub.put(encode(Sample(header=header(i * 4_000_000), value=float(i))))
        pub.put(b"\xff" * 3)
        for i in range(3, 6):
            pub.put(encode(Sample(header=header(i * 4_000_000), value=float(i))))
        pub.end()
        token_sub.undeclare()
        session.close()
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert err.count("undecodable payload on key 'ext/raw'") == 1
    assert "undecodable 4" in err
    filtered = list(read_recording(rec).messages(keys=["external/filter/filtered"]))
    assert len(filtered) == 6


def test_a_missing_recording_is_named() -> None:
    result = run_cli("info", "recordings/no-such-file.mcap")
    assert result.returncode == 2
    assert "recording not found: recordings/no-such-file.mcap" in result.stderr


def test_a_truncated_recording_reads_its_complete_part_and_says_so(tmp_path: Path) -> None:
    src = REPO / "recordings/reference-demo.mcap"
    cut = tmp_path / "cut.mcap"
    data = src.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    info = run_cli("info", str(cut))
    assert info.returncode == 0, info.stderr
    assert "truncated" in info.stdout
    replay = run_cli("replay", str(cut), "--flow", "flows/demo.yaml", "--through", "filter")
    assert replay.returncode == 0
    assert "truncated" in replay.stderr
    fixed = tmp_path / "fixed.mcap"
    recovered = run_cli("recover", str(cut), "--out", str(fixed))
    assert recovered.returncode == 0
    assert read_recording(fixed).complete
    assert f"kept {sum(1 for _ in read_recording(fixed).messages())} messages" in recovered.stdout


def test_an_unknown_operator_for_replay_gets_a_suggestion() -> None:
    result = run_cli("replay", "recordings/reference-demo.mcap", "--flow", "flows/demo.yaml", "--through", "filtr")
    assert result.returncode == 2
    assert "no operator 'filtr' (did you mean 'filter'?)" in result.stderr
