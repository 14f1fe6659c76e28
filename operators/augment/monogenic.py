"""The monogenic signal and its local energy (Felsberg and Sommer 2001), with numpy FFTs.

A log-Gabor band-pass picks the scale of bone echoes (centre wavelength about 15 px, bandwidth
sigma/f0 = 0.41 in the seed authors' code); its Riesz transform gives the two odd components. The
local energy LE = f_e^2 + f_o1^2 + f_o2^2 (seed eq. 7.3) is high on coherent structures whatever their
phase (a bright line, an edge) and low in speckle of another scale: the "signal" of SNR.

The image is mirrored at its borders before the FFT so the periodic wrap of the transform does not
make the skin and the deep shadow meet; the padded size is 5-smooth (fast for pocketfft).

The transforms run in single precision through ``scipy.fft`` (pocketfft, one worker) by default:
numpy's ``numpy.fft`` computes the same transforms (``backend="numpy"``, kept and tested) but runs
its 2-D transforms as loops of 1-D ones, several times slower at 256x256 (benchmarks/bench_augment.py
prints both).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Literal

import numpy as np
import scipy.fft
from numpy.typing import NDArray

from operators.augment.base import AugmentError


def smooth_length(n: int) -> int:
    """The smallest 2^a 3^b 5^c >= n."""
    best = 1 << max(0, (n - 1).bit_length())
    p3 = 1
    while p3 < best:
        p35 = p3
        while p35 < best:
            m = p35
            while m < n:
                m *= 2
            best = min(best, m)
            p35 *= 5
        p3 *= 3
    return best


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
              backend: FftBackend = "scipy") -> list[tuple[NDArray[np.float32], NDArray[np.float32],
                                                           NDArray[np.float32]]]:
    """(f_e, f_o1, f_o2) per scale, on the image's grid (float32)."""
    if image.ndim != 2:
        raise AugmentError(f"monogenic: expected a 2-D image, got shape {image.shape}")
    if not wavelengths_px or min(wavelengths_px) < 2.0:
        raise AugmentError(f"monogenic: wavelengths_px={wavelengths_px} must be non-empty and >= 2 px (Nyquist)")
    if not 0.0 < sigma_on_f < 1.0:
        raise AugmentError(f"monogenic: sigma_on_f={sigma_on_f} must lie in (0, 1)")
    rows, cols = image.shape
    pad = math.ceil(max(wavelengths_px))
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
                 backend: FftBackend = "scipy") -> NDArray[np.float32]:
    """LE (eq. 7.3) summed over scales, min-max normalised to [0, 1] (all zeros on a flat image)."""
    energy = np.zeros(image.shape, np.float32)
    for fe, fo1, fo2 in monogenic(image, wavelengths_px, sigma_on_f, backend):
        energy += fe * fe + fo1 * fo1 + fo2 * fo2
    lo, hi = float(energy.min()), float(energy.max())
    if hi - lo <= 1e-12 * max(1.0, hi):
        return np.zeros(image.shape, np.float32)
    return ((energy - lo) / (hi - lo)).astype(np.float32)
