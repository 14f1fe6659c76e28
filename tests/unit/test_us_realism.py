"""Our frames beside real ones (PLUS's test data): the same label-free statistics, in the same range."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from simrig.patient import Patient
from simrig.ultrasound import ProbeGeometry, draw_session_settings, probe_pose, render_frame, scan_convert
from simrig.us.realism import (
    bone_echo_stats,
    homogeneous_patches,
    imaged_region,
    load_real,
    read_metaimage,
    speckle_correlation_mm,
)

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real_us"
pytestmark = pytest.mark.skipif(not (REAL / "BoneUltrasound_L14.igs.mha").exists(), reason="no real data here")


def test_metaimage_sequences_read_with_their_pixel_size() -> None:
    header, frames = read_metaimage(REAL / "SpinePhantomFreehand.igs.mha")
    assert frames.shape == (21, 616, 820) and header["CompressedData"] == "True"
    seqs = {s.name: s for s in load_real(REAL)}
    assert seqs["in-vivo bone (L9-4)"].spacing_mm == pytest.approx((0.0854, 0.0854), abs=2e-4)
    assert seqs["in-vivo lumbar (C5-2)"].spacing_mm == (0.1526, 0.1526)


def test_our_speckle_and_shadows_fall_in_the_range_of_real_linear_array_frames() -> None:
    real = [s for s in load_real(REAL) if "C5" not in s.name]  # the two linear arrays
    real_ax, real_lat, real_shadow = [], [], []
    for seq in real:
        region = imaged_region(seq.frames)
        frame = seq.frames[len(seq.frames) // 2]
        ax, lat = speckle_correlation_mm(frame, homogeneous_patches(frame, region, seq.spacing_mm), seq.spacing_mm)
        real_ax.append(ax)
        real_lat.append(lat)
        real_shadow.append(bone_echo_stats(frame, region, seq.spacing_mm).shadow_to_tissue)
    patient = Patient.from_seed(31)
    probe = draw_session_settings(ProbeGeometry.linear(), np.random.default_rng(31))
    frames = []
    for level in ("L4", "L3"):
        pose = probe_pose(patient, patient.ground_truth()["spinous_y_m"][level])
        frames.append(scan_convert(render_frame(patient, pose, probe, force_n=5.0).bmode, probe))
    px = (probe.sample_spacing_m * 1e3,) * 2
    region = imaged_region(np.stack(frames))
    ours = [speckle_correlation_mm(f, homogeneous_patches(f, region, px), px) for f in frames]
    our_ax, our_lat = np.mean([o[0] for o in ours]), np.mean([o[1] for o in ours])
    our_shadow = np.mean([bone_echo_stats(f, region, px).shadow_to_tissue for f in frames])
    # Grains of real size (the emulator before the PSF work: 0.16 / 0.31 mm, half the real ones).
    assert 0.7 * min(real_ax) < our_ax < 1.4 * max(real_ax)
    assert 0.7 * min(real_lat) < our_lat < 1.4 * max(real_lat)
    # Shadows neither black nor brighter than the real ones' range.
    assert 0.5 * min(real_shadow) < our_shadow < 1.5 * max(real_shadow)
