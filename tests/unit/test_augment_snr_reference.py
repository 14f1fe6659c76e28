"""The fast SNR path (one forward FFT, one batched two-pass inverse, the bone weight in its box)
gives the output of the straightforward implementation it replaced, kept here as the reference:
three ``np.fft.irfft2`` calls on a ``np.pad`` mirror, the bone weight on the whole image."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from operators.augment import SnrParams, local_energy, modify_snr, monogenic
from operators.augment.base import as_float, like
from operators.augment.monogenic import smooth_length
from operators.augment.snr import bone_weight, snr_gain

REAL = Path(__file__).resolve().parents[3] / "shared" / "data" / "real_us"


def reference_monogenic(image: np.ndarray, wavelengths_px: tuple[float, ...], sigma_on_f: float
                        ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rows, cols = image.shape
    pad = math.ceil(0.8 * max(wavelengths_px))
    prow, pcol = smooth_length(rows + 2 * pad), smooth_length(cols + 2 * pad)
    top, left = (prow - rows) // 2, (pcol - cols) // 2
    padded = np.pad(image.astype(np.float32), ((top, prow - rows - top), (left, pcol - cols - left)),
                    mode="symmetric")
    spectrum = np.fft.rfft2(padded)
    u = np.fft.rfftfreq(pcol)[None, :]
    v = np.fft.fftfreq(prow)[:, None]
    radius = np.sqrt(u**2 + v**2)
    radius[0, 0] = 1.0
    out = []
    for wavelength in wavelengths_px:
        log_gabor = np.exp(-(np.log(radius * wavelength) ** 2) / (2.0 * math.log(sigma_on_f) ** 2))
        log_gabor[0, 0] = 0.0
        filters = (log_gabor.astype(np.float32), (log_gabor * 1j * u / radius).astype(np.complex64),
                   (log_gabor * 1j * v / radius).astype(np.complex64))
        fe, fo1, fo2 = (np.fft.irfft2(spectrum * f, s=(prow, pcol))[top:top + rows, left:left + cols]
                        for f in filters)
        out.append((fe, fo1, fo2))
    return out


def reference_local_energy(image: np.ndarray, wavelengths_px: tuple[float, ...] = (15.0,),
                           sigma_on_f: float = 0.41) -> np.ndarray:
    energy = np.zeros(image.shape, np.float32)
    for fe, fo1, fo2 in reference_monogenic(image, wavelengths_px, sigma_on_f):
        energy += fe * fe
        energy += fo1 * fo1
        energy += fo2 * fo2
    lo, hi = float(energy.min()), float(energy.max())
    energy -= np.float32(lo)
    energy *= np.float32(1.0 / (hi - lo))
    return energy


def reference_bone_weight(bone: np.ndarray, margin_px: int) -> np.ndarray:
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1, 2 * margin_px + 1))
    grown = cv2.dilate(bone.view(np.uint8), kernel).astype(np.float32)
    return np.asarray(cv2.GaussianBlur(grown, (0, 0), max(margin_px / 2.0, 0.5)), np.float32)


def reference_snr(image: np.ndarray, mask: np.ndarray, params: SnrParams) -> tuple[np.ndarray, np.ndarray]:
    le = reference_local_energy(as_float(image), params.wavelengths_px, params.sigma_on_f)
    gain = reference_bone_weight(mask > 0, params.bone_margin_px)
    gain *= np.float32(params.i_b - params.i_bg)
    gain += np.float32(params.i_bg - 1.0)
    gain *= le
    gain += np.float32(1.0)
    return gain, like(gain * as_float(image), image)


def fixed_frame(rows: int = 256, cols: int = 256, seed: int = 11) -> tuple[np.ndarray, np.ndarray]:
    """Speckle, a sloping bright bone band 3 rows thick over most columns, its shadow; the mask."""
    rng = np.random.default_rng(seed)
    image = rng.gamma(2.0, 30.0, (rows, cols)).clip(0, 200)
    mask = np.zeros((rows, cols), np.uint8)
    for x in range(cols // 8, cols - cols // 8):
        top = rows // 3 + (x - cols // 8) // 12
        mask[top:top + 3, x] = 255
        image[top:top + 3, x] = 240
        image[top + 3:, x] *= 0.15
    return image.astype(np.uint8), mask


@pytest.mark.parametrize(("shape", "wavelengths"), [((256, 256), (15.0,)), ((200, 173), (15.0,)),
                                                    ((97, 61), (8.0, 15.0)), ((5, 9), (4.0,)), ((64, 32), (3.75,))])
def test_local_energy_matches_the_three_irfft2_reference(shape: tuple[int, int],
                                                         wavelengths: tuple[float, ...]) -> None:
    image, _ = fixed_frame(*shape)
    ref = reference_local_energy(image.astype(np.float32), wavelengths)
    for backend in ("scipy", "numpy"):
        le = local_energy(image.astype(np.float32), wavelengths, backend=backend)
        assert le.dtype == np.float32 and le.shape == shape
        assert np.abs(le - ref).max() < 2e-6, backend  # float32 rounding of a [0, 1] map
    parts = monogenic(image.astype(np.float32), wavelengths)
    for ours, theirs in zip(parts, reference_monogenic(image, wavelengths, 0.41), strict=True):
        for a, b in zip(ours, theirs, strict=True):
            assert np.abs(a - b).max() <= 1e-5 * max(1.0, float(np.abs(b).max()))


@pytest.mark.parametrize("margin_px", [1, 2, 3, 6])
def test_bone_weight_in_its_box_is_the_whole_image_one(margin_px: int) -> None:
    _, mask = fixed_frame()
    corner = np.zeros((64, 50), bool)
    corner[0:3, 44:50] = True  # touches two borders: the blur mirrors there as on the whole image
    speck = np.zeros((64, 50), bool)
    speck[30, 20] = True
    for bone in (mask > 0, corner, speck):
        assert np.abs(bone_weight(bone, margin_px) - reference_bone_weight(bone, margin_px)).max() <= 2e-7
    assert not bone_weight(np.zeros((20, 30), bool), margin_px).any()


def test_snr_output_matches_the_reference_on_fixed_frames() -> None:
    frames = [fixed_frame(), fixed_frame(160, 120, seed=3)]
    if REAL.exists():
        from operators.plus import read_sequence

        real = read_sequence(REAL / "BoneUltrasound_L14.igs.mha").frames[10]
        real = np.ascontiguousarray(real[:256, :256])
        label = np.zeros_like(real, dtype=np.uint8)
        label[real > np.percentile(real, 98)] = 255  # the brightest echoes as the test's own "bone"
        frames.append((real, label))
    for image, mask in frames:
        for params in (SnrParams(1.4, 0.7), SnrParams(0.7, 1.4), SnrParams(1.2, 1.2), SnrParams(1.0, 0.8)):
            ref_gain, ref_out = reference_snr(image, mask, params)
            assert np.abs(snr_gain(image, mask > 0, params) - ref_gain).max() < 1e-5
            out, out_mask = modify_snr(image, mask, params)
            assert out.dtype == image.dtype and out_mask is not None and np.array_equal(out_mask, mask)
            diff = np.abs(out.astype(int) - ref_out.astype(int))
            assert diff.max() <= 1 and np.count_nonzero(diff) <= 1e-3 * diff.size  # a rounding tie at most
