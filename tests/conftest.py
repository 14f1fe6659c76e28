"""Shared helpers: run the real CLI in a real subprocess, read real recordings."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections import defaultdict
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest

from sonoflow.mcapio import read_recording

REPO = Path(__file__).resolve().parents[1]
# albumentations (under usaugment, an outside baseline of the augmentation experiment) would ask PyPI
# for a newer release at import: no network from tests.
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")


def sonoflow_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "sonoflow.cli", *args]


def demo_flow_text_without_record() -> str:
    """flows/demo.yaml less its ``record`` section: a flow recorded with ``--record`` alone."""
    return (REPO / "flows/demo.yaml").read_text().split("\nrecord:")[0]


def run_cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Run ``sonoflow ARGS`` from the repo root and capture its output."""
    return subprocess.run(
        sonoflow_cmd(*args), cwd=REPO, capture_output=True, text=True, timeout=timeout,
        env={**os.environ, "PYTHONUNBUFFERED": "1"}, check=False,
    )


def payloads_by_key(path: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = defaultdict(list)
    for m in read_recording(path).messages():
        out[m.key].append(m.payload)
    return dict(out)


def run_compose_services(compose_text: str, replace: dict[str, str], *, extra: Sequence[str] = (),
                         timeout_s: float = 120.0) -> None:
    """What the services of a compose file do, as plain processes: each ``python`` service's command
    with ``replace`` applied to its arguments (the router's endpoint, the recording's path) and
    ``extra`` appended; waits for the operators, then stops the recorder. The operators of a sim
    flow exit only once the recorder has taken all they published, so the stop loses nothing."""
    procs: list[subprocess.Popen[str]] = []
    try:
        for line in compose_text.splitlines():
            if not line.strip().startswith('command: ["python"'):
                continue
            argv = json.loads(line.split("command: ", 1)[1])
            for old, new in replace.items():
                argv = [a.replace(old, new) for a in argv]
            procs.append(subprocess.Popen([sonoflow_cmd()[0], *argv[1:], *extra], cwd=REPO,
                                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
        recorder, *operators = procs  # compose lists the recorder first
        for p in operators:
            out, _ = p.communicate(timeout=timeout_s)
            assert p.returncode == 0, out
        recorder.send_signal(signal.SIGTERM)
        out, _ = recorder.communicate(timeout=30)
        assert recorder.returncode == 0, out
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()


@pytest.fixture
def torch_one_thread() -> Iterator[None]:
    """One torch thread for the test, as a test on a shared 2-core machine should use; the
    count is put back afterwards. Modules opt in with ``pytest.mark.usefixtures("torch_one_thread")``."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def repo() -> Path:
    return REPO


#: The rig sweep that tests only read (tests/integration/test_rig_flow.py, test_ros2_interop.py).
RIG_SWEEP_SHORT = ("--set", "planner.length_mm=30", "--set", "planner.speed_mm_s=40")


@pytest.fixture(scope="session")
def rig_sweep_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """flows/rig_sweep.yaml with :data:`RIG_SWEEP_SHORT`, recorded once per session: one rig flow
    fewer (start-up, physics and emulator) for each module that reads it."""
    rec = tmp_path_factory.mktemp("rig-sweep") / "sweep.mcap"
    result = run_cli("run", "flows/rig_sweep.yaml", *RIG_SWEEP_SHORT, "--record", str(rec), timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    return rec


#: The demo flow that tests only read (tests/integration/test_demo_flow.py, test_shm_flow.py).
DEMO_SHORT = ("--set", "source.duration_s=1.5")


@pytest.fixture(scope="session")
def demo_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """flows/demo.yaml with :data:`DEMO_SHORT` (shared memory on, its default), recorded once per
    session with its launcher log: the same run was started by both modules that read it."""
    rec = tmp_path_factory.mktemp("demo") / "demo.mcap"
    result = run_cli("run", "flows/demo.yaml", *DEMO_SHORT, "--record", str(rec))
    assert result.returncode == 0, result.stderr
    return rec, result.stderr


_STARTS_PROCESSES = ("run_cli(", "sonoflow_cmd(", "subprocess.Popen(", "RobotSim(")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests in a module that starts flows, processes or the physics take seconds each: they are
    ``slow``, so ``pytest -m "not slow"`` is the quick loop (``make test`` and CI run everything)."""
    heavy: dict[Path, bool] = {}
    for item in items:
        path = Path(str(item.fspath))
        if path not in heavy:
            text = path.read_text(encoding="utf-8")
            heavy[path] = path.name != "conftest.py" and any(s in text for s in _STARTS_PROCESSES)
        if heavy[path]:
            item.add_marker(pytest.mark.slow)
