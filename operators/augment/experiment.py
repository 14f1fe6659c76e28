"""The Table 7.2 experiment (seed ch. 7.3): does an augmentation help a U-Net segment bone and a
DenseNet121 classify bone / no bone, on subjects, scanners and a simulator it was not made from?

Per row (an augmentation pipeline) and fold (held-out subjects of the rig's training pool) one U-Net
and one DenseNet121 are trained from the same initial weights and the same batch order; only the
augmentation differs. Each is scored on the fold's held-out rig subjects, on a shifted rig set (other
BMI, force, gain, dynamic range, frequency, depth) and on PyMUST phantoms (see
:mod:`operators.augment.datasets`); mean and standard deviation over folds. Trivial baselines beside
them: the training set's bone-frequency prior as a mask, and the majority class.

Rows: ``none``; ``classical`` (:func:`classical_pipeline`); ``reverberation``, ``deformation``, ``snr``
(each alone, p 0.25 as the seed authors); ``all`` (:func:`physics_pipeline`, the three at p 0.25);
``usaugment`` (usaugment 1.0.1's DepthAttenuation, GaussianShadow, HazeArtifact and
SpeckleReduction, p 0.25 each, at their defaults; intensity-only, mask unchanged);
``trivialaugment`` (torchvision's TrivialAugmentWide on the uint8 frame; for segmentation its
geometric ops move the mask too, nearest-neighbour).

Physics parameters in pixels (d_probe, the reverberation blur, the log-Gabor wavelength, the
deformation's lateral sigma) are Table 7.1's read as pixels of the emulator's full 512-row frame
(0.137 mm, 70 mm deep) and scaled to the training rows: the d_probe range 30-100 px is 4-14 mm of
extra probe push whatever the training size.

Training as the seed (ch. 7.3.5): Adam at 0.01, binary cross-entropy, a fixed number of epochs and
the last weights (no validation set, no early stopping: there is no time for one on 2 cores); the
U-Net gets more epochs than the DenseNet because its step is 6x cheaper and it needs more of them.
``torch.set_num_threads(1)``: on this shared 2-core machine one thread trains about 6x faster than
two (OpenMP threads wait on each other under load; measured 14 vs 2.3 U-Net images/s at 64x64).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from operators.augment.base import Compose
from operators.augment.datasets import (
    CACHE_ROOT,
    SHIFTED_CONDITIONS,
    TRAIN_CONDITION,
    DatasetError,
    FrameSet,
    phantom_specs,
    pymust_available,
    pymust_set,
    rig_set,
    subject_seeds,
)

UInt8Array = NDArray[np.uint8]
BoolArray = NDArray[np.bool_]

ROWS = ("none", "classical", "reverberation", "deformation", "snr", "all", "usaugment", "trivialaugment")
REFERENCE_ROWS = 512
"""Table 7.1's pixel parameters are read as pixels of a frame this many rows deep (the emulator's)."""
TRAIN_SUBJECT_BASE = 7000
SHIFTED_SUBJECT_BASE = 8000


# --------------------------------------------------------------------------- metrics


def dice(pred: NDArray[Any], truth: NDArray[Any]) -> float:
    """2|P & T| / (|P| + |T|); 1 when both are empty (nothing to find, nothing found)."""
    p, t = np.asarray(pred) > 0, np.asarray(truth) > 0
    if p.shape != t.shape:
        raise ValueError(f"dice: prediction {p.shape} and truth {t.shape} differ in shape")
    total = int(p.sum()) + int(t.sum())
    return 1.0 if total == 0 else 2.0 * int((p & t).sum()) / total


def hausdorff_mm(pred: NDArray[Any], truth: NDArray[Any], spacing_mm: Sequence[float] = (1.0, 1.0)) -> float:
    """Symmetric Hausdorff distance between the two pixel sets in mm (``spacing_mm`` = row, column).
    0 when both are empty, ``inf`` when only one is (no distance exists: the caller decides)."""
    from scipy.ndimage import distance_transform_edt

    p, t = np.asarray(pred) > 0, np.asarray(truth) > 0
    if p.shape != t.shape:
        raise ValueError(f"hausdorff_mm: prediction {p.shape} and truth {t.shape} differ in shape")
    if not p.any() and not t.any():
        return 0.0
    if not p.any() or not t.any():
        return math.inf
    sampling = (float(spacing_mm[0]), float(spacing_mm[1]))
    to_t = distance_transform_edt(~t, sampling=sampling)
    to_p = distance_transform_edt(~p, sampling=sampling)
    return float(max(to_t[p].max(), to_p[t].max()))


def accuracy(pred: NDArray[Any], truth: NDArray[Any]) -> float:
    p, t = np.asarray(pred).astype(bool), np.asarray(truth).astype(bool)
    if p.shape != t.shape or p.size == 0:
        raise ValueError(f"accuracy: need equal non-empty shapes, got {p.shape} and {t.shape}")
    return float(np.mean(p == t))


def f1_score(pred: NDArray[Any], truth: NDArray[Any]) -> float:
    """F1 of the positive class (bone): 2TP / (2TP + FP + FN); 1 when there is no positive in either."""
    p, t = np.asarray(pred).astype(bool), np.asarray(truth).astype(bool)
    if p.shape != t.shape:
        raise ValueError(f"f1_score: prediction {p.shape} and truth {t.shape} differ in shape")
    tp, fp, fn = int((p & t).sum()), int((p & ~t).sum()), int((~p & t).sum())
    return 1.0 if tp + fp + fn == 0 else 2.0 * tp / (2 * tp + fp + fn)


def segmentation_scores(pred: BoolArray, truth: BoolArray, spacing_mm: NDArray[np.float64]) -> dict[str, float]:
    """Mean Dice and Hausdorff over images. An image where only one of prediction and truth is empty
    gets the image diagonal (in mm) as its Hausdorff distance, counted in ``hd_empty``."""
    dices, hds, empty = [], [], 0
    for k in range(pred.shape[0]):
        dices.append(dice(pred[k], truth[k]))
        hd = hausdorff_mm(pred[k], truth[k], spacing_mm[k])
        if math.isinf(hd):
            empty += 1
            hd = float(math.hypot(pred.shape[1] * spacing_mm[k][0], pred.shape[2] * spacing_mm[k][1]))
        hds.append(hd)
    return {"dice": float(np.mean(dices)), "hd_mm": float(np.mean(hds)), "hd_empty": float(empty)}


def classification_scores(pred: NDArray[Any], truth: NDArray[Any]) -> dict[str, float]:
    return {"acc": accuracy(pred, truth), "f1": f1_score(pred, truth)}


# --------------------------------------------------------------------------- augmenters


def item_seed(*parts: int) -> int:
    """A 63-bit seed from integers (seed, fold, epoch, index): the same parts, the same draw."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(2, np.uint32).view(np.uint64)[0] >> 1)


