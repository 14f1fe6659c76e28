"""The monogenic signal and its local energy (Felsberg and Sommer 2001), with numpy FFTs.

A log-Gabor band-pass picks the scale of bone echoes (centre wavelength about 15 px, bandwidth
sigma/f0 = 0.41 in the seed authors' code); its Riesz transform gives the two odd components. The
local energy LE = f_e^2 + f_o1^2 + f_o2^2 (seed eq. 7.3) is high on coherent structures whatever their
phase (a bright line, an edge) and low in speckle of another scale: the "signal" of SNR.

The image is mirrored at its borders before the FFT so the periodic wrap of the transform does not
make the skin and the deep shadow meet (a margin of 0.8 wavelengths: at 15 px it changes LE by at most
0.04 against a 40 px margin, at the border, and 0.008 inside); the padded size is 7-smooth.

The transforms run in single precision with ``numpy.fft`` (numpy >= 2 keeps float32 as float32);
``backend="scipy"`` runs the same pocketfft through ``scipy.fft`` with one worker, about 10 % faster
at 256x256 on our machine (benchmarks/bench_augment.py prints both, interleaved in one run).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Literal

import cv2
import numpy as np
import scipy.fft
from numpy.typing import NDArray

from operators.augment.base import AugmentError


def smooth_length(n: int) -> int:
    """The smallest m >= n whose prime factors are all 2, 3, 5 or 7 (pocketfft's fast radices)."""
    m = max(1, n)
    while True:
        rest = m
        for p in (2, 3, 5, 7):
            while rest % p == 0:
                rest //= p
        if rest == 1:
            return m
        m += 1


FftBackend = Literal["scipy", "numpy"]


@lru_cache(maxsize=32)
def _filters(rows: int, cols: int, wavelengths_px: tuple[float, ...], sigma_on_f: float
             ) -> tuple[tuple[NDArray[np.float32], NDArray[np.complex64], NDArray[np.complex64]], ...]:
    """Per scale: the log-Gabor radial filter on the rfft grid, and its two Riesz-weighted copies."""
    u = np.fft.rfftfreq(cols)[None, :]
    v = np.fft.fftfreq(rows)[:, None]
    radius = np.sqrt(u**2 + v**2)
    radius[0, 0] = 1.0
    riesz1, riesz2 = 1j * u / radius, 1j * v / radius
    out = []
    denom = 2.0 * math.log(sigma_on_f) ** 2
    for wavelength in wavelengths_px:
        log_gabor = np.exp(-(np.log(radius * wavelength) ** 2) / denom)
        log_gabor[0, 0] = 0.0  # no DC: the filter is a band-pass
        out.append((log_gabor.astype(np.float32), (log_gabor * riesz1).astype(np.complex64),
                    (log_gabor * riesz2).astype(np.complex64)))
    return tuple(out)


def monogenic(image: NDArray[np.floating], wavelengths_px: tuple[float, ...] = (15.0,), sigma_on_f: float = 0.41,
              backend: FftBackend = "numpy") -> list[tuple[NDArray[np.float32], NDArray[np.float32],
                                                           NDArray[np.float32]]]:
    """(f_e, f_o1, f_o2) per scale, on the image's grid (float32)."""
    if image.ndim != 2:
        raise AugmentError(f"monogenic: expected a 2-D image, got shape {image.shape}")
    if not wavelengths_px or min(wavelengths_px) < 2.0:
        raise AugmentError(f"monogenic: wavelengths_px={wavelengths_px} must be non-empty and >= 2 px (Nyquist)")
    if not 0.0 < sigma_on_f < 1.0:
        raise AugmentError(f"monogenic: sigma_on_f={sigma_on_f} must lie in (0, 1)")
    rows, cols = image.shape
    pad = math.ceil(0.8 * max(wavelengths_px))  # 12 px at 15: 256 -> 280, a fast size
    prow, pcol = smooth_length(rows + 2 * pad), smooth_length(cols + 2 * pad)
    top, left = (prow - rows) // 2, (pcol - cols) // 2
    padded = np.pad(image.astype(np.float32, copy=False), ((top, prow - rows - top), (left, pcol - cols - left)),
                    mode="symmetric")
    if backend == "scipy":
        spectrum = scipy.fft.rfft2(padded, workers=1)

        def inverse(s: NDArray[np.complex64]) -> NDArray[np.float32]:
            return np.asarray(scipy.fft.irfft2(s, s=(prow, pcol), workers=1), np.float32)
    elif backend == "numpy":
        spectrum = np.fft.rfft2(padded)

        def inverse(s: NDArray[np.complex64]) -> NDArray[np.float32]:
            return np.asarray(np.fft.irfft2(s, s=(prow, pcol)), np.float32)
    else:
        raise AugmentError(f"monogenic: backend={backend!r}: expected 'scipy' or 'numpy'")
    crop = (slice(top, top + rows), slice(left, left + cols))
    parts = []
    for even, odd1, odd2 in _filters(prow, pcol, tuple(float(w) for w in wavelengths_px), float(sigma_on_f)):
        fe, fo1, fo2 = (inverse(spectrum * f)[crop] for f in (even, odd1, odd2))
        parts.append((fe, fo1, fo2))
    return parts


def local_energy(image: NDArray[np.floating], wavelengths_px: tuple[float, ...] = (15.0,), sigma_on_f: float = 0.41,
                 backend: FftBackend = "numpy", downsample: int = 1) -> NDArray[np.float32]:
    """LE (eq. 7.3) summed over scales, min-max normalised to [0, 1] (all zeros on a flat image).

    ``downsample`` k > 1 computes it on the image shrunk k times (area average, wavelengths / k) and
    enlarges the result bilinearly: k^2 fewer FFT points for an envelope that is smooth at the scale
    of the wavelength (k = 2 at 15 px: correlation 0.98-0.99 with k = 1 on rig and real frames).
    """
    if downsample < 1:
        raise AugmentError(f"local_energy: downsample={downsample} must be >= 1")
    rows, cols = image.shape
    work = image
    if downsample > 1:
        small = (max(1, round(cols / downsample)), max(1, round(rows / downsample)))
        work = np.asarray(cv2.resize(image.astype(np.float32), small, interpolation=cv2.INTER_AREA), np.float32)
        wavelengths_px = tuple(w / downsample for w in wavelengths_px)
    energy = np.zeros(work.shape, np.float32)
    for fe, fo1, fo2 in monogenic(work, wavelengths_px, sigma_on_f, backend):
        energy += fe * fe
        energy += fo1 * fo1
        energy += fo2 * fo2
    if downsample > 1:
        energy = np.asarray(cv2.resize(energy, (cols, rows), interpolation=cv2.INTER_LINEAR), np.float32)
    lo, hi = float(energy.min()), float(energy.max())
    if hi - lo <= 1e-12 * max(1.0, hi):
        return np.zeros(image.shape, np.float32)
    energy -= np.float32(lo)
    energy *= np.float32(1.0 / (hi - lo))
    return energy
