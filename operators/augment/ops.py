"""The augmentations as a stream operator: perturb a live or replayed image stream so a downstream
operator's robustness can be tested without new data.

``image`` (sensor_msgs/Image) in, optionally with ``bone_mask`` (the rig's emulator publishes both,
``us/image`` and ``us/bone_mask``, at the same stamp); the augmented ``image`` and warped
``bone_mask`` out with the input's header. Frames are paired by stamp: the runtime delivers inputs
in stamp order and, at equal stamps, ``image`` before ``bone_mask``, so an image whose mask has not
come by the time a later stamp arrives never gets one and is augmented without it. The parameters
come from ``ctx.rng``: the same flow seed gives the same perturbed stream.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from operators.augment.base import AugmentError, Compose, make_transform
from sonoflow.messages import Image, array_from_image, image_from_array, stamp_ns_of
from sonoflow.operator import Context, Operator, Yields


class TransformSpec(BaseModel):
    """One transform: its name, probability (default: the transform's own) and parameter overrides
    (a number fixes a range, a pair sets it), e.g. ``{name: deformation, p: 1, params: {d_probe_px: [50, 150]}}``."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    name: str
    p: float | None = Field(None, ge=0.0, le=1.0)
    params: dict[str, float | list[float]] = Field(default_factory=dict)

    def build(self) -> Any:
        overrides: dict[str, Any] = dict(self.params)
        if self.p is not None:
            overrides["p"] = self.p
        return make_transform(self.name, **overrides)


def grey(pixels: np.ndarray) -> np.ndarray:
    """A 2-D image from mono or rgb(a) pixels (colour: the rounded mean of r, g, b, same dtype)."""
    if pixels.ndim == 2:
        return pixels
    return np.rint(pixels[..., :3].mean(axis=2)).astype(pixels.dtype)


class AugmentOperator(Operator):
    """Applies the configured transforms to each frame (and its bone mask, when paired)."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        transforms: list[TransformSpec] = Field(
            default_factory=lambda: [TransformSpec(name=n, p=None) for n in ("deformation", "reverberation", "snr")])
        with_mask: bool = Field(True, description="wait for a bone_mask at each image's stamp (else images only)")
        on_no_bone: Literal["skip", "error"] = Field(
            "skip", description="a physics transform on a frame without bone: skip it (counted), or fail")

        @field_validator("transforms")
        @classmethod
        def _buildable(cls, specs: list[TransformSpec]) -> list[TransformSpec]:
            for i, spec in enumerate(specs):
                try:
                    spec.build()
                except AugmentError as exc:
                    raise ValueError(f"transforms[{i}]: {exc}") from exc
            return specs

    inputs = {"image": Image, "bone_mask": Image}
    outputs = {"image": Image, "bone_mask": Image}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.compose = Compose(tuple(spec.build() for spec in cfg.transforms), cfg.on_no_bone)
        self._pending: dict[int, Any] = {}
        self.frames = 0
        self.unpaired_images = 0
        self.dropped_masks = 0
        self.skipped: Counter[str] = Counter()

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if port == "image" and not ctx.config.with_mask:
            yield from self._augment(msg, None, ctx)
            return
        yield from self._flush_before(stamp_ns, ctx)
        if port == "image":
            self._pending[stamp_ns] = msg
            return
        if not ctx.config.with_mask:
            return
        image = self._pending.pop(stamp_ns, None)
        if image is None:
            self.dropped_masks += 1
            ctx.log.warning("bone_mask at %d ns has no image at its stamp: dropped (%d so far)",
                            stamp_ns, self.dropped_masks)
            return
        yield from self._augment(image, msg, ctx)

    def on_stop(self, ctx: Context) -> Yields:
        yield from self._flush_before(None, ctx)
        ctx.log.info("augmented %d frames; %d without a mask; %d masks dropped; skipped for want of bone: %s",
                     self.frames, self.unpaired_images, self.dropped_masks, dict(self.skipped) or "none")

    def _flush_before(self, stamp_ns: int | None, ctx: Context) -> Yields:
        """Images older than ``stamp_ns`` (all, at the end) will get no mask: augment them without."""
        for old in sorted(s for s in self._pending if stamp_ns is None or s < stamp_ns):
            self.unpaired_images += 1
            ctx.log.warning("image at %d ns got no bone_mask at its stamp: augmented without one", old)
            yield from self._augment(self._pending.pop(old), None, ctx)

    def _augment(self, image_msg: Any, mask_msg: Any | None, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(image_msg) or 0
        image = grey(array_from_image(image_msg))
        mask = None if mask_msg is None else grey(array_from_image(mask_msg))
        if mask is not None and mask.shape != image.shape:
            raise AugmentError(f"bone_mask at {stamp_ns} ns is {mask.shape}, its image {image.shape}")
        result = self.compose(image, mask, ctx.rng)
        for name, reason in result.skipped:
            self.skipped[name] += 1
            ctx.log.debug("frame at %d ns: %s", stamp_ns, reason)
        self.frames += 1
        frame_id = image_msg.header.frame_id
        yield "image", image_from_array(np.ascontiguousarray(result.image), stamp_ns=stamp_ns, frame_id=frame_id)
        if result.mask is not None and mask_msg is not None:
            yield "bone_mask", image_from_array(np.ascontiguousarray(result.mask), stamp_ns=stamp_ns,
                                                frame_id=mask_msg.header.frame_id)
