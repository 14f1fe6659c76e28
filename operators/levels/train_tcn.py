"""Training the MS-TCN of seed ch. 6.2.7 from a simulated cohort (``sonoflow train tcn``).

Each training sweep becomes one sequence, as the flow sees it at the end of a sweep: the tangential
force (the wrench's probe y, the seed's Fy) and the classifier's per-frame vertebra probability,
both zero-phase filtered in time and resampled at 1 mm along the spine (``operators.levels.signals``),
labelled per position with the level classes of the subject's ground truth (``class_labels``).
The classifier's probabilities come from the weights given (on the training subjects' own frames,
as the seed trained its TCN on its classifier's output). Validation subjects are a seeded fifth of
the training split, by subject (``train.subject_split``); the cohort's test split is never read.
Seed settings: cross-entropy, Adam at 0.0005, batch 1, 110 epochs (ch. 6.2.7).

The weights go to ``OUT/tcn-MODE.pt`` for each mode (image, force, fusion) with the JSON beside
(seed, data manifest hash, epochs, validation metrics, git revision, CPU). Mode ``blank`` is the
trivial baseline: the same network, labels and sequence lengths, but its one input channel is all
zeros, so whatever it gets right it reads from the position along the sequence alone (its ends).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from operators.levels.dataset import (
    FRAME_HZ,
    WRENCH_HZ,
    DatasetError,
    SweepData,
    git_revision,
    load_manifest,
    load_subject,
    manifest_sha256,
)
from operators.levels.eval_args import SEED_EPOCHS
from operators.levels.force import SMOOTH_CUTOFF_HZ
from operators.levels.labels import SIGNAL_CHANNELS, TruthLevels, class_labels
from operators.levels.signals import (
    DEFAULT_SPACING_M,
    SpatialSignals,
    align,
    force_along_spine,
    probability_along_spine,
)

Progress = Callable[[str], None]
MODES: tuple[str, ...] = ("image", "force", "fusion")
BLANK = "blank"
"""The position-only mode (``operators.levels.tcn.BLANK``): a zero channel of the sweep's length."""


def sweep_signals_of(sweep: SweepData, probability: NDArray[np.float64] | None, *,
                     smooth_cutoff_hz: float = SMOOTH_CUTOFF_HZ,
                     spacing_m: float = DEFAULT_SPACING_M) -> SpatialSignals:
    """Zero-phase force (and probability, when given) of one recorded sweep along the spine.

    ``smooth_cutoff_hz`` is the force and probability low-pass (seed 0.3 Hz; 1 Hz the ablation)."""
    found = {"force": force_along_spine(sweep.wrench_force_n[:, 1], sweep.wrench_position_m, float(WRENCH_HZ),
                                        spacing_m=spacing_m, zero_phase=True, smooth_cutoff_hz=smooth_cutoff_hz)}
    if probability is not None:
        if len(probability) != len(sweep.frame_stamp_ns):
            raise DatasetError(f"sweep {sweep.name}: {len(probability)} probabilities for "
                               f"{len(sweep.frame_stamp_ns)} frames")
        found["probability"] = probability_along_spine(probability, sweep.frame_position_m, FRAME_HZ,
                                                       spacing_m=spacing_m, zero_phase=True,
                                                       smooth_cutoff_hz=smooth_cutoff_hz)
    return align(spacing_m, **found)


def truth_of(ground_truth: dict[str, Any]) -> TruthLevels:
    return TruthLevels.from_ground_truth(ground_truth)


@dataclass(frozen=True)
class SweepSignals:
    """One sweep's signals along the spine and its true classes there."""

    subject: int
    sweep: str
    signals: SpatialSignals
    labels: NDArray[np.int64]


def cohort_signals(root: Path, seeds: Sequence[int], classifier: Any, input_size: int, *,
                   sweep_prefixes: Sequence[str] | None = None, smooth_cutoff_hz: float = SMOOTH_CUTOFF_HZ,
                   progress: Progress | None = None) -> list[SweepSignals]:
    """Signals and labels of every sweep of the subjects ``seeds`` (probabilities from ``classifier``;
    ``None``: a zero probability, for the position-only mode, on the same grid span as a real one)."""
    from operators.levels.classifier import predict

    manifest = load_manifest(root)
    by_seed = {int(e["seed"]): e for e in manifest["subjects"]}
    missing = [s for s in seeds if s not in by_seed]
    if missing:
        raise DatasetError(f"{root}: subjects {missing} are not in the manifest")
    out = []
    for seed in seeds:
        subject = load_subject(root / by_seed[seed]["file"])
        truth = truth_of(subject.ground_truth)
        for name, sweep in subject.sweeps.items():
            if sweep_prefixes is not None and not name.startswith(tuple(sweep_prefixes)):
                continue
            p = (np.zeros(len(sweep.frame_stamp_ns)) if classifier is None
                 else predict(classifier, sweep.frames, size=input_size))
            signals = sweep_signals_of(sweep, p, smooth_cutoff_hz=smooth_cutoff_hz)
            out.append(SweepSignals(seed, name, signals, class_labels(truth, signals.positions_m)))
        if progress is not None:
            progress(f"signals of subject {seed}: {len(subject.sweeps)} sweeps")
    return out


def mode_input(signals: SpatialSignals, mode: str) -> NDArray[np.float32]:
    """The (C, N) network input of ``mode``: the mode's signals, or for ``blank`` one zero channel."""
    if mode == BLANK:
        return np.zeros((1, signals.size), np.float32)
    return signals.stack(mode)


