"""The facet networks, the depth-shift augmentation and the weights file checks (no dataset)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from operators.facets.dataset import FacetDatasetError
from operators.facets.train import (
    FacetModelError,
    FacetTrainConfig,
    build_facet_network,
    load_facet_model,
    shift_rows,
)
from operators.levels.classifier import predict, save_weights

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("torch_one_thread")]  # builds torch networks


@pytest.mark.parametrize("arch", ["small", "resnet18"])
def test_networks_give_two_logits_per_frame(arch: str) -> None:
    import torch

    net = build_facet_network(arch, 64).eval()
    with torch.inference_mode():
        assert tuple(net(torch.zeros(3, 3, 64, 64)).shape) == (3, 2)
    p = predict(net, np.zeros((2, 64, 64), np.uint8), size=64)
    assert p.shape == (2,) and np.all((p >= 0) & (p <= 1))


def test_bad_architecture_and_size_are_refused() -> None:
    with pytest.raises(FacetModelError, match="unknown architecture"):
        build_facet_network("vgg11", 64)
    with pytest.raises(FacetModelError, match="divisible by 16"):
        build_facet_network("small", 60)
    with pytest.raises(FacetDatasetError, match="unknown architecture"):
        FacetTrainConfig(arch="densenet121")


def test_shift_rows_moves_whole_frames_and_fills_zeros() -> None:
    import torch

    x = torch.arange(2 * 1 * 8 * 3, dtype=torch.float32).reshape(2, 1, 8, 3) + 1
    g = torch.Generator().manual_seed(4)
    out = shift_rows(x, 0.5, g)
    for i in range(2):
        rows = out[i, 0]
        nonzero = torch.nonzero(rows.abs().sum(dim=1)).flatten()
        shift = int(nonzero[0]) if int(nonzero[0]) > 0 else -(8 - 1 - int(nonzero[-1]))
        expected = torch.roll(x[i, 0], shift, dims=0)
        keep = rows.abs().sum(dim=1) > 0
        assert torch.equal(rows[keep], expected[keep])
        assert abs(shift) <= 4
    assert torch.equal(shift_rows(x, 0.0, g), x)


def test_load_checks_task_hash_and_architecture(tmp_path: Path) -> None:
    net = build_facet_network("small", 64)
    path = tmp_path / "w.pt"
    save_weights(net, path, {"task": "facet-frame", "arch": "small", "input_size": 64})
    model, meta = load_facet_model(path)
    assert meta["arch"] == "small" and not model.training
    for mine, theirs in zip(model.state_dict().values(), net.state_dict().values(), strict=True):
        assert mine.equal(theirs)
    meta["arch"] = "resnet18"
    path.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(FacetModelError, match="does not fit resnet18"):
        load_facet_model(path)
    with pytest.raises(FacetModelError, match="no such weights file"):
        load_facet_model(tmp_path / "none.pt")
    (tmp_path / "bare.pt").write_bytes(path.read_bytes())
    with pytest.raises(FacetModelError, match="no metadata"):
        load_facet_model(tmp_path / "bare.pt")


def test_int8_storage_loads_dequantised_within_a_step_of_each_weight(tmp_path: Path) -> None:
    net = build_facet_network("small", 64)
    path = tmp_path / "w8.pt"
    meta = save_weights(net, path, {"task": "facet-frame", "arch": "small", "input_size": 64}, store="int8")
    assert meta["dtype"] == "int8"
    model, _ = load_facet_model(path)
    for (key, mine), theirs in zip(model.state_dict().items(), net.state_dict().values(), strict=True):
        if theirs.is_floating_point() and theirs.dim() >= 2:  # quantised per output channel
            step = theirs.reshape(len(theirs), -1).abs().amax(dim=1) / 127
            assert ((mine - theirs).reshape(len(theirs), -1).abs() <= step[:, None] / 2 + 1e-7).all(), key
            assert not mine.equal(theirs), key
        else:
            assert mine.equal(theirs), key
    with pytest.raises(FacetDatasetError, match="unknown weights storage 'int4'"):
        FacetTrainConfig(store="int4")
