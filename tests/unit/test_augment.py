"""Augmentations (seed ch. 7) on synthetic phantoms: the geometry of each transform, the identities,
determinism, Compose and bad input. Rig and real frames: test_augment_real.py."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from operators.augment import (
    CLASSICAL,
    PHYSICS,
    REGISTRY,
    AugmentError,
    Compose,
    DeformationParams,
    NoBoneError,
    ReverberationParams,
    SnrParams,
    deform,
    effective_d_probe_px,
    local_energy,
    make_transform,
    modify_snr,
    monogenic,
    physics_pipeline,
    reverberate,
)
from operators.augment.classical import (
    BrightnessParams,
    FlipParams,
    RotationParams,
    ScalingParams,
    ShearingParams,
    TranslationParams,
    brighten,
    hflip,
    rotate,
    scale,
    shear,
    translate,
    vflip,
)
from operators.augment.deformation import bone_top_rows, source_offset
from operators.augment.monogenic import smooth_length
from operators.augment.reverberation import bone_centroid_row, reverberation_weight
from operators.augment.snr import snr_gain


def phantom(rows: int = 160, cols: int = 120, seed: int = 0, bone_rows: tuple[int, int] = (60, 63),
            bone_cols: tuple[int, int] = (30, 90), bone_value: int = 250) -> tuple[np.ndarray, np.ndarray]:
    """Speckle-like tissue, a bright bone surface (a slanted band) and its shadow; the bone mask."""
    rng = np.random.default_rng(seed)
    image = rng.gamma(2.0, 30.0, (rows, cols)).clip(0, 200)
    mask = np.zeros((rows, cols), np.uint8)
    for x in range(*bone_cols):
        top = bone_rows[0] + (x - bone_cols[0]) // 10  # a gently sloping surface: tops differ per column
        mask[top: top + bone_rows[1] - bone_rows[0], x] = 255
        image[top: top + bone_rows[1] - bone_rows[0], x] = bone_value
        image[top + bone_rows[1] - bone_rows[0]:, x] *= 0.1  # acoustic shadow
    return image.astype(np.uint8), mask


# --- deformation -----------------------------------------------------------------------------------

def test_deformation_moves_bone_and_below_by_exactly_d_and_keeps_the_skin() -> None:
    image, mask = phantom()
    d = 20
    out, out_mask = deform(image, mask, DeformationParams(d_probe_px=d))
    top = bone_top_rows(mask > 0)
    rows = image.shape[0]
    for x in np.nonzero(top >= 0)[0]:
        y0 = top[x]
        assert np.array_equal(out[y0 - d: rows - d, x], image[y0:rows, x]), x
        assert np.array_equal(out_mask[y0 - d: rows - d, x], mask[y0:rows, x]), x
    assert np.array_equal(out[0], image[0])  # the row under the transducer does not move
    assert np.array_equal(out_mask > 0, np.roll(mask > 0, -d, axis=0))  # no bone lost or made


def test_deformation_compresses_tissue_above_bone_linearly() -> None:
    image, mask = phantom()
    d = 24.0
    offset = source_offset(mask > 0, d)
    top = bone_top_rows(mask > 0)
    x = 30
    knee = top[x] - d
    y = np.arange(int(knee))
    assert np.allclose(offset[y, x], d * y / knee, atol=1e-4)  # Algorithm 1: -d_probe / y_bone * j
    assert np.all(np.diff(np.arange(image.shape[0])[:, None] + offset, axis=0) >= 0)  # no fold in any column


def test_deformation_fractional_d_keeps_mask_and_image_aligned() -> None:
    image, mask = phantom(seed=1)
    d = 17.3
    out, out_mask = deform(image, mask, DeformationParams(d_probe_px=d))
    x, y0 = 50, int(bone_top_rows(mask > 0)[50])
    ys = np.arange(y0 - 17, y0 + 40)
    expected = 0.7 * image[ys + 17, x].astype(float) + 0.3 * image[ys + 18, x]
    assert np.abs(out[ys, x] - expected).max() <= 1.5  # bilinear (1/32 px fixed point) + rounding
    assert np.array_equal(out_mask[ys, x], mask[ys + 17, x])  # nearest: the same map, rounded
    bright = out > 240
    labelled = out_mask > 0
    assert (bright & labelled).sum() >= 0.6 * labelled.sum()  # the label sits on the warped bone echo


def thin_label_frame(top: int, thick: int, rows: int = 64, cols: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A bone label ``thick`` rows deep from row ``top`` over columns 6-33 (stepping down by one row
    every 7 columns), bright in the image over speckle."""
    rng = np.random.default_rng(top * 10 + thick)
    image = rng.integers(20, 120, (rows, cols)).astype(np.uint8)
    mask = np.zeros((rows, cols), np.uint8)
    for x in range(6, 34):
        y = top + (x - 6) // 7
        mask[y:y + thick, x] = 255
        image[y:y + thick, x] = 250
    return image, mask


