"""The vertebra classifier: networks, weights files, the operator's inputs, and a tiny retraining that learns."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from operators.levels.classifier import (
    ARCHS,
    DEFAULT_WEIGHTS,
    QUANT_ENGINE,
    ClassifierError,
    VertebraClassifier,
    activation_ranges,
    build_model,
    calibration_path,
    file_sha256,
    load_classifier,
    load_int8,
    predict,
    quantize,
    save_weights,
)
from sonoflow.harness import run_operator
from sonoflow.messages import image_from_array

# torch networks; the retraining runs the rig and trains for a minute
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("torch_one_thread")]


def tiny_weights(tmp_path: Path, arch: str = "resnet18", size: int = 32) -> Path:
    import torch

    torch.manual_seed(0)
    path = tmp_path / f"{arch}.pt"
    save_weights(build_model(arch), path, {"arch": arch, "input_size": size})
    return path


@pytest.mark.parametrize("arch", ARCHS)
def test_each_architecture_gives_probabilities(arch: str) -> None:
    import torch

    torch.manual_seed(0)
    model = build_model(arch)
    frames = np.random.default_rng(0).integers(0, 256, (3, 70, 40), dtype=np.uint8)  # resized to 32 x 32
    p = predict(model, frames, size=32)
    assert p.shape == (3,) and np.all((p >= 0) & (p <= 1))
    assert np.array_equal(p, predict(model, list(frames), size=32))  # same frames, same answer


def test_local_init_weights_load_except_the_head(tmp_path: Path) -> None:
    import torch

    from operators.torchvision_compat import import_torchvision

    torch.manual_seed(1)
    imagenet = import_torchvision().models.resnet18(weights=None)  # 1000 classes, as an ImageNet file
    torch.save(imagenet.state_dict(), tmp_path / "imagenet.pth")
    model = build_model("resnet18", init_weights=tmp_path / "imagenet.pth")
    assert torch.equal(model.conv1.weight, imagenet.conv1.weight)
    assert model.fc.out_features == 2
    torch.save(build_model("vgg11_bn").state_dict(), tmp_path / "vgg.pth")
    with pytest.raises(ClassifierError, match="not a resnet18 state_dict"):
        build_model("resnet18", init_weights=tmp_path / "vgg.pth")
    with pytest.raises(ClassifierError, match="unknown architecture 'resnet50'"):
        build_model("resnet50")


@pytest.mark.parametrize("store", ["float32", "float16", "int8"])
def test_weights_round_trip(tmp_path: Path, store: str) -> None:
    import torch

    torch.manual_seed(0)
    model = build_model("resnet18")
    frames = np.random.default_rng(1).integers(0, 256, (4, 32, 32), dtype=np.uint8)
    meta = save_weights(model, tmp_path / "w.pt", {"arch": "resnet18", "input_size": 32}, store=store)
    loaded, meta = load_classifier(tmp_path / "w.pt")
    assert meta["dtype"] == store and meta["weights_sha256"]
    size_mb = (tmp_path / "w.pt").stat().st_size / 1e6
    assert size_mb == pytest.approx({"float32": 44.8, "float16": 22.4, "int8": 11.3}[store], rel=0.05)
    p_loaded, p_model = predict(loaded, frames, size=32), predict(model, frames, size=32)
    assert np.allclose(p_loaded, p_model, atol=0 if store == "float32" else 0.02)


def test_missing_or_mismatched_weights_fail_setup_clearly(tmp_path: Path) -> None:
    frame = ("image", image_from_array(np.zeros((512, 256), np.uint8), stamp_ns=1))
    with pytest.raises(ClassifierError, match="no such weights file"):
        run_operator(VertebraClassifier, [frame], config={"weights": str(tmp_path / "none.pt")})
    path = tiny_weights(tmp_path)
    meta = json.loads(path.with_suffix(".json").read_text())
    path.with_suffix(".json").write_text(json.dumps({**meta, "arch": "densenet121", "weights_sha256": None}))
    with pytest.raises(ClassifierError, match="does not fit densenet121"):
        load_classifier(path)
    path.with_suffix(".json").write_text(json.dumps(meta))
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(ClassifierError, match="sha256 differs"):
        load_classifier(path)
    path.with_suffix(".json").unlink()
    with pytest.raises(ClassifierError, match="no metadata"):
        load_classifier(path)


def test_operator_stamps_probabilities_and_skips_bad_frames(tmp_path: Path) -> None:
    path = tiny_weights(tmp_path)
    rng = np.random.default_rng(2)
    good = [rng.integers(0, 256, (512, 256), dtype=np.uint8) for _ in range(3)]
    inputs = [
        ("image", image_from_array(good[0], stamp_ns=100)),
        ("image", image_from_array(np.zeros((256, 256), np.uint8), stamp_ns=200)),  # wrong size
        ("image", image_from_array(np.zeros((512, 256, 3), np.uint8), stamp_ns=300)),  # rgb8
        ("image", image_from_array(good[1], stamp_ns=400)),
        ("image", image_from_array(good[2], stamp_ns=500)),
    ]
    out = run_operator(VertebraClassifier, inputs, config={"weights": str(path)})
    probs = [(msg.header.stamp.nanosec, msg.value) for port, msg in out if port == "probability"]
    status = [msg for port, msg in out if port == "status"]
    assert [s for s, _ in probs] == [100, 400, 500]
    model, _ = load_classifier(path)
    expected = predict(model, good, size=32)
    assert np.allclose([p for _, p in probs], expected, atol=1e-6)
    assert [s.skipped for s in status] == [1, 2]
    assert "size 256x256" in status[0].detail and "expected 256x512" in status[0].detail
    assert "encoding 'rgb8'" in status[1].detail and status[1].header.stamp.nanosec == 300


def calibrated_tiny_weights(tmp_path: Path) -> tuple[Path, list[np.ndarray]]:
    """Tiny weights with a ``.int8.json`` beside them (ranges from 16 random frames), and 3 other frames."""
    path = tiny_weights(tmp_path)
    model, _ = load_classifier(path)
    rng = np.random.default_rng(5)
    calibration = rng.integers(0, 256, (16, 32, 32), dtype=np.uint8)
    record = {"weights_sha256": file_sha256(path), "engine": QUANT_ENGINE,
              "ranges": activation_ranges(model, calibration, 32)}
    calibration_path(path).write_text(json.dumps(record))
    return path, [rng.integers(0, 256, (512, 256), dtype=np.uint8) for _ in range(3)]


def test_int8_path_is_deterministic_and_close_to_float32(tmp_path: Path) -> None:
    path, frames = calibrated_tiny_weights(tmp_path)
    model, _ = load_classifier(path)
    ranges = json.loads(calibration_path(path).read_text())["ranges"]
    assert ranges and all(low <= high for low, high in ranges.values())
    q = quantize(model, ranges, 32)
    p = predict(q, frames, size=32)
    assert np.array_equal(p, predict(load_int8(path), frames, size=32))  # rebuilt from the file: same bits
    assert np.array_equal(p, np.concatenate([predict(q, [f], size=32) for f in frames]))  # batch 1 = batched
    assert not np.array_equal(p, predict(model, frames, size=32))  # really another path
    assert np.max(np.abs(p - predict(model, frames, size=32))) < 0.05
    inputs = [("image", image_from_array(f, stamp_ns=100 * (i + 1))) for i, f in enumerate(frames)]
    runs = [[m.value for port, m in run_operator(VertebraClassifier, inputs, config={
        "weights": str(path), "precision": "int8"}) if port == "probability"] for _ in range(2)]
    assert runs[0] == runs[1] == p.tolist()


def test_int8_calibration_must_fit_the_weights(tmp_path: Path) -> None:
    path, _ = calibrated_tiny_weights(tmp_path)
    record = json.loads(calibration_path(path).read_text())
    model, _ = load_classifier(path)
    with pytest.raises(ClassifierError, match="do not fit this network"):
        quantize(model, dict(list(record["ranges"].items())[1:]), 32)
    calibration_path(path).write_text(json.dumps({**record, "weights_sha256": "0" * 64}))
    with pytest.raises(ClassifierError, match="calibrated for other weights"):
        load_int8(path)
    calibration_path(path).unlink()
    with pytest.raises(ClassifierError, match="int8 inference needs"):
        run_operator(VertebraClassifier, [], config={"weights": str(path), "precision": "int8"})


def test_shipped_weights_have_a_current_int8_calibration() -> None:
    """The flow runs the shipped weights in int8: their calibration must be of these weights."""
    model, meta = load_classifier(DEFAULT_WEIGHTS)
    record = json.loads(calibration_path(DEFAULT_WEIGHTS).read_text())
    assert record["weights_sha256"] == file_sha256(DEFAULT_WEIGHTS)
    assert not set(record["data"]["subjects"]) & set(meta["test"]["subjects"])  # never calibrated on test frames
    frames = np.random.default_rng(9).integers(0, 256, (2, 512, 256), dtype=np.uint8)
    p = predict(load_int8(DEFAULT_WEIGHTS, model, meta), frames, size=int(meta["input_size"]))
    assert p.shape == (2,) and np.all((p >= 0) & (p <= 1))


def test_a_tiny_retraining_learns(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Three subjects' short sweeps at 32 x 32 (the rig's frames resized smaller: a quarter of the pixels
    of 64 x 64 to train on); trained on two, scored on the third: well above chance.

    10 epochs: at 6, seed 0 hit an epoch that calls most of the dark test subject's vertebra frames gaps
    (0.485) once the sweeps began at their drawn start (a few ramp frames changed); seeds 1-3 gave 0.90-0.97,
    and at 10 epochs seeds 0-2 gave 0.88-0.97."""
    from operators.levels.dataset import DATASET_I, CohortPlan, GeneratorSettings, generate_cohort
    from operators.levels.train import TrainConfig, train_and_save

    root = tmp_path_factory.mktemp("cohort")
    plan = CohortPlan((1000, 1001), (2000,), DATASET_I, DATASET_I, GeneratorSettings(size=32, max_length_m=0.08))
    generate_cohort(root, plan, jobs=2)
    out = root / "w.pt"
    cfg = TrainConfig(epochs=10, batch_size=16, threads=1, val_fraction=0.0)
    report = train_and_save(root, out, cfg)
    meta = json.loads(out.with_suffix(".json").read_text())
    test = meta["test"]["classifier"]
    assert meta["data"]["train_subjects"] == [1000, 1001] and meta["data"]["test_subjects"] == [2000]
    assert len(meta["history"]) == 10 and meta["git_revision"] and meta["cpu"]
    assert test["frames"] > 40
    assert test["accuracy"] >= 0.75 and test["accuracy"] > test["majority"] + 0.15, report
    assert "shadow-box rule" in report
