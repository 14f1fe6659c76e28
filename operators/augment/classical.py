"""Classical augmentations (seed ch. 7.1.2, Fig. 7.2, Table 7.1), the baseline the physics beats.

Ranges follow Table 7.1 as the seed authors' code ran them (torchvision RandomAffine and ColorJitter
arguments): rotation -10..10 degrees, translation up to 0.2 of the width and height, scaling "1, 1"
(scale fixed at 1, i.e. none: widen it with ``scale=(0.9, 1.1)``), shearing "1, 1" (read here as
-1..1 degrees on each axis), brightness 0.2 (a factor in 0.8..1.2), horizontal flip with p 0.3.

Rotation, translation, scaling and shearing move the image against a fixed transducer and leave
black voids where no tissue was imaged (the seed's criticism). A horizontal flip is a 180-degree turn
of the probe and physically sound; a vertical flip puts the transducer at the bottom, with the
shadow between it and the reflector, which no scan can produce: it exists for comparison only and is
in no default pipeline. Image bilinear, mask nearest, outside filled with 0.
"""

from __future__ import annotations

import math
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
    check_image,
    check_mask,
    in_range,
    like,
    register,
    uniform,
)


def centred(matrix: NDArray[np.float64], rows: int, cols: int) -> NDArray[np.float64]:
    """A 2x2 linear map acting about the image centre, as cv2's 2x3 forward matrix."""
    c = np.array([(cols - 1) / 2.0, (rows - 1) / 2.0])
    return np.hstack([matrix, (c - matrix @ c)[:, None]])