@pytest.mark.parametrize("thick", [1, 2])
def test_deformation_keeps_thin_labels_at_any_fractional_d(thick: int) -> None:
    """At 64 rows the bone label is 1-2 pixels thick; it must survive every sub-pixel d (a backward
    nearest warp kept 14 of 28 pixels at d = 3.5 and lost whole lines next to a compressed knee)."""
    sweep = [(30, 3.5)] + [(top, float(d)) for top in (8, 20, 30)
                           for d in np.arange(0.1, 0.8 * top, 0.35)]  # fractions 0.1-0.95, strain to 0.8
    for top, d in sweep:
        image, mask = thin_label_frame(top, thick)
        out, out_mask = deform(image, mask, DeformationParams(d_probe_px=d, edge_sigma_px=6.0))
        kept = np.count_nonzero(out_mask)
        assert kept >= 0.9 * np.count_nonzero(mask), (top, d, kept)
        assert kept == np.count_nonzero(mask), (top, d)  # moved whole: none lost, none made
        for x in range(6, 34):  # each label row moved by d within half a pixel, the rows still adjacent
            src, dst = np.flatnonzero(mask[:, x]), np.flatnonzero(out_mask[:, x])
            assert dst.size == src.size and np.all(np.abs(dst - (src - d)) <= 0.5), (top, d, x)
        # the premise of moving label rows whole: the image's field is the constant d where they land
        offset = source_offset(mask > 0, d, 6.0)
        at_or_below_knee = np.arange(image.shape[0])[:, None] >= (bone_top_rows(mask > 0) - d)[None, :]
        assert np.all(offset[at_or_below_knee & mask.any(axis=0)[None, :]] == np.float32(d)), (top, d)
        assert out.shape == image.shape and out.dtype == image.dtype


def test_deformation_zero_is_identity_and_far_columns_stay() -> None:
    image, mask = phantom(cols=400, bone_cols=(30, 90))
    out, out_mask = deform(image, mask, DeformationParams(d_probe_px=0.0))
    assert out.tobytes() == image.tobytes() and out_mask.tobytes() == mask.tobytes()
    out, _ = deform(image, mask, DeformationParams(d_probe_px=30.0, edge_sigma_px=20.0))
    assert np.array_equal(out[:, 300:], image[:, 300:])  # > 10 sigma from the bone: no displacement
    assert not np.array_equal(out[:, 95], image[:, 95])  # just beside it: smoothed, not a step


def test_deformation_lateral_step_is_smoothed() -> None:
    _, mask = phantom(cols=240, bone_cols=(100, 140))
    offset = source_offset(mask > 0, 30.0, edge_sigma_px=20.0)
    deep = offset[150]  # a row below the bone: d in bone columns
    assert np.allclose(deep[100:140], 30.0)
    assert np.all(np.diff(deep[60:101]) >= 0) and np.all(np.diff(deep[139:180]) <= 0)
    assert 30.0 * np.exp(-0.5) - 0.5 < deep[120 + 20 + 19] < 30.0 * np.exp(-0.5) + 0.5  # sigma 20 from the end


def test_deformation_is_limited_by_the_shallowest_bone() -> None:
    image, mask = phantom(bone_rows=(10, 12))
    assert effective_d_probe_px(mask > 0, 50.0, max_strain=0.8) == pytest.approx(8.0)
    _, out_mask = deform(image, mask, DeformationParams(d_probe_px=50.0))
    assert np.array_equal(out_mask > 0, np.roll(mask > 0, -8, axis=0))


def test_deformation_refuses_an_image_without_bone() -> None:
    image, _ = phantom()
    with pytest.raises(NoBoneError, match="deformation: the bone mask has no bone pixel"):
        deform(image, np.zeros_like(image), DeformationParams(40.0))
    with pytest.raises(NoBoneError, match="no bone mask given"):
        deform(image, None, DeformationParams(40.0))
    with pytest.raises(AugmentError, match="d_probe_px=-1"):
        deform(image, phantom()[1], DeformationParams(-1.0))


# --- reverberation ---------------------------------------------------------------------------------

