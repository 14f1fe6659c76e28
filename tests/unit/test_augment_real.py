"""Augmentations on a rig frame with its bone mask and on real B-mode frames (PLUS test data, no
masks): the geometric checks hold on real content, an unlabelled real frame is refused or skipped."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from operators.augment import (
    CLASSICAL,
    PHYSICS,
    Compose,
    DeformationParams,
    NoBoneError,
    ReverberationParams,
    SnrParams,
    classical_pipeline,
    deform,
    local_energy,
    modify_snr,
    reverberate,
)
from operators.augment.deformation import bone_top_rows, effective_d_probe_px
from operators.augment.reverberation import bone_centroid_row
from operators.plus import read_sequence
from simrig.render_cli import render_to_png

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real_us"


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, np.ndarray]:
    """Subject 3, probe 45 mm cranial of the sacrum: a spinous process and both laminae, labelled."""
    out = tmp_path_factory.mktemp("rig")
    render_to_png(3, 45.0, "transverse", 10.0, out / "f.png", out / "m.png")
    image = cv2.imread(str(out / "f.png"), cv2.IMREAD_GRAYSCALE)
    mask = cv2.imread(str(out / "m.png"), cv2.IMREAD_GRAYSCALE)
    assert image is not None and mask is not None and (mask > 0).sum() > 100
    return image, mask


@pytest.fixture(scope="module")
def real() -> np.ndarray:
    """A real in vivo frame (Ultrasonix L9-4, a convex bone surface with its shadow), cropped to the
    scan area."""
    if not REAL.exists():
        pytest.skip("shared real data not present")
    frame = read_sequence(REAL / "BoneUltrasound_L14.igs.mha").frames[10]
    cols = np.nonzero(frame.max(axis=0) > 0)[0]
    return np.ascontiguousarray(frame[:, cols[0]: cols[-1] + 1])


def surface_label(image: np.ndarray) -> np.ndarray:
    """A test's own bone label for a real frame: per column, the brightest smoothed row below the
    skin, where it is among the brightest 2 % of the frame, 3 rows thick."""
    smooth = cv2.GaussianBlur(image, (0, 0), 3)
    rows = image.shape[0]
    depth = np.arange(rows)[:, None]
    below = np.where(depth > rows // 5, smooth, 0)
    top = np.argmax(below, axis=0)
    strong = below.max(axis=0) >= np.percentile(smooth, 98)
    mask = np.zeros(image.shape, np.uint8)
    for x in np.nonzero(strong)[0]:
        mask[top[x]: top[x] + 3, x] = 255
    return mask


def test_rig_frame_deformation_moves_the_labelled_bone_by_d(rig: tuple[np.ndarray, np.ndarray]) -> None:
    image, mask = rig
    bone = mask > 0
    d = int(effective_d_probe_px(bone, 40.0))
    assert d >= 20
    out, out_mask = deform(image, mask, DeformationParams(float(d)))
    top = bone_top_rows(bone)
    for x in np.nonzero(top >= 0)[0][::7]:
        assert np.array_equal(out[top[x] - d:-d, x], image[top[x]:, x]), x
    assert np.array_equal(out[0], image[0])
    assert np.array_equal(out_mask > 0, np.roll(bone, -d, axis=0))
    assert abs(float(out[out_mask > 0].mean()) - float(image[bone].mean())) < 1.0  # label on the echo


def test_rig_frame_reverberation_and_snr(rig: tuple[np.ndarray, np.ndarray]) -> None:
    image, mask = rig
    bone = mask > 0
    y_c = bone_centroid_row(bone)
    out, _ = reverberate(image, mask, ReverberationParams(0.8))
    added = np.clip(out.astype(float) - image, 0, None)
    rows = np.arange(image.shape[0])[:, None]
    assert float((added * rows).sum() / added.sum()) == pytest.approx(2 * y_c, abs=0.1 * y_c)
    assert added[: int(y_c)].sum() == 0  # nothing added between the probe and the bone

    def contrast(img: np.ndarray) -> float:
        return float(img[bone].mean() / img[~bone & (img > 0)].mean())

    up, _ = modify_snr(image, mask, SnrParams(1.4, 0.8))
    down, _ = modify_snr(image, mask, SnrParams(0.8, 1.4))
    assert contrast(up) > 1.05 * contrast(image) > 1.05 * contrast(down)


def test_rig_frame_pipeline_is_deterministic(rig: tuple[np.ndarray, np.ndarray]) -> None:
    image, mask = rig
    pipe = Compose.from_names((*PHYSICS, *CLASSICAL), overrides={n: {"p": 1.0} for n in PHYSICS})
    a = pipe(image, mask, np.random.default_rng(9))
    b = pipe(image, mask, np.random.default_rng(9))
    c = pipe(image, mask, np.random.default_rng(10))
    assert a.image.tobytes() == b.image.tobytes() and a.mask is not None and b.mask is not None
    assert a.mask.tobytes() == b.mask.tobytes()
    assert a.image.tobytes() != c.image.tobytes()
    assert set(PHYSICS) <= set(a.applied)


def test_real_frame_without_label_is_refused_or_skipped(real: np.ndarray) -> None:
    empty = np.zeros_like(real)
    pipe = Compose.from_names(PHYSICS, "error", {n: {"p": 1.0} for n in PHYSICS})
    with pytest.raises(NoBoneError, match="deformation: the bone mask has no bone pixel"):
        pipe(real, empty, np.random.default_rng(0))
    with pytest.raises(NoBoneError, match="no bone mask given"):
        pipe(real, None, np.random.default_rng(0))
    skipping = Compose(pipe.transforms, "skip")(real, None, np.random.default_rng(0))
    assert skipping.image.tobytes() == real.tobytes() and len(skipping.skipped) == 3
    classical = classical_pipeline()(real, None, np.random.default_rng(0))  # needs no label
    assert classical.image.shape == real.shape and classical.mask is None


def test_real_frame_with_a_derived_label(real: np.ndarray) -> None:
    mask = surface_label(real)
    bone = mask > 0
    assert bone.sum() > 200
    le = local_energy(real.astype(np.float32))
    assert le[bone].mean() > 3 * le[~bone].mean()  # the bone surface is where the energy is
    d = int(effective_d_probe_px(bone, 60.0))
    out, _ = deform(real, mask, DeformationParams(float(d)))
    top = bone_top_rows(bone)
    for x in np.nonzero(top >= 0)[0][::11]:
        assert np.array_equal(out[top[x] - d:-d, x], real[top[x]:, x]), x
    assert np.array_equal(out[0], real[0])
    up, _ = modify_snr(real, mask, SnrParams(1.4, 0.7))
    assert up[bone].mean() / up[~bone].mean() > 1.1 * real[bone].mean() / real[~bone].mean()
