"""PLUS files: the tracked-sequence and config readers, and the real spine-phantom sweep
reconstructed as its config asks (PLUS's own test data, shared/data/real_us)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from operators.compounding.plus import Reconstruction, mf_frames, reconstruct
from operators.plus import TrackedSequence, read_config, read_sequence
from operators.plus.sequence import PlusFormatError, read_metaimage

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real_us"
SEQ = REAL / "SpinePhantomFreehand.igs.mha"
CONFIG = REAL / "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml"
pytestmark = pytest.mark.skipif(not SEQ.exists(), reason="shared data not present")


@pytest.fixture(scope="module")
def seq() -> TrackedSequence:
    return read_sequence(SEQ)


@pytest.fixture(scope="module")
def rec(seq: TrackedSequence) -> Reconstruction:
    return reconstruct(seq, read_config(CONFIG))  # 0.5 mm, LINEAR, MEAN, stick hole filling


def test_sequence_reader(seq: TrackedSequence) -> None:
    assert seq.frames.shape == (21, 616, 820) and seq.frames.dtype == np.uint8
    assert {"ProbeToTracker", "ReferenceToTracker", "StylusToTracker"} <= set(seq.transforms)
    assert seq.valid["ProbeToTracker"].all() and seq.orientation == "MFA"
    assert np.all(np.diff(seq.timestamps_s) > 0) and seq.timestamps_s[0] == pytest.approx(215.102186)
    probe, _ = seq.transform("ProbeToTracker")
    np.testing.assert_allclose(probe[0, 0], [0.231245, 0.951424, -0.203269, 172.641])
    p2r, ok = seq.probe_to_reference()
    ref, _ = seq.transform("ReferenceToTracker")
    assert ok.all()
    np.testing.assert_allclose(ref[3] @ p2r[3], probe[3], atol=1e-9)
    with pytest.raises(KeyError, match="no NeedleToTracker"):
        seq.transform("NeedleToTracker")


def test_config_reader() -> None:
    cfg = read_config(CONFIG)
    r = cfg.reconstruction
    assert r.output_spacing_mm == (0.5, 0.5, 0.5) and r.interpolation == "LINEAR" and r.compounding == "MEAN"
    assert r.fill_holes and r.stick_length_limit_vox == 9 and r.clip_size_px == (820, 616)
    np.testing.assert_allclose(np.linalg.norm(cfg.image_to_probe[:3, :2], axis=0), [0.0854, 0.0790], atol=1e-3)


def test_not_a_metaimage_is_refused(tmp_path: Path) -> None:
    (tmp_path / "x.mha").write_bytes(b"NDims = 3\nDimSize = 2 2 2\n")
    with pytest.raises(PlusFormatError, match="ElementDataFile"):
        read_metaimage(tmp_path / "x.mha")


def _reslice(rec: Reconstruction, world_from_image: np.ndarray, bin_px: int, shape: tuple[int, int]) -> np.ndarray:
    """The volume on the plane of one frame (voxels within 0.75 mm), binned to ``bin_px`` pixels."""
    ijk = np.argwhere(rec.filled)
    pts = np.asarray(rec.grid.origin_mm) + ijk * np.asarray(rec.grid.spacing_mm)
    inv = np.linalg.inv(world_from_image)
    cr = pts @ inv[:3, :3].T + inv[:3, 3]
    near = np.abs(cr[:, 2] * np.linalg.norm(world_from_image[:3, 2])) < 0.75
    rows, cols = shape[0] // bin_px, shape[1] // bin_px
    r = (cr[near, 1] / bin_px).astype(int)
    c = (cr[near, 0] / bin_px).astype(int)
    keep = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    total = np.bincount(r[keep] * cols + c[keep], rec.volume[tuple(ijk[near][keep].T)], rows * cols)
    count = np.bincount(r[keep] * cols + c[keep], None, rows * cols)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan).reshape(rows, cols)


def test_real_sweep_reconstructs_the_phantom_in_the_reference_frame(seq: TrackedSequence, rec: Reconstruction) -> None:
    assert rec.frames_used == 21 and rec.frames_without_pose == 0
    # Holes filled: inside the swept region (the observed voxels, closed over gaps of a few voxels)
    # everything has a value after the stick filling, though many voxels were never hit.
    swept = ndimage.binary_erosion(ndimage.binary_closing(rec.observed, np.ones((7, 7, 7), bool)))
    assert rec.observed[swept].mean() < 0.85
    assert rec.filled[swept].mean() > 0.99
    assert rec.filled.mean() < 0.8  # the bounding box's corners, outside the sweep, stay empty
    # The volume on the middle frame's plane is that frame: calibration and transforms compose right.
    mid = 10
    p2r, _ = seq.probe_to_reference()
    wfi = p2r[mid] @ read_config(CONFIG).image_to_probe
    bin_px = 12
    plane = _reslice(rec, wfi, bin_px, seq.frames.shape[1:])
    frame = mf_frames(seq)[mid].astype(float)
    frame = frame[: plane.shape[0] * bin_px, : plane.shape[1] * bin_px]
    binned = frame.reshape(plane.shape[0], bin_px, plane.shape[1], bin_px).mean(axis=(1, 3))
    ok = np.isfinite(plane) & (binned > 0)
    assert ok.mean() > 0.3
    assert np.corrcoef(plane[ok], binned[ok])[0, 1] > 0.8
    # Bone: a bright lamina echo with a dark shadow below it, in the compounded volume.
    rows = plane.shape[0]
    img = np.nan_to_num(plane)
    echo = ndimage.uniform_filter(img, (1, 3))
    echo[: int(rows * 0.3)] = 0  # below the bright gel and skin layer
    r, c = np.unravel_index(int(np.argmax(echo)), echo.shape)
    shadow = img[r + 4: r + 20, max(0, c - 1): c + 2]
    assert shadow.mean() < 0.35 * echo[r, c], (shadow.mean(), echo[r, c])


def test_frames_without_a_pose_are_counted_not_compounded(seq: TrackedSequence) -> None:
    valid = dict(seq.valid)
    valid["ProbeToTracker"] = valid["ProbeToTracker"].copy()
    valid["ProbeToTracker"][[3, 7]] = False
    broken = replace(seq, valid=valid)
    rec = reconstruct(broken, read_config(CONFIG), spacing_mm=2.0, method="voxel")
    assert rec.frames_used == 19 and rec.frames_without_pose == 2
    assert "2 without a valid pose skipped" in str(rec)


def test_cli_compound_writes_a_volume_slicer_and_itk_read(tmp_path: Path) -> None:
    sitk = pytest.importorskip("SimpleITK")
    from operators.cli import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    out = tmp_path / "vol.nrrd"
    args = parser.parse_args(["compound", str(SEQ), "--config", str(CONFIG), "--out", str(out),
                              "--spacing-mm", "2", "--method", "voxel"])
    assert args.func(args) == 0
    img = sitk.ReadImage(str(out))
    assert img.GetSpacing() == (2.0, 2.0, 2.0) and img.GetPixelID() == sitk.sitkUInt8
    vol = sitk.GetArrayFromImage(img)
    assert (vol > 0).mean() > 0.2
    # The frames' corners lie inside the volume, in the sequence's reference frame (mm).
    seq = read_sequence(SEQ)
    p2r, _ = seq.probe_to_reference()
    corner = (p2r[0] @ read_config(CONFIG).image_to_probe @ [0, 0, 0, 1])[:3]
    index = img.TransformPhysicalPointToContinuousIndex(tuple(corner))
    assert all(-1 <= i <= n for i, n in zip(index, img.GetSize(), strict=True))