Augmenter = Callable[[UInt8Array, UInt8Array, int], tuple[UInt8Array, UInt8Array]]
"""(image uint8, mask 0/1 uint8, seed) -> (image, mask): one augmented training sample."""


def identity(image: UInt8Array, mask: UInt8Array, seed: int) -> tuple[UInt8Array, UInt8Array]:
    return image, mask


WORK_ROWS = 256
"""Our transforms run on the frame enlarged to about this many rows and are shrunk back after."""


@dataclass(frozen=True)
class ComposeAugmenter:
    """One of our pipelines, applied at ``factor`` times the training size (image bilinear, mask
    nearest) and shrunk back with :func:`resize_pair`. Why: the physics transforms' pixel parameters
    are Table 7.1's for a 512-row frame, scaled to the rows they run on; at 64 rows the log-Gabor
    wavelength of SNR would be 1.9 px, clamped to the 2 px Nyquist floor (a different filter), and
    its bone margin 1 px; at 4x (256 rows) they are 7.5 px and 2 px, as at the emulator's resolution.
    (It used to be needed for the deformation's mask too, which dropped 1-pixel labels near half-pixel
    displacements; that warp now moves label rows whole and keeps them at any size.)"""

    compose: Compose
    factor: int = 1

    def __call__(self, image: UInt8Array, mask: UInt8Array, seed: int) -> tuple[UInt8Array, UInt8Array]:
        import cv2

        rows, cols = image.shape
        if self.factor > 1:
            size = (cols * self.factor, rows * self.factor)
            big_i = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
            big_m = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
        else:
            big_i, big_m = image, mask
        result = self.compose(big_i, big_m, np.random.default_rng(seed))
        if not result.applied:
            return image, mask
        out_m = np.asarray(big_m if result.mask is None else np.asarray(result.mask) > 0, np.uint8)
        if self.factor == 1:
            return np.asarray(result.image, np.uint8), out_m
        small_i = cv2.resize(np.asarray(result.image, np.uint8), (cols, rows), interpolation=cv2.INTER_AREA)
        # half a pixel, not resize_pair's quarter: the enlarged label is whole pixels, so a line
        # shrinks back to the one row it covers most (two only at an exact tie), not thicker
        frac = cv2.resize(out_m.astype(np.float32), (cols, rows), interpolation=cv2.INTER_AREA)
        return np.asarray(small_i, np.uint8), (frac >= 0.5 - 1e-6).astype(np.uint8)


