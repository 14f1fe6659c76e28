"""``sonoflow augment`` in-process: one transform on a user's image and mask, a grid, refusals."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from operators.augment import DeformationParams, deform
from operators.augment.cli import parse_params
from sonoflow.cli import main

Files = tuple[Path, Path, np.ndarray, np.ndarray]


@pytest.fixture
def files(tmp_path: Path) -> Files:
    rng = np.random.default_rng(0)
    image = rng.integers(20, 120, (120, 90), dtype=np.uint8)
    mask = np.zeros_like(image)
    mask[50:53, 20:70] = 255
    image[50:53, 20:70] = 240
    cv2.imwrite(str(tmp_path / "img.png"), image)
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    return tmp_path / "img.png", tmp_path / "mask.png", image, mask


def test_applies_one_transform_with_a_fixed_parameter(files: Files, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    img, mask, image, label = files
    rc = main(["augment", str(img), "--mask", str(mask), "--transform", "deformation", "--param", "d_probe_px=15",
               "--seed", "3", "--out", str(tmp_path / "o.png"), "--out-mask", str(tmp_path / "om.png")])
    assert rc == 0
    assert "deformation: d_probe_px=15" in capsys.readouterr().out
    want_img, want_mask = deform(image, label, DeformationParams(15.0))
    assert np.array_equal(cv2.imread(str(tmp_path / "o.png"), cv2.IMREAD_GRAYSCALE), want_img)
    assert np.array_equal(cv2.imread(str(tmp_path / "om.png"), cv2.IMREAD_GRAYSCALE), want_mask)


def test_same_seed_same_file_and_grid(files: Files, tmp_path: Path) -> None:
    img, mask, image, _ = files
    outs = []
    for i, seed in enumerate((5, 5, 6)):
        out = tmp_path / f"r{i}.png"
        assert main(["augment", str(img), "--mask", str(mask), "--transform", "reverberation", "--transform", "snr",
                     "--seed", str(seed), "--out", str(out)]) == 0
        outs.append(out.read_bytes())
    assert outs[0] == outs[1] != outs[2]
    grid = tmp_path / "grid.png"
    assert main(["augment", str(img), "--mask", str(mask), "--transform", "deformation", "--transform", "hflip",
                 "--grid", "3", "--out", str(grid)]) == 0
    figure = cv2.imread(str(grid))
    assert figure.shape[0] > 2 * 256 and figure.shape[1] > 4 * image.shape[1]  # 2 rows, 1 + 3 columns


def test_an_image_without_bone_label_is_refused_or_skipped(files: Files, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    img, _, image, _ = files
    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), np.zeros_like(image))
    args = ["augment", str(img), "--mask", str(empty), "--transform", "snr", "--out", str(tmp_path / "o.png")]
    assert main(args) == 1
    assert "snr: the bone mask has no bone pixel" in capsys.readouterr().out
    assert main([*args, "--no-bone", "skip"]) == 0
    assert "skipped snr" in capsys.readouterr().out
    assert np.array_equal(cv2.imread(str(tmp_path / "o.png"), cv2.IMREAD_GRAYSCALE), image)


def test_bad_arguments(files: Files, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    img, mask, _, _ = files
    base = ["augment", str(img), "--mask", str(mask), "--out", str(tmp_path / "o.png")]
    assert main([*base, "--transform", "bend"]) == 2
    assert "unknown transform 'bend'" in capsys.readouterr().out
    assert main([*base, "--transform", "snr", "--param", "d_probe_px=3"]) == 2
    assert "no transform given has a parameter 'd_probe_px'" in capsys.readouterr().out
    assert main(["augment", str(tmp_path / "missing.png"), "--transform", "snr", "--out", "x.png"]) == 2
    assert "not an image OpenCV can read" in capsys.readouterr().out
    assert main(["augment", "--list"]) == 0
    assert "vflip" in capsys.readouterr().out


def test_parse_params_targets() -> None:
    got = parse_params(["snr.i_b=1,1.4", "p=0.5"], ["snr", "deformation"])
    assert got == {"snr": {"i_b": ["1", "1.4"], "p": "0.5"}, "deformation": {"p": "0.5"}}
