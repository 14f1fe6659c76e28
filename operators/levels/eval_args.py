"""Command-line options of ``sonoflow train tcn`` and ``sonoflow evaluate spine``.

Kept apart from ``train_tcn`` and ``evaluate`` (which import numpy, scipy and torch) so that
``cli.register`` can build the parsers at every ``sonoflow`` start without importing them.
"""

from __future__ import annotations

import argparse

SEED_EPOCHS = 110
"""The seed's TCN epochs (ch. 6.2.7)."""


def millimetres_at_least_0(text: str) -> float:
    """An argparse type: a length in mm, 0 or more (argparse names the option in its message)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of mm: {text!r}") from None
    if not value >= 0:  # also refuses NaN
        raise argparse.ArgumentTypeError(f"must be at least 0 mm, got {text}")
    return value


def add_train_tcn_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="cohort directory from `sonoflow dataset spine`")
    p.add_argument("--classifier", required=True, help="classifier weights (.pt with .json beside)")
    p.add_argument("--out", required=True, help="directory for tcn-MODE.pt and tcn-MODE.json")
    p.add_argument("--modes", default="image,force,fusion", help="signals to train a network on (comma list)")
    p.add_argument("--epochs", type=int, default=SEED_EPOCHS, help=f"default {SEED_EPOCHS} (the seed's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-fraction", type=float, default=0.2, help="training subjects held back for validation")
    p.add_argument("--sweeps", default=None, help="only sweeps whose names start with these (comma list)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--crop-mm", type=millimetres_at_least_0, default=0.0,
                   help="cut each end of a training sweep by up to this many mm at random (default 0: whole)")


def add_evaluate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="cohort directory from `sonoflow dataset spine` (its test split)")
    p.add_argument("--classifier", required=True, help="classifier weights (.pt with .json beside)")
    p.add_argument("--tcn", nargs="*", default=[], help="MS-TCN weights from `sonoflow train tcn` (one per mode)")
    p.add_argument("--out", required=True, help="directory for evaluation.md, CSVs, JSON and PNGs")
    p.add_argument("--quick", action="store_true", help="2 test subjects, box rule fitted on 2, one figure")
    p.add_argument("--sweeps", default="protocol", help="sweeps scored, by name prefix (comma list; a subject "
                                                        "without one is scored on all its sweeps); '' for all")
    p.add_argument("--max-subjects", type=int, default=None, help="score only the first N test subjects")
    p.add_argument("--figures", type=int, default=3, help="scans drawn like seed Fig. 6.11")
    p.add_argument("--cv", nargs="*", default=[], help="`sonoflow train classifier --folds 5` JSON reports")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
