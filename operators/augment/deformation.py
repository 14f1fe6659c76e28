"""Deformation by probe pressure (seed ch. 7.2.1, eq. 7.1, Algorithm 1).

Pushing the probe ``d_probe`` deeper compresses the soft tissue between the transducer and the bone
(taken as rigid) and leaves the bone and everything under it shifted towards the probe by
``d_probe``. In the bone's frame (eq. 7.1) the displacement is 0 at the bone and ``d_probe`` at the
skin, which would open a void under the transducer; in the probe's frame (Algorithm 1) it is 0 at the
skin, rising linearly to ``d_probe`` at the bone, and ``d_probe`` at and below it, so the image stays
filled. Columns with no bone get no displacement; the step at a bone's lateral ends is smoothed with
a half-Gaussian (sigma 50 px in the seed authors' code), the Gaussian term standing for the lateral
deformation.

The image is warped with a backward map (each output pixel reads its source), exactly: the bone
that sat at row ``y_b`` lands at ``y_b - d``; output rows above it read the compressed tissue
linearly (source row = y' * y_b / (y_b - d)); rows at and below read ``y' + d``. Bottom rows read
past the image and repeat its last row (shadow under bone).

The mask is moved by the same field, mapped forward: every labelled pixel lies at or below its
column's bone top (the bone *is* the label), where the field is the constant ``d``, so each label row
goes to row ``r - round(d)`` (half up), and no bone remains in the bottom rows. A backward
nearest-neighbour warp instead rounds each output row's source ``y' + d`` on its own: at a half-pixel
``d`` OpenCV rounds the ties half to even, reads every other source row twice and drops the others
(a 1-pixel label kept 14 of 28 pixels at d = 3.5 on a 64-row frame), and near the knee, where the
tissue is compressed up to 5x, it can step over the top label row. Moving rows whole keeps thin
labels and their thickness at any ``d``, within half a pixel of the image's (bilinear) bone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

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
class DeformationParams:
    d_probe_px: float
    edge_sigma_px: float = 50.0
    max_strain: float = 0.8


def bone_top_rows(bone: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Per column, the first (shallowest) bone row; -1 where the column has no bone."""
    top = np.argmax(bone, axis=0).astype(np.int64)
    top[~bone.any(axis=0)] = -1
    return top


def effective_d_probe_px(bone: NDArray[np.bool_], d_probe_px: float, max_strain: float = 0.8) -> float:
    """``d_probe`` limited so the tissue above the shallowest bone is compressed by at most
    ``max_strain`` (the probe cannot push through the bone): min(d, max_strain * min bone depth)."""
    top = bone_top_rows(bone)
    has = top >= 0
    if not has.any():
        return 0.0
    return float(min(d_probe_px, max_strain * float(top[has].min())))


