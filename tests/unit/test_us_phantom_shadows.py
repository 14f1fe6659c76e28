"""Every ch. 8 phantom casts a shadow that the confidence map marks (seed ch. 8.3.1, Table 8.2:
the shadow reduction pass needs occluded voxels under each structure), in both media."""

from __future__ import annotations

import numpy as np
import pytest

from operators.confidence import ConfidenceMap, ConfidenceParams
from operators.planning.geometry import world_from_probe
from simrig.ultrasound import CH8_PHANTOMS, ProbeGeometry, ch8_phantom, render_frame

pytestmark = pytest.mark.slow
PROBE = ProbeGeometry.ch8_linear(n_lines=64, n_samples=256, reverberation_orders=0)


def _under_and_free(name: str, medium: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """(B-mode, confidence) 4-20 mm below the first block, at its y and at a y with no material."""
    phantom = ch8_phantom(name, medium)
    block = CH8_PHANTOMS[name][0]
    bottom_m = -(block.centre_m[2] - block.half_m[2])
    du = PROBE.sample_spacing_m
    rows = slice(round((bottom_m + 0.004) / du), round((bottom_m + 0.020) / du))
    x = PROBE.aperture_m * ((np.arange(PROBE.n_lines) + 0.5) / PROBE.n_lines - 0.5)
    cols = np.abs(x - block.centre_m[0]) < min(block.half_m[0], 0.008) - 0.001
    cm = ConfidenceMap(ConfidenceParams())
    out = []
    for y in (block.centre_m[1], 0.026):
        bmode = render_frame(phantom, world_from_probe(0.0, y, 0.0, "transverse"), PROBE, force_n=5.0).bmode
        out.append((float(bmode[rows][:, cols].mean()), float(cm(bmode)[rows][:, cols].mean())))
    return out[0], out[1]


@pytest.mark.parametrize("name", sorted(CH8_PHANTOMS))
@pytest.mark.parametrize("medium", ["soft_tissue", "water"])
def test_the_map_marks_the_shadow_under_every_phantom(name: str, medium: str) -> None:
    (grey_under, conf_under), (grey_free, conf_free) = _under_and_free(name, medium)
    assert grey_under < 0.3 * grey_free  # an acoustic shadow in the B-mode
    assert conf_under < 0.4 <= conf_free  # occluded by the planner's rule where it is, covered where not