def test_reverberation_echo_is_centred_at_twice_the_bone_depth() -> None:
    rows, cols = 200, 120
    image = np.full((rows, cols), 50, np.uint8)
    mask = np.zeros((rows, cols), np.uint8)
    mask[40:44, 30:90] = 255
    image[40:44, 30:90] = 250
    y_c = bone_centroid_row(mask > 0)
    out, out_mask = reverberate(image, mask, ReverberationParams(r_i=0.8))
    added = out.astype(float) - image
    assert added.min() >= 0  # a brighter ghost on flat tissue
    ys = np.arange(rows)[:, None]
    centroid = float((added * ys).sum() / added.sum())
    assert centroid == pytest.approx(2 * y_c, abs=1.0)
    assert added[:60].max() == 0  # nothing above the ghost's weight; the original bone is untouched
    assert np.array_equal(out_mask, mask)  # a ghost is not bone
    peak = added[round(2 * y_c)].max()
    assert peak == pytest.approx(0.8 * 200, abs=2)  # r_i is the peak weight of the merge


def test_reverberation_zero_intensity_is_identity_and_weight_scales() -> None:
    image, mask = phantom()
    out, out_mask = reverberate(image, mask, ReverberationParams(r_i=0.0))
    assert out.tobytes() == image.tobytes() and out_mask.tobytes() == mask.tobytes()
    w5, shift = reverberation_weight(mask > 0, ReverberationParams(0.5))
    w9, _ = reverberation_weight(mask > 0, ReverberationParams(0.9))
    assert w5.max() == pytest.approx(0.5) and np.allclose(w9, w5 * 1.8, atol=1e-6)
    assert shift == round(bone_centroid_row(mask > 0))
    with pytest.raises(NoBoneError, match="reverberation"):
        reverberate(image, np.zeros_like(mask), ReverberationParams(0.5))


# --- SNR / monogenic -------------------------------------------------------------------------------

def test_local_energy_is_phase_invariant_on_lines_and_edges() -> None:
    cols = 128
    line = np.zeros((96, cols))
    line[:, 64] = 1.0
    edge = np.zeros((96, cols))
    edge[:, 64:] = 1.0
    for img in (line, edge):
        le = local_energy(img, (8.0,))
        assert le.min() >= 0 and le.max() == pytest.approx(1.0)
        assert abs(int(np.argmax(le[48])) - 64) <= 1
        assert le[48, 20] < 0.05
    (fe, fo1, fo2), = monogenic(edge, (8.0,))
    assert np.abs(fo1[48, 63:65]).min() > 1.5 * np.abs(fe[48, 63:65]).max()  # an edge (at 63.5) is odd
    assert np.abs(fo2).max() < 1e-6 * np.abs(fo1).max()  # along x only: no energy on the other Riesz axis
    (fe, fo1, _), = monogenic(line, (8.0,))
    assert abs(fe[48, 64]) > 5 * abs(fo1[48, 64])  # a line is even
    assert not local_energy(np.full((40, 50), 7.0)).any()  # flat: no signal


def test_snr_identity_and_contrast() -> None:
    image, mask = phantom(seed=2, bone_value=150)
    out, out_mask = modify_snr(image, mask, SnrParams(1.0, 1.0))
    assert out.tobytes() == image.tobytes() and out_mask.tobytes() == mask.tobytes()
    assert np.array_equal(snr_gain(image, mask > 0, SnrParams(1.0, 1.0)), np.ones(image.shape, np.float32))
    near, _ = modify_snr(image, mask, SnrParams(1.0, 1.0 + 1e-6))
    assert np.abs(near.astype(int) - image).max() <= 1  # unchanged within rounding
    bone, background = mask > 0, mask == 0

    def contrast(img: np.ndarray) -> float:
        return float(img[bone].mean() / img[background].mean())

    up, _ = modify_snr(image, mask, SnrParams(1.4, 0.7))
    down, _ = modify_snr(image, mask, SnrParams(0.7, 1.4))
    assert contrast(up) > 1.1 * contrast(image) > 1.1 * contrast(down)
    assert np.array_equal(up > 0, image > 0)  # a gain, not an offset: black stays black


def test_numpy_and_scipy_ffts_agree() -> None:
    image, _ = phantom(seed=5)
    a = local_energy(image.astype(np.float32), backend="scipy")
    b = local_energy(image.astype(np.float32), backend="numpy")
    assert np.abs(a - b).max() < 1e-4
    with pytest.raises(AugmentError, match="backend='fftw'"):
        local_energy(image.astype(np.float32), backend="fftw")  # type: ignore[arg-type]


