"""Fixtures shared by the unit-test modules of one package (session scope: made once, read by many)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture(scope="session")
def tiny_levels_cohort(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The synthetic spine cohort of levels_cohort_helper (5 train, 3 test subjects) and its tiny
    classifier, made once for test_levels_train_tcn.py and test_levels_evaluate.py, which only read them
    (each trained its own classifier on its own copy of the cohort before: the same work twice)."""
    import torch
    from levels_cohort_helper import train_tiny_classifier, write_cohort

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        root = write_cohort(tmp_path_factory.mktemp("levels-cohort"), train=5, test=3)
        weights = train_tiny_classifier(root, tmp_path_factory.mktemp("levels-clf") / "tiny.pt")
    finally:
        torch.set_num_threads(before)
    return root, weights
