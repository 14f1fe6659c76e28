"""The bone probability map's physics on hand-made frames: a bright reflector with a shadow below
scores, a bright layer that sound passes through does not, and bad input is named."""

from __future__ import annotations

import numpy as np
import pytest

from operators.facets.bone import BoneMapError, BoneMapParams, bone_probability, depth_gradient, mask_scores

SPACING_M = 0.070 / 64


def _speckle(shape: tuple[int, int], seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(40, 80, shape)


def test_reflector_with_shadow_beats_a_layer_sound_passes() -> None:
    img = _speckle((64, 64))
    img[30, :32] = 250  # bone: bright, black below
    img[31:, :32] = 2
    img[30, 32:] = 250  # a fascia: as bright, speckle continues below
    p = bone_probability(img, SPACING_M)
    bone, fascia = p[30, 4:28].mean(), p[30, 36:60].mean()
    # the random walk's confidence drops behind any strong edge, so only the darkness term D separates
    # them: speckle below at a quarter of the echo leaves the fascia at about 0.75 of the bone
    assert bone > 1.2 * fascia
    # the maximum of every bone column is on the reflector
    assert (np.argmax(p[:, 4:28], axis=0) == 30).all()


def test_shadowed_and_dark_pixels_score_low() -> None:
    img = _speckle((64, 64), 1)
    img[20, :] = 250
    img[21:, :] = 5
    img[45, 10:50] = 250  # bright but inside the shadow (no sound reaches it)
    p = bone_probability(img, SPACING_M)
    assert p[45, 10:50].mean() < 0.2 * p[20, 10:50].mean()
    assert p[10, :].mean() < 0.2 * p[20, :].mean()  # speckle above the bone
    assert p.min() >= 0.0 and p.max() <= 1.0


def test_shadow_offset_is_in_metres() -> None:
    img = _speckle((128, 32), 2)
    img[60, :] = 250
    img[61:, :] = 2
    coarse = bone_probability(img[::2], 2 * SPACING_M, BoneMapParams(shadow_offset_m=0.003))
    fine = bone_probability(img, SPACING_M, BoneMapParams(shadow_offset_m=0.003))
    assert int(np.argmax(coarse.mean(axis=1))) == 30 and int(np.argmax(fine.mean(axis=1))) == 60


@pytest.mark.parametrize(("image", "spacing", "match"), [
    (np.zeros((8, 8)), SPACING_M, "constant"),
    (np.ones((2, 8)), SPACING_M, "at least 4 rows"),
    (np.ones((8, 8, 3)), SPACING_M, "2-D"),
    (np.arange(64.0).reshape(8, 8), 0.0, "row_spacing_m"),
    (np.where(np.eye(8) > 0, np.nan, 1.0), SPACING_M, "NaN"),
])
def test_bad_input_is_named(image: np.ndarray, spacing: float, match: str) -> None:
    with pytest.raises(BoneMapError, match=match):
        bone_probability(image, spacing)


def test_depth_gradient_is_along_rows() -> None:
    img = np.tile(np.arange(16.0)[:, None], (1, 5))
    g = depth_gradient(img)
    assert np.allclose(g, 1.0 / 15.0)
    assert np.allclose(depth_gradient(img.T), 0.0)


def test_mask_scores_count_with_tolerance() -> None:
    mask = np.zeros((10, 10), np.uint8)
    mask[5, 2:8] = 1
    p = np.zeros((10, 10))
    p[6, 2:8] = 1.0  # one row off: found with 1 px slack, not without
    loose = mask_scores(p, mask, threshold=0.5, tolerance_px=1)
    strict = mask_scores(p, mask, threshold=0.5, tolerance_px=0)
    assert loose["precision"] == 1.0 and loose["recall"] == 1.0
    assert strict["precision"] == 0.0 and strict["recall"] == 0.0
    with pytest.raises(BoneMapError, match="shape"):
        mask_scores(p, mask[:5], threshold=0.5)
