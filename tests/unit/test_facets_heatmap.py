"""The heat-map localiser's parts: the frame geometry both ways, the Gaussian target and its read-out,
augmentation that moves the target with the image, the network's shape, and the checked loader."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from operators.facets.heatmap import (
    FrameGeometry,
    HeatmapModelError,
    HeatmapTrainConfig,
    build_heatmap_network,
    decode,
    joint_in_probe_m,
    pixel_to_patient_m,
    pixel_to_probe_m,
    probe_to_pixel,
)

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("torch_one_thread")]  # builds torch networks

TRAPEZOID = FrameGeometry(aperture_m=0.038, apex_distance_m=0.019 / math.tan(math.radians(20)), depth_m=0.070,
                          n_samples=128, size=64)


@pytest.mark.parametrize("g", [TRAPEZOID, FrameGeometry(0.038, math.inf, 0.070, 256, 64)])
def test_pixel_probe_round_trip(g: FrameGeometry) -> None:
    rows, cols = np.meshgrid(np.linspace(0, 63, 9), np.linspace(0, 63, 7), indexing="ij")
    x, z = pixel_to_probe_m(rows, cols, g)
    r2, c2 = probe_to_pixel(x, z, g)
    assert np.allclose(r2, rows, atol=1e-9) and np.allclose(c2, cols, atol=1e-9)


def test_trapezoid_fans_out_and_centre_line_is_straight_down() -> None:
    x_top, _ = pixel_to_probe_m(0.0, 63.0, TRAPEZOID)
    x_bottom, z_bottom = pixel_to_probe_m(63.0, 63.0, TRAPEZOID)
    assert x_bottom > x_top + 0.02  # the outer line leans out by 20 degrees: ~24 mm over 69 mm
    xc, zc = pixel_to_probe_m(40.0, 31.5, TRAPEZOID)
    assert abs(float(xc)) < 1e-12 and abs(float(zc) - (40.5 * 0.070 / 64 - 0.5 * 0.070 / 128)) < 1e-12
    assert float(z_bottom) < 0.070  # a slanted line reaches less depth


def test_patient_frame_through_the_pose() -> None:
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]  # probe x -> patient y, probe z -> patient x
    pose[:3, 3] = [0.1, 0.2, 0.3]
    p = pixel_to_patient_m(30.0, 20.0, pose, TRAPEZOID)
    back = joint_in_probe_m(pose, p)
    x, z = pixel_to_probe_m(30.0, 20.0, TRAPEZOID)
    assert np.allclose(back, [float(x), 0.0, float(z)])


def test_gaussian_target_and_decode_find_a_subpixel_peak() -> None:
    import torch

    from operators.facets.heatmap import gaussian_targets

    t = torch.tensor([[20.3, 40.7], [5.0, 60.0]])
    g = gaussian_targets(t, 64, 1.5)
    assert torch.allclose(g.sum(dim=(1, 2)), torch.ones(2))
    got = decode(torch.log(g + 1e-12).numpy())
    assert np.allclose(got[0], [20.3, 40.7], atol=0.15)
    assert np.abs(got[1] - [5.0, 60.0]).max() < 0.3  # near the border the window is clipped


def test_augment_moves_the_target_with_the_image() -> None:
    import torch

    from operators.facets.heatmap import _augment

    n = 16
    x = torch.zeros(n, 3, 64, 64)
    t = torch.tensor([[30.0, 10.0]] * n)
    x[:, :, 30, 10] = 1.0
    cfg = HeatmapTrainConfig(depth_shift_frac=0.2)
    xa, ta = _augment(x, t, cfg, torch.Generator().manual_seed(3))
    for i in range(n):
        r, c = np.unravel_index(int(torch.argmax(xa[i, 0])), (64, 64))
        assert (r, c) == (int(ta[i, 0]), int(ta[i, 1]))
    assert len({(float(a), float(b)) for a, b in ta}) > 3  # flips and shifts both happened


def test_network_gives_one_logit_per_pixel() -> None:
    import torch

    net = build_heatmap_network(8)
    assert net(torch.zeros(2, 3, 64, 64)).shape == (2, 64, 64)
    with pytest.raises(HeatmapModelError, match="width"):
        build_heatmap_network(1)
    with pytest.raises(HeatmapModelError, match="unknown heat-map architecture 'fcn'"):
        build_heatmap_network(8, "fcn")


def test_the_seeds_fcn_gives_one_logit_per_pixel_and_loads_by_its_arch(tmp_path: Path) -> None:
    """torchvision's FCN (the 50-layer one: the seed's 101 has the same head and takes longer to build)."""
    import torch

    from operators.facets.heatmap import TASK, load_heatmap_model
    from operators.levels.classifier import save_weights

    net = build_heatmap_network(16, "fcn_resnet50").eval()
    x = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = net(x)
    assert out.shape == (1, 64, 64) and torch.isfinite(out).all()
    path = tmp_path / "fcn.pt"
    save_weights(net, path, {"task": TASK, "arch": "fcn_resnet50", "width": 16, "input_size": 64})
    model, meta = load_heatmap_model(path)
    assert meta["arch"] == "fcn_resnet50"
    with torch.no_grad():
        assert torch.equal(model(x), out)  # the same weights came back into the same network
    meta_path = path.with_suffix(".json")
    meta_path.write_text(json.dumps({**json.loads(meta_path.read_text()), "arch": "unet-small"}))
    with pytest.raises(HeatmapModelError, match="does not fit unet-small"):
        load_heatmap_model(path)
    from operators.facets.dataset import FacetDatasetError

    with pytest.raises(FacetDatasetError, match="unknown heat-map architecture"):
        HeatmapTrainConfig(arch="resnet18")


def test_loader_checks_task_hash_and_width(tmp_path: Path) -> None:
    from operators.facets.heatmap import TASK, load_heatmap_model
    from operators.levels.classifier import save_weights

    path = tmp_path / "h.pt"
    save_weights(build_heatmap_network(8), path, {"task": TASK, "width": 8, "input_size": 64})
    model, meta = load_heatmap_model(path)
    assert meta["width"] == 8 and not model.training
    meta_path = path.with_suffix(".json")
    good = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**good, "width": 16}))
    with pytest.raises(HeatmapModelError, match="does not fit"):
        load_heatmap_model(path)
    meta_path.write_text(json.dumps({**good, "task": "facet-frame"}))
    with pytest.raises(HeatmapModelError, match="task 'facet-frame'"):
        load_heatmap_model(path)
    meta_path.write_text(json.dumps(good))
    path.write_bytes(path.read_bytes() + b"x")
    with pytest.raises(HeatmapModelError, match="sha256"):
        load_heatmap_model(path)
    with pytest.raises(HeatmapModelError, match="no such weights"):
        load_heatmap_model(tmp_path / "missing.pt")
