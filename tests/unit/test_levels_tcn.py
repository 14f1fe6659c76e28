"""MS-TCN (architecture, learning a small task, weights on disk) and the Kalman tracker."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from operators.levels.labels import NUM_CLASSES, TruthLevels, class_labels, segments_from_classes
from operators.levels.metrics import score_levels
from operators.levels.synthetic import jittered_tips, synthetic_truth
from operators.levels.tcn import (
    MultiStageTcn,
    TcnArchitecture,
    TcnError,
    TrainMetrics,
    _random_crop,
    dilated_conv3,
    load_tcn,
    save_tcn,
    tcn_classes,
    train_tcn,
)
from operators.levels.tracker import ConstantVelocityTracker

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("torch_one_thread")]  # trains a network for a few seconds


def test_architecture_is_the_seeds() -> None:
    model = MultiStageTcn(TcnArchitecture(in_channels=2))
    assert len(model.stages) == 3
    stage: Any = model.stages[0]
    assert stage.conv_in.in_channels == 2 and stage.conv_in.out_channels == 32 and stage.conv_in.kernel_size == (1,)
    assert [layer.conv_dilated.dilation[0] for layer in stage.layers] == [2**i for i in range(9)]
    assert all(layer.conv_dilated.kernel_size == (3,) for layer in stage.layers)
    second: Any = model.stages[1]
    assert second.conv_in.in_channels == NUM_CLASSES  # refines the softmax of the stage before
    out = model(torch.zeros(1, 2, 250))
    assert out.shape == (3, 1, NUM_CLASSES, 250)


SPACING_M = 0.002  # a coarser grid than the flow's 1 mm keeps the training short


def _sweep(seed: int) -> tuple[TruthLevels, np.ndarray, np.ndarray, np.ndarray]:
    """A 'probability' along the spine, high over each spinous process, with noise; labels from the truth."""
    rng = np.random.default_rng(seed)
    truth = TruthLevels.from_ground_truth(synthetic_truth(jittered_tips(seed), 0.009))
    y = np.arange(rng.uniform(-0.012, 0.0), truth.gap_mid_m[-1] + 0.01, SPACING_M)
    labels = class_labels(truth, y)
    signal = np.where(labels % 2 == 0, 0.85, 0.15) + rng.normal(0, 0.1, y.size)
    return truth, y, signal[None].astype(np.float32), labels


def _sequences(seeds: range) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(x, labels) for _, _, x, labels in map(_sweep, seeds)]


@pytest.fixture(scope="module")
def trained() -> tuple[MultiStageTcn, TrainMetrics]:
    torch.set_num_threads(1)
    return train_tcn(_sequences(range(0, 8)), epochs=8, seed=0, validation=_sequences(range(100, 103)),
                     architecture=TcnArchitecture(dropout=0.2))


def test_tcn_learns_to_count_levels_on_a_small_synthetic_task(trained: tuple[MultiStageTcn, TrainMetrics]) -> None:
    model, metrics = trained
    assert metrics.loss[-1] < 0.5 * metrics.loss[0]
    chance = 1.0 / NUM_CLASSES
    assert metrics.validation_accuracy[-1] > 0.5 > 5 * chance  # 0.69 when written
    assert metrics.train_accuracy > 0.5
    # its classes become levels that the seed's metric scores, on spines it never saw
    fractions = []
    for seed in range(200, 203):
        truth, y, x, _ = _sweep(seed)
        segs = segments_from_classes(tcn_classes(model, x), y)
        fractions.append(score_levels(segs, truth, sweep_m=(y[0], y[-1])).fraction_correct)
    assert np.mean(fractions) >= 0.6


def test_training_is_reproducible_for_a_seed() -> None:
    data = _sequences(range(2))
    a, _ = train_tcn(data, epochs=1, seed=5)
    b, _ = train_tcn(data, epochs=1, seed=5)
    c, _ = train_tcn(data, epochs=1, seed=6)
    pairs = list(zip(a.state_dict().values(), b.state_dict().values(), c.state_dict().values(), strict=True))
    assert all(torch.equal(x, y) for x, y, _ in pairs)
    assert not all(torch.equal(x, z) for x, _, z in pairs)


def test_random_crops_cut_signal_and_labels_together_and_reproducibly() -> None:
    n, crop = 200, 40
    x = torch.arange(2 * n, dtype=torch.float32).reshape(1, 2, n)  # channel 0: the sample index
    y = torch.arange(n)[None]
    rng = np.random.default_rng(3)
    heads, tails = [], []
    for _ in range(400):
        cx, cy = _random_crop(x, y, crop, rng)
        assert torch.equal(cx[0, 0].long(), cy[0])  # the labels stay on their samples
        head, tail = int(cy[0, 0]), n - 1 - int(cy[0, -1])
        assert 0 <= head <= crop and 0 <= tail <= crop and cy.shape[-1] == n - head - tail
        heads.append(head)
        tails.append(tail)
    assert 0.4 < np.mean(np.array(heads) == 0) < 0.6 and 0.4 < np.mean(np.array(tails) == 0) < 0.6
    assert max(heads) == crop and max(tails) == crop
    assert _random_crop(x[..., :8], y[..., :8], crop, rng)[1].shape[-1] >= 4  # at most a quarter off each end
    data = _sequences(range(2))
    a, _ = train_tcn(data, epochs=1, seed=5, crop_max=crop)
    b, _ = train_tcn(data, epochs=1, seed=5, crop_max=crop)
    c, _ = train_tcn(data, epochs=1, seed=5)
    pairs = list(zip(a.state_dict().values(), b.state_dict().values(), c.state_dict().values(), strict=True))
    assert all(torch.equal(p, q) for p, q, _ in pairs)
    assert not all(torch.equal(p, r) for p, _, r in pairs)
    with pytest.raises(TcnError, match="crop_max"):
        train_tcn(data, epochs=1, seed=5, crop_max=-1)


def test_unfolded_dilated_convolution_equals_torchs() -> None:
    conv = torch.nn.Conv1d(4, 5, 3, padding=8, dilation=8)
    x = torch.randn(1, 4, 37)
    torch.testing.assert_close(dilated_conv3(x, conv), conv(x), rtol=0, atol=1e-5)


def test_weights_round_trip_and_bad_files_are_refused(tmp_path: Path) -> None:
    model, metrics = train_tcn(_sequences(range(2)), epochs=1, seed=0)
    path = tmp_path / "tcn" / "fusion.pt"
    with pytest.raises(TcnError, match="channels"):
        save_tcn(model, path, signals="fusion")  # trained on 1 channel
    meta_path = save_tcn(model, path, signals="image", metadata={"seed": 0, "metrics": metrics.to_dict()})
    loaded, meta = load_tcn(path)
    assert meta["signals"] == "image" and meta["seed"] == 0 and meta["architecture"]["in_channels"] == 1
    x = _sequences(range(7, 8))[0][0]
    np.testing.assert_array_equal(tcn_classes(loaded, x), tcn_classes(model, x))
    with pytest.raises(TcnError, match="reads"):
        tcn_classes(loaded, np.zeros((2, 50), np.float32))
    meta_json = json.loads(meta_path.read_text())
    meta_json["architecture"]["channels"] = 16
    meta_path.write_text(json.dumps(meta_json))
    with pytest.raises(TcnError, match="do not load"):
        load_tcn(path)
    meta_path.unlink()
    with pytest.raises(TcnError, match="metadata"):
        load_tcn(path)
    with pytest.raises(TcnError, match="no such"):
        load_tcn(tmp_path / "missing.pt")
    with pytest.raises(TcnError, match="labels"):
        train_tcn([(np.zeros((1, 5), np.float32), np.array([0, 1, 2, 3, 99]))], epochs=1, seed=0)


def test_kalman_tracks_a_constant_velocity_target() -> None:
    rng = np.random.default_rng(4)
    v_true, x0 = 0.02, 0.05
    tracker = ConstantVelocityTracker(x0 + rng.normal(0, 0.003), stamp_ns=0, measurement_std_m=0.003,
                                      acceleration_std_mps2=0.001, initial_velocity_std_mps=0.05)
    errors, raw = [], []
    for k in range(1, 200):
        t_ns = k * 50_000_000
        truth = x0 + v_true * t_ns / 1e9
        z = truth + rng.normal(0, 0.003)
        tracker.update(z, t_ns)
        if k > 100:
            errors.append(tracker.position_m - truth)
            raw.append(z - truth)
    assert tracker.velocity_mps == pytest.approx(v_true, abs=0.002)
    assert np.sqrt(np.mean(np.square(errors))) < 0.5 * np.sqrt(np.mean(np.square(raw)))
    # prediction between measurements moves with the velocity; the uncertainty grows
    std_before = tracker.position_std_m
    at = tracker.stamp_ns + 1_000_000_000
    predicted = tracker.predict_to(at)
    assert predicted == pytest.approx(x0 + v_true * at / 1e9, abs=0.003)
    assert tracker.position_std_m > std_before
    with pytest.raises(ValueError, match="finite"):
        tracker.update(float("nan"), at)
