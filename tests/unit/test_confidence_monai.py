"""Our confidence maps against MONAI's ``UltrasoundConfidenceMapTransform``, an independent port.

The MATLAB reference (test_confidence.py) fixes one case: sinks on the whole last row, one set of
parameters, one image.  MONAI implements the same random walk separately (its own graph, labels and
solver) and has the sink modes the MATLAB code lacks, so it checks what the reference cannot: other
alpha / beta / gamma, the ``mid``, ``min`` and mask sinks, and real frames of a bone and a spine."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from operators.confidence import ConfidenceMap, ConfidenceParams
from operators.plus import read_sequence

monai_transforms = pytest.importorskip("monai.transforms", reason="MONAI (dev extra) not installed")

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
pytestmark = pytest.mark.skipif(not (DATA / "confidence_maps").exists(), reason="shared data not present")


def _monai(image: np.ndarray, params: ConfidenceParams, sink: str, mask: np.ndarray | None = None) -> np.ndarray:
    transform = monai_transforms.UltrasoundConfidenceMapTransform(
        alpha=params.alpha, beta=params.beta, gamma=params.gamma, sink_mode=sink)
    args = () if mask is None else (mask[None].astype(np.float32),)
    return np.asarray(transform(image[None].astype(np.float32), *args), np.float64).reshape(image.shape)


def _images() -> dict[str, np.ndarray]:
    neck = np.asarray(cv2.imread(str(DATA / "confidence_maps" / "neck_input.png"), cv2.IMREAD_GRAYSCALE))
    images = {"neck": cv2.resize(neck, (128, 140), interpolation=cv2.INTER_AREA)}
    for name in ("BoneUltrasound_L14.igs.mha", "SpineUltrasound-Lumbar-C5-Trimmed.mha"):
        frame = read_sequence(DATA / "real_us" / name).frames[0]
        images[name.split("_")[0].split("-")[0]] = cv2.resize(frame, (frame.shape[1] // 4, frame.shape[0] // 4),
                                                               interpolation=cv2.INTER_AREA)
    return images


IMAGES = _images() if (DATA / "real_us").exists() else {}


@pytest.mark.parametrize("name", sorted(IMAGES))
@pytest.mark.parametrize("sink", ["all", "mid", "min", "mask"])
@pytest.mark.parametrize("params", [ConfidenceParams(2.0, 90.0, 0.03), ConfidenceParams(1.0, 40.0, 0.2)],
                         ids=["matlab", "other"])
def test_our_map_is_monais(name: str, sink: str, params: ConfidenceParams) -> None:
    image = IMAGES[name]
    mask = None
    if sink == "mask":
        mask = np.zeros(image.shape, bool)
        mask[-image.shape[0] // 4:, image.shape[1] // 3: image.shape[1] // 2] = True
    ours = ConfidenceMap(replace(params, sink="all" if sink == "mask" else sink)).map64(image, mask)  # type: ignore[arg-type]
    theirs = _monai(image, params, sink, mask)
    assert ours.std() > 0.05, "a real map, not a constant"
    assert float(np.abs(ours - theirs).max()) < 1e-8, (name, sink, params)  # measured 8e-13..7e-11
