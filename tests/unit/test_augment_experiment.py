"""The Table 7.2 experiment (operators/augment/experiment.py, datasets.py): metrics on hand-made
masks, deterministic data, the outside baselines' adapters, a model that learns a toy task, and
(slow) the whole experiment end to end on a tiny dataset."""

from __future__ import annotations

import csv
import dataclasses
import math
import random
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from operators.augment import datasets as D
from operators.augment import experiment as E

pytestmark = pytest.mark.usefixtures("torch_one_thread")


# --------------------------------------------------------------------------- metrics


def test_dice_on_hand_made_masks() -> None:
    a = np.zeros((8, 8), np.uint8)
    a[2, 1:7] = 1  # 6 pixels
    b = np.zeros_like(a)
    b[2, 4:7] = 1  # 3 of them
    assert E.dice(a, a) == 1.0
    assert E.dice(a, b) == pytest.approx(2 * 3 / (6 + 3))
    assert E.dice(a, np.roll(a, 3, axis=0)) == 0.0
    assert E.dice(np.zeros_like(a), np.zeros_like(a)) == 1.0
    with pytest.raises(ValueError, match="differ in shape"):
        E.dice(a, a[:4])


def test_hausdorff_in_mm_on_hand_made_masks() -> None:
    truth = np.zeros((20, 10), bool)
    truth[5, 2:8] = True
    moved = np.roll(truth, 4, axis=0)  # the line 4 rows deeper
    assert E.hausdorff_mm(truth, truth) == 0.0
    assert E.hausdorff_mm(moved, truth, (0.5, 0.8)) == pytest.approx(4 * 0.5)
    extra = truth.copy()
    extra[5, 9] = True  # one pixel 2 columns past the line's end: directed from prediction only
    assert E.hausdorff_mm(extra, truth, (1.0, 0.8)) == pytest.approx(2 * 0.8)
    assert E.hausdorff_mm(np.zeros_like(truth), np.zeros_like(truth)) == 0.0
    assert math.isinf(E.hausdorff_mm(np.zeros_like(truth), truth))
    scores = E.segmentation_scores(np.zeros((1, 20, 10), bool), truth[None], np.array([[1.0, 1.0]]))
    assert scores["dice"] == 0.0 and scores["hd_empty"] == 1.0
    assert scores["hd_mm"] == pytest.approx(math.hypot(20, 10))  # an empty prediction scores the diagonal


def test_f1_and_accuracy_by_hand() -> None:
    truth = np.array([1, 1, 1, 0, 0, 0, 0, 1])
    pred = np.array([1, 1, 0, 1, 0, 0, 0, 0])  # TP 2, FP 1, FN 2, TN 3
    assert E.f1_score(pred, truth) == pytest.approx(2 * 2 / (2 * 2 + 1 + 2))
    assert E.accuracy(pred, truth) == pytest.approx(5 / 8)
    assert E.f1_score(np.zeros(4), np.zeros(4)) == 1.0  # nothing to find, nothing found
    assert E.f1_score(np.ones(4), np.zeros(4)) == 0.0
    with pytest.raises(ValueError):
        E.accuracy(np.zeros(3), np.zeros(4))


# --------------------------------------------------------------------------- data


def test_resize_keeps_a_thin_bone_line_continuous() -> None:
    image = np.full((512, 256), 60, np.uint8)
    mask = np.zeros((512, 256), bool)
    for start in (200, 203, 206):  # a 4-row label at every phase of the 8-row blocks
        mask[:] = False
        mask[start:start + 4] = True
        img, small = D.resize_pair(image, mask, 64, 32)
        assert img.shape == small.shape == (64, 32)
        assert small.any(axis=0).all(), f"label at row {start} lost columns"
        assert small.sum(axis=0).max() <= 2
    with pytest.raises(D.DatasetError, match="mask of its shape"):
        D.resize_pair(image, mask[:10], 64, 32)


def test_rig_subject_is_deterministic_to_the_byte(tmp_path: Path) -> None:
    files = []
    for k in range(2):
        arrays, info = D.render_rig_subject(4242, 2, D.TRAIN_CONDITION, 32, 16)
        path = tmp_path / f"s{k}.npz"
        D.write_npz(path, arrays, {"key": {"k": 1}, "info": info})
        files.append(path.read_bytes())
    assert files[0] == files[1]
    assert arrays["images"].shape == (2, 32, 16) and arrays["images"].dtype == np.uint8
    assert set(np.unique(arrays["masks"])) <= {0, 1} and arrays["masks"].any()
    assert 20.0 <= info["bmi"] <= 25.0
    other, _ = D.render_rig_subject(4243, 2, D.TRAIN_CONDITION, 32, 16)
    assert not np.array_equal(other["images"], arrays["images"])


