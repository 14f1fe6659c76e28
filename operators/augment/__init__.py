"""Physics-inspired ultrasound augmentation (seed ch. 7): deformation by probe pressure,
reverberation, SNR modification, and the classical baseline, for training and as a stream operator.

Every transform draws its parameters in one step (``draw(rng) -> Params``) and applies them in a
pure function (``apply(image, mask, params) -> (image, mask)``); ``Compose`` chains them with their
probabilities. Images are 2-D grey arrays with rows = depth from the transducer face; the mask is the
bone label (> 0 is bone), warped with the image wherever the geometry changes.

    rng = np.random.default_rng(7)
    out = physics_pipeline(on_no_bone="skip")(image, mask, rng)   # out.image, out.mask, out.applied
"""

from __future__ import annotations

from operators.augment.base import (
    REGISTRY,
    AugmentError,
    AugmentResult,
    Compose,
    Draw,
    NoBoneError,
    NoBonePolicy,
    Transform,
    make_transform,
    parameters,
)
from operators.augment.classical import (
    Brightness,
    BrightnessParams,
    FlipParams,
    HorizontalFlip,
    Rotation,
    RotationParams,
    Scaling,
    ScalingParams,
    Shearing,
    ShearingParams,
    Translation,
    TranslationParams,
    VerticalFlip,
)
from operators.augment.dataset import AugmentedDataset
from operators.augment.deformation import Deformation, DeformationParams, deform, effective_d_probe_px
from operators.augment.monogenic import local_energy, monogenic
from operators.augment.reverberation import Reverberation, ReverberationParams, reverberate
from operators.augment.snr import Snr, SnrParams, modify_snr

PHYSICS = ("deformation", "reverberation", "snr")
CLASSICAL = ("rotation", "translation", "scaling", "shearing", "brightness", "hflip")
"""The seed's classical baseline; ``vflip`` is left out on purpose (physically wrong, ch. 7.1.2)."""


def physics_pipeline(on_no_bone: NoBonePolicy = "error") -> Compose:
    """Deformation, reverberation and SNR, each with p 0.25 (the seed authors' setting)."""
    return Compose.from_names(PHYSICS, on_no_bone)


def classical_pipeline() -> Compose:
    return Compose.from_names(CLASSICAL)


__all__ = [
    "CLASSICAL",
    "PHYSICS",
    "REGISTRY",
    "AugmentError",
    "AugmentResult",
    "AugmentedDataset",
    "Brightness",
    "BrightnessParams",
    "Compose",
    "Deformation",
    "DeformationParams",
    "Draw",
    "FlipParams",
    "HorizontalFlip",
    "NoBoneError",
    "Reverberation",
    "ReverberationParams",
    "Rotation",
    "RotationParams",
    "Scaling",
    "ScalingParams",
    "Shearing",
    "ShearingParams",
    "Snr",
    "SnrParams",
    "Transform",
    "Translation",
    "TranslationParams",
    "VerticalFlip",
    "classical_pipeline",
    "deform",
    "effective_d_probe_px",
    "local_energy",
    "make_transform",
    "modify_snr",
    "monogenic",
    "parameters",
    "physics_pipeline",
    "reverberate",
]
