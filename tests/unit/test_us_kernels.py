"""The compiled per-sample kernels (simrig/us/kernels.py) give the numpy path's bytes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from simrig.patient import Patient
from simrig.ultrasound import ProbeGeometry, ch8_phantom, draw_session_settings, probe_pose, render_frame
from simrig.us import kernels
from simrig.us.echo import echo_amplitudes
from simrig.us.properties import scanline_properties
from simrig.us.tables import _tables

pytest.importorskip("numba")


def _both(
    monkeypatch: pytest.MonkeyPatch, medium: object, pose: object, probe: ProbeGeometry, force_n: float = 5.0
) -> list[tuple]:
    """Properties, echo and frame from the numpy path, then from the kernels."""
    out = []
    for path in ("numpy", "numba"):
        monkeypatch.setenv("SIMRIG_US_KERNELS", path)
        assert kernels.enabled() == (path == "numba")
        props = scanline_properties(medium, pose, probe, force_n=force_n)  # type: ignore[arg-type]
        echo = echo_amplitudes(props, medium.tissues, probe)  # type: ignore[attr-defined]
        frame = render_frame(medium, pose, probe, force_n=force_n, noise_rng=np.random.default_rng(4))  # type: ignore[arg-type]
        out.append((props, echo, frame))
    return out


@pytest.mark.parametrize("orientation", ["transverse", "paramedian_sagittal"])
def test_kernels_give_the_numpy_paths_bytes_on_a_subject(monkeypatch: pytest.MonkeyPatch, orientation: str) -> None:
    patient = Patient.from_seed(11)
    base = ProbeGeometry.linear() if orientation == "transverse" else ProbeGeometry.trapezoidal()
    probe = draw_session_settings(base, np.random.default_rng(2))
    y = patient.ground_truth()["spinous_y_m"]["L3"]
    mixed = 0
    for dy in (0.0, 0.011):  # over a spinous process and beside it
        pose = probe_pose(patient, y + dy, orientation)
        (p0, e0, f0), (p1, e1, f1) = _both(monkeypatch, patient, pose, probe)
        assert p0.first_bone.max() >= 0  # bone in view: the interfaces and shadow are exercised
        assert p0.side_rows is not None
        r0 = np.where(p0.first_bone >= 0, p0.first_bone, probe.n_samples)
        mixed += int((p0.side_rows != r0[None, :]).any(axis=0).sum())  # lines the side slices change
        assert p0.labels.tobytes() == p1.labels.tobytes()
        assert p0.speckle.tobytes() == p1.speckle.tobytes()
        assert e0.tobytes() == e1.tobytes()
        assert f0.bmode.tobytes() == f1.bmode.tobytes()
        assert f0.bone_mask.tobytes() == f1.bone_mask.tobytes()
    assert mixed > 0


def test_kernels_give_the_numpy_paths_bytes_pressed_hard(monkeypatch: pytest.MonkeyPatch) -> None:
    """20 N squeezes the tissue: the display grid reads undeformed tissue below the first lookup."""
    patient = Patient.from_seed(11)
    probe = ProbeGeometry.linear()
    pose = probe_pose(patient, patient.ground_truth()["spinous_y_m"]["L4"] + 0.015, "transverse")
    (p0, e0, f0), (p1, e1, f1) = _both(monkeypatch, patient, pose, probe, force_n=20.0)
    assert p0.indentation_m.max() > 5e-3
    assert p0.labels.tobytes() == p1.labels.tobytes()
    assert p0.speckle.tobytes() == p1.speckle.tobytes()
    assert e0.tobytes() == e1.tobytes()
    assert f0.bmode.tobytes() == f1.bmode.tobytes()


def test_kernels_give_the_numpy_paths_bytes_on_a_phantom_without_fibres(monkeypatch: pytest.MonkeyPatch) -> None:
    """A medium whose tissues have no fibre bundles (the other branch of the scatter)."""
    fibred = ch8_phantom(sorted(_phantom_names())[0], speckle_seed=5)
    plain = tuple(replace(t, fascicle_contrast=0.0) for t in fibred.tissues)
    phantom = replace(fibred, tissues=plain)
    probe = ProbeGeometry.ch8_linear()
    pose = probe_pose(phantom, 0.0, "transverse")
    assert not _tables(phantom.tissues, probe).fascicle_sigma.any()
    (p0, e0, f0), (p1, e1, f1) = _both(monkeypatch, phantom, pose, probe)
    assert np.abs(p0.speckle).max() > 0
    assert p0.speckle.tobytes() == p1.speckle.tobytes()
    assert e0.tobytes() == e1.tobytes()
    assert f0.bmode.tobytes() == f1.bmode.tobytes()


def _phantom_names() -> list[str]:
    from simrig.ultrasound import CH8_PHANTOMS

    return list(CH8_PHANTOMS)


def test_receiver_noise_kernel_adds_the_numpy_paths_noise(monkeypatch: pytest.MonkeyPatch) -> None:
    from simrig.us.display import _add_electronic_noise

    rng = np.random.default_rng(8)
    echo = (rng.standard_normal((6, 40)) + 1j * rng.standard_normal((6, 40))).astype(np.complex64)
    level = np.linspace(0.1, 2.0, 40, dtype=np.float32)
    coupled = np.array([True, False, True, True, False, True])
    out = []
    for path in ("numpy", "numba"):
        monkeypatch.setenv("SIMRIG_US_KERNELS", path)
        iq = echo.copy()
        _add_electronic_noise(iq, np.random.default_rng(5), level, coupled)
        out.append(iq)
    assert out[0].tobytes() == out[1].tobytes()
    assert (out[1][coupled] != echo[coupled]).all() and (out[1][~coupled] == echo[~coupled]).all()