def test_rig_cache_is_reused_and_keyed(tmp_path: Path) -> None:
    a = D.rig_set("rig", [4242], 2, [D.TRAIN_CONDITION], 32, 16, cache=tmp_path)
    files = sorted((tmp_path / "rig").glob("*.npz"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    b = D.rig_set("rig", [4242], 2, [D.TRAIN_CONDITION], 32, 16, cache=tmp_path)
    assert files[0].stat().st_mtime_ns == stamp  # read, not rewritten
    assert np.array_equal(a.images, b.images) and np.array_equal(a.labels, b.labels)
    D.rig_set("rig", [4242], 2, [D.SHIFTED_CONDITIONS[0]], 32, 16, cache=tmp_path)
    assert len(list((tmp_path / "rig").glob("*.npz"))) == 2  # another condition, another file


def test_shifted_conditions_lie_outside_the_training_ranges() -> None:
    from simrig.us.display import SESSION_RANGES

    train = D.TRAIN_CONDITION
    for c in D.SHIFTED_CONDITIONS:
        assert c.bmi[0] > train.bmi[1]
        assert c.force_n[1] < train.force_n[0] or c.force_n[0] > train.force_n[1]
        assert c.gain_db is not None and abs(c.gain_db) > SESSION_RANGES["gain_db"][1]
        lo, hi = SESSION_RANGES["dynamic_range_db"]
        assert c.dynamic_range_db is not None and not lo <= c.dynamic_range_db <= hi
        assert c.frequency_hz is not None and c.frequency_hz != 10e6
        assert c.depth_m is not None and c.depth_m != 0.070


def test_phantom_geometry_mask_and_shadow() -> None:
    for kind in ("vertebra", "gap"):
        spec = D.PhantomSpec(3, kind, grid_rows=128, grid_cols=64)
        rng = np.random.default_rng(0)
        surfaces = D.phantom_surfaces(spec, rng)
        x, z, _ = D.phantom_scatterers(spec, rng, surfaces)
        mask = D.phantom_mask(spec, surfaces)
        assert mask.shape == (128, 64) and mask.any()
        depth = D._bone_depth_at(x, surfaces)
        assert np.sum(z > depth + 1e-4) == 0  # nothing behind bone: its shadow
        xs = np.linspace(-0.019, 0.019, 381)
        top = D._bone_depth_at(xs, surfaces)
        shallowest_x = abs(float(xs[np.argmin(top)]))
        if kind == "vertebra":  # the spinous tip, near the midline, is the shallowest bone
            assert shallowest_x < 0.007
        else:  # no tip: the midline's bone (the deep arc) lies below the laminae
            assert float(top[np.abs(xs) < 0.002].min()) > float(top.min()) + 0.005
    with pytest.raises(D.DatasetError, match="kind"):
        D.phantom_surfaces(D.PhantomSpec(0, "rib"), np.random.default_rng(0))


def test_folds_are_disjoint_and_cover_every_subject() -> None:
    seeds = list(range(100, 110))
    groups = E.fold_subjects(seeds, 5, seed=3)
    assert sorted(s for g in groups for s in g) == seeds
    assert all(len(g) == 2 for g in groups)
    assert groups == E.fold_subjects(seeds, 5, seed=3)


# --------------------------------------------------------------------------- augmenters


def _frame() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    image = rng.integers(40, 90, (64, 32)).astype(np.uint8)
    mask = np.zeros((64, 32), np.uint8)
    mask[20, 4:28] = 1
    image[20] = 230
    image[21:] //= 4  # shadow
    return image, mask


def test_our_pipelines_keep_a_one_pixel_label_through_the_deformation() -> None:
    image, mask = _frame()
    aug = E.make_augmenter("deformation", 64)
    assert isinstance(aug, E.ComposeAugmenter) and aug.factor == 4
    always = dataclasses.replace(aug, compose=dataclasses.replace(
        aug.compose, transforms=tuple(dataclasses.replace(t, p=1.0) for t in aug.compose.transforms)))
    for seed in range(6):
        img, out = always(image, mask, seed)
        assert img.shape == image.shape and img.dtype == np.uint8
        assert out.any(axis=0)[4:28].all()  # every bone column keeps its label
        row = int(np.argmax(out[:, 16]))
        assert row < 20 and img[row, 16] > 120  # moved up, still on the bright echo (background <= 90)
    assert np.array_equal(always(image, mask, 3)[0], always(image, mask, 3)[0])


def test_every_row_has_an_augmenter_and_repeats_with_its_seed() -> None:
    image, mask = _frame()
    for row in E.ROWS:
        aug = E.make_augmenter(row, 64)
        a, b = aug(image, mask, 11), aug(image, mask, 11)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]), row
        assert a[0].shape == image.shape and a[1].shape == mask.shape
    with pytest.raises(ValueError, match="unknown row"):
        E.make_augmenter("mixup", 64)


