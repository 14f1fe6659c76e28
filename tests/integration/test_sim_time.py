"""Sim time: a simulated flow records the same bytes whatever else the machine is doing; wall time
lets a bridge and timers share one clock, and the robot holds when its planner freezes."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from sonoflow.launcher import runtime_file
from sonoflow.mcapio import read_recording
from sonoflow.messages import decode
from sonoflow.transport import open_client
from tests.conftest import REPO, payloads_by_key, run_cli, sonoflow_cmd

SHORT_SWEEP = ["--set", "planner.length_mm=12", "--set", "planner.hold_s=0.2"]


@contextlib.contextmanager
def busy_cores(n: int) -> Iterator[None]:
    """``n`` processes spinning a core each: the 'other work on the machine' of the issue."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def _sweep(tmp_path: Path, name: str, *extra: str, flow: str = "flows/rig_sweep.yaml") -> dict[str, list[bytes]]:
    rec = tmp_path / f"{name}.mcap"
    result = run_cli("run", flow, "--seed", "29", *SHORT_SWEEP, "--record", str(rec), *extra, timeout=400)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "lost messages" not in result.stderr
    return payloads_by_key(rec)


@pytest.mark.slow
def test_a_rig_sweep_records_the_same_bytes_idle_loaded_slowed_and_at_any_rate(tmp_path: Path) -> None:
    idle = _sweep(tmp_path, "idle", "--rate", "max")
    assert len(idle["rig/us/image"]) > 10 and len(idle["rig/robot/probe_pose"]) > 50
    with busy_cores(2):
        loaded_max = _sweep(tmp_path, "loaded-max", "--rate", "max")
        loaded_1 = _sweep(tmp_path, "loaded-1", "--rate", "1")
    slowed = _sweep(tmp_path, "slowed", "--rate", "max", flow="tests/flows/rig-sweep-slow.yaml")
    for name, run in [("loaded, --rate max", loaded_max), ("loaded, --rate 1", loaded_1), ("slowed", slowed)]:
        assert sorted(run) == sorted(idle), name
        differing = [k for k in idle if run[k] != idle[k]]
        assert not differing, f"{name}: keys differ from the idle run: {differing}"


def test_replay_takes_flow_seed_and_overrides_from_the_recording(tmp_path: Path) -> None:
    rec = tmp_path / "demo.mcap"
    run = run_cli("run", "flows/demo.yaml", "--seed", "5", "--set", "source.duration_s=1.5", "--rate", "max",
                  "--record", str(rec))
    assert run.returncode == 0, run.stderr[-3000:]
    meta = read_recording(rec).metadata["sonoflow.flow"]
    assert (meta["seed"], json.loads(meta["overrides"]), meta["clock"]) == ("5", ["source.duration_s=1.5"], "sim")
    again = run_cli("replay", str(rec), "--through", "source,filter,sink", "--compare")
    assert again.returncode == 0, again.stdout + again.stderr
    assert again.stdout.count("identical") == 4, again.stdout  # image, signal, filtered, summary
    other = run_cli("replay", str(rec), "--through", "source", "--seed", "6", "--compare")
    assert other.returncode == 1 and "DIFFERENT from message 0" in other.stdout


def _launcher_child(launcher_pid: int, operator: str) -> int:
    """The pid of the node process of ``operator`` started by ``launcher_pid``."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").split()  # a forked child's title too
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == launcher_pid and b"sonoflow.node" in cmd and operator.encode() in cmd:
            return int(entry.name)
    raise AssertionError(f"no node process of {operator!r} under {launcher_pid}")


@pytest.mark.slow
def test_in_wall_time_a_frozen_planner_makes_the_robot_hold_within_100_ms(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        sonoflow_cmd("run", "flows/rig_sweep.yaml", "--clock", "wall", "--no-record", "--seed", "3"),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    statuses: list[tuple[int, str, int]] = []  # (header stamp, mode, receive time)
    poses = threading.Event()
    session = None
    try:
        marker = runtime_file("rig")
        deadline = time.monotonic() + 120
        while not (marker.exists() and json.loads(marker.read_text())["pid"] == proc.pid):
            assert time.monotonic() < deadline and proc.poll() is None, "the flow did not start"
            time.sleep(0.05)
        session = open_client(json.loads(marker.read_text())["endpoint"])

        def on_status(sample: object) -> None:
            msg = decode(sample.payload.to_bytes(), "sonoflow_msgs/msg/RigStatus")  # type: ignore[attr-defined]
            statuses.append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, msg.mode, time.time_ns()))

        session.declare_subscriber("rig/robot/status", on_status)
        session.declare_subscriber("rig/robot/probe_pose", lambda _s: poses.set())
        assert poses.wait(120), "the robot never published"
        time.sleep(1.5)  # in contact and scanning
        planner = _launcher_child(proc.pid, "planner")
        frozen_ns = time.time_ns()
        os.kill(planner, signal.SIGSTOP)
        try:  # the robot may lag the wall clock on a slow machine: its own stamps say when it held
            deadline = time.monotonic() + 60
            while not any(mode == "hold" and stamp >= frozen_ns for stamp, mode, _ in statuses):
                assert time.monotonic() < deadline, f"no hold within 60 s: {statuses}"
                time.sleep(0.01)
        finally:
            os.kill(planner, signal.SIGCONT)
    finally:
        if session is not None:
            session.close()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    hold_ns, seen_ns = next((stamp, seen) for stamp, mode, seen in statuses if mode == "hold" and stamp >= frozen_ns)
    print(f"robot hold {(hold_ns - frozen_ns) / 1e6:.1f} ms after SIGSTOP of the planner (robot's clock); "
          f"seen here {(seen_ns - frozen_ns) / 1e6:.1f} ms after it")
    assert hold_ns - frozen_ns <= 100_000_000, err[-2000:]