def test_half_resolution_local_energy_tracks_the_full_one() -> None:
    image, mask = phantom(rows=256, cols=256, seed=6, bone_cols=(40, 200))
    full = local_energy(image.astype(np.float32))
    half = local_energy(image.astype(np.float32), downsample=2)
    assert half.shape == full.shape and half.min() == 0 and half.max() == pytest.approx(1.0)
    assert np.corrcoef(full.ravel(), half.ravel())[0, 1] > 0.95
    out_full, _ = modify_snr(image, mask, SnrParams(1.4, 0.7))
    out_half, _ = modify_snr(image, mask, SnrParams(1.4, 0.7, le_downsample=2))
    assert np.abs(out_full.astype(int) - out_half).mean() < 1.0
    with pytest.raises(AugmentError, match="wavelength_px >= 2 \\* le_downsample"):
        make_transform("snr", wavelength_px=3, le_downsample=2)


def test_smooth_length() -> None:
    assert [smooth_length(n) for n in (1, 7, 11, 17, 250, 257, 280, 286)] == [1, 7, 12, 18, 250, 270, 280, 288]


# --- classical -------------------------------------------------------------------------------------

def test_classical_geometry() -> None:
    image, mask = phantom(rows=65, cols=65, bone_rows=(20, 23), bone_cols=(10, 50))
    out, out_mask = rotate(image, mask, RotationParams(90.0))
    assert np.array_equal(out_mask, np.rot90(mask)) and np.abs(out.astype(int) - np.rot90(image)).max() <= 1
    shift = 16
    out, out_mask = translate(image, mask, TranslationParams(shift / 65, 0.0))
    assert np.array_equal(out[:, shift:], image[:, :-shift]) and not out[:, :shift].any()  # a void
    out, _ = scale(image, mask, ScalingParams(2.0))
    assert out[32, 32] == image[32, 32]
    for fn, params in ((rotate, RotationParams(0.0)), (scale, ScalingParams(1.0)), (shear, ShearingParams(0, 0)),
                       (brighten, BrightnessParams(1.0))):
        out, out_mask = fn(image, mask, params)  # type: ignore[operator]
        assert out.tobytes() == image.tobytes() and out_mask.tobytes() == mask.tobytes(), fn
    out, _ = brighten(image, mask, BrightnessParams(1.2))
    assert out.max() == 255 and out[0, 0] == min(255, round(image[0, 0] * 1.2))
    assert np.array_equal(hflip(*hflip(image, mask, FlipParams()), FlipParams())[0], image)
    assert np.array_equal(vflip(image, mask, FlipParams())[1], mask[::-1])


def test_table_7_1_defaults() -> None:
    assert make_transform("deformation").d_probe_px == (30.0, 100.0)  # type: ignore[attr-defined]
    assert make_transform("reverberation").r_i == (0.5, 0.9)  # type: ignore[attr-defined]
    snr = make_transform("snr")
    assert snr.i_b == snr.i_bg == (0.7, 1.4)  # type: ignore[attr-defined]
    assert make_transform("rotation").angle_deg == (-10.0, 10.0)  # type: ignore[attr-defined]
    assert make_transform("brightness").factor == (0.8, 1.2)  # type: ignore[attr-defined]
    assert all(make_transform(n).p == 0.25 for n in PHYSICS)
    assert "vflip" in REGISTRY and "vflip" not in CLASSICAL


# --- determinism, Compose, configuration -----------------------------------------------------------

@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_same_seed_same_bytes(name: str) -> None:
    image, mask = phantom(seed=3)
    t = make_transform(name)
    a = t.apply(image, mask, t.draw(np.random.default_rng(11)))
    b = t.apply(image, mask, t.draw(np.random.default_rng(11)))
    assert a[0].tobytes() == b[0].tobytes() and a[1] is not None and a[1].tobytes() == b[1].tobytes()
    if name not in ("hflip", "vflip", "scaling"):  # these draw nothing at their defaults
        assert t.draw(np.random.default_rng(11)) != t.draw(np.random.default_rng(12))


def test_compose_draws_are_stable_and_probabilities_independent() -> None:
    image, mask = phantom(seed=4)
    pipe = physics_pipeline()
    draws = pipe.draw(np.random.default_rng(5))
    assert [d.name for d in draws] == list(PHYSICS)
    again = pipe.apply(image, mask, draws)
    first = pipe(image, mask, np.random.default_rng(5))
    assert again.image.tobytes() == first.image.tobytes() and again.applied == first.applied
    always = Compose.from_names(PHYSICS, overrides={"deformation": {"p": 1.0}})
    draws_always = always.draw(np.random.default_rng(5))
    assert [d.params for d in draws_always] == [d.params for d in draws]  # p changes nothing else
    assert draws_always[0].applied
    fired = [sum(d.applied for d in pipe.draw(np.random.default_rng(s))) for s in range(400)]
    assert 0.6 < np.mean(fired) < 0.9  # 3 transforms x p 0.25


