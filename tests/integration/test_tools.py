"""The inspection tools against live flows, compose output, and a flow spread over an external router."""

from __future__ import annotations

import itertools
import json
import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

from sonoflow.compose import compose_yaml
from sonoflow.flow import load_flow
from sonoflow.launcher import runtime_file
from sonoflow.mcapio import read_recording
from sonoflow.transport import free_loopback_endpoint, open_client, open_router
from tests.conftest import REPO, payloads_by_key, run_cli, run_compose_services, sonoflow_cmd


def start_long_demo(tmp_path: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        sonoflow_cmd("run", "flows/demo.yaml", "--set", "source.duration_s=600", *extra),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def wait_for_flow(proc: subprocess.Popen[str], namespace: str = "demo", key: str = "demo/filter/filtered") -> None:
    """Until this launcher (not a killed one before it) has written its endpoint and ``key`` carried a
    message: the operators are released and the data flows."""
    marker = runtime_file(namespace)
    deadline = time.monotonic() + 120
    while not (marker.exists() and json.loads(marker.read_text())["pid"] == proc.pid):
        assert time.monotonic() < deadline and proc.poll() is None, "the flow did not start"
        time.sleep(0.05)
    flowing = threading.Event()
    session = open_client(json.loads(marker.read_text())["endpoint"])
    try:
        session.declare_subscriber(key, lambda _sample: flowing.set())
        assert flowing.wait(max(1.0, deadline - time.monotonic())), f"nothing on {key}"
    finally:
        session.close()


def stop(proc: subprocess.Popen[str]) -> str:
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    return err


def test_echo_and_hz_inspect_a_running_flow(tmp_path: Path) -> None:
    proc = start_long_demo(tmp_path, "--no-record")
    try:
        wait_for_flow(proc)
        echo = run_cli("echo", "demo/filter/filtered", "--count", "3", "--timeout", "60", timeout=90)
        hz = run_cli("hz", "demo/source/image", "--duration", "3", timeout=90)
    finally:
        err = stop(proc)
    assert proc.returncode == 0, err
    assert echo.returncode == 0, echo.stderr
    assert echo.stdout.count("--- demo/filter/filtered (sonoflow_msgs/msg/Sample) seq ") == 3
    assert "'value':" in echo.stdout and "'frame_id': 'demo_sensor'" in echo.stdout
    rates = [float(r) for r in re.findall(r"demo/source/image:\s+([\d.]+) Hz", hz.stdout)]
    assert rates and 20 < rates[-1] < 40, hz.stdout


def test_echo_without_a_running_flow_says_so() -> None:
    result = run_cli("echo", "nosuchflow/x/y", "--count", "1")
    assert result.returncode == 2
    assert "no running flow with namespace 'nosuchflow'" in result.stderr


def test_graph_and_check() -> None:
    graph = run_cli("graph", "flows/demo.yaml")
    assert graph.returncode == 0
    assert 'op_source -->|"signal → signal"| op_filter' in graph.stdout
    assert 'op_filter -->|"filtered → signal"| op_sink' in graph.stdout
    check = run_cli("check", "flows/demo.yaml")
    assert check.returncode == 0 and "3 operators" in check.stdout


def test_the_repo_compose_file_is_the_generated_one() -> None:
    flow = load_flow(REPO / "flows/demo.yaml")
    assert (REPO / "compose.yaml").read_text() == compose_yaml(flow, "flows/demo.yaml")


def test_compose_commands_run_a_flow_on_an_external_router(tmp_path: Path) -> None:
    """What the compose services do, as plain processes: a router, then every service by itself."""
    endpoint = free_loopback_endpoint()
    router = open_router(endpoint)
    flow = load_flow(REPO / "flows/demo.yaml", overrides=["source.duration_s=1"])
    rec = tmp_path / "compose.mcap"
    try:
        run_compose_services(compose_yaml(flow, "flows/demo.yaml"),
                             {"tcp/zenoh:7447": endpoint, "recordings/demo-7.mcap": str(rec)},
                             extra=["--set", "source.duration_s=1"], timeout_s=90)
    finally:
        router.close()
    counts = {k: len(v) for k, v in payloads_by_key(rec).items()}
    assert counts == {"demo/source/image": 31, "demo/source/signal": 250, "demo/filter/filtered": 250,
                      "demo/sink/summary": 1}


def test_a_stalled_subscriber_does_not_stall_the_flow(tmp_path: Path) -> None:
    """In wall time (a live view): a viewer that stops reading costs the flow nothing. In sim time
    the flow publishes with BLOCK, so such a viewer can hold it up to a minute (README)."""
    rec = tmp_path / "stalled.mcap"
    proc = start_long_demo(tmp_path, "--record", str(rec), "--clock", "wall")
    frozen = None
    try:
        wait_for_flow(proc)
        frozen = subprocess.Popen(sonoflow_cmd("echo", "demo/source/image"), cwd=REPO,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(2.0)
        frozen.send_signal(signal.SIGSTOP)  # a subscriber that stops reading
        time.sleep(4.0)
    finally:
        err = stop(proc)
        if frozen is not None:
            frozen.send_signal(signal.SIGKILL)
            frozen.wait()
    assert proc.returncode == 0, err
    recording = read_recording(rec)
    # A frozen subscriber could block the publisher (a stall) or fill a queue the others share (a
    # run of losses to the recorder for the rest of the freeze): either is a gap of seconds in the
    # recorded stream. Zero loss is not asserted: in wall time a loaded machine may drop a message
    # to the recorder by itself (1 run in 14 under with-load 2), and the recording counts it.
    stamps = [m.log_time_ns for m in recording.messages(keys=["demo/source/image"])]
    worst_gap_s = max(b - a for a, b in itertools.pairwise(stamps)) / 1e9
    missed = recording.metadata["sonoflow.missed"]
    assert worst_gap_s < 0.5, f"image stream paused {worst_gap_s:.2f} s while a subscriber was frozen ({missed=})"


def test_run_can_join_an_external_router(tmp_path: Path) -> None:
    endpoint = free_loopback_endpoint()
    router = open_router(endpoint)
    rec = tmp_path / "joined.mcap"
    try:
        result = run_cli("run", "flows/demo.yaml", "--set", "source.duration_s=1", "--connect", endpoint,
                         "--record", str(rec))
    finally:
        router.close()
    assert result.returncode == 0, result.stderr
    assert len(payloads_by_key(rec)["demo/filter/filtered"]) == 250


def test_play_publishes_a_recording_with_its_timing(tmp_path: Path) -> None:
    endpoint = free_loopback_endpoint()
    router = open_router(endpoint)
    got: list[tuple[str, int]] = []
    sub = router.declare_subscriber("demo/**", lambda s: got.append((str(s.key_expr), time.monotonic_ns())))
    try:
        t0 = time.monotonic()
        result = run_cli("play", "recordings/reference-demo.mcap", "--rate", "2", "--connect", endpoint)
        elapsed_s = time.monotonic() - t0
    finally:
        sub.undeclare()
        router.close()
    assert result.returncode == 0, result.stderr
    recorded = payloads_by_key(REPO / "recordings/reference-demo.mcap")
    data = [k for k, _ in got]
    for key, payloads in recorded.items():
        assert data.count(key) == len(payloads) + 1, key  # every message, then the end-of-stream marker
    span_s = (max(t for _, t in got) - min(t for _, t in got)) / 1e9
    assert 0.3 < span_s < elapsed_s  # ~1 s of recording at rate 2
