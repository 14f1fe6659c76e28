"""The monogenic signal and its local energy (Felsberg and Sommer 2001), with numpy FFTs.

A log-Gabor band-pass picks the scale of bone echoes (centre wavelength about 15 px, bandwidth
sigma/f0 = 0.41 in the seed authors' code); its Riesz transform gives the two odd components. The
local energy LE = f_e^2 + f_o1^2 + f_o2^2 (seed eq. 7.3) is high on coherent structures whatever their
phase (a bright line, an edge) and low in speckle of another scale: the "signal" of SNR.

The image is mirrored at its borders before the FFT so the periodic wrap of the transform does not
make the skin and the deep shadow meet (a margin of 0.8 wavelengths: at 15 px it changes LE by at most
0.04 against a 40 px margin, at the border, and 0.008 inside); the padded size is 7-smooth.

The transforms run in single precision (numpy >= 2 keeps float32 as float32) with pocketfft, through
``scipy.fft`` with one worker (``backend="scipy"``, the default) or ``numpy.fft`` (``"numpy"``, its
forward transform about twice as slow). One forward FFT; the three filtered spectra of every scale go
through one batched inverse, done as its two 1-D passes with the margin rows dropped between them
(the second pass then transforms ``rows`` lines, not ``rows + 2 pad``). The filters are cached per
(shape, wavelengths, bandwidth). At 256x256 on one core this takes about 0.7 of the time of the
three separate ``numpy.fft.irfft2`` calls it replaced and 0.8 of the same through ``scipy.fft``
(3.4 against 4.8 and 4.3 ms, interleaved), with the same output within float32 rounding
(tests/unit/test_augment_snr_reference.py keeps the three-``irfft2`` reference). The FFTs are then
about three quarters of it. What is left: a smaller padded size would change the output at the
borders; f_o1 + i f_o2 through one complex inverse (tried: its filter must be the Hermitian part
of the Riesz pair) was no faster, since a full-grid c2c costs what two half-grid c2r do; ducc0's
or MKL's (torch's) FFTs measured 20-25 % and 12 % faster here, not worth a dependency.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import lru_cache, partial
from typing import Any, Literal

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


def check_monogenic_args(image: NDArray[np.floating], wavelengths_px: tuple[float, ...], sigma_on_f: float) -> None:
    if image.ndim != 2:
        raise AugmentError(f"monogenic: expected a 2-D image, got shape {image.shape}")
    if not wavelengths_px or min(wavelengths_px) < 2.0:
        raise AugmentError(f"monogenic: wavelengths_px={wavelengths_px} must be non-empty and >= 2 px (Nyquist)")
    if not 0.0 < sigma_on_f < 1.0:
        raise AugmentError(f"monogenic: sigma_on_f={sigma_on_f} must lie in (0, 1)")


@lru_cache(maxsize=32)
def _filters(rows: int, cols: int, wavelengths_px: tuple[float, ...], sigma_on_f: float) -> NDArray[np.complex64]:
    """(3 * scales, rows, cols // 2 + 1), on the rfft grid: per scale the log-Gabor radial filter
    and its two Riesz-weighted copies (f_e, f_o1, f_o2). Read-only: it is shared by the cache."""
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
        out += [log_gabor + 0j, log_gabor * riesz1, log_gabor * riesz2]
    stack = np.stack(out).astype(np.complex64)
    stack.setflags(write=False)
    return stack


_CV_PADDABLE = (np.uint8, np.uint16, np.int16, np.float32, np.float64)


def _symmetric_pad(image: NDArray[Any], top: int, bottom: int, left: int, right: int) -> NDArray[np.float32]:
    """``np.pad(mode="symmetric")`` as float32; OpenCV's BORDER_REFLECT (the same "cba|abc") in the
    image's own dtype where the margins are smaller than the image, about 5x faster."""
    rows, cols = image.shape
    if max(top, bottom) < rows and max(left, right) < cols and image.dtype in _CV_PADDABLE:
        padded = cv2.copyMakeBorder(np.ascontiguousarray(image), top, bottom, left, right, cv2.BORDER_REFLECT)
        return np.asarray(padded).astype(np.float32, copy=False)
    return np.pad(image.astype(np.float32, copy=False), ((top, bottom), (left, right)), mode="symmetric")


def _components(image: NDArray[Any], wavelengths_px: tuple[float, ...], sigma_on_f: float,
                backend: FftBackend) -> tuple[NDArray[np.float32], slice]:
    """(3 * scales, rows, padded cols) float32 (f_e, f_o1, f_o2 per scale) and the slice of the
    image's columns in the last axis."""
    check_monogenic_args(image, wavelengths_px, sigma_on_f)
    rfft2: Callable[..., NDArray[Any]]
    ifft: Callable[..., NDArray[Any]]
    irfft: Callable[..., NDArray[Any]]
    if backend == "scipy":
        rfft2 = partial(scipy.fft.rfft2, workers=1)
        ifft = partial(scipy.fft.ifft, workers=1, overwrite_x=True)  # given temporaries only
        irfft = partial(scipy.fft.irfft, workers=1, overwrite_x=True)
    elif backend == "numpy":
        rfft2, ifft, irfft = np.fft.rfft2, np.fft.ifft, np.fft.irfft
    else:
        raise AugmentError(f"monogenic: backend={backend!r}: expected 'scipy' or 'numpy'")
    rows, cols = image.shape
    pad = math.ceil(0.8 * max(wavelengths_px))  # 12 px at 15: 256 -> 280, a fast size
    prow, pcol = smooth_length(rows + 2 * pad), smooth_length(cols + 2 * pad)
    top, left = (prow - rows) // 2, (pcol - cols) // 2
    padded = _symmetric_pad(image, top, prow - rows - top, left, pcol - cols - left)
    filtered = rfft2(padded)[None] * _filters(prow, pcol, tuple(float(w) for w in wavelengths_px), float(sigma_on_f))
    # irfft2 as its two passes: columns (all of them), then only the image's rows
    along_rows = ifft(filtered, axis=1)[:, top:top + rows]
    return np.asarray(irfft(along_rows, n=pcol, axis=2), np.float32), slice(left, left + cols)


def monogenic(image: NDArray[np.floating], wavelengths_px: tuple[float, ...] = (15.0,), sigma_on_f: float = 0.41,
              backend: FftBackend = "scipy") -> list[tuple[NDArray[np.float32], NDArray[np.float32],
                                                           NDArray[np.float32]]]:
    """(f_e, f_o1, f_o2) per scale, on the image's grid (float32)."""
    parts, keep = _components(image, wavelengths_px, sigma_on_f, backend)
    return [(parts[i, :, keep], parts[i + 1, :, keep], parts[i + 2, :, keep]) for i in range(0, len(parts), 3)]


def local_energy(image: NDArray[np.floating], wavelengths_px: tuple[float, ...] = (15.0,), sigma_on_f: float = 0.41,
                 backend: FftBackend = "scipy", downsample: int = 1) -> NDArray[np.float32]:
    """LE (eq. 7.3) summed over scales, min-max normalised to [0, 1] (all zeros on a flat image).

    ``downsample`` k > 1 computes it on the image shrunk k times (area average, wavelengths / k) and
    enlarges the result bilinearly: k^2 fewer FFT points for an envelope that is smooth at the scale
    of the wavelength (k = 2 at 15 px: correlation 0.98-0.99 with k = 1 on rig and real frames).
    """
    if downsample < 1:
        raise AugmentError(f"local_energy: downsample={downsample} must be >= 1")
    if image.ndim != 2:
        raise AugmentError(f"local_energy: expected a 2-D image, got shape {image.shape}")
    rows, cols = image.shape
    work = image
    if downsample > 1:
        small = (max(1, round(cols / downsample)), max(1, round(rows / downsample)))
        work = np.asarray(cv2.resize(image.astype(np.float32), small, interpolation=cv2.INTER_AREA), np.float32)
        wavelengths_px = tuple(w / downsample for w in wavelengths_px)
    parts, keep = _components(work, wavelengths_px, sigma_on_f, backend)
    np.square(parts, out=parts)
    energy = parts[0, :, keep] + parts[1, :, keep]
    for more in parts[2:]:
        energy += more[:, keep]
    if downsample > 1:
        energy = np.asarray(cv2.resize(energy, (cols, rows), interpolation=cv2.INTER_LINEAR), np.float32)
    lo, hi = float(energy.min()), float(energy.max())
    if hi - lo <= 1e-12 * max(1.0, hi):
        return np.zeros(image.shape, np.float32)
    energy -= np.float32(lo)
    energy *= np.float32(1.0 / (hi - lo))
    return energy
