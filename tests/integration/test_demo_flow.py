"""The demo flow end to end: real processes, real Zenoh on loopback, real MCAP files."""

from __future__ import annotations

from pathlib import Path

import pytest

from sonoflow.mcapio import read_recording, summarize
from tests.conftest import DEMO_SHORT, payloads_by_key, run_cli

SHORT = DEMO_SHORT


@pytest.fixture(scope="module")
def two_runs(demo_recording: tuple[Path, str], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    a, log = demo_recording  # tests/conftest.py: the first run, shared with test_shm_flow.py
    b = tmp_path_factory.mktemp("demo") / "b.mcap"
    second = run_cli("run", "flows/demo.yaml", *SHORT, "--record", str(b))
    assert second.returncode == 0, second.stderr
    return a, b, log


def test_run_ends_by_itself_and_reports_each_operator(two_runs: tuple[Path, Path, str]) -> None:
    _, _, log = two_runs
    assert "[sink] INFO summary: 46 frames" in log  # ticks k/30 s < 1.5 s: k = 0..45
    for op in ("source", "filter", "sink", "_recorder"):
        assert any(line.split()[:2] == [op, "done"] for line in log.splitlines()), op


def test_same_seed_gives_identical_payloads_on_every_key(two_runs: tuple[Path, Path, str]) -> None:
    a, b, _ = two_runs
    first, second = payloads_by_key(a), payloads_by_key(b)
    assert sorted(first) == ["demo/filter/filtered", "demo/sink/summary", "demo/source/image", "demo/source/signal"]
    assert {k: len(v) for k, v in first.items()} == {
        "demo/filter/filtered": 375, "demo/sink/summary": 1, "demo/source/image": 46, "demo/source/signal": 375,
    }
    for key in first:
        assert first[key] == second[key], key


def test_another_seed_gives_other_payloads(two_runs: tuple[Path, Path, str], tmp_path: Path) -> None:
    a, _, _ = two_runs
    other = tmp_path / "seed8.mcap"
    assert run_cli("run", "flows/demo.yaml", *SHORT, "--seed", "8", "--record", str(other)).returncode == 0
    first, third = payloads_by_key(a), payloads_by_key(other)
    assert first["demo/source/signal"] != third["demo/source/signal"]
    assert first["demo/source/image"] != third["demo/source/image"]


def test_recording_has_metadata_sequences_and_no_gaps(two_runs: tuple[Path, Path, str]) -> None:
    a, _, _ = two_runs
    rec = read_recording(a)
    assert rec.complete
    flow_meta = rec.metadata["sonoflow.flow"]
    assert flow_meta["seed"] == "7" and "ButterworthFilter" in flow_meta["yaml"]
    assert "git_revision" in rec.metadata["sonoflow.build"]
    assert "eclipse-zenoh" in rec.metadata["sonoflow.versions"]
    assert all(v == "0" for v in rec.metadata["sonoflow.missed"].values())
    seqs = [m.sequence for m in rec.messages(keys=["demo/source/signal"])]
    assert seqs == list(range(1, 376))
    stamps = [m.publish_time_ns for m in rec.messages(keys=["demo/source/signal"])]
    assert stamps == [i * 4_000_000 for i in range(375)]  # publish_time is the header stamp
    info = summarize(a)
    assert {k.key: k.count for k in info.keys}["demo/source/image"] == 46


def test_replay_through_the_filter_reproduces_the_recording(two_runs: tuple[Path, Path, str], tmp_path: Path) -> None:
    a, _, _ = two_runs
    out = tmp_path / "replayed.mcap"
    result = run_cli("replay", str(a), "--flow", "flows/demo.yaml", "--through", "filter,sink",
                     "--out", str(out), "--compare")
    assert result.returncode == 0, result.stdout + result.stderr
    assert "demo/filter/filtered" in result.stdout and "identical" in result.stdout
    assert payloads_by_key(out)["demo/filter/filtered"] == payloads_by_key(a)["demo/filter/filtered"]


def test_replay_with_another_config_reports_the_difference(two_runs: tuple[Path, Path, str]) -> None:
    a, _, _ = two_runs
    result = run_cli("replay", str(a), "--flow", "flows/demo.yaml", "--through", "filter",
                     "--set", "filter.cutoff_hz=3", "--compare")
    assert result.returncode == 1
    assert "DIFFERENT from message 0" in result.stdout


def test_the_reference_recording_replays_identically() -> None:
    result = run_cli("replay", "recordings/reference-demo.mcap", "--flow", "flows/demo.yaml",
                     "--through", "filter,sink", "--compare")
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.count("identical") == 2