def work_factor(rows: int) -> int:
    return max(1, round(WORK_ROWS / rows))


def scaled_overrides(rows: int) -> dict[str, dict[str, Any]]:
    """Table 7.1's pixel parameters for a frame ``rows`` deep (they are pixels of REFERENCE_ROWS)."""
    s = rows / REFERENCE_ROWS
    return {
        "deformation": {"d_probe_px": (30.0 * s, 100.0 * s), "edge_sigma_px": 50.0 * s},
        "reverberation": {"blur_ksize_px": max(3, round(45 * s)) | 1, "blur_sigma_px": 20.0 * s},
        "snr": {"wavelength_px": max(15.0 * s, 2.0), "bone_margin_px": max(1, round(3 * s))},
    }


class UsAugmenter:
    """usaugment's four transforms (p 0.25 each, defaults) on the frame as float [0, 1]. They draw
    from Python's and numpy's global generators, so those are seeded per sample and restored.
    An output pixel that is not finite (the medium run met one: numpy warned on the uint8 cast; not
    traced to a transform) keeps its input value; ``nonfinite`` counts the samples."""

    def __init__(self, p: float = 0.25) -> None:
        import os

        os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")  # no version check over the network on import
        import albumentations as A
        from usaugment.albumentations import DepthAttenuation, GaussianShadow, HazeArtifact, SpeckleReduction

        self.pipe = A.Compose([DepthAttenuation(p=p), GaussianShadow(p=p), HazeArtifact(p=p), SpeckleReduction(p=p)],
                              additional_targets={"scan_mask": "mask"})
        self.nonfinite = 0

    def __call__(self, image: UInt8Array, mask: UInt8Array, seed: int) -> tuple[UInt8Array, UInt8Array]:
        py_state, np_state = random.getstate(), np.random.get_state()
        try:
            random.seed(seed)
            np.random.seed(seed % 2**32)
            self.pipe.set_random_seed(seed % 2**32)
            out = self.pipe(image=image.astype(np.float32) / 255.0, scan_mask=np.ones_like(mask))["image"]
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)
        arr = np.asarray(out, np.float32) * np.float32(255.0)
        bad = ~np.isfinite(arr)
        if bad.any():
            self.nonfinite += 1
            arr[bad] = image[bad]
        return np.clip(np.rint(arr), 0, 255).astype(np.uint8), mask


GEOMETRIC_TA_OPS = ("ShearX", "ShearY", "TranslateX", "TranslateY", "Rotate")


class TrivialAugmenter:
    """torchvision's TrivialAugmentWide: one op and magnitude drawn exactly as its ``forward``
    draws them (torch generator seeded per sample, the global one left alone), applied to the
    uint8 frame; the geometric ops also to the mask (nearest)."""

    def __init__(self) -> None:
        from operators.torchvision_compat import import_torchvision

        import_torchvision()
        from torchvision.transforms import InterpolationMode, TrivialAugmentWide
        from torchvision.transforms.autoaugment import _apply_op

        self.ta = TrivialAugmentWide()
        self.apply_op = _apply_op
        self.nearest = InterpolationMode.NEAREST

    def draw(self, seed: int) -> tuple[str, float]:
        import torch

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            meta = self.ta._augmentation_space(self.ta.num_magnitude_bins)
            name = list(meta)[int(torch.randint(len(meta), (1,)).item())]
            mags, signed = meta[name]
            mag = float(mags[torch.randint(len(mags), (1,), dtype=torch.long)].item()) if mags.ndim > 0 else 0.0
            if signed and torch.randint(2, (1,)):
                mag *= -1.0
        return name, mag

    def __call__(self, image: UInt8Array, mask: UInt8Array, seed: int) -> tuple[UInt8Array, UInt8Array]:
        import torch

        name, mag = self.draw(seed)
        img = self.apply_op(torch.from_numpy(np.ascontiguousarray(image))[None], name, mag,
                            interpolation=self.ta.interpolation, fill=[0.0])
        out_mask = mask
        if name in GEOMETRIC_TA_OPS:
            m = self.apply_op(torch.from_numpy(np.ascontiguousarray(mask))[None], name, mag,
                              interpolation=self.nearest, fill=[0.0])
            out_mask = m[0].numpy().astype(np.uint8)
        return img[0].numpy().astype(np.uint8), out_mask


