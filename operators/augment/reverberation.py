"""Reverberation (seed ch. 7.2.2, eq. 7.2).

An echo from a strong reflector at depth y_c that bounces off the transducer face and returns shows
as a ghost reflector at 2 y_c (eq. 7.2: Delta_r = 2 Delta). The bone patch around the bone centroid is
cut out with a soft weight (the bone label blurred: 45 px kernel, sigma 20 in the seed authors'
code, normalised to a peak of 1), moved down by y_c so it lands at 2 y_c, and merged:

    out = (1 - w_r) * image + w_r * echo,    w_r = r_i * (soft bone weight, moved down by y_c)

with ``r_i`` the reverberation intensity (Table 7.1: 0.5-0.9). The mask is unchanged: a ghost is
not bone. Depth is measured from row 0, the transducer face (the probe frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from operators.augment.base import (
    AugmentError,
    Image,
    Mask,
    Transform,
    as_float,
    bone_of,
    check_image,
    check_mask,
    in_range,
    like,
    register,
    uniform,
)


@dataclass(frozen=True)
class ReverberationParams:
    r_i: float
    blur_ksize_px: int = 45
    blur_sigma_px: float = 20.0


def bone_centroid_row(bone: NDArray[np.bool_]) -> float:
    """The bone's centroid depth y_c in rows from the transducer face."""
    rows = np.nonzero(bone)[0]
    return float(rows.mean())


def shift_down(array: NDArray[np.float32], rows: int) -> NDArray[np.float32]:
    """``array`` moved ``rows`` rows deeper; rows moved past the bottom are lost, the top filled with 0."""
    out = np.zeros_like(array)
    if rows < array.shape[0]:
        out[rows:] = array[: array.shape[0] - rows]
    return out


def reverberation_weight(bone: NDArray[np.bool_], params: ReverberationParams) -> tuple[NDArray[np.float32], int]:
    """w_r (rows, cols) and the shift y_c (rows) it was moved by."""
    k = int(params.blur_ksize_px) | 1  # odd kernel
    soft = np.asarray(cv2.GaussianBlur(bone.astype(np.float32), (k, k), params.blur_sigma_px), np.float32)
    soft = soft * np.float32(1.0 / soft.max())
    shift = round(bone_centroid_row(bone))
    return np.float32(params.r_i) * shift_down(soft, shift), shift


def reverberate(image: Image, mask: Mask, params: ReverberationParams) -> tuple[Image, Mask]:
    check_image(image)
    check_mask(image, mask)
    bone = bone_of(mask, "reverberation")
    if not 0.0 <= params.r_i <= 1.0:
        raise AugmentError(f"reverberation: r_i={params.r_i} must lie in [0, 1] (it weights a convex merge)")
    if params.r_i == 0.0:
        return image.copy(), None if mask is None else mask.copy()
    img = as_float(image)
    w, shift = reverberation_weight(bone, params)
    out = img + w * (shift_down(img, shift) - img)
    return like(out, image), None if mask is None else mask.copy()


@register
@dataclass(frozen=True)
class Reverberation(Transform):
    """A ghost of the bone at twice its depth; ``r_i`` drawn uniformly (Table 7.1: 0.5-0.9)."""

    name = "reverberation"
    needs_bone = True
    p: float = 0.25
    r_i: tuple[float, float] = (0.5, 0.9)
    blur_ksize_px: int = 45
    blur_sigma_px: float = 20.0

    def validate(self) -> None:
        in_range(self.name, "r_i", self.r_i, 0.0, 1.0)
        if self.blur_ksize_px < 1 or self.blur_sigma_px <= 0:
            raise AugmentError(f"{self.name}: blur_ksize_px >= 1 and blur_sigma_px > 0 needed, got "
                               f"{self.blur_ksize_px}, {self.blur_sigma_px}")

    def draw(self, rng: np.random.Generator) -> ReverberationParams:
        return ReverberationParams(uniform(rng, self.r_i), self.blur_ksize_px, self.blur_sigma_px)

    def apply(self, image: Image, mask: Mask, params: ReverberationParams) -> tuple[Image, Mask]:
        return reverberate(image, mask, params)
