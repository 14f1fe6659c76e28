"""The monogenic signal and its local energy (Felsberg and Sommer 2001), with numpy FFTs.

A log-Gabor band-pass picks the scale of bone echoes (centre wavelength about 15 px, bandwidth
sigma/f0 = 0.41 in the seed authors' code); its Riesz transform gives the two odd components. The
local energy LE = f_e^2 + f_o1^2 + f_o2^2 (seed eq. 7.3) is high on coherent structures whatever their
phase (a bright line, an edge) and low in speckle of another scale: the "signal" of SNR.

The image is mirrored at its borders before the FFT so the periodic wrap of the transform does not
make the skin and the deep shadow meet; the padded size is 5-smooth (fast for pocketfft).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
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


@lru_cache(maxsize=32)
def _filters(rows: int, cols: int, wavelengths_px: tuple[float, ...], sigma_on_f: float
             ) -> tuple[tuple[NDArray[np.float64], NDArray[np.complex128], NDArray[np.complex128]], ...]:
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
        out.append((log_gabor, log_gabor * riesz1, log_gabor * riesz2))
    return tuple(out)


def monogenic(image: NDArray[np.floating], wavelengths_px: tuple[float, ...] = (15.0,), sigma_on_f: float = 0.41
              ) -> list[tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]]:
    """(f_e, f_o1, f_o2) per scale, on the image's grid."""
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
    padded = np.pad(image.astype(np.float64, copy=False), ((top, prow - rows - top), (left, pcol - cols - left)),
                    mode="symmetric")
    spectrum = np.fft.rfft2(padded)
    crop = (slice(top, top + rows), slice(left, left + cols))
    parts = []
    for even, odd1, odd2 in _filters(prow, pcol, tuple(float(w) for w in wavelengths_px), float(sigma_on_f)):
        parts.append(tuple(np.fft.irfft2(spectrum * f, s=(prow, pcol))[crop] for f in (even, odd1, odd2)))
    return parts  # type: ignore[return-value]


def local_energy(image: NDArray[np.floating], wavelengths_px: tuple[float, ...] = (15.0,), sigma_on_f: float = 0.41
                 ) -> NDArray[np.float32]:
    """LE (eq. 7.3) summed over scales, min-max normalised to [0, 1] (all zeros on a flat image)."""
    energy = sum(fe**2 + fo1**2 + fo2**2 for fe, fo1, fo2 in monogenic(image, wavelengths_px, sigma_on_f))
    energy = np.asarray(energy)
    lo, hi = float(energy.min()), float(energy.max())
    if hi - lo <= 1e-12 * max(1.0, hi):
        return np.zeros(image.shape, np.float32)
    return ((energy - lo) / (hi - lo)).astype(np.float32)