def source_offset(bone: NDArray[np.bool_], d_probe_px: float, edge_sigma_px: float = 50.0,
                  max_strain: float = 0.8) -> NDArray[np.float32]:
    """The backward field B (rows, cols): output pixel (y, x) reads source row y + B(y, x).

    In a bone column B rises linearly from 0 at the skin to d at the bone's new depth (y_b - d) and
    is d below; a bone-free column blends its nearest bone columns on either side, damped by a
    half-Gaussian of its distance to them, so the field is continuous and each column monotone.
    """
    rows, cols = bone.shape
    d = effective_d_probe_px(bone, d_probe_px, max_strain)
    top = bone_top_rows(bone)
    has = top >= 0
    if d <= 0.0:
        return np.zeros((rows, cols), np.float32)
    knee = np.where(has, top - d, 1.0).astype(np.float32)  # the bone's row in the deformed image
    y = np.arange(rows, dtype=np.float32)[:, None]
    field = np.float32(d) * np.minimum(y / knee[None, :], np.float32(1.0))
    field[:, ~has] = 0.0
    if has.all():
        return field
    x = np.arange(cols)
    left = np.maximum.accumulate(np.where(has, x, -1))
    right = np.minimum.accumulate(np.where(has, x, cols)[::-1])[::-1]
    has_left, has_right = left >= 0, right < cols
    dist_left = np.where(has_left, x - left, 0).astype(np.float64)
    dist_right = np.where(has_right, right - x, 0).astype(np.float64)
    two_var = 2.0 * max(edge_sigma_px, 1e-6) ** 2
    g_left = np.where(has_left, np.exp(-dist_left**2 / two_var), 0.0)
    g_right = np.where(has_right, np.exp(-dist_right**2 / two_var), 0.0)
    both = has_left & has_right
    t = np.where(both, dist_left / np.maximum(dist_left + dist_right, 1.0), np.where(has_left, 0.0, 1.0))
    envelope = np.maximum(g_left, g_right)
    w_left = np.where(has, 1.0, envelope * (1.0 - t)).astype(np.float32)
    w_right = np.where(has, 0.0, envelope * t).astype(np.float32)
    blended = (field[:, np.clip(left, 0, cols - 1)] * w_left + field[:, np.clip(right, 0, cols - 1)] * w_right)
    return np.where(has[None, :], field, blended).astype(np.float32)


def shift_mask_up(mask: NDArray[Any], d_px: float) -> NDArray[Any]:
    """The mask moved up by ``d_px`` rounded half up, whole rows, zeros entering at the bottom."""
    shift = math.floor(d_px + 0.5)
    out = np.zeros_like(mask)
    if shift < mask.shape[0]:
        out[: mask.shape[0] - shift] = mask[shift:]
    return out


def deform(image: Image, mask: Mask, params: DeformationParams) -> tuple[Image, Mask]:
    """Image and mask moved by the same field (image bilinear backward map, mask rows forward)."""
    check_image(image)
    check_mask(image, mask)
    bone = bone_of(mask, "deformation")
    if params.d_probe_px < 0:
        raise AugmentError(f"deformation: d_probe_px={params.d_probe_px} < 0 (the probe pushes, it does not pull)")
    offset = source_offset(bone, params.d_probe_px, params.edge_sigma_px, params.max_strain)
    if not offset.any():
        return image.copy(), None if mask is None else mask.copy()
    rows, cols = image.shape
    map_y = np.arange(rows, dtype=np.float32)[:, None] + offset
    map_x = np.ascontiguousarray(np.broadcast_to(np.arange(cols, dtype=np.float32)[None, :], (rows, cols)))
    warped = cv2.remap(as_float(image), map_x, map_y, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    assert mask is not None  # bone_of checked it
    return like(warped, image), shift_mask_up(mask, effective_d_probe_px(bone, params.d_probe_px, params.max_strain))


@register
@dataclass(frozen=True)
class Deformation(Transform):
    """Probe-pressure deformation; ``d_probe_px`` drawn uniformly (seed Table 7.1: 30-100 px)."""

    name = "deformation"
    needs_bone = True
    p: float = 0.25
    d_probe_px: tuple[float, float] = (30.0, 100.0)
    edge_sigma_px: float = 50.0
    max_strain: float = 0.8

    def validate(self) -> None:
        in_range(self.name, "d_probe_px", self.d_probe_px, 0.0, 1e4)
        if not 0.0 < self.max_strain < 1.0:
            raise AugmentError(f"{self.name}: max_strain={self.max_strain} must lie in (0, 1)")
        if self.edge_sigma_px <= 0:
            raise AugmentError(f"{self.name}: edge_sigma_px={self.edge_sigma_px} must be > 0")

    def draw(self, rng: np.random.Generator) -> DeformationParams:
        return DeformationParams(uniform(rng, self.d_probe_px), self.edge_sigma_px, self.max_strain)

    def apply(self, image: Image, mask: Mask, params: DeformationParams) -> tuple[Image, Mask]:
        return deform(image, mask, params)
