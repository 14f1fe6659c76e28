"""The augmentation stream operator through the harness: pairing by stamp, determinism from the
flow seed, frames without bone or without a mask, configuration errors."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from operators.augment import DeformationParams, deform
from operators.augment.ops import AugmentOperator
from sonoflow.harness import run_operator
from sonoflow.messages import array_from_image, image_from_array, stamp_ns_of


def frame(stamp_ns: int, seed: int, bone: bool = True) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    image = rng.integers(20, 120, (96, 80), dtype=np.uint8)
    mask = np.zeros_like(image)
    if bone:
        mask[40:43, 20:60] = 255
        image[40:43, 20:60] = 230
        image[43:, 20:60] //= 8
    return image, mask


def stream(n: int, *, bone_every: int = 1, frame_id: str = "probe") -> dict[str, list]:
    images, masks = [], []
    for i in range(n):
        stamp = (i + 1) * 50_000_000
        image, mask = frame(stamp, i, bone=i % bone_every == 0)
        images.append(image_from_array(image, stamp_ns=stamp, frame_id=frame_id))
        masks.append(image_from_array(mask, stamp_ns=stamp, frame_id=frame_id))
    return {"image": images, "bone_mask": masks}


DEFORM_ALWAYS = {"transforms": [{"name": "deformation", "p": 1.0, "params": {"d_probe_px": 12}}]}


def test_paired_frames_are_warped_together() -> None:
    inputs = stream(4)
    out = run_operator(AugmentOperator, inputs, config=DEFORM_ALWAYS, seed=1)
    images = [m for port, m in out if port == "image"]
    masks = [m for port, m in out if port == "bone_mask"]
    assert len(images) == len(masks) == 4
    for src_img, src_mask, img, mask in zip(inputs["image"], inputs["bone_mask"], images, masks, strict=True):
        assert stamp_ns_of(img) == stamp_ns_of(src_img) == stamp_ns_of(mask)
        assert img.header.frame_id == "probe" and img.encoding == "mono8"
        want_img, want_mask = deform(array_from_image(src_img), array_from_image(src_mask), DeformationParams(12.0))
        assert np.array_equal(array_from_image(img), want_img)
        assert np.array_equal(array_from_image(mask), want_mask)


def test_same_seed_same_stream_bytes() -> None:
    config = {"transforms": [{"name": n, "p": 0.5} for n in ("deformation", "reverberation", "snr", "rotation")]}
    runs = [run_operator(AugmentOperator, stream(6), config=config, seed=s) for s in (3, 3, 4)]
    payloads = [[bytes(np.asarray(m.data)) for _, m in run] for run in runs]
    assert payloads[0] == payloads[1]
    assert payloads[0] != payloads[2]


def test_frames_without_bone_are_skipped_or_refused() -> None:
    config = {"transforms": [{"name": "snr", "p": 1.0}, {"name": "brightness", "params": {"factor": 0.5}}]}
    inputs = stream(4, bone_every=2)  # frames 1 and 3 have an empty mask
    out = run_operator(AugmentOperator, inputs, config=config, seed=0)
    images = [array_from_image(m) for port, m in out if port == "image"]
    assert len(images) == 4
    for i in (1, 3):  # snr skipped, brightness still applied
        expected = np.rint(array_from_image(inputs["image"][i]) * np.float32(0.5)).astype(np.uint8)
        assert np.array_equal(images[i], expected)
    with pytest.raises(Exception, match="snr: the bone mask has no bone pixel"):
        run_operator(AugmentOperator, inputs, config={**config, "on_no_bone": "error"}, seed=0)


def test_an_image_whose_mask_never_comes_is_augmented_without_it() -> None:
    full = stream(3)
    inputs = {"image": full["image"], "bone_mask": [full["bone_mask"][0], full["bone_mask"][2]]}
    out = run_operator(AugmentOperator, inputs, config=DEFORM_ALWAYS, seed=0)
    images = [m for port, m in out if port == "image"]
    masks = [m for port, m in out if port == "bone_mask"]
    assert [stamp_ns_of(m) for m in images] == [stamp_ns_of(m) for m in full["image"]]
    assert [stamp_ns_of(m) for m in masks] == [stamp_ns_of(full["bone_mask"][i]) for i in (0, 2)]
    assert np.array_equal(array_from_image(images[1]), array_from_image(full["image"][1]))  # no mask: no deformation
    only_images = run_operator(AugmentOperator, {"image": full["image"]}, config={**DEFORM_ALWAYS, "with_mask": False})
    assert [port for port, _ in only_images] == ["image"] * 3


def test_rgb_frames_are_greyed_and_config_errors_are_clear() -> None:
    image, mask = frame(0, 0)
    rgb = np.repeat(image[:, :, None], 3, axis=2)
    out = run_operator(AugmentOperator, {"image": [image_from_array(rgb, stamp_ns=5)],
                                         "bone_mask": [image_from_array(mask, stamp_ns=5)]},
                       config=DEFORM_ALWAYS)
    assert array_from_image(out[0][1]).shape == image.shape
    with pytest.raises(ValidationError, match=r"transforms\[0\]: unknown transform 'deform'"):
        AugmentOperator.Config(transforms=[{"name": "deform"}])  # type: ignore[list-item]
    with pytest.raises(ValidationError, match="reverberation has no parameter 'intensity'"):
        AugmentOperator.Config(transforms=[{"name": "reverberation", "params": {"intensity": 1}}])  # type: ignore[list-item]