def sequences_of(items: Sequence[SweepSignals], mode: str) -> list[tuple[NDArray[np.float32], NDArray[np.int64]]]:
    return [(mode_input(s.signals, mode), s.labels) for s in items if s.signals.size > 0]


def train_from_cohort(root: Path, classifier_weights: Path, out_dir: Path, *, modes: Sequence[str] = MODES,
                      epochs: int = SEED_EPOCHS, seed: int = 0, val_fraction: float = 0.2,
                      sweep_prefixes: Sequence[str] | None = None, threads: int = 1, crop_mm: float = 0.0,
                      progress: Progress | None = None) -> dict[str, dict[str, Any]]:
    """Train one MS-TCN per mode on the cohort's training split; write ``out_dir/tcn-MODE.pt`` + JSON.
    ``crop_mm``: cut each end of a training sweep by up to this much, at random (``tcn.train_tcn``).

    Returns the metadata written, by mode."""
    revision = git_revision()
    import torch

    from operators.levels.classifier import file_sha256, load_classifier
    from operators.levels.tcn import save_tcn, train_tcn
    from operators.levels.train import subject_split
    from sonoflow.procfs import cpu_model

    say = progress or (lambda _: None)
    bad = [m for m in modes if m not in SIGNAL_CHANNELS and m != BLANK]
    if bad:
        raise DatasetError(f"unknown modes {bad}; use {', '.join(SIGNAL_CHANNELS)} or {BLANK}")
    needs_classifier = any(m != BLANK for m in modes)
    start = time.perf_counter()
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        manifest = load_manifest(root)
        train_all = sorted(int(e["seed"]) for e in manifest["subjects"] if e["split"] == "train")
        if not train_all:
            raise DatasetError(f"{root}: the manifest has no training subjects")
        train_seeds, val_seeds = subject_split(train_all, val_fraction, seed)
        classifier, cmeta = load_classifier(classifier_weights)
        size = int(cmeta["input_size"])
        say(f"classifier {cmeta['arch']} at {size}x{size}; {len(train_seeds)} training subjects, "
            f"{len(val_seeds)} validation subjects")
        reader = classifier if needs_classifier else None  # blank alone: no frame is classified
        train_items = cohort_signals(root, train_seeds, reader, size, sweep_prefixes=sweep_prefixes, progress=say)
        val_items = cohort_signals(root, val_seeds, reader, size, sweep_prefixes=sweep_prefixes, progress=say)
        written: dict[str, dict[str, Any]] = {}
        for mode in modes:
            mode_start = time.perf_counter()
            train_seq, val_seq = sequences_of(train_items, mode), sequences_of(val_items, mode)

            def report(epoch: int, loss: float, val: float | None, mode: str = mode) -> None:
                if epoch == 0 or (epoch + 1) % 10 == 0 or epoch + 1 == epochs:
                    val_text = "" if val is None else f", validation accuracy {val:.3f}"
                    say(f"tcn {mode} epoch {epoch + 1}/{epochs}: loss {loss:.3f}{val_text}")

            model, metrics = train_tcn(train_seq, epochs=epochs, seed=seed, validation=val_seq, progress=report,
                                       crop_max=round(crop_mm / 1000 / DEFAULT_SPACING_M))
            meta = {
                "seed": seed, "epochs": epochs, "learning_rate": 5e-4, "crop_mm": crop_mm,
                "data": {"path": str(root), "manifest_sha256": manifest_sha256(root),
                         "train_subjects": train_seeds, "val_subjects": val_seeds,
                         "train_sequences": len(train_seq), "val_sequences": len(val_seq),
                         "sweeps": list(sweep_prefixes) if sweep_prefixes else "all",
                         "smooth_cutoff_hz": SMOOTH_CUTOFF_HZ, "spacing_m": DEFAULT_SPACING_M},
                "classifier": {"weights": str(classifier_weights), "sha256": file_sha256(classifier_weights),
                               "arch": cmeta["arch"], "read": mode != BLANK},
                "metrics": {"train_accuracy": metrics.train_accuracy,
                            "validation_accuracy": metrics.validation_accuracy[-1]
                            if metrics.validation_accuracy else None,
                            "loss": metrics.loss, "validation_accuracy_per_epoch": metrics.validation_accuracy},
                "git_revision": revision, "cpu": cpu_model(), "torch": torch.__version__,
                "threads": threads, "wall_s": round(time.perf_counter() - mode_start, 1),
            }
            path = out_dir / f"tcn-{mode}.pt"
            save_tcn(model, path, signals=mode, metadata=meta)
            written[mode] = meta
            val_acc = metrics.validation_accuracy[-1] if metrics.validation_accuracy else None
            say(f"wrote {path}: train accuracy {metrics.train_accuracy:.3f}, validation "
                f"{'n/a' if val_acc is None else f'{val_acc:.3f}'} ({meta['wall_s']:.0f} s)")
        say(f"done in {time.perf_counter() - start:.0f} s")
        return written
    finally:
        torch.set_num_threads(before)


def run_training(args: argparse.Namespace) -> int:
    """``sonoflow train tcn``: the command's body (cli.py imports it lazily)."""
    from operators.levels.classifier import ClassifierError
    from operators.levels.tcn import TcnError

    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip())
    try:
        train_from_cohort(Path(args.data), Path(args.classifier), Path(args.out), modes=modes, epochs=args.epochs,
                          seed=args.seed, val_fraction=args.val_fraction,
                          sweep_prefixes=tuple(args.sweeps.split(",")) if args.sweeps else None,
                          threads=args.threads, crop_mm=args.crop_mm, progress=lambda line: print(line, flush=True))
    except (DatasetError, ClassifierError, TcnError) as exc:
        print(f"error: {exc}")
        return 2
    return 0
