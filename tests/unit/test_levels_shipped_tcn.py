"""The shipped MS-TCN weights: a flow selects them with ``method: tcn`` alone, they match the
cohort and classifier their JSON names, and the weights directory stays under 20 MB."""

from __future__ import annotations

import json

import pytest
import torch

from operators.levels.classifier import DEFAULT_WEIGHTS, file_sha256
from operators.levels.ops import LevelFusion
from operators.levels.tcn import WEIGHTS_DIR, load_tcn, shipped_weights
from operators.levels.train_tcn import MODES
from sonoflow.harness import run_operator

torch.set_num_threads(1)


@pytest.mark.parametrize("mode", MODES)
def test_fusion_loads_the_shipped_tcn_without_a_weights_path(mode: str) -> None:
    assert LevelFusion.Config.model_validate({"method": "tcn", "signals": mode}).weights is None
    out = run_operator(LevelFusion, [], config={"method": "tcn", "signals": mode})  # setup loads the network
    assert [port for port, _ in out] == ["status", "status"]  # and, with no input, says so at the end
    assert {msg.code for _, msg in out} == {"no_final", "no_signal"}
    model, meta = load_tcn(shipped_weights(mode))
    assert meta["signals"] == mode and model.arch.in_channels == len(meta["channels"])


def test_shipped_tcns_name_their_training_and_the_shipped_classifier() -> None:
    classifier_sha = file_sha256(DEFAULT_WEIGHTS)
    for mode in MODES:
        meta = json.loads(shipped_weights(mode).with_suffix(".json").read_text())
        assert meta["classifier"]["sha256"] == classifier_sha
        assert meta["epochs"] >= 1 and meta["git_revision"] and meta["data"]["manifest_sha256"]
        assert not set(meta["data"]["train_subjects"]) & set(meta["data"]["val_subjects"])
        assert all(s < 2000 for s in meta["data"]["train_subjects"])  # the cohort's test subjects are 2000..
        assert meta["metrics"]["validation_accuracy"] > 0.5


def test_weights_directory_stays_under_20_mb() -> None:
    assert sum(p.stat().st_size for p in WEIGHTS_DIR.iterdir() if p.is_file()) < 20e6