def test_trivialaugment_draws_exactly_as_torchvision() -> None:
    from operators.torchvision_compat import import_torchvision

    import_torchvision()
    from torchvision.transforms import TrivialAugmentWide

    image, mask = _frame()
    ta = E.TrivialAugmenter()
    moved = 0
    for seed in range(12):
        ours, out_mask = ta(image, mask, seed)
        torch.manual_seed(seed)
        theirs = TrivialAugmentWide()(torch.from_numpy(image)[None])[0].numpy()
        assert np.array_equal(ours, theirs), seed
        name, _ = ta.draw(seed)
        if name in E.GEOMETRIC_TA_OPS:
            moved += int(not np.array_equal(out_mask, mask))
        else:
            assert np.array_equal(out_mask, mask)
    assert moved > 0
    state = torch.get_rng_state()
    ta(image, mask, 5)
    assert torch.equal(state, torch.get_rng_state())  # the global generator is left alone


def test_usaugment_is_seeded_and_leaves_global_generators_alone() -> None:
    image, mask = _frame()
    us = E.UsAugmenter(p=1.0)
    random.seed(9)
    np.random.seed(9)
    py, nps = random.random(), np.random.random()
    random.seed(9)
    np.random.seed(9)
    a, am = us(image, mask, 4)
    assert (random.random(), np.random.random()) == (py, nps)
    b, _ = us(image, mask, 4)
    assert np.array_equal(a, b) and np.array_equal(am, mask)
    assert not np.array_equal(a, image)
    assert not np.array_equal(us(image, mask, 5)[0], a)


def test_physics_pixel_parameters_scale_with_the_frame() -> None:
    over = E.scaled_overrides(256)
    assert over["deformation"]["d_probe_px"] == (15.0, 50.0)  # Table 7.1's 30-100 px of a 512-row frame
    assert over["reverberation"]["blur_ksize_px"] % 2 == 1
    assert E.scaled_overrides(512)["snr"]["wavelength_px"] == 15.0


# --------------------------------------------------------------------------- models


