"""Quick dataset -> train -> evaluate through the commands: the classifier must beat chance on the
held-out subjects' frames, and the report must hold every method; bad weights and data are refused."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from sonoflow.cli import main as sonoflow_main

# renders ~1,700 frames and trains a CNN for about a minute
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("torch_one_thread")]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("facets-rt")
    data, weights, results = root / "data", root / "w" / "facets.pt", root / "results"
    # Two worker processes, one subject each: the same files as --jobs 1 (per-subject seeds; every
    # subject's sha256 compared), the renders are a third to half of this module's time and pytest
    # leaves the second core idle.
    assert sonoflow_main(["dataset", "facets", "--subjects", "8", "--seed", "3", "--out", str(data), "--quick",
                          "--jobs", "2"]) == 0
    assert sonoflow_main(["train", "facets", "--data", str(data), "--out", str(weights), "--quick"]) == 0
    assert sonoflow_main(["evaluate", "facets", "--data", str(data), "--weights", str(weights),
                          "--out", str(results)]) == 0
    return data, weights, results


def test_classifier_beats_chance_on_held_out_frames(trained: tuple[Path, Path, Path]) -> None:
    from operators.facets.dataset import load_frames
    from operators.facets.evaluate import roc_auc
    from operators.facets.train import load_facet_model
    from operators.levels.classifier import predict

    data, weights, _ = trained
    model, meta = load_facet_model(weights)
    test = load_frames(data, "test")
    assert not set(test.subjects.tolist()) & set(meta["data"]["train_subjects"] + meta["data"]["val_subjects"])
    p = predict(model, test.frames, size=int(meta["input_size"]))
    assert roc_auc(test.labels, p) > 0.6
    # and facet frames score higher on average than the rest
    assert p[test.labels == 1].mean() > p[test.labels == 0].mean()


def test_the_shipped_resnet18_is_the_seeds_network_and_finds_facet_frames(trained: tuple[Path, Path, Path]) -> None:
    """operators/facets/weights/facets-resnet18.pt (int8 storage) on subjects it never saw."""
    from operators.facets.dataset import load_frames
    from operators.facets.evaluate import roc_auc
    from operators.facets.train import load_facet_model
    from operators.levels.classifier import predict

    data, _, _ = trained
    model, meta = load_facet_model(Path("operators/facets/weights/facets-resnet18.pt"))
    cfg = meta["train_config"]
    assert (meta["arch"], meta["dtype"], cfg["epochs"], cfg["lr"], cfg["lr_step_epochs"], cfg["lr_gamma"]) == (
        "resnet18", "int8", 30, 5e-4, 5, 0.1)
    test = load_frames(data, "test")
    assert not set(test.subjects.tolist()) & set(meta["data"]["train_subjects"] + meta["data"]["val_subjects"])
    p = predict(model, test.frames, size=int(meta["input_size"]))
    assert roc_auc(test.labels, p) > 0.85


def test_weights_metadata_names_seed_data_and_metrics(trained: tuple[Path, Path, Path]) -> None:
    from operators.facets.dataset import manifest_sha256

    data, weights, _ = trained
    meta = json.loads(weights.with_suffix(".json").read_text())
    assert meta["task"] == "facet-frame" and meta["arch"] == "small" and meta["seed"] == 0
    assert meta["data"]["manifest_sha256"] == manifest_sha256(data)
    assert meta["data"]["dataset_seed"] == 3
    assert len(meta["history"]) == 6 and [h["lr"] for h in meta["history"]][4:] == pytest.approx([2e-3, 2e-4])
    assert 0 <= meta["metrics"]["val_accuracy"] <= 1


def test_report_has_every_method_per_joint(trained: tuple[Path, Path, Path]) -> None:
    _, _, results = trained
    text = (results / "facets.md").read_text()
    methods = {"classifier", "classifier, no gate", "prior (no image)", "label ceiling"}
    for method in methods:
        assert f"| {method} | all |" in text
    assert "37/40" in text
    with (results / "facets.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r["method"] for r in rows} == methods
    assert len(rows) == 4 * 2 * 4  # 4 methods x 2 test subjects x 4 sweeps
    ceiling = [float(r["error_mm"]) for r in rows if r["method"] == "label ceiling" and r["error_mm"] != "-"]
    assert ceiling and max(ceiling) < 5.0  # the plane rule on true labels finds the joint
    for r in rows:
        assert (r["error_mm"] == "-") == bool(r["reason"])


def test_every_subject_split_says_which_subjects_trained_the_weights(trained: tuple[Path, Path, Path]) -> None:
    from operators.facets.evaluate import evaluate, markdown

    data, weights, _ = trained
    test = evaluate(data, weights)
    assert test["seen_subjects"] == [] and "Not held out" not in markdown(test)
    every = evaluate(data, weights, split="all")
    meta = json.loads(weights.with_suffix(".json").read_text())
    assert every["seen_subjects"] == sorted(meta["data"]["train_subjects"] + meta["data"]["val_subjects"])
    assert len({r.subject for r in every["results"]}) == 8
    assert f"**Not held out**: {len(every['seen_subjects'])} of these subjects" in markdown(every)


def test_foreign_weights_and_data_are_refused(trained: tuple[Path, Path, Path], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    data, weights, _ = trained
    foreign = tmp_path / "levels.pt"
    foreign.write_bytes(weights.read_bytes())
    meta = json.loads(weights.with_suffix(".json").read_text())
    meta["task"] = "vertebra"
    foreign.with_suffix(".json").write_text(json.dumps(meta))
    assert sonoflow_main(["evaluate", "facets", "--data", str(data), "--weights", str(foreign),
                          "--out", str(tmp_path / "r")]) == 2
    assert "task 'vertebra', expected 'facet-frame'" in capsys.readouterr().out
    assert sonoflow_main(["train", "facets", "--data", str(tmp_path), "--out", str(tmp_path / "x.pt"),
                          "--quick"]) == 2
    assert "no manifest.json" in capsys.readouterr().out
    tampered = tmp_path / "tampered.pt"
    tampered.write_bytes(weights.read_bytes() + b"\0")
    tampered.with_suffix(".json").write_text(weights.with_suffix(".json").read_text())
    assert sonoflow_main(["evaluate", "facets", "--data", str(data), "--weights", str(tampered),
                          "--out", str(tmp_path / "r")]) == 2
    assert "sha256 differs" in capsys.readouterr().out


def test_a_sweep_without_facet_frames_is_a_miss_with_its_reason(trained: tuple[Path, Path, Path]) -> None:
    from operators.facets.dataset import load_manifest, load_subject
    from operators.facets.evaluate import score_sweep

    data, _, _ = trained
    entry = load_manifest(data)["subjects"][-1]
    sweep = next(iter(load_subject(data / entry["file"]).sweeps.values()))
    result = score_sweep(sweep, np.zeros(len(sweep.frames)), entry["seed"], entry["bmi"], "classifier")
    assert not result.within and "no run of at least 3 frames" in result.reason


@pytest.fixture(scope="module")
def heatmap(trained: tuple[Path, Path, Path]) -> tuple[Path, Path]:
    data, weights, results = trained
    heat = results.parent / "w" / "heat.pt"
    assert sonoflow_main(["train", "facets", "--task", "heatmap", "--data", str(data), "--out", str(heat),
                          "--quick"]) == 0
    out = results.parent / "results-heat"
    assert sonoflow_main(["evaluate", "facets", "--data", str(data), "--weights", str(weights),
                          "--heatmap-weights", str(heat), "--out", str(out)]) == 0
    return heat, out


def test_heatmap_finds_the_joint_better_than_the_mean_offset(heatmap: tuple[Path, Path]) -> None:
    from operators.facets.evaluate import LOC_METHODS

    _, out = heatmap
    with (out / "facets_localisation.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r["method"] for r in rows} == set(LOC_METHODS)
    assert len(rows) == len(LOC_METHODS) * 2 * 4

    def in_plane(method: str) -> list[float]:
        return [float(r["in_plane_mm"]) for r in rows if r["method"] == method and r["in_plane_mm"] != "-"]

    ours, trivial = in_plane("heatmap, true plane"), in_plane("mean offset, true plane")
    assert len(ours) == len(trivial) == 8
    assert np.mean(ours) < 0.6 * np.mean(trivial)  # the network reads the joint off the image
    assert np.mean(ours) < 5.0
    text = (out / "facets.md").read_text()
    for method in LOC_METHODS:
        assert f"| {method} | all |" in text


def test_heatmap_metadata_names_seed_data_and_metrics(trained: tuple[Path, Path, Path],
                                                      heatmap: tuple[Path, Path]) -> None:
    from operators.facets.dataset import manifest_sha256
    from operators.facets.heatmap import load_heatmap_model

    data, _, _ = trained
    heat, _ = heatmap
    _, meta = load_heatmap_model(heat)
    assert meta["task"] == "facet-heatmap" and meta["seed"] == 0 and meta["width"] == 8
    assert meta["data"]["manifest_sha256"] == manifest_sha256(data)
    assert len(meta["history"]) == 12 and meta["git_revision"]
    assert meta["metrics"]["val_mean_mm"] == min(h["val_mean_mm"] for h in meta["history"])
    assert meta["bone_map"]["shadow_offset_m"] == pytest.approx(0.002)
    assert heat.stat().st_size < 5e6