def warp_affine(image: Image, mask: Mask, forward: NDArray[np.float64]) -> tuple[Image, Mask]:
    check_image(image)
    check_mask(image, mask)
    rows, cols = image.shape
    out = cv2.warpAffine(as_float(image), forward, (cols, rows), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    out_mask = None
    if mask is not None:
        m = mask if mask.dtype in (np.uint8, np.uint16, np.float32) else mask.astype(np.uint8)
        out_mask = cv2.warpAffine(m, forward, (cols, rows), flags=cv2.INTER_NEAREST,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(mask.dtype)
    return like(out, image), out_mask


@dataclass(frozen=True)
class RotationParams:
    angle_deg: float


@dataclass(frozen=True)
class TranslationParams:
    dx_frac: float
    dy_frac: float


@dataclass(frozen=True)
class ScalingParams:
    scale: float


@dataclass(frozen=True)
class ShearingParams:
    shear_x_deg: float
    shear_y_deg: float


@dataclass(frozen=True)
class BrightnessParams:
    factor: float


@dataclass(frozen=True)
class FlipParams:
    """A flip has nothing to draw."""


def rotate(image: Image, mask: Mask, params: RotationParams) -> tuple[Image, Mask]:
    a = math.radians(params.angle_deg)  # counter-clockwise on screen for a positive angle
    rot = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    return warp_affine(image, mask, centred(rot, *image.shape))


def translate(image: Image, mask: Mask, params: TranslationParams) -> tuple[Image, Mask]:
    rows, cols = image.shape
    forward = np.array([[1.0, 0.0, params.dx_frac * cols], [0.0, 1.0, params.dy_frac * rows]])
    return warp_affine(image, mask, forward)


def scale(image: Image, mask: Mask, params: ScalingParams) -> tuple[Image, Mask]:
    if params.scale <= 0:
        raise AugmentError(f"scaling: scale={params.scale} must be > 0")
    return warp_affine(image, mask, centred(np.eye(2) * params.scale, *image.shape))


def shear(image: Image, mask: Mask, params: ShearingParams) -> tuple[Image, Mask]:
    sx, sy = math.tan(math.radians(params.shear_x_deg)), math.tan(math.radians(params.shear_y_deg))
    return warp_affine(image, mask, centred(np.array([[1.0, sx], [sy, 1.0]]), *image.shape))


def brighten(image: Image, mask: Mask, params: BrightnessParams) -> tuple[Image, Mask]:
    check_image(image)
    check_mask(image, mask)
    if params.factor < 0:
        raise AugmentError(f"brightness: factor={params.factor} must be >= 0")
    return like(as_float(image) * np.float32(params.factor), image), None if mask is None else mask.copy()


def hflip(image: Image, mask: Mask, params: FlipParams) -> tuple[Image, Mask]:
    check_image(image)
    check_mask(image, mask)
    return image[:, ::-1].copy(), None if mask is None else mask[:, ::-1].copy()


def vflip(image: Image, mask: Mask, params: FlipParams) -> tuple[Image, Mask]:
    check_image(image)
    check_mask(image, mask)
    return image[::-1].copy(), None if mask is None else mask[::-1].copy()


@register
@dataclass(frozen=True)
class Rotation(Transform):
    """Rotation about the image centre (Table 7.1: -10..10 degrees)."""

    name = "rotation"
    angle_deg: tuple[float, float] = (-10.0, 10.0)

    def validate(self) -> None:
        in_range(self.name, "angle_deg", self.angle_deg, -180.0, 180.0)

    def draw(self, rng: np.random.Generator) -> RotationParams:
        return RotationParams(uniform(rng, self.angle_deg))

    def apply(self, image: Image, mask: Mask, params: RotationParams) -> tuple[Image, Mask]:
        return rotate(image, mask, params)


@register
@dataclass(frozen=True)
class Translation(Transform):
    """Shift by a fraction of the width and height (Table 7.1: up to 0.2, 0.2)."""

    name = "translation"
    dx_frac: tuple[float, float] = (-0.2, 0.2)
    dy_frac: tuple[float, float] = (-0.2, 0.2)

    def validate(self) -> None:
        in_range(self.name, "dx_frac", self.dx_frac, -1.0, 1.0)
        in_range(self.name, "dy_frac", self.dy_frac, -1.0, 1.0)

    def draw(self, rng: np.random.Generator) -> TranslationParams:
        return TranslationParams(uniform(rng, self.dx_frac), uniform(rng, self.dy_frac))

    def apply(self, image: Image, mask: Mask, params: TranslationParams) -> tuple[Image, Mask]:
        return translate(image, mask, params)


@register
@dataclass(frozen=True)
class Scaling(Transform):
    """Isotropic zoom about the centre (Table 7.1 "1, 1": fixed at 1 unless widened)."""

    name = "scaling"
    scale: tuple[float, float] = (1.0, 1.0)

    def validate(self) -> None:
        in_range(self.name, "scale", self.scale, 0.05, 20.0)

    def draw(self, rng: np.random.Generator) -> ScalingParams:
        return ScalingParams(uniform(rng, self.scale))

    def apply(self, image: Image, mask: Mask, params: ScalingParams) -> tuple[Image, Mask]:
        return scale(image, mask, params)


@register
@dataclass(frozen=True)
class Shearing(Transform):
    """Shear about the centre on both axes (Table 7.1 "1, 1": -1..1 degrees each)."""

    name = "shearing"
    shear_x_deg: tuple[float, float] = (-1.0, 1.0)
    shear_y_deg: tuple[float, float] = (-1.0, 1.0)

    def validate(self) -> None:
        in_range(self.name, "shear_x_deg", self.shear_x_deg, -80.0, 80.0)
        in_range(self.name, "shear_y_deg", self.shear_y_deg, -80.0, 80.0)

    def draw(self, rng: np.random.Generator) -> ShearingParams:
        return ShearingParams(uniform(rng, self.shear_x_deg), uniform(rng, self.shear_y_deg))

    def apply(self, image: Image, mask: Mask, params: ShearingParams) -> tuple[Image, Mask]:
        return shear(image, mask, params)


@register
@dataclass(frozen=True)
class Brightness(Transform):
    """Intensity times a factor (Table 7.1 brightness 0.2: 0.8..1.2), clipped to the dtype."""

    name = "brightness"
    factor: tuple[float, float] = (0.8, 1.2)

    def validate(self) -> None:
        in_range(self.name, "factor", self.factor, 0.0, 10.0)

    def draw(self, rng: np.random.Generator) -> BrightnessParams:
        return BrightnessParams(uniform(rng, self.factor))

    def apply(self, image: Image, mask: Mask, params: BrightnessParams) -> tuple[Image, Mask]:
        return brighten(image, mask, params)


@register
@dataclass(frozen=True)
class HorizontalFlip(Transform):
    """Mirror left-right: the probe turned by 180 degrees (p 0.3 in the seed authors' code)."""

    name = "hflip"
    p: float = 0.3

    def draw(self, rng: np.random.Generator) -> FlipParams:
        return FlipParams()

    def apply(self, image: Image, mask: Mask, params: FlipParams) -> tuple[Image, Mask]:
        return hflip(image, mask, params)


@register
@dataclass(frozen=True)
class VerticalFlip(Transform):
    """Mirror top-bottom. PHYSICALLY WRONG (seed ch. 7.1.2): the shadow then lies between the
    transducer and the reflector. Kept to show and measure what an unphysical augmentation does."""

    name = "vflip"
    p: float = 0.3

    def draw(self, rng: np.random.Generator) -> FlipParams:
        return FlipParams()

    def apply(self, image: Image, mask: Mask, params: FlipParams) -> tuple[Image, Mask]:
        return vflip(image, mask, params)