def make_augmenter(row: str, rows_px: int) -> Augmenter:
    """The training-time augmentation of a Table 7.2 row at a training size of ``rows_px`` rows."""
    from operators.augment import CLASSICAL, PHYSICS

    factor = work_factor(rows_px)
    over = scaled_overrides(rows_px * factor)
    if row == "none":
        return identity
    if row == "classical":
        return ComposeAugmenter(Compose.from_names(CLASSICAL), factor)
    if row in PHYSICS:
        return ComposeAugmenter(Compose.from_names([row], "skip", over), factor)
    if row == "all":
        return ComposeAugmenter(Compose.from_names(PHYSICS, "skip", over), factor)
    if row == "usaugment":
        return UsAugmenter()
    if row == "trivialaugment":
        return TrivialAugmenter()
    raise ValueError(f"unknown row {row!r} (known: {', '.join(ROWS)})")


# --------------------------------------------------------------------------- models


def unet(base: int = 16, depth: int = 4, prior: float = 0.02) -> Any:
    """A small U-Net (Ronneberger 2015): ``depth`` levels of two 3x3 conv-BN-ReLU, ``base`` channels
    at the top, doubling per level; transposed-conv up-sampling, skip concatenation, one logit per
    pixel. Input sides must divide by 2**(depth-1). The output bias starts at the logit of ``prior``
    (about the bone share of pixels), so the first steps are not spent learning that bone is rare
    (Lin et al. 2017's prior initialisation): with plain BCE and a zero bias, a few hundred steps
    went by here before any pixel was predicted background."""
    import torch
    from torch import nn

    def block(cin: int, cout: int) -> nn.Sequential:
        return nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    class UNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            widths = [base * 2**k for k in range(depth)]
            self.down = nn.ModuleList()
            c = 1
            for w in widths:
                self.down.append(block(c, w))
                c = w
            self.up, self.dec = nn.ModuleList(), nn.ModuleList()
            for w in reversed(widths[:-1]):
                self.up.append(nn.ConvTranspose2d(c, w, 2, stride=2))
                self.dec.append(block(2 * w, w))
                c = w
            self.head = nn.Conv2d(c, 1, 1)
            assert self.head.bias is not None
            nn.init.constant_(self.head.bias, math.log(prior / (1.0 - prior)))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            skips = []
            for k, layer in enumerate(self.down):
                if k:
                    x = nn.functional.max_pool2d(x, 2)
                x = layer(x)
                skips.append(x)
            for up, dec, skip in zip(self.up, self.dec, reversed(skips[:-1]), strict=True):
                x = dec(torch.cat([up(x), skip], 1))
            return self.head(x)

    return UNet()


def densenet121() -> Any:
    """torchvision's DenseNet121 (random init, one logit); the grey frame is repeated to 3 channels."""
    from torch import nn

    from operators.torchvision_compat import import_torchvision

    tv = import_torchvision()
    net = tv.models.densenet121(weights=None, num_classes=1)

    class Grey3(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def forward(self, x: Any) -> Any:
            return self.net(x.expand(-1, 3, -1, -1))

    return Grey3()


# --------------------------------------------------------------------------- training


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 4
    batch: int = 16
    lr: float = 0.01


def _batch_tensors(images: UInt8Array, masks: UInt8Array) -> tuple[Any, Any]:
    import torch

    x = torch.from_numpy(np.ascontiguousarray(images, np.float32) / np.float32(255.0))[:, None]
    y = torch.from_numpy(np.ascontiguousarray(masks, np.float32))[:, None]
    return x, y


def train_model(model: Any, images: UInt8Array, masks: UInt8Array, labels: UInt8Array, task: str,
                augment: Augmenter, cfg: TrainConfig, seed: int) -> dict[str, float]:
    """Adam + binary cross-entropy for ``cfg.epochs``; ``task`` 'seg' (per pixel) or 'cls' (per frame).
    The batch order and every augmentation draw come from ``seed``; returns the last epoch's mean loss."""
    import torch

    if task not in ("seg", "cls"):
        raise ValueError(f"task {task!r}: expected 'seg' or 'cls'")
    n = images.shape[0]
    if n == 0:
        raise ValueError(f"train_model ({task}): no training frames")
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    order_rng = np.random.default_rng(np.random.SeedSequence([seed, 0x0DE5]))
    model.train()
    last = math.nan
    for epoch in range(cfg.epochs):
        perm = order_rng.permutation(n)
        losses = []
        for start in range(0, n, cfg.batch):
            idx = perm[start:start + cfg.batch]
            if idx.size < 2:  # BatchNorm needs two samples
                continue
            pairs = [augment(images[i], masks[i], item_seed(seed, epoch, int(i))) for i in idx]
            x, y = _batch_tensors(np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs]))
            target = y if task == "seg" else torch.from_numpy(labels[idx].astype(np.float32))[:, None]
            loss = loss_fn(model(x), target)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.item()))
        last = float(np.mean(losses)) if losses else math.nan
    return {"loss": last}


