"""The optional MKL PARDISO backend of the confidence map: the official MATLAB map, CHOLMOD's map to
1e-6, byte-identical maps run after run (a fresh analysis, a fresh process) and at 1 and 2 threads,
and a clear error naming the install command where pypardiso is absent."""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from operators.confidence import ConfidenceMap, ConfidenceMapOperator, ConfidenceParams
from operators.confidence import pardiso as pardiso_mod
from operators.confidence.core import confidence_map
from sonoflow.harness import run_operator
from sonoflow.messages import array_from_image, image_from_array

REPO = Path(__file__).resolve().parents[2]
REF = Path(__file__).resolve().parents[3] / "shared" / "data" / "confidence_maps"
HAVE_PARDISO = importlib.util.find_spec("pypardiso") is not None
needs_pardiso = pytest.mark.skipif(not HAVE_PARDISO, reason="pypardiso (MKL PARDISO) not installed: "
                                   "pip install -e '.[pardiso]'")
needs_data = pytest.mark.skipif(not REF.exists(), reason="shared data not present")


@pytest.fixture(scope="module")
def neck() -> tuple[np.ndarray, np.ndarray]:
    if not REF.exists():
        pytest.skip("shared data not present")
    image = cv2.imread(str(REF / "neck_input.png"), cv2.IMREAD_GRAYSCALE)
    assert image is not None
    return np.asarray(image), np.load(REF / "neck_result.npy")


def _small(neck: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    return cv2.resize(neck[0], (90, 120), interpolation=cv2.INTER_AREA)


@needs_pardiso
@pytest.mark.slow  # the full 597 x 568 image
def test_pardiso_reproduces_the_official_matlab_result(neck: tuple[np.ndarray, np.ndarray]) -> None:
    image, expected = neck
    got = confidence_map(image, alpha=2.0, beta=90.0, gamma=0.03, sink="all", method="pardiso", threads=2)
    assert got.shape == expected.shape and got.dtype == np.float32
    assert float(np.abs(got - expected).max()) < 1e-3


@needs_pardiso
@pytest.mark.parametrize("sink", ["all", "mid", "min", "mask"])
@pytest.mark.parametrize("ordering", ["nd", "amd"])
def test_pardiso_gives_the_cholmod_map(neck: tuple[np.ndarray, np.ndarray], sink: str, ordering: str) -> None:
    image = _small(neck)
    params = ConfidenceParams(2.0, 90.0, 0.03, "all" if sink == "mask" else sink)  # type: ignore[arg-type]
    mask = None
    if sink == "mask":
        mask = np.zeros(image.shape, bool)
        mask[70:, 30:55] = True
    ours = ConfidenceMap(params, "pardiso", ordering).map64(image, mask)  # type: ignore[arg-type]
    ref = ConfidenceMap(params, "cholmod").map64(image, mask)
    assert float(np.abs(ours - ref).max()) < 1e-6
    assert ours.std() > 0.05  # a real map, not a constant


def _digest(conf: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(conf).tobytes()).hexdigest()


@needs_pardiso
def test_same_bytes_run_after_run_and_at_one_or_two_threads(neck: tuple[np.ndarray, np.ndarray]) -> None:
    image = _small(neck)
    other = np.flipud(image).copy()
    params = ConfidenceParams(2.0, 90.0, 0.03)
    one, two = ConfidenceMap(params, "pardiso", threads=1), ConfidenceMap(params, "pardiso", threads=2)
    stream = [one(image), one(other), one(image)]  # the factor of another frame in between
    assert _digest(stream[0]) == _digest(stream[2]) != _digest(stream[1])
    assert _digest(two(image)) == _digest(stream[0])
    assert _digest(two(other)) == _digest(stream[1])
    assert _digest(ConfidenceMap(params, "pardiso", threads=2)(image)) == _digest(stream[0])  # a fresh analysis


SCRIPT = """
import sys, hashlib, cv2, numpy as np
from operators.confidence.core import confidence_map
image = cv2.resize(cv2.imread(sys.argv[1], cv2.IMREAD_GRAYSCALE), (90, 120), interpolation=cv2.INTER_AREA)
conf = confidence_map(image, 2.0, 90.0, 0.03, method="pardiso", threads=int(sys.argv[2]))
print(hashlib.sha256(conf.tobytes()).hexdigest())
"""


@needs_pardiso
@needs_data
@pytest.mark.slow
def test_same_bytes_in_fresh_processes(neck: tuple[np.ndarray, np.ndarray]) -> None:
    """Other processes (other addresses, MKL loaded anew) at 1 and 2 threads give this process's bytes."""
    here = _digest(confidence_map(_small(neck), 2.0, 90.0, 0.03, method="pardiso"))
    for threads in ("1", "2"):
        out = subprocess.run([sys.executable, "-c", SCRIPT, str(REF / "neck_input.png"), threads], cwd=REPO,
                             capture_output=True, text=True, timeout=120, check=True)
        assert out.stdout.strip() == here, out.stderr


@needs_pardiso
def test_operator_and_cli_take_the_solver(neck: tuple[np.ndarray, np.ndarray], tmp_path: Path) -> None:
    small = cv2.resize(neck[0], (64, 60), interpolation=cv2.INTER_AREA)
    frames = [image_from_array(small, stamp_ns=10, frame_id="probe")]
    out = run_operator(ConfidenceMapOperator, {"image": frames},
                       config={"gamma": 0.03, "solver": "pardiso", "threads": 2})
    (_port, msg), = out
    np.testing.assert_allclose(array_from_image(msg), confidence_map(small, 2.0, 90.0, 0.03), atol=1e-6)

    from operators.cli import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    cv2.imwrite(str(tmp_path / "small.png"), small)
    args = parser.parse_args(["confidence", str(tmp_path / "small.png"), "--gamma", "0.03", "--solver", "pardiso",
                              "--threads", "2", "--out", str(tmp_path / "map.npy")])
    assert args.func(args) == 0
    np.testing.assert_allclose(np.load(tmp_path / "map.npy"), confidence_map(small, 2.0, 90.0, 0.03), atol=1e-6)


def test_missing_pypardiso_names_the_install_command(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "pypardiso", None)  # import fails as if not installed
    monkeypatch.setattr(pardiso_mod, "_MKL", None)
    with pytest.raises(pardiso_mod.SolverUnavailable, match=r"pip install -e '\.\[pardiso\]'"):
        ConfidenceMap(method="pardiso")
    with pytest.raises(pardiso_mod.SolverUnavailable, match="pypardiso"):
        run_operator(ConfidenceMapOperator, {"image": []}, config={"solver": "pardiso"})
    from operators.cli import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    cv2.imwrite(str(tmp_path / "x.png"), (np.arange(400).reshape(20, 20) % 251).astype(np.uint8))
    args = parser.parse_args(["confidence", str(tmp_path / "x.png"), "--solver", "pardiso",
                              "--out", str(tmp_path / "x.npy")])
    assert args.func(args) == 1 and not (tmp_path / "x.npy").exists()


def test_bad_solver_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="solver must be one of"):
        ConfidenceMap(method="umfpack")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="threads must be >= 1"):
        ConfidenceMap(threads=0)
    with pytest.raises(Exception, match="solver"):
        run_operator(ConfidenceMapOperator, {"image": []}, config={"solver": "umfpack"})
