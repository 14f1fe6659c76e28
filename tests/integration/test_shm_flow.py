"""The demo flow (800x600 frames) with shared memory on, off, by default (off: it is a sim flow) and
with a pool too small for one frame: the same bytes on every key, and what the pool did in the
recording's metadata."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sonoflow.mcapio import read_recording
from sonoflow.shm import SHM_METADATA
from tests.conftest import DEMO_SHORT, REPO, payloads_by_key, run_cli

pytestmark = pytest.mark.slow
SHORT = DEMO_SHORT


def run_demo(tmp: Path, name: str, shm_block: str) -> tuple[Path, str]:
    flow = tmp / f"demo-{name}.yaml"
    flow.write_text((REPO / "flows" / "demo.yaml").read_text() + shm_block + "\n")
    out = tmp / f"{name}.mcap"
    done = run_cli("run", str(flow), *SHORT, "--record", str(out))
    assert done.returncode == 0, done.stderr
    return out, done.stderr


@pytest.fixture(scope="module")
def logged_runs(demo_recording: tuple[Path, str],
                tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, str]]:
    tmp = tmp_path_factory.mktemp("shm")
    return {
        "default": demo_recording,  # tests/conftest.py: flows/demo.yaml as it is, shared with test_demo_flow.py
        "shm": run_demo(tmp, "shm", "shm: {enabled: true}"),
        "copy": run_demo(tmp, "copy", "shm: {enabled: false}"),
        "tiny": run_demo(tmp, "tiny", "shm: {enabled: true, pool_bytes: 131072}"),  # smaller than one frame
    }


@pytest.fixture
def runs(logged_runs: dict[str, tuple[Path, str]]) -> dict[str, Path]:
    return {name: path for name, (path, _) in logged_runs.items()}


def source_counts(path: Path) -> dict[str, int]:
    meta = read_recording(path).metadata[SHM_METADATA]
    return dict(json.loads(meta["source"]))


def test_shared_memory_changes_no_byte_on_any_key(runs: dict[str, Path]) -> None:
    shm = payloads_by_key(runs["shm"])
    assert len(shm["demo/source/image"]) == 46
    for other in ("default", "copy", "tiny"):
        assert payloads_by_key(runs[other]) == shm, other


def test_the_recording_says_the_frames_went_through_the_pool(runs: dict[str, Path]) -> None:
    counts = source_counts(runs["shm"])
    assert counts["shared"] > 0 and counts["exhausted"] == 0 and counts["unavailable"] == 0
    settings = json.loads(read_recording(runs["shm"]).metadata[SHM_METADATA]["settings"])
    assert settings["enabled"] is True and settings["threshold_bytes"] == 65536


def test_a_flow_with_shm_off_sends_nothing_through_a_pool(runs: dict[str, Path]) -> None:
    assert source_counts(runs["copy"])["shared"] == 0


def test_a_sim_flow_copies_by_default(runs: dict[str, Path]) -> None:
    assert source_counts(runs["default"])["shared"] == 0
    settings = json.loads(read_recording(runs["default"]).metadata[SHM_METADATA]["settings"])
    assert settings["enabled"] is False and settings["threshold_bytes"] == 65536


def test_a_pool_too_small_for_a_frame_is_reported_exhausted_and_the_flow_still_completes(
        runs: dict[str, Path]) -> None:
    counts = source_counts(runs["tiny"])
    assert counts["shared"] == 0 and counts["exhausted"] > 0


def test_the_launcher_shows_the_exhaustion_in_its_status_lines(logged_runs: dict[str, tuple[Path, str]]) -> None:
    tiny = [line.split() for line in logged_runs["tiny"][1].splitlines()]
    assert any(words[:1] == ["source"] and "exhausted" in words for words in tiny)
    assert not any("exhausted" in line for line in logged_runs["shm"][1].splitlines())