def predict(model: Any, images: UInt8Array, batch: int = 64) -> NDArray[np.float32]:
    """Sigmoid outputs, eval mode, no gradients: (n, 1, H, W) for a U-Net, (n, 1) for a classifier."""
    import torch

    model.eval()
    outs = []
    with torch.no_grad():
        for start in range(0, images.shape[0], batch):
            x, _ = _batch_tensors(images[start:start + batch], images[start:start + batch])
            outs.append(torch.sigmoid(model(x)).numpy())
    return np.concatenate(outs) if outs else np.zeros((0, 1), np.float32)


def prior_mask(masks: UInt8Array) -> BoolArray:
    """Trivial segmentation baseline: pixels that are bone in at least the share of training masks
    that maximises the training Dice (a fixed mask for every frame)."""
    freq = masks.astype(np.float32).mean(axis=0)
    best, best_d = freq > 0.5, -1.0
    for thr in (0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5):
        cand = freq >= thr
        d = float(np.mean([dice(cand, m) for m in masks]))
        if d > best_d:
            best, best_d = cand, d
    return best


# --------------------------------------------------------------------------- profiles


@dataclass(frozen=True)
class ExperimentConfig:
    """One run. ``folds`` splits the training pool by subject; ``run_folds`` of them are run."""

    name: str = "quick"
    subjects: int = 6
    frames: int = 10
    rows_px: int = 64
    cols_px: int = 32
    folds: int = 3
    run_folds: int = 1
    shifted_subjects: int = 2
    shifted_frames: int = 6
    pymust_images: int = 2
    unet_base: int = 8
    seg_epochs: int = 6
    cls_epochs: int = 1
    batch: int = 8
    lr: float = 0.01
    """The seed's (ch. 7.3.5). On the quick data the U-Net reached Dice 0.72 after 72 steps at 0.01 and 0.55 at 1e-3."""
    rows: tuple[str, ...] = ROWS
    seed: int = 0
    threads: int = 1
    pymust_scatterers_per_cm2: float = 120.0

    def validate(self) -> None:
        unknown = [r for r in self.rows if r not in ROWS]
        if unknown:
            raise ValueError(f"rows: unknown {unknown} (known: {', '.join(ROWS)})")
        if self.folds < 2 or not 1 <= self.run_folds <= self.folds:
            raise ValueError(f"folds={self.folds}, run_folds={self.run_folds}: "
                             "need folds >= 2 and 1 <= run_folds <= folds")
        if self.subjects < self.folds:
            raise ValueError(f"subjects={self.subjects} < folds={self.folds}: every fold needs a test subject")
        if min(self.rows_px, self.cols_px) < 32:
            raise ValueError(f"size {self.rows_px}x{self.cols_px}: both sides must be at least 32 "
                             "(DenseNet121 halves the frame five times)")
        if self.rows_px % 8 or self.cols_px % 8:
            raise ValueError(f"size {self.rows_px}x{self.cols_px}: both sides must divide by 8 (U-Net of 4 levels)")
        if min(self.seg_epochs, self.cls_epochs, self.frames) < 1 or self.batch < 2:
            raise ValueError(f"seg_epochs={self.seg_epochs}, cls_epochs={self.cls_epochs}, frames={self.frames}, "
                             f"batch={self.batch}: need epochs and frames >= 1, batch >= 2")


