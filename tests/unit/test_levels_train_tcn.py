"""``sonoflow train tcn`` on a tiny cohort: signals and labels of a sweep, metadata, and that it learns (slow)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from operators.levels.dataset import load_subject
from operators.levels.eval_args import add_train_tcn_arguments
from operators.levels.labels import NUM_CLASSES, TruthLevels, class_labels
from operators.levels.tcn import accuracy, load_tcn
from operators.levels.train_tcn import run_training, sweep_signals_of, train_from_cohort

sys.path.insert(0, str(Path(__file__).resolve().parent))
from levels_cohort_helper import write_cohort

torch.set_num_threads(1)


def test_sweep_signals_cover_the_sweep_with_both_channels(tmp_path: Path) -> None:
    root = write_cohort(tmp_path / "c", train=1, test=0)
    subject = load_subject(root / "subject-01000.npz")
    sweep = next(iter(subject.sweeps.values()))
    signals = sweep_signals_of(sweep, sweep.frame_label.astype(np.float64))
    assert set(signals.channels) == {"force", "probability"}
    assert signals.stack("fusion").shape == (2, signals.size)
    y = signals.positions_m
    assert y[0] == pytest.approx(sweep.frame_position_m[0, 1], abs=0.002)
    assert y[-1] == pytest.approx(sweep.frame_position_m[-1, 1], abs=0.002)
    labels = class_labels(TruthLevels.from_ground_truth(subject.ground_truth), y)
    assert labels.min() == 0 and labels.max() == NUM_CLASSES - 1  # S1 .. past L1
    f = signals.channels["force"]
    assert f.min() == pytest.approx(0.0, abs=0.02) and f.max() == pytest.approx(1.0, abs=0.02)  # normalised


def test_bad_mode_and_missing_data_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    add_train_tcn_arguments(parser)  # the command's own options, defaults included
    args = parser.parse_args(["--data", str(tmp_path / "none"), "--classifier", str(tmp_path / "c.pt"),
                              "--out", str(tmp_path / "o"), "--modes", "fusion", "--epochs", "1"])
    assert run_training(args) == 2
    assert "manifest" in capsys.readouterr().out
    args.modes = "sound"
    assert run_training(args) == 2
    assert "unknown modes" in capsys.readouterr().out
    for bad in ("-5", "nan", "forty"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--data", "d", "--classifier", "c", "--out", "o", "--crop-mm", bad])
        assert "argument --crop-mm" in capsys.readouterr().err


@pytest.mark.slow
def test_train_tcn_learns_above_chance_on_held_out_subjects(tiny_levels_cohort: tuple[Path, Path],
                                                           tmp_path: Path) -> None:
    from operators.levels.classifier import load_classifier
    from operators.levels.train_tcn import cohort_signals, sequences_of

    root, weights = tiny_levels_cohort  # 5 training subjects (one kept for validation), test 2000-2002
    written = train_from_cohort(root, weights, tmp_path / "tcn", modes=("fusion",), epochs=25, seed=0)
    meta = written["fusion"]
    for key in ("seed", "epochs", "data", "metrics", "git_revision", "cpu", "classifier"):
        assert key in meta
    assert meta["data"]["manifest_sha256"] and len(meta["data"]["val_subjects"]) == 1
    assert not {2000, 2001} & set(meta["data"]["train_subjects"] + meta["data"]["val_subjects"])
    model, saved = load_tcn(tmp_path / "tcn" / "tcn-fusion.pt")
    assert saved["signals"] == "fusion" and saved["epochs"] == 25
    assert json.loads((tmp_path / "tcn" / "tcn-fusion.json").read_text())["metrics"]["train_accuracy"] > 0
    classifier, cmeta = load_classifier(weights)
    test = cohort_signals(root, [2000, 2001], classifier, int(cmeta["input_size"]))
    seqs = sequences_of(test, "fusion")
    labels = np.concatenate([y for _, y in seqs])
    chance = np.bincount(labels).max() / labels.size  # always the commonest class
    acc = accuracy(model, seqs)
    assert acc > max(0.5, 3 * chance), (acc, chance)
