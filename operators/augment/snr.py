"""SNR modification (seed ch. 7.2.3, eq. 7.3, Fig. 7.5).

The local energy LE of the monogenic signal (min-max normalised) says how much of each pixel is
coherent signal. That share of the image is scaled by ``i_b`` in bone and ``i_bg`` in the background,
the rest is kept:

    out = image * ((1 - LE) + LE * (i_b * W_b + i_bg * (1 - W_b)))

with W_b the bone label, dilated by ``bone_margin_px`` (the echo around the labelled surface) and
softened. i_b = i_bg = 1 is the identity; i_b > i_bg raises the bone against the background, and
i_b < i_bg lowers it. Table 7.1 draws both from 0.7-1.4.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from operators.augment.base import (
    AugmentError,
    Image,
    Mask,
    Transform,
    bone_of,
    check_image,
    check_mask,
    in_range,
    like,
    register,
    uniform,
)
from operators.augment.monogenic import local_energy


@dataclass(frozen=True)
class SnrParams:
    i_b: float
    i_bg: float
    wavelengths_px: tuple[float, ...] = (15.0,)
    sigma_on_f: float = 0.41
    bone_margin_px: int = 3
    le_downsample: int = 1


def bone_box(bone: NDArray[np.bool_], reach_px: int) -> tuple[slice, slice] | None:
    """The bone's bounding box grown by ``reach_px`` (clipped to the image); None without bone."""
    x, y, width, height = cv2.boundingRect(np.ascontiguousarray(bone).view(np.uint8))
    if width == 0:
        return None
    rows, cols = bone.shape
    return (slice(max(0, y - reach_px), min(rows, y + height + reach_px)),
            slice(max(0, x - reach_px), min(cols, x + width + reach_px)))


@lru_cache(maxsize=16)
def _disc(radius_px: int) -> NDArray[np.uint8]:
    return np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1)))


def bone_weight_in_box(bone: NDArray[np.bool_], margin_px: int) -> tuple[NDArray[np.float32], tuple[slice, slice]]:
    """The bone label grown by ``margin_px`` and softened over about half that, in [0, 1], computed
    only in the box where it is not 0: (weight in the box, the box). The box reaches past the bone
    by the dilation and twice the blur radius, so the blur's mirrored border inside it reads zeros as
    the whole image's would: the same values as on the whole image, in a fraction of the time."""
    if margin_px <= 0:
        return bone.astype(np.float32), (slice(None), slice(None))
    sigma = max(margin_px / 2.0, 0.5)
    ksize = round(8.0 * sigma + 1.0) | 1  # what OpenCV picks itself for float32 at this sigma
    box = bone_box(bone, margin_px + 2 * (ksize // 2) + 1)
    if box is None:
        return np.zeros((0, 0), np.float32), (slice(0, 0), slice(0, 0))
    grown = cv2.dilate(np.ascontiguousarray(bone[box]).view(np.uint8), _disc(margin_px)).astype(np.float32)
    return np.asarray(cv2.GaussianBlur(grown, (ksize, ksize), sigma), np.float32), box  # stays in [0, 1]


def bone_weight(bone: NDArray[np.bool_], margin_px: int) -> NDArray[np.float32]:
    """The bone label grown by ``margin_px`` and softened over about half that, in [0, 1]."""
    weight, box = bone_weight_in_box(bone, margin_px)
    out = np.zeros(bone.shape, np.float32)
    out[box] = weight
    return out


def snr_gain(image: Image, bone: NDArray[np.bool_], params: SnrParams) -> NDArray[np.float32]:
    """1 + LE * (i_b W_b + i_bg (1 - W_b) - 1), as ((W_b (i_b - i_bg) + (i_bg - 1)) LE) + 1 in float32;
    outside the bone's box, where W_b = 0, as (i_bg - 1) LE + 1 (the same numbers)."""
    le = local_energy(image, params.wavelengths_px, params.sigma_on_f, downsample=params.le_downsample)
    weight, box = bone_weight_in_box(bone, params.bone_margin_px)
    gain = le * np.float32(params.i_bg - 1.0)
    weight *= np.float32(params.i_b - params.i_bg)
    weight += np.float32(params.i_bg - 1.0)
    weight *= le[box]
    gain[box] = weight
    gain += np.float32(1.0)
    return gain


def modify_snr(image: Image, mask: Mask, params: SnrParams) -> tuple[Image, Mask]:
    check_image(image)
    check_mask(image, mask)
    bone = bone_of(mask, "snr")
    if params.i_b < 0 or params.i_bg < 0:
        raise AugmentError(f"snr: i_b={params.i_b}, i_bg={params.i_bg} must be >= 0")
    if params.i_b == 1.0 and params.i_bg == 1.0:
        return image.copy(), None if mask is None else mask.copy()
    out = snr_gain(image, bone, params)
    np.multiply(out, image, out=out, casting="unsafe")  # float32 = float32 * image, no float copy of it
    if image.dtype.kind in "ui":  # like(), in place on our own temporary
        info = np.iinfo(image.dtype)
        np.clip(np.rint(out, out=out), info.min, info.max, out=out)
        return out.astype(image.dtype), None if mask is None else mask.copy()
    return like(out, image), None if mask is None else mask.copy()


@register
@dataclass(frozen=True)
class Snr(Transform):
    """Bone and background energy scaled by i_b and i_bg, each drawn uniformly (Table 7.1: 0.7-1.4)."""

    name = "snr"
    needs_bone = True
    p: float = 0.25
    i_b: tuple[float, float] = (0.7, 1.4)
    i_bg: tuple[float, float] = (0.7, 1.4)
    wavelength_px: float = 15.0
    sigma_on_f: float = 0.41
    bone_margin_px: int = 3
    le_downsample: int = 1
    """2 computes the local energy at half resolution: about 2x faster, LE correlation 0.98 (see monogenic)."""

    def validate(self) -> None:
        in_range(self.name, "i_b", self.i_b, 0.0, 10.0)
        in_range(self.name, "i_bg", self.i_bg, 0.0, 10.0)
        if (self.wavelength_px < 2.0 * self.le_downsample or not 0.0 < self.sigma_on_f < 1.0
                or self.bone_margin_px < 0 or self.le_downsample < 1):
            raise AugmentError(f"{self.name}: wavelength_px >= 2 * le_downsample, 0 < sigma_on_f < 1, "
                               f"bone_margin_px >= 0, le_downsample >= 1 needed, got {self.wavelength_px}, "
                               f"{self.sigma_on_f}, {self.bone_margin_px}, {self.le_downsample}")

    def draw(self, rng: np.random.Generator) -> SnrParams:
        return SnrParams(uniform(rng, self.i_b), uniform(rng, self.i_bg), (self.wavelength_px,), self.sigma_on_f,
                         self.bone_margin_px, self.le_downsample)

    def apply(self, image: Image, mask: Mask, params: SnrParams) -> tuple[Image, Mask]:
        return modify_snr(image, mask, params)