PROFILES: dict[str, ExperimentConfig] = {
    # CI: 6 subjects x 10 frames at 64x32, 1 of 3 folds, every row: about 2-3 minutes on 2 cores.
    "quick": ExperimentConfig(),
    # What ran here in about 40 minutes (see docs/augmentation.md).
    "medium": ExperimentConfig(name="medium", subjects=10, frames=20, rows_px=64, cols_px=32, folds=5, run_folds=3,
                               shifted_subjects=4, shifted_frames=16, pymust_images=24, unet_base=8, seg_epochs=12,
                               cls_epochs=2, batch=16),
    # The seed's scale (24 subjects, about 2,400 frames, 5 folds): days on 2 cores, see the docs.
    "full": ExperimentConfig(name="full", subjects=24, frames=100, rows_px=96, cols_px=48, folds=5, run_folds=5,
                             shifted_subjects=6, shifted_frames=40, pymust_images=24, unet_base=16, seg_epochs=20,
                             cls_epochs=20, batch=16),
}


def fold_subjects(seeds: Sequence[int], folds: int, seed: int) -> list[list[int]]:
    """Subjects shuffled by ``seed`` and dealt into ``folds`` groups (sizes differ by at most one)."""
    perm = np.random.default_rng(np.random.SeedSequence([seed, 0xF01D])).permutation(len(seeds))
    return [sorted(int(seeds[i]) for i in part) for part in np.array_split(perm, folds)]


# --------------------------------------------------------------------------- the run


@dataclass
class Results:
    config: ExperimentConfig
    records: list[dict[str, Any]] = field(default_factory=list)  # one per row x fold x test set x metric
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)


def load_data(cfg: ExperimentConfig, cache: Path | None, log: Callable[[str], None]) -> dict[str, FrameSet | None]:
    pool = rig_set("rig", subject_seeds(TRAIN_SUBJECT_BASE, cfg.subjects), cfg.frames, [TRAIN_CONDITION],
                   cfg.rows_px, cfg.cols_px, cache, log)
    shifted = rig_set("shifted", subject_seeds(SHIFTED_SUBJECT_BASE, cfg.shifted_subjects), cfg.shifted_frames,
                      SHIFTED_CONDITIONS, cfg.rows_px, cfg.cols_px, cache, log) if cfg.shifted_subjects else None
    phantoms = None
    if cfg.pymust_images > 0:
        if pymust_available():
            specs = phantom_specs(cfg.pymust_images, scatterers_per_cm2=cfg.pymust_scatterers_per_cm2)
            phantoms = pymust_set(specs, cfg.rows_px, cfg.cols_px, cache, log)
        else:
            log("pymust is not installed (pip install pymust): the PyMUST test set is left out")
    return {"rig": pool, "shifted": shifted, "pymust": phantoms}


def _record(res: Results, row: str, fold: int, test: str, task: str, scores: dict[str, float], n: int) -> None:
    for metric, value in scores.items():
        res.records.append({"row": row, "fold": fold, "test_set": test, "task": task, "metric": metric,
                            "value": value, "n": n})


