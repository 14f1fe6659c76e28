"""The facet frame classifier and its training (seed ch. 6.2.8).

The seed's ResNet18 (torchvision's, two classes, :func:`operators.levels.classifier.build_model`)
with Adam, cross-entropy, learning rate 0.0005 decaying by 0.1 every 5 epochs, 30 epochs, on the
dataset's train split, the epoch with the best validation accuracy kept.  Frames are fed as the
level classifier feeds them (per-frame standardised grey replicated to 3 channels,
:func:`operators.levels.classifier.predict`).  Augmentation: a flip along the array (caudal <->
cranial), which keeps the label (a joint within 5 mm of the central beam stays there).

``small`` is a 4-block CNN whose head sees the final 4 x 4 map unpooled, so it keeps where in the
image the joint is (the label depends on it); it trains about 20 times faster than ResNet18 on one
core and is the quick profile's network (the tests' round trip).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from operators.facets.dataset import FacetDatasetError, load_frames, load_manifest, manifest_sha256
from operators.levels.classifier import STORES, predict, restored_state, save_weights
from operators.levels.dataset import FrameSet, git_revision
from operators.levels.train import _Deterministic, cpu_model, scores
from operators.weights import load_state, metadata_path, read_metadata

Progress = Callable[[str], None]
ARCHS = ("resnet18", "small")
TASK = "facet-frame"
CLASSES = ["no_facet", "facet"]


class FacetModelError(ValueError):
    """A weights file or its metadata that cannot be used for facet frames; says which and why."""


@dataclass(frozen=True)
class FacetTrainConfig:
    arch: str = "resnet18"
    epochs: int = 30
    batch_size: int = 32
    lr: float = 5e-4
    lr_step_epochs: int = 5
    lr_gamma: float = 0.1
    seed: int = 0
    threads: int = 1
    flip: bool = True
    balance: bool = True
    """Weight the cross-entropy by inverse class frequency."""
    depth_shift_frac: float = 0.2
    """Shift each training frame up or down by up to this fraction of its rows (zero fill): subjects'
    joints lie 25-45 mm deep, and a few training subjects do not span that."""
    store: str = "float32"
    """How the weights file keeps floats (:data:`operators.levels.classifier.STORES`): int8 puts
    ResNet18 in 11 MB, dequantised at load."""

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise FacetDatasetError(f"unknown architecture {self.arch!r}; one of {', '.join(ARCHS)}")
        if self.store not in STORES:
            raise FacetDatasetError(f"unknown weights storage {self.store!r}; one of {', '.join(STORES)}")
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0 or self.lr_step_epochs < 1:
            raise FacetDatasetError("epochs, batch size and lr step must be at least 1 and the learning rate positive")


def quick_config(seed: int = 0) -> FacetTrainConfig:
    """The small CNN for 6 epochs at 0.002 (a network from scratch on a few hundred frames needs a
    larger step than the seed's ResNet18), decaying to 0.0002 after 5 as the seed's schedule."""
    return FacetTrainConfig(arch="small", epochs=6, lr=2e-3, seed=seed)


def build_facet_network(arch: str, size: int) -> Any:
    """``resnet18`` (torchvision, 2 classes) or ``small`` for ``size`` x ``size`` 3-channel input."""
    from torch import nn

    if arch == "resnet18":
        from operators.levels.classifier import build_model

        return build_model("resnet18")
    if arch != "small":
        raise FacetModelError(f"unknown architecture {arch!r}; one of {', '.join(ARCHS)}")
    if size % 16:
        raise FacetModelError(f"the small network needs an input size divisible by 16, got {size}")
    layers: list[nn.Module] = []
    channels = 3
    for width in (16, 32, 48, 64):
        layers += [nn.Conv2d(channels, width, 3, padding=1, bias=False), nn.BatchNorm2d(width), nn.ReLU(),
                   nn.MaxPool2d(2)]
        channels = width
    layers += [nn.AdaptiveAvgPool2d(4), nn.Flatten(), nn.Dropout(0.3), nn.Linear(64 * 16, 2)]
    return nn.Sequential(*layers)


def shift_rows(x: Any, max_frac: float, generator: Any) -> Any:
    """Each (N, C, H, W) frame moved along H by a uniform whole number of rows in +-``max_frac`` H,
    the rows moved in filled with zeros (the standardised mean)."""
    import torch

    n, _, h, _ = x.shape
    limit = int(max_frac * h)
    if limit < 1:
        return x
    shifts = torch.randint(-limit, limit + 1, (n,), generator=generator)
    rows = torch.arange(h).view(1, h) - shifts.view(n, 1)  # source row of each output row
    valid = (rows >= 0) & (rows < h)
    index = rows.clamp(0, h - 1).view(n, 1, h, 1).expand(-1, x.shape[1], -1, x.shape[3])
    out = torch.gather(x, 2, index)
    return out * valid.view(n, 1, h, 1).to(out.dtype)


def fit(train: FrameSet, val: FrameSet, cfg: FacetTrainConfig, size: int,
        progress: Progress | None = None) -> tuple[Any, list[dict[str, Any]], int]:
    """Train a fresh network; return it at its best validation epoch, the history and that epoch."""
    import torch

    from operators.levels.classifier import _grey_to_imagenet

    say = progress or (lambda _: None)
    with _Deterministic(cfg.seed, cfg.threads):
        model = build_facet_network(cfg.arch, size)
        optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        schedule = torch.optim.lr_scheduler.StepLR(optimiser, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
        # Class-weighted: facet frames are a fifth to a third of a sweep; unweighted, every probability
        # stayed under 0.5 on held-out subjects and no sweep had a facet run.
        positive = float(train.labels.mean()) if len(train.labels) else 0.5
        if not 0 < positive < 1:
            raise FacetDatasetError(f"the training frames are all of one class (facet fraction {positive:.2f})")
        weight = torch.tensor([0.5 / (1 - positive), 0.5 / positive], dtype=torch.float32)
        loss_fn = torch.nn.CrossEntropyLoss(weight=weight if cfg.balance else None)
        x_all = torch.from_numpy(np.ascontiguousarray(train.frames))
        y_all = torch.from_numpy(train.labels.astype(np.int64))
        generator = torch.Generator().manual_seed(cfg.seed)
        history: list[dict[str, Any]] = []
        best_state: dict[str, Any] | None = None
        best_acc, best_epoch = -1.0, 0
        n_batches = math.ceil(len(y_all) / cfg.batch_size)
        for epoch in range(1, cfg.epochs + 1):
            start = time.perf_counter()
            lr = float(optimiser.param_groups[0]["lr"])
            model.train()
            order = torch.randperm(len(y_all), generator=generator)
            total_loss, hits = 0.0, 0
            for b in range(n_batches):
                idx = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
                x = _grey_to_imagenet(x_all[idx])
                if cfg.flip:
                    flip = torch.rand(len(idx), generator=generator) < 0.5
                    x = torch.where(flip.view(-1, 1, 1, 1), torch.flip(x, dims=(3,)), x)
                if cfg.depth_shift_frac > 0:
                    x = shift_rows(x, cfg.depth_shift_frac, generator)
                y = y_all[idx]
                optimiser.zero_grad()
                logits = model(x)
                loss = loss_fn(logits, y)
                loss.backward()
                optimiser.step()
                total_loss += float(loss.detach()) * len(idx)
                hits += int((logits.argmax(1) == y).sum())
            schedule.step()
            p = predict(model, val.frames, size=size)
            v = scores(val.labels, p)
            row = {"epoch": epoch, "lr": lr, "train_loss": total_loss / len(y_all), "train_accuracy": hits / len(y_all),
                   "val_accuracy": v["accuracy"], "val_confusion": v["confusion"],
                   "val_loss": float(-np.mean(np.log(np.where(val.labels == 1, p, 1 - p) + 1e-7))),
                   "wall_s": round(time.perf_counter() - start, 2)}
            history.append(row)
            if row["val_accuracy"] > best_acc:
                best_acc, best_epoch = row["val_accuracy"], epoch
                best_state = {k: t.detach().clone() for k, t in model.state_dict().items()}
            say(f"epoch {epoch}/{cfg.epochs} (lr {lr:.1e}): train loss {row['train_loss']:.3f} acc "
                f"{row['train_accuracy']:.3f}, val acc {row['val_accuracy']:.3f} ({row['wall_s']:.0f} s)")
        assert best_state is not None
        model.load_state_dict(best_state)
        model.eval()
    return model, history, best_epoch


def train_and_save(root: Path, out: Path, cfg: FacetTrainConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Train on ``root``'s train split, select on its val split, write ``out`` (.pt) and ``out.json``."""
    revision = git_revision()
    import torch

    say = progress or (lambda _: None)
    start = time.perf_counter()
    manifest = load_manifest(root)
    size = int(manifest["settings"]["size"])
    train, val = load_frames(root, "train"), load_frames(root, "val")
    say(f"{cfg.arch} at {size}x{size}: {len(train.labels)} training frames ({int(train.labels.sum())} facet) of "
        f"{len(set(train.subjects.tolist()))} subjects, {len(val.labels)} validation frames; {cfg.threads} threads, "
        f"{cpu_model()}")
    model, history, best_epoch = fit(train, val, cfg, size, say)
    best = history[best_epoch - 1]
    meta = {
        "task": TASK, "arch": cfg.arch, "input_size": size, "classes": CLASSES, "input_normalisation": "per_frame",
        "input": "grey frame (rows depth, columns scanlines caudal to cranial) resized with cv2 INTER_AREA, /255, "
                 "standardised per frame, replicated to 3 channels",
        "train_config": asdict(cfg), "seed": cfg.seed,
        "data": {"path": str(root), "manifest_sha256": manifest_sha256(root), "dataset_seed": manifest["seed"],
                 "generated_at": manifest["git_revision"], "settings": manifest["settings"],
                 "train_subjects": sorted(set(train.subjects.tolist())),
                 "val_subjects": sorted(set(val.subjects.tolist())),
                 "train_frames": len(train.labels), "val_frames": len(val.labels)},
        "best_epoch": best_epoch,
        "metrics": {"val_accuracy": best["val_accuracy"], "val_confusion": best["val_confusion"],
                    "val_majority": float(max(val.labels.mean(), 1 - val.labels.mean()))},
        "history": history, "git_revision": revision, "cpu": cpu_model(), "torch": torch.__version__,
        "wall_s": round(time.perf_counter() - start, 1),
    }
    return save_weights(model, out, meta, store=cfg.store)


def load_facet_model(path: Path | str) -> tuple[Any, dict[str, Any]]:
    """The network and metadata of ``WEIGHTS.pt`` + ``WEIGHTS.json`` from :func:`train_and_save`, checked."""
    path = Path(path)
    meta = read_metadata(path, FacetModelError, train_hint=f"sonoflow train facets --data DIR --out {path}",
                         require_sha256=True)
    if meta.get("task") != TASK:
        raise FacetModelError(f"{metadata_path(path)}: task {meta.get('task')!r}, expected {TASK!r} (a facet "
                              "classifier)")
    model = build_facet_network(str(meta["arch"]), int(meta["input_size"]))
    try:
        model.load_state_dict(restored_state(load_state(path, FacetModelError)))
    except (RuntimeError, KeyError) as exc:
        raise FacetModelError(f"{path}: does not fit {meta['arch']}: {str(exc).splitlines()[0]}") from exc
    model.eval()
    return model, meta
