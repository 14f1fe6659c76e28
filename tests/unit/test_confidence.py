"""Confidence maps: the official MATLAB result, real shadows under bone, bad input, the operator."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import ndimage

from operators.confidence import ConfidenceInputError, ConfidenceMap, ConfidenceMapOperator, ConfidenceParams
from operators.confidence.core import confidence_map
from operators.plus import read_sequence
from sonoflow.harness import run_operator
from sonoflow.messages import array_from_image, image_from_array

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
REF = DATA / "confidence_maps"
REAL = DATA / "real_us"
pytestmark = pytest.mark.skipif(not REF.exists(), reason="shared data not present")


@pytest.fixture(scope="module")
def neck() -> tuple[np.ndarray, np.ndarray]:
    image = cv2.imread(str(REF / "neck_input.png"), cv2.IMREAD_GRAYSCALE)
    return image, np.load(REF / "neck_result.npy")


def test_reproduces_the_official_matlab_result(neck: tuple[np.ndarray, np.ndarray]) -> None:
    image, expected = neck
    got = confidence_map(image, alpha=2.0, beta=90.0, gamma=0.03, sink="all")
    assert got.shape == expected.shape and got.dtype == np.float32
    assert float(np.abs(got - expected).max()) < 1e-3
    assert np.isfinite(got).all() and got.min() >= 0 and got.max() <= 1


def test_cholmod_and_superlu_agree_and_sinks_change_the_map(neck: tuple[np.ndarray, np.ndarray]) -> None:
    small = cv2.resize(neck[0], (96, 100), interpolation=cv2.INTER_AREA)
    params = ConfidenceParams(2.0, 90.0, 0.03)
    exact = ConfidenceMap(params, "splu")(small)
    assert float(np.abs(ConfidenceMap(params)(small) - exact).max()) < 1e-6
    mid = confidence_map(small, 2.0, 90.0, 0.03, sink="mid")
    assert mid[-1, 48] == 0 and mid[-1, 0] > 0  # only the middle of the last row is a sink
    mask = np.zeros(small.shape, bool)
    mask[60:, 40:50] = True
    masked = confidence_map(small, 2.0, 90.0, 0.03, sink_mask=mask)
    assert (masked[mask] == 0).all() and masked[-1, 0] > 0
    lowest = confidence_map(small, 2.0, 90.0, 0.03, sink="min")
    middle = small[-1, 9:-9]  # a tenth of the 96 columns left out at each edge
    assert (lowest[-1] == 0).sum() == (middle == middle.min()).sum() and (lowest[-1, :9] > 0).all()


def test_stream_reuses_the_analysis_and_follows_the_shape() -> None:
    rng = np.random.default_rng(1)
    cm = ConfidenceMap()
    a = cm(rng.integers(0, 255, (40, 30)).astype(np.uint8))
    b = cm(rng.integers(0, 255, (40, 30)).astype(np.uint8))
    c = cm(rng.integers(0, 255, (25, 35)).astype(np.uint8))
    assert a.shape == b.shape == (40, 30) and c.shape == (25, 35) and not np.array_equal(a, b)


@pytest.mark.parametrize("image", [np.zeros((50, 40), np.uint8), np.full((50, 40), 7.0), np.zeros((0, 0))])
def test_empty_or_constant_image_says_so(image: np.ndarray) -> None:
    with pytest.raises(ConfidenceInputError, match=r"constant|at least"):
        confidence_map(image)


def test_nan_pixels_are_refused() -> None:
    image = np.ones((20, 20))
    image[3, 3] = np.nan
    with pytest.raises(ConfidenceInputError, match="NaN"):
        confidence_map(image)


def _imaged_crop(frames: np.ndarray) -> tuple[slice, slice]:
    lit = ndimage.binary_opening(frames.max(axis=0) > 8, structure=np.ones((9, 9), bool))
    rows, cols = np.flatnonzero(lit.any(axis=1)), np.flatnonzero(lit.any(axis=0))
    return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)


@pytest.mark.parametrize("name", ["BoneUltrasound_L14.igs.mha", "SpinePhantomFreehand.igs.mha"])
def test_confidence_falls_into_real_bone_shadows(name: str) -> None:
    """Below the brightest bone echo confidence is far lower than at the same depth beside it."""
    frames = read_sequence(REAL / name).frames
    image = frames[10][_imaged_crop(frames)]
    image = cv2.resize(image, (image.shape[1] // 3, image.shape[0] // 3), interpolation=cv2.INTER_AREA)
    conf = confidence_map(image, alpha=2.0, beta=90.0, gamma=0.05)
    rows, cols = image.shape
    smooth = ndimage.uniform_filter(image.astype(float), (3, 9))
    smooth[: rows // 5] = 0  # the echo of bone, not of the skin line
    r, c = np.unravel_index(int(np.argmax(smooth)), smooth.shape)
    below = slice(r + 8, min(rows, r + 30))
    under = conf[below, max(0, c - 4): c + 5].mean()
    side = np.r_[0: max(0, c - cols // 3), min(cols, c + cols // 3): cols]
    beside = conf[below][:, side].max(axis=1).mean()  # the best-lit column at each depth beside it
    assert under < 0.7 * beside, (name, under, beside)  # measured 0.02 (in vivo), 0.58 (phantom)
    assert under < conf[max(0, r - 20): r - 5, max(0, c - 4): c + 5].mean()


def test_operator_streams_32fc1_maps_and_skips_blank_frames(neck: tuple[np.ndarray, np.ndarray]) -> None:
    small = cv2.resize(neck[0], (64, 60), interpolation=cv2.INTER_AREA)
    frames = [image_from_array(small, stamp_ns=10, frame_id="probe"),
              image_from_array(np.zeros_like(small), stamp_ns=20, frame_id="probe"),
              image_from_array(small, stamp_ns=30, frame_id="probe")]
    out = run_operator(ConfidenceMapOperator, {"image": frames}, config={"gamma": 0.03})
    maps = [msg for port, msg in out if port == "confidence"]
    assert [m.header.stamp.nanosec for m in maps] == [10, 30]
    assert maps[0].encoding == "32FC1" and maps[0].header.frame_id == "probe"
    np.testing.assert_allclose(array_from_image(maps[0]), confidence_map(small, 2.0, 90.0, 0.03), atol=1e-7)


def test_cli_writes_npy_and_png(tmp_path: Path) -> None:
    import argparse

    from operators.cli import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(REF / "neck_input.png"), cv2.IMREAD_GRAYSCALE), (60, 64)))
    for out in ("map.npy", "map.png"):
        args = parser.parse_args(["confidence", str(small), "--gamma", "0.03", "--sink", "mid",
                                  "--out", str(tmp_path / out)])
        assert args.func(args) == 0
    conf = np.load(tmp_path / "map.npy")
    assert conf.shape == (64, 60) and conf[-1, 30] == 0 and conf[0, 0] == 1
    assert cv2.imread(str(tmp_path / "map.png"), cv2.IMREAD_GRAYSCALE).shape == (64, 60)
    cv2.imwrite(str(tmp_path / "blank.png"), np.zeros((20, 20), np.uint8))
    args = parser.parse_args(["confidence", str(tmp_path / "blank.png"), "--out", str(tmp_path / "b.npy")])
    assert args.func(args) == 1 and not (tmp_path / "b.npy").exists()