def run_experiment(cfg: ExperimentConfig, out: Path, *, cache: Path | None = CACHE_ROOT,
                   log: Callable[[str], None] = print) -> Results:
    """Train and score every row on every fold run; write results.md, results.csv, summary.csv and
    augmentations.png into ``out``."""
    import torch

    cfg.validate()
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    threads, det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(cfg.threads)
    torch.use_deterministic_algorithms(True)
    res = Results(cfg)
    try:
        data = load_data(cfg, cache, log)
        res.timings["data_s"] = time.perf_counter() - t_wall
        pool = data["rig"]
        assert pool is not None
        res.data = {k: _describe_set(v) for k, v in data.items() if v is not None}
        seeds = sorted(set(int(s) for s in pool.subject))
        groups = fold_subjects(seeds, cfg.folds, cfg.seed)
        augmenters = {row: make_augmenter(row, cfg.rows_px) for row in cfg.rows}
        seg_cfg = TrainConfig(cfg.seg_epochs, cfg.batch, cfg.lr)
        cls_cfg = TrainConfig(cfg.cls_epochs, cfg.batch, cfg.lr)
        for fold in range(cfg.run_folds):
            test_subjects = groups[fold]
            train = pool.of_subjects([s for s in seeds if s not in test_subjects], "train")
            tests: dict[str, FrameSet] = {"rig held-out": pool.of_subjects(test_subjects, "rig held-out")}
            for name in ("shifted", "pymust"):
                if data[name] is not None and len(data[name]):  # type: ignore[arg-type]
                    tests[name] = data[name]  # type: ignore[assignment]
            seg_train = train.with_bone()
            _baselines(res, fold, seg_train, train, tests)
            for row in cfg.rows:
                t0 = time.perf_counter()
                fold_seed = item_seed(cfg.seed, fold)
                torch.manual_seed(fold_seed)
                seg = unet(cfg.unet_base)
                s_loss = train_model(seg, seg_train.images, seg_train.masks, seg_train.labels, "seg",
                                     augmenters[row], seg_cfg, fold_seed)
                torch.manual_seed(fold_seed + 1)
                cls = densenet121()
                c_loss = train_model(cls, train.images, train.masks, train.labels, "cls", augmenters[row], cls_cfg,
                                     fold_seed + 1)
                for test_name, test in tests.items():
                    seg_test = test.with_bone()
                    if len(seg_test):
                        prob = predict(seg, seg_test.images)[:, 0] > 0.5
                        _record(res, row, fold, test_name, "seg",
                                segmentation_scores(prob, seg_test.masks > 0, seg_test.spacing_mm), len(seg_test))
                    logits = predict(cls, test.images)[:, 0] > 0.5
                    _record(res, row, fold, test_name, "cls", classification_scores(logits, test.labels > 0), len(test))
                dt = time.perf_counter() - t0
                res.timings[f"fold{fold}/{row}_s"] = dt
                held = {r["metric"]: r["value"] for r in res.records if r["row"] == row and r["fold"] == fold
                        and r["test_set"] == "rig held-out"}
                log(f"fold {fold} {row:14s} seg loss {s_loss['loss']:.3f} cls loss {c_loss['loss']:.3f} | held-out "
                    f"Dice {held.get('dice', math.nan):.3f} HD {held.get('hd_mm', math.nan):.1f} mm acc "
                    f"{held.get('acc', math.nan):.3f} F1 {held.get('f1', math.nan):.3f} ({dt:.0f} s)")
        us = augmenters.get("usaugment")
        if isinstance(us, UsAugmenter) and us.nonfinite:
            res.notes.append(f"usaugment returned non-finite pixels in {us.nonfinite} training samples; "
                             "those pixels kept their input value")
        out.mkdir(parents=True, exist_ok=True)
        write_grid(out / "augmentations.png", pool, cfg)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(det)
    res.timings["wall_s"] = time.perf_counter() - t_wall
    res.timings["cpu_s"] = time.process_time() - t_cpu
    write_outputs(res, out)
    return res


def _baselines(res: Results, fold: int, seg_train: FrameSet, train: FrameSet, tests: dict[str, FrameSet]) -> None:
    """Trivial baselines: the prior mask for every frame; the training set's majority class."""
    prior = prior_mask(seg_train.masks)
    majority = bool(train.labels.mean() >= 0.5)
    for name, test in tests.items():
        seg_test = test.with_bone()
        if len(seg_test):
            pred = np.broadcast_to(prior, seg_test.masks.shape)
            _record(res, "baseline: prior mask / majority", fold, name, "seg",
                    segmentation_scores(pred, seg_test.masks > 0, seg_test.spacing_mm), len(seg_test))
        _record(res, "baseline: prior mask / majority", fold, name, "cls",
                classification_scores(np.full(len(test), majority), test.labels > 0), len(test))


def _describe_set(s: FrameSet) -> dict[str, Any]:
    return {"frames": len(s), "subjects": len(set(s.subject.tolist())), "bone_label_share": float(s.labels.mean()),
            "frames_with_bone_mask": int(s.masks.reshape(len(s), -1).any(axis=1).sum())}


# --------------------------------------------------------------------------- outputs


METRICS = (("seg", "dice", "Dice"), ("seg", "hd_mm", "HD mm"), ("cls", "acc", "ACC"), ("cls", "f1", "F1"))


