"""The launcher as a supervisor: deadlines, graceful stops, signals, and no orphans."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

from sonoflow.mcapio import read_recording
from tests.conftest import REPO, run_cli, sonoflow_cmd


def our_processes(marker: str) -> list[int]:
    """PIDs of live processes whose command line mentions ``marker`` (a flow path unique to a test)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            state = (entry / "stat").read_text().split()[2]
        except OSError:
            continue
        if marker in cmdline and "sonoflow." in cmdline and state != "Z":
            pids.append(int(entry.name))
    return pids


def wait_until(predicate: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return True
        time.sleep(0.05)
    return False


def private_flow(tmp_path: Path, name: str = "demo.yaml") -> Path:
    """A copy of the demo flow under a unique path, so its processes can be found in /proc."""
    path = tmp_path / name
    path.write_text((REPO / "flows/demo.yaml").read_text())
    return path


def test_a_start_deadline_fails_the_run_and_leaves_nothing_behind() -> None:
    t0 = time.monotonic()
    result = run_cli("run", "tests/flows/slow-start.yaml", "--no-record", "--grace", "1")
    assert result.returncode == 1
    assert "[slow] did not become ready within its start deadline of 3 s" in result.stderr
    assert time.monotonic() - t0 < 25
    assert our_processes("tests/flows/slow-start.yaml") == []


def test_duration_stops_sources_first_and_everyone_ends_well(tmp_path: Path) -> None:
    rec = tmp_path / "long.mcap"
    result = run_cli("run", "flows/demo.yaml", "--set", "source.duration_s=600", "--duration", "2",
                     "--record", str(rec))
    assert result.returncode == 0, result.stderr
    assert "stopping flow: duration reached" in result.stderr
    assert "[sink] INFO summary:" in result.stderr  # the sink drained and flushed
    recording = read_recording(rec)
    assert recording.complete
    signal_count = sum(1 for _ in recording.messages(keys=["demo/source/signal"]))
    filtered_count = sum(1 for _ in recording.messages(keys=["demo/filter/filtered"]))
    assert signal_count > 100 and filtered_count == signal_count


def test_ctrl_c_stops_gracefully_and_keeps_the_recording(tmp_path: Path) -> None:
    flow = private_flow(tmp_path)
    rec = tmp_path / "interrupted.mcap"
    proc = subprocess.Popen(
        sonoflow_cmd("run", str(flow), "--set", "source.duration_s=600", "--record", str(rec)),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    assert wait_until(lambda: rec.exists() and rec.stat().st_size > 2_000_000, 60), "no data recorded"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "stopping flow: interrupted" in err
    assert read_recording(rec).complete
    assert "[sink] INFO summary:" in err
    assert wait_until(lambda: our_processes(str(flow)) == [], 5)


def test_ctrl_c_while_starting_ends_everyone_quickly_and_cleanly(tmp_path: Path) -> None:
    flow = private_flow(tmp_path)
    proc = subprocess.Popen(
        sonoflow_cmd("run", str(flow), "--no-record"),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    assert wait_until(lambda: len(our_processes(str(flow))) >= 4, 60)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "stopping flow: interrupted" in err
    assert wait_until(lambda: our_processes(str(flow)) == [], 5)


def test_a_killed_launcher_leaves_no_orphans(tmp_path: Path) -> None:
    flow = private_flow(tmp_path)
    proc = subprocess.Popen(
        sonoflow_cmd("run", str(flow), "--set", "source.duration_s=600", "--no-record"),
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    assert wait_until(lambda: len(our_processes(str(flow))) >= 4, 60)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert wait_until(lambda: our_processes(str(flow)) == [], 10), our_processes(str(flow))


def test_a_killed_recorder_leaves_a_readable_file_that_recover_completes(tmp_path: Path) -> None:
    flow = private_flow(tmp_path)
    rec = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        sonoflow_cmd("run", str(flow), "--set", "source.duration_s=600", "--record", str(rec), "--grace", "1"),
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )

    def recorder_pid() -> int | None:
        for pid in our_processes(str(flow)):
            if b"sonoflow.recorder" in Path(f"/proc/{pid}/cmdline").read_bytes():
                return pid
        return None

    assert wait_until(lambda: recorder_pid() is not None and rec.exists() and rec.stat().st_size > 5_000_000, 60)
    os.kill(recorder_pid() or 0, signal.SIGKILL)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1  # the recorder did not end well, so neither did the run
    assert "[_recorder] failed (exit code -9)" in err
    info = run_cli("info", str(rec))
    assert info.returncode == 0 and "truncated" in info.stdout
    fixed = tmp_path / "fixed.mcap"
    recovered = run_cli("recover", str(rec), "--out", str(fixed))
    assert recovered.returncode == 0 and read_recording(fixed).complete
    kept = [m.sequence for m in read_recording(fixed).messages(keys=["demo/source/signal"])]
    assert kept and kept == list(range(1, len(kept) + 1))  # a clean prefix, no holes


def test_policy_always_restarts_an_operator_that_ended_well(tmp_path: Path) -> None:
    rec = tmp_path / "always.mcap"
    result = run_cli("run", "tests/flows/restart-always.yaml", "--record", str(rec))
    assert result.returncode == 0, result.stderr
    assert "[source] restarting (restart 1 of 1)" in result.stderr
    images = list(read_recording(rec).messages(keys=["always/source/image"]))
    assert [m.sequence for m in images] == list(range(1, 17)) * 2  # two instances, each from sequence 1
    assert read_recording(rec).metadata["sonoflow.missed"]["always/source/image"] == "0"


def test_in_sim_time_nobody_waits_for_an_operator_that_ended_without_its_goodbye(tmp_path: Path) -> None:
    """An operator that exits cleanly mid-stream before its last acknowledgements, its "gone" and
    its end markers go out (what Zenoh's close can do under load) must leave neither its producer
    nor its consumer waiting for it: the launcher says them again (before, both waited forever; a
    loaded test hung that way)."""
    flow = tmp_path / "vanish.yaml"
    flow.write_text("""flow: vanish
namespace: vanish
seed: 1
clock: sim
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {duration_s: 3.0, width: 32, height: 24}
    inputs: {frame_tick: timer/hz/30, sample_tick: timer/ms/10}
  - id: faulty
    use: tests.operators.faults:FaultyPassThrough
    config: {fail_in: vanish, after_messages: 5}
    inputs: {signal: {source: source/signal, queue_size: 8}}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    config: {cutoff_hz: 5.0, sample_rate_hz: 100}
    inputs: {signal: faulty/signal}
""")
    rec = tmp_path / "vanish.mcap"
    result = run_cli("run", str(flow), "--rate", "max", "--record", str(rec), timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    recording = read_recording(rec)
    samples = list(recording.messages(keys=["vanish/source/signal"]))
    assert [m.sequence for m in samples] == list(range(1, 301))  # the source ran to its end
    assert recording.metadata["sonoflow.missed"]["vanish/source/signal"] == "0"
    # What it passed on before it vanished (its last outputs may have died with it), and the filter
    # ended (the run did) on what reached it.
    passed = [m.payload for m in recording.messages(keys=["vanish/faulty/signal"])]
    assert passed == [m.payload for m in samples[:len(passed)]] and len(passed) <= 5
    assert len(list(recording.messages(keys=["vanish/filter/filtered"]))) <= len(passed)
