"""Training and cross-validation of the vertebra classifier on a simulated cohort (seed ch. 6.2.6, 6.3.1).

Cross-entropy, Adam at 0.0005 (the seed's settings), splits by subject only (no subject's frames
on both sides), seeded shuffling and augmentation (a horizontal flip: a transverse view of the
spine is left-right symmetric), deterministic CPU kernels.  A fifth of the training subjects is
held back to validate each epoch; the epoch with the best validation accuracy is kept (the seed
took its best cross-validation model).  The held-out test subjects are scored at the end, beside a
trivial baseline on the same frames: the fraction of black pixels in a 3 mm x 7 mm box under the
true spinous tip (a threshold fitted on the training frames; ``benchmarks/bench_rig_baselines.py``'s
shadow-box rule, given the tip depth the network is not told).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from operators.levels.classifier import build_model, predict, save_weights
from operators.levels.dataset import (
    DatasetError,
    FrameSet,
    git_revision,
    load_frames,
    load_manifest,
    load_subject,
    manifest_sha256,
)
from sonoflow.procfs import cpu_model

Progress = Callable[[str], None]

BLACK_LEVEL = 8  # of 255, as bench_rig_baselines
BOX_WIDTH_M = 0.003
BOX_DEPTH_M = 0.007
BOX_GAP_M = 0.001


@dataclass(frozen=True)
class TrainConfig:
    arch: str = "resnet18"
    epochs: int = 8
    batch_size: int = 32
    lr: float = 5e-4
    seed: int = 0
    threads: int = 2
    sweeps: tuple[str, ...] | None = None
    """Train on the sweeps whose names start with these (``("I_",)``: Dataset I only); None: all."""
    init_weights: str | None = None
    max_frames: int | None = None
    store: str = "float32"
    """How the weights file stores floats: float32, float16 or int8 (per output channel, for size)."""
    val_fraction: float = 0.2
    flip: bool = True

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0:
            raise DatasetError("epochs and batch size must be at least 1 and the learning rate positive")


# --------------------------------------------------------------------------- metrics


def confusion(labels: NDArray[np.int64], predicted: NDArray[np.int64]) -> list[list[int]]:
    """[[TN, FP], [FN, TP]]: rows actual gap/vertebra, columns predicted gap/vertebra."""
    return [[int(np.sum((labels == a) & (predicted == p))) for p in (0, 1)] for a in (0, 1)]


def scores(labels: NDArray[np.int64], probability: NDArray[np.float64]) -> dict[str, Any]:
    predicted = (probability >= 0.5).astype(np.int64)
    return {"accuracy": float(np.mean(predicted == labels)) if labels.size else math.nan,
            "confusion": confusion(labels, predicted), "frames": int(labels.size),
            "majority": float(max(np.mean(labels), 1 - np.mean(labels))) if labels.size else math.nan}


# --------------------------------------------------------------------------- trivial baseline


def shadow_fractions(root: Path, seeds: Sequence[int], sweep_prefixes: Sequence[str] | None) -> NDArray[np.float64]:
    """Per frame (in :func:`load_frames` order) the black fraction in the box under the nearest level's
    spinous tip: depth from the ground truth, less the skin indentation at that scanline."""
    manifest = load_manifest(root)
    settings = manifest["settings"]
    wanted = set(seeds)
    out = []
    for entry in manifest["subjects"]:
        if entry["seed"] not in wanted:
            continue
        subject = load_subject(root / entry["file"])
        truth = subject.ground_truth
        for name, sweep in subject.sweeps.items():
            if sweep_prefixes is not None and not name.startswith(tuple(sweep_prefixes)):
                continue
            aperture_m = float(sweep.info["probe"]["aperture_m"])
            out.append(box_fractions(sweep.frames, sweep.frame_level, sweep.frame_position_m,
                                     sweep.frame_indentation_m, truth, depth_m=float(settings["depth_m"]),
                                     aperture_m=aperture_m))
    return np.concatenate(out) if out else np.zeros(0)


def box_fractions(frames: NDArray[np.uint8], levels: NDArray[np.str_], positions_m: NDArray[np.float64],
                  indentation_m: NDArray[np.float32], truth: dict[str, Any], *, depth_m: float,
                  aperture_m: float) -> NDArray[np.float64]:
    """The shadow-box statistic of each frame (rows span ``depth_m``, columns the aperture)."""
    n, rows, cols = frames.shape
    dz, dx = depth_m / rows, aperture_m / cols
    out = np.zeros(n)
    for i in range(n):
        level = str(levels[i]) or "S1"
        tip_depth = float(truth["spinous_depth_m"][level])
        # probe x runs along -patient x in the transverse view (bench_rig_baselines.shadow_fraction)
        x_probe = -(float(truth["spinous_x_m"][level]) - float(positions_m[i, 0]))
        col = min(max(round((x_probe + 0.5 * aperture_m) / dx - 0.5), 0), cols - 1)
        line = min(round((col + 0.5) / cols * indentation_m.shape[1] - 0.5), indentation_m.shape[1] - 1)
        top = tip_depth - float(indentation_m[i, line]) + BOX_GAP_M
        r0, r1 = round(top / dz), round((top + BOX_DEPTH_M) / dz)
        half = max(1, round(0.5 * BOX_WIDTH_M / dx))
        box = frames[i, max(r0, 0):min(r1, rows), max(col - half, 0):min(col + half + 1, cols)]
        out[i] = float(np.mean(box <= BLACK_LEVEL)) if box.size else 0.0
    return out


def best_threshold(values: NDArray[np.float64], labels: NDArray[np.int64]) -> tuple[float, float]:
    """The threshold on ``values`` (vertebra when above) with the best accuracy, and that accuracy."""
    candidates = np.unique(np.concatenate([[0.0, 1.0], values]))
    mids = 0.5 * (candidates[1:] + candidates[:-1])
    accs = [float(np.mean((values > t) == labels)) for t in mids]
    k = int(np.argmax(accs))
    return float(mids[k]), accs[k]


# --------------------------------------------------------------------------- training


class _Deterministic:
    """Seeded torch with deterministic kernels and ``threads`` threads; restores the process state."""

    def __init__(self, seed: int, threads: int) -> None:
        self.seed, self.threads = seed, threads

    def __enter__(self) -> None:
        import torch

        self._before = (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled())
        torch.set_num_threads(self.threads)
        torch.use_deterministic_algorithms(True)
        torch.manual_seed(self.seed)

    def __exit__(self, *exc: object) -> None:
        import torch

        torch.set_num_threads(self._before[0])
        torch.use_deterministic_algorithms(self._before[1])


def subject_split(seeds: Sequence[int], fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """(train, validation) subjects: a seeded ``fraction`` of them (at least one of two or more) held back."""
    ordered = sorted(set(int(s) for s in seeds))
    if len(ordered) < 2 or fraction <= 0:
        return ordered, []
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5A11]))
    shuffled = [ordered[i] for i in rng.permutation(len(ordered))]
    n_val = min(len(ordered) - 1, max(1, round(fraction * len(ordered))))
    return sorted(shuffled[n_val:]), sorted(shuffled[:n_val])


def fit(train: FrameSet, val: FrameSet | None, cfg: TrainConfig, progress: Progress | None = None,
        size: int | None = None) -> tuple[Any, list[dict[str, Any]], int]:
    """Train a fresh model; return it at its best validation epoch, the per-epoch history and that epoch."""
    import torch

    say = progress or (lambda _: None)
    input_size = size or train.frames.shape[1]
    frames, labels = train.frames, train.labels
    if cfg.max_frames is not None and len(labels) > cfg.max_frames:
        keep = np.sort(np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xF4A3])).choice(
            len(labels), cfg.max_frames, replace=False))
        frames, labels = frames[keep], labels[keep]
    with _Deterministic(cfg.seed, cfg.threads):
        from operators.levels.classifier import _grey_to_imagenet

        model = build_model(cfg.arch, init_weights=cfg.init_weights)
        optimiser = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        loss_fn = torch.nn.CrossEntropyLoss()
        x_all = torch.from_numpy(np.ascontiguousarray(frames))
        y_all = torch.from_numpy(labels.astype(np.int64))
        generator = torch.Generator().manual_seed(cfg.seed)
        history: list[dict[str, Any]] = []
        best_state: dict[str, Any] | None = None
        best_acc, best_epoch = -1.0, 0
        n_batches = math.ceil(len(y_all) / cfg.batch_size)
        for epoch in range(1, cfg.epochs + 1):
            start = time.perf_counter()
            model.train()
            order = torch.randperm(len(y_all), generator=generator)
            total_loss, hits = 0.0, 0
            for b in range(n_batches):
                idx = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
                x = _grey_to_imagenet(x_all[idx])
                if cfg.flip:
                    flip = torch.rand(len(idx), generator=generator) < 0.5
                    x = torch.where(flip.view(-1, 1, 1, 1), torch.flip(x, dims=(3,)), x)
                y = y_all[idx]
                optimiser.zero_grad()
                logits = model(x)
                loss = loss_fn(logits, y)
                loss.backward()
                optimiser.step()
                total_loss += float(loss.detach()) * len(idx)
                hits += int((logits.argmax(1) == y).sum())
            row: dict[str, Any] = {"epoch": epoch, "train_loss": total_loss / len(y_all),
                                   "train_accuracy": hits / len(y_all)}
            if val is not None and len(val.labels):
                p = predict(model, val.frames, size=input_size)
                v = scores(val.labels, p)
                eps = 1e-7
                row["val_loss"] = float(-np.mean(np.log(np.where(val.labels == 1, p, 1 - p) + eps)))
                row["val_accuracy"], row["val_confusion"] = v["accuracy"], v["confusion"]
            row["wall_s"] = time.perf_counter() - start
            history.append(row)
            acc = row.get("val_accuracy", row["train_accuracy"])
            if acc > best_acc:
                best_acc, best_epoch = acc, epoch
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
            val_text = (f", val loss {row['val_loss']:.3f} acc {row['val_accuracy']:.3f}" if "val_accuracy" in row
                        else "")
            say(f"epoch {epoch}/{cfg.epochs}: train loss {row['train_loss']:.3f} acc {row['train_accuracy']:.3f}"
                f"{val_text} ({row['wall_s']:.0f} s, {len(y_all)} frames)")
        assert best_state is not None
        model.load_state_dict(best_state)
        model.eval()
    return model, history, best_epoch


def _train_seeds(root: Path) -> list[int]:
    seeds = [int(s["seed"]) for s in load_manifest(root)["subjects"] if s["split"] == "train"]
    if not seeds:
        raise DatasetError(f"{root}: the manifest has no training subjects")
    return seeds


def _test_seeds(root: Path) -> list[int]:
    return [int(s["seed"]) for s in load_manifest(root)["subjects"] if s["split"] == "test"]


def evaluate_with_baseline(root: Path, model: Any, size: int, train_seeds: Sequence[int], test_seeds: Sequence[int],
                           sweeps: Sequence[str] | None) -> dict[str, Any]:
    """Classifier and shadow-box rule on the test subjects' frames (rule's threshold from training frames)."""
    test = load_frames(root, seeds=test_seeds, sweep_prefixes=sweeps)
    result: dict[str, Any] = {"subjects": sorted(set(test.subjects.tolist())), "sweeps": sorted(set(
        test.sweeps.tolist())), "classifier": scores(test.labels, predict(model, test.frames, size=size))}
    per_subject = {}
    p = predict(model, test.frames, size=size)
    for s in result["subjects"]:
        mask = test.subjects == s
        per_subject[str(s)] = float(np.mean((p[mask] >= 0.5) == test.labels[mask]))
    result["classifier"]["per_subject_accuracy"] = per_subject
    train_frac = shadow_fractions(root, train_seeds, sweeps)
    train_labels = load_frames(root, seeds=train_seeds, sweep_prefixes=sweeps).labels
    threshold, train_acc = best_threshold(train_frac, train_labels)
    test_frac = shadow_fractions(root, test_seeds, sweeps)
    hits = (test_frac > threshold).astype(np.int64)
    result["shadow_box_baseline"] = {"threshold": threshold, "train_accuracy": train_acc,
                                     "accuracy": float(np.mean(hits == test.labels)),
                                     "confusion": confusion(test.labels, hits)}
    return result


def train_and_save(root: Path, out: Path, cfg: TrainConfig, progress: Progress | None = None) -> str:
    """Train on the cohort's training split, keep the best validation epoch, score the test split
    beside the baseline, write ``out`` (.pt) and ``out.json``; return a short report."""
    revision = git_revision()
    say = progress or (lambda _: None)
    start = time.perf_counter()
    manifest = load_manifest(root)
    size = int(manifest["settings"]["size"])
    train_seeds, val_seeds = subject_split(_train_seeds(root), cfg.val_fraction, cfg.seed)
    train = load_frames(root, seeds=train_seeds, sweep_prefixes=cfg.sweeps)
    val = load_frames(root, seeds=val_seeds, sweep_prefixes=cfg.sweeps) if val_seeds else None
    say(f"{cfg.arch} at {size}x{size}: {len(train.labels)} frames of {len(train_seeds)} subjects for training, "
        f"{0 if val is None else len(val.labels)} of {len(val_seeds)} for validation; {cfg.threads} threads, "
        f"{cpu_model()}")
    model, history, best_epoch = fit(train, val, cfg, say, size)
    test_seeds = _test_seeds(root)
    test = evaluate_with_baseline(root, model, size, train_seeds, test_seeds, cfg.sweeps) if test_seeds else None
    import torch

    meta = {
        "arch": cfg.arch, "input_size": size, "classes": ["gap", "vertebra"],
        "input": "grey frame resized (cv2 INTER_AREA) to input_size, /255, standardised per frame, replicated to "
                 "3 channels", "input_normalisation": "per_frame", "train_config": asdict(cfg), "seed": cfg.seed,
        "data": {"path": str(root), "manifest_sha256": manifest_sha256(root), "generated_at": manifest["git_revision"],
                 "train_subjects": train_seeds, "val_subjects": val_seeds, "test_subjects": test_seeds,
                 "train_frames": int(len(train.labels) if cfg.max_frames is None else min(cfg.max_frames,
                                                                                            len(train.labels)))},
        "epochs": cfg.epochs, "best_epoch": best_epoch, "history": history, "test": test,
        "git_revision": revision, "cpu": cpu_model(), "torch": torch.__version__,
        "wall_s": round(time.perf_counter() - start, 1),
    }
    saved = save_weights(model, out, meta, store=cfg.store)
    lines = [f"wrote {out} ({saved['bytes'] / 1e6:.1f} MB, {saved['dtype']}) and {out.with_suffix('.json')}; "
             f"best epoch {best_epoch}, {meta['wall_s']:.0f} s"]
    if test is not None:
        c, b = test["classifier"], test["shadow_box_baseline"]
        lines.append(f"test subjects {test['subjects']}: {c['frames']} frames; {cfg.arch} accuracy {c['accuracy']:.3f} "
                     f"(confusion [[TN, FP], [FN, TP]] {c['confusion']}); shadow-box rule {b['accuracy']:.3f}; "
                     f"majority class {c['majority']:.3f}")
    return "\n".join(lines)


def score_weights(root: Path, weights: Path, *, sweeps: Sequence[str] | None = None) -> str:
    """Score trained weights on ``root``'s test split beside the shadow-box rule (threshold fitted on the
    subjects the weights were trained on, from their metadata) and write the result into WEIGHTS.json
    as ``test`` (the weights themselves are untouched)."""
    from operators.levels.classifier import load_classifier, metadata_path

    model, meta = load_classifier(weights)
    test_seeds = _test_seeds(root)
    if not test_seeds:
        raise DatasetError(f"{root}: the manifest has no test subjects")
    trained_on = sorted(set(meta["data"]["train_subjects"]) | set(meta["data"].get("val_subjects", [])))
    overlap = sorted(set(trained_on) & set(test_seeds))
    if overlap:
        raise DatasetError(f"{root}: test subjects {overlap} were used to train {weights}")
    result = evaluate_with_baseline(root, model, int(meta["input_size"]), meta["data"]["train_subjects"],
                                    test_seeds, sweeps)
    result["data"] = {"path": str(root), "manifest_sha256": manifest_sha256(root)}
    meta["test"] = result
    metadata_path(weights).write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    c, b = result["classifier"], result["shadow_box_baseline"]
    return (f"{weights}: test subjects {result['subjects']}, {c['frames']} frames: {meta['arch']} accuracy "
            f"{c['accuracy']:.3f} (confusion [[TN, FP], [FN, TP]] {c['confusion']}); shadow-box rule "
            f"{b['accuracy']:.3f}; majority class {c['majority']:.3f}")


def cross_validate(root: Path, cfg: TrainConfig, *, folds: int = 5, out: Path | None = None,
                   progress: Progress | None = None) -> str:
    """K-fold cross-validation over the training subjects (folds by subject): accuracy per fold, the
    summed confusion matrix and the shadow-box rule per fold; written to ``out`` as JSON when given."""
    revision = git_revision()
    say = progress or (lambda _: None)
    seeds = sorted(_train_seeds(root))
    if folds < 2 or folds > len(seeds):
        raise DatasetError(f"{folds} folds need between 2 and {len(seeds)} (the training subjects) folds")
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xF01D]))
    shuffled = [seeds[i] for i in rng.permutation(len(seeds))]
    fold_of = {s: k % folds for k, s in enumerate(shuffled)}
    size = int(load_manifest(root)["settings"]["size"])
    rows = []
    total = np.zeros((2, 2), dtype=np.int64)
    start = time.perf_counter()
    for k in range(folds):
        held = [s for s in seeds if fold_of[s] == k]
        rest = [s for s in seeds if fold_of[s] != k]
        say(f"fold {k + 1}/{folds}: test subjects {held}")
        train = load_frames(root, seeds=rest, sweep_prefixes=cfg.sweeps)
        model, history, _ = fit(train, None, cfg, say, size)
        result = evaluate_with_baseline(root, model, size, rest, held, cfg.sweeps)
        c = result["classifier"]
        total += np.asarray(c["confusion"])
        rows.append({"fold": k + 1, "test_subjects": held, "accuracy": c["accuracy"], "confusion": c["confusion"],
                     "baseline_accuracy": result["shadow_box_baseline"]["accuracy"], "history": history})
        say(f"fold {k + 1}: accuracy {c['accuracy']:.3f}, shadow-box rule "
            f"{result['shadow_box_baseline']['accuracy']:.3f}")
    accs = np.array([r["accuracy"] for r in rows])
    base = np.array([r["baseline_accuracy"] for r in rows])
    report = {"arch": cfg.arch, "folds": rows, "accuracy_mean": float(accs.mean()), "accuracy_std": float(accs.std()),
              "baseline_mean": float(base.mean()), "confusion": total.tolist(), "train_config": asdict(cfg),
              "data": {"path": str(root), "manifest_sha256": manifest_sha256(root)}, "git_revision": revision,
              "cpu": cpu_model(), "wall_s": round(time.perf_counter() - start, 1)}
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")
    return (f"{cfg.arch} {folds}-fold by subject: accuracy {accs.mean():.3f} +- {accs.std():.3f} "
            f"(folds {', '.join(f'{a:.3f}' for a in accs)}); shadow-box rule {base.mean():.3f}; "
            f"confusion [[TN, FP], [FN, TP]] {total.tolist()}")
