"""The contact model's compiled kernels give its numpy path's bytes (issue 9's speed-up)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from simrig.controller import Pose, quat_to_matrix
from simrig.tissue_contact import (
    TRANSVERSE_QUAT_XYZW,
    BumpTissue,
    ContactConfig,
    ContactResult,
    GriddedTissue,
    face_samples_probe_m,
    tissue_contact,
)
from simrig.tissue_models import Breathing, TissueRealism, TissueState

pytest.importorskip("numba")


def _run(monkeypatch: pytest.MonkeyPatch, mode: str, grid: GriddedTissue,
         realism: TissueRealism) -> list[ContactResult]:
    """Contact along a pressing, sliding, tilting path that also leaves the grid (edge clamping)
    and the skin (release), with the tissue memory carried from step to step."""
    monkeypatch.setenv("SIMRIG_CONTACT_KERNELS", mode)
    cfg = ContactConfig()
    face = face_samples_probe_m(cfg)
    state = TissueState(realism, np.random.default_rng(5))
    base = quat_to_matrix(TRANSVERSE_QUAT_XYZW)
    out = []
    for k in range(400):
        t_s = k * 1e-3
        state.begin_step(t_s, 1e-3)
        angle = 0.2 * np.sin(7.0 * t_s)
        c, s = np.cos(angle), np.sin(angle)
        tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        depth_m = -0.006 * np.sin(np.pi * k / 300) + (0.01 if k > 330 else 0.0)
        skin = float(grid.skin_z_m(np.array([0.0]), np.array([0.3 * t_s]))[0])
        pose = Pose(np.array([0.04 * np.sin(3 * t_s), -0.05 + 0.4 * t_s, skin + depth_m]), tilt @ base)
        out.append(tissue_contact(grid, pose, np.array([0.01, 0.4, -0.02]), np.array([1.4, -0.3, 0.2]), cfg, face,
                                  state))
    return out


def _bytes(result: ContactResult) -> bytes:
    return (result.force_patient_n.tobytes() + result.point_patient_m.tobytes()
            + np.array([result.normal_force_n, result.max_penetration_m, result.contact_fraction,
                        *result.friction_patient_n, result.sticking]).tobytes())


@pytest.mark.parametrize("breathing", [False, True])
def test_kernels_give_the_numpy_paths_bytes(monkeypatch: pytest.MonkeyPatch, breathing: bool) -> None:
    grid = GriddedTissue.from_surface(BumpTissue(), step_x_m=0.002)
    realism = replace(TissueRealism(), breathing=Breathing(enabled=breathing))
    numpy_path = _run(monkeypatch, "numpy", grid, realism)
    kernels = _run(monkeypatch, "numba", grid, realism)
    touching = sum(r.in_contact for r in numpy_path)
    assert 100 < touching < len(numpy_path)  # the path presses, and also leaves the skin
    assert [_bytes(r) for r in kernels] == [_bytes(r) for r in numpy_path]