def _toy(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half the frames carry a bright horizontal bar (bone, label 1), half are noise only."""
    images = rng.integers(0, 60, (n, 32, 32)).astype(np.uint8)
    masks = np.zeros((n, 32, 32), np.uint8)
    labels = (np.arange(n) % 2).astype(np.uint8)
    for k in np.flatnonzero(labels):
        r = int(rng.integers(6, 24))
        images[k, r:r + 2] = 250
        masks[k, r:r + 2] = 1
    return images, masks, labels


def test_a_unet_learns_a_toy_bone_in_a_few_steps() -> None:
    rng = np.random.default_rng(0)
    images, masks, labels = _toy(32, rng)
    test_i, test_m, _ = _toy(16, rng)
    torch.manual_seed(0)
    net = E.unet(base=4)
    E.train_model(net, images, masks, labels, "seg", E.identity, E.TrainConfig(epochs=15, batch=8, lr=0.01), seed=1)
    pred = E.predict(net, test_i)[:, 0] > 0.5
    with_bone = test_m.reshape(16, -1).any(axis=1)
    score = np.mean([E.dice(p, m) for p, m in zip(pred[with_bone], test_m[with_bone], strict=True)])
    prior = np.mean([E.dice(E.prior_mask(masks), m) for m in test_m[with_bone]])
    assert score > 0.5 and score > prior + 0.2


@pytest.mark.slow
def test_densenet121_beats_chance_on_a_separable_toy_set() -> None:
    """32 steps (about 10 s CPU here): at 12 steps it still called every toy frame one class."""
    rng = np.random.default_rng(0)
    images, masks, labels = _toy(32, rng)
    test_i, _, test_l = _toy(32, rng)
    torch.manual_seed(0)
    net = E.densenet121()
    E.train_model(net, images, masks, labels, "cls", E.identity, E.TrainConfig(epochs=8, batch=8, lr=0.01), seed=2)
    pred = E.predict(net, test_i)[:, 0] > 0.5
    assert E.accuracy(pred, test_l) > 0.75


def test_training_repeats_to_the_bit() -> None:
    rng = np.random.default_rng(0)
    images, masks, labels = _toy(16, rng)
    outs = []
    for _ in range(2):
        torch.manual_seed(3)
        net = E.unet(base=4)
        E.train_model(net, images, masks, labels, "seg", E.make_augmenter("all", 32), E.TrainConfig(2, 8), seed=5)
        outs.append(E.predict(net, images[:4]))
    assert np.array_equal(outs[0], outs[1])


def test_bad_configs_are_refused_with_the_reason() -> None:
    with pytest.raises(ValueError, match="unknown"):
        dataclasses.replace(E.PROFILES["quick"], rows=("none", "cutmix")).validate()
    with pytest.raises(ValueError, match="divide by 8"):
        dataclasses.replace(E.PROFILES["quick"], rows_px=60).validate()
    with pytest.raises(ValueError, match="at least 32"):
        dataclasses.replace(E.PROFILES["quick"], cols_px=16).validate()
    with pytest.raises(ValueError, match="every fold needs"):
        dataclasses.replace(E.PROFILES["quick"], subjects=2).validate()
    with pytest.raises(ValueError, match="no training frames"):
        E.train_model(E.unet(4), np.zeros((0, 32, 32), np.uint8), np.zeros((0, 32, 32), np.uint8),
                      np.zeros(0, np.uint8), "seg", E.identity, E.TrainConfig(), seed=0)


# --------------------------------------------------------------------------- end to end (slow)


TINY = dataclasses.replace(E.PROFILES["quick"], name="tiny", subjects=3, frames=4, rows_px=32, cols_px=32, folds=3,
                           run_folds=1, shifted_subjects=2, shifted_frames=2, pymust_images=0, unet_base=4,
                           seg_epochs=1, cls_epochs=1, batch=4)


@pytest.mark.slow
def test_tiny_experiment_writes_every_row(tmp_path: Path) -> None:
    res = E.run_experiment(TINY, tmp_path / "out", cache=tmp_path / "cache", log=lambda _: None)
    out = tmp_path / "out"
    for name in ("results.md", "results.csv", "summary.csv", "augmentations.png"):
        assert (out / name).is_file(), name
    with open(out / "summary.csv") as fh:
        summary = list(csv.DictReader(fh))
    for test_set in ("rig held-out", "shifted"):
        rows = {s["row"] for s in summary if s["test_set"] == test_set}
        assert rows == set(E.ROWS) | {"baseline: prior mask / majority"}, test_set
    for s in summary:
        assert 0.0 <= float(s["dice_mean"]) <= 1.0 and 0.0 <= float(s["acc_mean"]) <= 1.0
        assert float(s["hd_mm_mean"]) >= 0.0
    md = (out / "results.md").read_text()
    assert "## Test set: rig held-out" in md and "## Test set: shifted" in md
    assert all(f"| {row} |" in md for row in E.ROWS)
    grid = cv2.imread(str(out / "augmentations.png"))
    assert grid is not None and grid.shape[0] > len(E.ROWS) * TINY.rows_px
    again = E.run_experiment(TINY, tmp_path / "again", cache=tmp_path / "cache", log=lambda _: None)
    assert [r["value"] for r in again.records] == [r["value"] for r in res.records]  # same seed, same table


@pytest.mark.slow
def test_pymust_phantom_is_deterministic_and_labelled(tmp_path: Path) -> None:
    spec = D.PhantomSpec(1, "vertebra", depth_m=0.03, grid_rows=64, grid_cols=32, scatterers_per_cm2=10.0)
    a, _info = D.phantom(spec, cache=tmp_path)
    files = list((tmp_path / "pymust").glob("*.npz"))
    first = files[0].read_bytes()
    files[0].unlink()
    b, _ = D.phantom(spec, cache=tmp_path)
    assert files[0].read_bytes() == first
    assert np.array_equal(a["bmode"], b["bmode"]) and a["bmode"].shape == (64, 32)
    assert int(a["label"]) == 1 and a["mask"].any()
    bone = a["mask"] > 0
    assert a["bmode"][bone].mean() > 3 * a["bmode"][~bone].mean()  # the label sits on the bright echo
    s = D.pymust_set([spec], 32, 16, cache=tmp_path)
    assert len(s) == 1 and s.images.shape == (1, 32, 16)


def test_usaugment_nan_pixels_keep_their_input_value() -> None:
    """The medium run met a usaugment output that did not cast to uint8 (NaN or inf): such pixels
    keep their input value and are counted."""
    image, mask = _frame()
    us = E.UsAugmenter(p=1.0)

    class Broken:
        def set_random_seed(self, seed: int) -> None:
            pass

        def __call__(self, **data: np.ndarray) -> dict[str, np.ndarray]:
            out = data["image"].copy()
            out[3, 4], out[5, 6] = np.nan, np.inf
            return {"image": out}

    us.pipe = Broken()
    out, _ = us(image, mask, 1)
    assert us.nonfinite == 1
    assert out[3, 4] == image[3, 4] and out[5, 6] == image[5, 6]
    assert np.array_equal(np.delete(out.ravel(), [3 * 32 + 4, 5 * 32 + 6]),
                          np.delete(image.ravel(), [3 * 32 + 4, 5 * 32 + 6]))
