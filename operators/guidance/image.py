"""Where the spinous process lies across a transverse frame: a pure function on the B-mode image.

In a transverse view over a vertebra the spinous process is the shallowest bone: a bright tip just
under the soft tissue and, under it, an acoustic shadow a few millimetres wide that the deeper
laminae and the gaps' soft tissue do not cast at that depth.  The darkest run of columns in a
shallow depth band is therefore the process; its centre, from the middle column, is the lateral
offset the servo removes (seed Fig. 4.4: image feature -> displacement of the controller's target).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


class ImageError(ValueError):
    """A frame or geometry the offset cannot be computed on: says which and why."""


@dataclass(frozen=True)
class LateralOffset:
    """``offset_m`` along the array (probe x, + towards higher columns) of the shadow's centre;
    ``contrast`` how much darker the shadow is than the band's median (0..1 of the median)."""

    offset_m: float
    column: float
    width_m: float
    contrast: float


def _box_blur_1d(x: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    if k <= 1:
        return x
    kernel = np.ones(k) / k
    padded = np.pad(x, (k // 2, k - 1 - k // 2), mode="edge")
    return np.convolve(padded, kernel, mode="valid")


def spinous_lateral_offset(image: NDArray[np.uint8], *, lateral_spacing_m: float, axial_spacing_m: float,
                           band_top_m: float = 0.004, band_bottom_m: float = 0.030,
                           min_contrast: float = 0.25, min_width_m: float = 0.003,
                           max_width_m: float = 0.025) -> LateralOffset | None:
    """The spinous process's lateral offset in a transverse B-mode ``image`` (rows = depth, columns =
    scanlines), or None when no shadow of a process stands out (a gap, no contact, a blank frame).

    Per column, the mean intensity in the depth band ``[band_top_m, band_bottom_m]`` below the face;
    the shadow is the widest-and-darkest contiguous run of columns at least ``min_contrast`` of the
    band's median darker than that median, ``min_width_m`` to ``max_width_m`` wide and not touching
    the image's edge (where an uncoupled face leaves black columns); its
    darkness-weighted centre gives the offset."""
    img = np.asarray(image)
    if img.ndim != 2 or img.shape[0] < 8 or img.shape[1] < 8:
        raise ImageError(f"image: expected a 2-D B-mode frame of at least 8 x 8, got shape {img.shape}")
    if not (1e-7 < lateral_spacing_m < 1 and 1e-7 < axial_spacing_m < 1):
        raise ImageError(f"pixel spacing must be 0.1 um to 1 m, got lateral {lateral_spacing_m}, "
                         f"axial {axial_spacing_m}")
    r0 = round(band_top_m / axial_spacing_m)
    r1 = min(img.shape[0], round(band_bottom_m / axial_spacing_m))
    if r1 - r0 < 4:
        raise ImageError(f"depth band {band_top_m * 1e3:.1f}-{band_bottom_m * 1e3:.1f} mm holds {r1 - r0} rows of "
                         f"{axial_spacing_m * 1e3:.3f} mm: too few")
    profile = img[r0:r1].astype(np.float64).mean(axis=0)
    profile = _box_blur_1d(profile, min(img.shape[1], max(1, round(0.001 / lateral_spacing_m))))
    median = float(np.median(profile))
    if median <= 1.0:
        return None
    darkness = np.clip((median - profile) / median, 0.0, None)
    dark = np.concatenate([[False], darkness >= min_contrast, [False]])
    edges = np.flatnonzero(np.diff(dark.astype(np.int8)))
    best: tuple[float, int, int] | None = None
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        width_m = (b - a) * lateral_spacing_m
        if not min_width_m <= width_m <= max_width_m or a == 0 or b == len(darkness):
            continue  # a run at the image's edge is the face off the skin there, not bone
        score = float(darkness[a:b].sum())
        if best is None or score > best[0]:
            best = (score, int(a), int(b))
    if best is None:
        return None
    _, a, b = best
    w = darkness[a:b]
    column = float((w * np.arange(a, b)).sum() / w.sum())
    centre = 0.5 * (img.shape[1] - 1)
    return LateralOffset(offset_m=(column - centre) * lateral_spacing_m, column=column,
                         width_m=(b - a) * lateral_spacing_m, contrast=float(w.max()))
