"""The bone probability map against the rig's visible-bone masks on a rendered paramedian sweep:
it must rank bone pixels above the rest better than brightness alone does."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # renders a 40 mm sweep (about 50 frames)


@pytest.fixture(scope="module")
def sweep() -> dict[str, np.ndarray]:
    from operators.facets.dataset import quick_settings, simulate_sweep
    from simrig.patient import Patient

    return simulate_sweep(Patient.from_seed(4242), "L4-L5", "right", 0, quick_settings())


def test_map_ranks_bone_pixels_above_brightness(sweep: dict[str, np.ndarray]) -> None:
    from operators.facets.bone import bone_probability, mask_scores
    from operators.facets.evaluate import roc_auc

    frames, masks = sweep["frames"][::3], sweep["bone_mask"][::3]
    assert masks.sum() > 0
    p = np.stack([bone_probability(f, 0.070 / f.shape[0]) for f in frames])
    s = mask_scores(p, masks, threshold=0.1, tolerance_px=1)
    brightness = roc_auc(masks.ravel(), frames.astype(np.float64).ravel())
    assert s["auc"] > 0.9
    assert 1 - s["auc"] < 0.5 * (1 - brightness)  # half brightness's ranking errors or fewer (subject 4242: 0.010
    # against 0.032; the medium set's test frames: 0.047 against 0.149)
    # at 0.1 most detections touch bone and most bone is detected (medium set: P 0.78, R 0.86)
    assert s["precision"] > 0.6 and s["recall"] > 0.6