def summarise(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and standard deviation (population, over folds) per row x test set x metric."""
    out: dict[tuple[str, str], dict[str, Any]] = {}
    for r in records:
        key = (r["row"], r["test_set"])
        entry = out.setdefault(key, {"row": r["row"], "test_set": r["test_set"]})
        entry.setdefault(r["metric"], []).append(float(r["value"]))
    rows = []
    for entry in out.values():
        row = {"row": entry["row"], "test_set": entry["test_set"]}
        folds = 0
        for _, metric, _ in (*METRICS, ("seg", "hd_empty", "")):
            values = entry.get(metric, [])
            row[f"{metric}_mean"] = float(np.mean(values)) if values else math.nan
            row[f"{metric}_std"] = float(np.std(values)) if values else math.nan
            folds = max(folds, len(values))
        row["folds"] = folds
        rows.append(row)
    return rows


def markdown_table(summary: Sequence[dict[str, Any]], test_set: str) -> str:
    lines = ["| row | Dice | HD (mm) | ACC | F1 |", "|---|---:|---:|---:|---:|"]
    entries = [s for s in summary if s["test_set"] == test_set]
    if not entries:
        return ""
    order = {r: k for k, r in enumerate(ROWS)}
    entries.sort(key=lambda s: order.get(s["row"], -1))
    best = {m: (max if m != "hd_mm" else min)(s[f"{m}_mean"] for s in entries
                                              if not s["row"].startswith("baseline")
                                              and not math.isnan(s[f"{m}_mean"])) for _, m, _ in METRICS
            if any(not math.isnan(s[f"{m}_mean"]) for s in entries if not s["row"].startswith("baseline"))}
    for s in entries:
        cells = []
        for _, m, _ in METRICS:
            mean, std = s[f"{m}_mean"], s[f"{m}_std"]
            if math.isnan(mean):
                cells.append("")
                continue
            text = f"{mean:.3f} ± {std:.3f}" if m != "hd_mm" else f"{mean:.2f} ± {std:.2f}"
            cells.append(f"**{text}**" if not s["row"].startswith("baseline") and mean == best.get(m) else text)
        lines.append(f"| {s['row']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_outputs(res: Results, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "results.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, ["row", "fold", "test_set", "task", "metric", "value", "n"])
        writer.writeheader()
        for r in res.records:
            writer.writerow({**r, "value": f"{r['value']:.6g}"})
    summary = summarise(res.records)
    keys = ["row", "test_set", "folds"] + [f"{m}_{s}" for _, m, _ in METRICS for s in ("mean", "std")] + [
        "hd_empty_mean"]
    with open(out / "summary.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, keys, extrasaction="ignore")
        writer.writeheader()
        for s in summary:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in s.items()})
    cfg = res.config
    parts = [f"# Augmentation experiment (seed Table 7.2), profile `{cfg.name}`", "",
             f"Mean ± std over {cfg.run_folds} of {cfg.folds} subject folds. U-Net (base {cfg.unet_base}) Dice and "
             f"Hausdorff distance (mm; an empty prediction scores the image diagonal) on frames with a bone label; "
             f"DenseNet121 accuracy and F1 (bone = spinous process / sacral crest under the probe centre). "
             f"Best mean per column in bold (baselines excluded).", "",
             "Settings: " + ", ".join(f"{k}={v}" for k, v in dataclasses.asdict(cfg).items()), "",
             "Data: " + json.dumps(res.data), "",
             f"Runtime: {res.timings.get('wall_s', 0.0):.0f} s wall, {res.timings.get('cpu_s', 0.0):.0f} s CPU "
             f"(data {res.timings.get('data_s', 0.0):.0f} s wall)."]
    for test in ("rig held-out", "shifted", "pymust"):
        table = markdown_table(summary, test)
        if table:
            parts += ["", f"## Test set: {test}", "", table]
    parts += ["", *[f"- {n}" for n in res.notes], "", "![augmentations](augmentations.png)", ""]
    (out / "results.md").write_text("\n".join(parts))


def write_grid(path: Path, pool: FrameSet, cfg: ExperimentConfig, draws: int = 4) -> None:
    """Per row, a frame with a spinous process and ``draws`` training-time draws of that row beside it."""
    import cv2

    from operators.augment.figure import tile

    seg = pool.with_bone()
    candidates = np.flatnonzero(seg.labels > 0)
    k = int(candidates[len(candidates) // 2]) if candidates.size else 0
    image, mask = seg.images[k], seg.masks[k]
    height = 4 * cfg.rows_px if cfg.rows_px < 128 else cfg.rows_px
    lines = []
    for row in cfg.rows:
        aug = make_augmenter(row, cfg.rows_px)
        cells = [tile(image, mask, f"original | {row}", height)]
        for d in range(draws):
            img, msk = aug(image, mask, item_seed(cfg.seed, 0xF16, d))
            cells.append(tile(img, msk, f"{row} {d + 1}", height))
        gap = np.zeros((cells[0].shape[0], 3, 3), np.uint8)
        line = [cells[0]]
        for c in cells[1:]:
            line += [gap, c]
        lines.append(np.hstack(line))
    width = max(line.shape[1] for line in lines)
    grid = np.vstack([np.pad(line, ((0, 3), (0, width - line.shape[1]), (0, 0))) for line in lines])
    if not cv2.imwrite(str(path), grid):
        raise DatasetError(f"could not write {path}")