def test_compose_no_bone_policy() -> None:
    image, _ = phantom()
    empty = np.zeros_like(image)
    all_on = {n: {"p": 1.0} for n in (*PHYSICS, "brightness")}
    with pytest.raises(NoBoneError, match="deformation: the bone mask has no bone pixel"):
        Compose.from_names(PHYSICS, "error", all_on)(image, empty, np.random.default_rng(0))
    result = Compose.from_names((*PHYSICS, "brightness"), "skip", all_on)(image, empty, np.random.default_rng(0))
    assert [name for name, _ in result.skipped] == list(PHYSICS) and result.applied == ["brightness"]
    assert all("no bone pixel" in reason for _, reason in result.skipped)
    assert not np.array_equal(result.image, image)  # the classical one still ran


def test_configuration_errors_name_what_is_wrong() -> None:
    with pytest.raises(AugmentError, match=r"unknown transform 'deform' .*deformation"):
        make_transform("deform")
    with pytest.raises(AugmentError, match="deformation has no parameter 'd_probe'"):
        make_transform("deformation", d_probe=3)
    with pytest.raises(AugmentError, match=r"p=1\.5 is not a probability"):
        make_transform("snr", p=1.5)
    with pytest.raises(AugmentError, match=r"r_i=\(0.5, 1.5\) must lie within \[0.0, 1.0\]"):
        make_transform("reverberation", r_i=[0.5, 1.5])
    with pytest.raises(AugmentError, match="lower bound above the upper"):
        make_transform("rotation", angle_deg=[5, -5])
    with pytest.raises(AugmentError, match="is not a number"):
        make_transform("deformation", d_probe_px="a lot")
    fixed = make_transform("deformation", d_probe_px=60)
    assert dataclasses.asdict(fixed.draw(np.random.default_rng(0)))["d_probe_px"] == 60.0
    image, mask = phantom()
    with pytest.raises(AugmentError, match="expected a 2-D grey image"):
        fixed.apply(np.zeros((4, 4, 3), np.uint8), None, fixed.draw(np.random.default_rng(0)))
    with pytest.raises(AugmentError, match=r"mask: shape \(3, 3\) differs"):
        fixed.apply(image, np.zeros((3, 3), np.uint8), fixed.draw(np.random.default_rng(0)))
    assert mask.any()


def test_float_and_uint16_images_keep_their_dtype() -> None:
    image, mask = phantom()
    for dtype, factor in ((np.float32, 1 / 255), (np.uint16, 200)):
        img = (image.astype(np.float64) * factor).astype(dtype)
        for name in PHYSICS:
            t = make_transform(name)
            out, _ = t.apply(img, mask, t.draw(np.random.default_rng(1)))
            assert out.dtype == dtype and out.shape == img.shape and np.isfinite(out.astype(float)).all()


def test_augmented_dataset_is_independent_of_loading_order() -> None:
    import torch

    from operators.augment.dataset import AugmentedDataset

    torch.set_num_threads(1)
    base = [(*phantom(seed=s), s) for s in range(4)]
    pipe = Compose.from_names(("deformation", "snr", "hflip"), "skip", {"deformation": {"p": 1.0}})
    ds = AugmentedDataset(base, pipe, seed=3)
    forward = [ds[i][0].tobytes() for i in range(4)]
    backward = [ds[i][0].tobytes() for i in reversed(range(4))][::-1]
    assert forward == backward and ds[2][2] == 2 and len(ds) == 4
    ds.set_epoch(1)
    assert [ds[i][0].tobytes() for i in range(4)] != forward  # new draws each epoch
    tensors = AugmentedDataset(base, pipe, seed=3, to_tensor=True)
    img, msk, label = tensors[0]
    assert tuple(img.shape) == (1, 160, 120) and img.dtype == torch.float32 and float(img.max()) <= 1.0
    assert set(torch.unique(msk).tolist()) <= {0.0, 1.0} and label == 0
    assert np.array_equal(np.rint(img[0].numpy() * 255).astype(np.uint8), np.frombuffer(forward[0], np.uint8)
                          .reshape(160, 120))
