"""Compounding: both ways of seed ch. 5.1 reconstruct a known field, modes, hole filling, bad input,
NRRD read back by an independent reader (SimpleITK), the operator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from operators.compounding import CompoundingOperator, probe_from_image_linear
from operators.compounding.core import Compounder, VolumeError, VolumeGrid, fill_holes
from operators.compounding.nrrd import read_nrrd, write_nrrd
from sonoflow.harness import run_operator
from sonoflow.messages import PoseStamped, UsImageInfo, array_from_image, header, image_from_array, message_class

GRID = VolumeGrid((-20.0, -4.0, -20.0), (0.8, 0.8, 0.8), (52, 40, 52))
ROWS = COLS = 60
PX_MM = 0.6


def field(p: np.ndarray) -> np.ndarray:
    return (100 + 40 * np.sin(p[..., 0] / 6) + 30 * np.cos(p[..., 2] / 5) + p[..., 1]).astype(np.float32)


def sweep(n: int = 40) -> list[np.ndarray]:
    """world_from_image of a tilting sweep along y, the image plane roughly x-z."""
    poses = []
    for k in range(n):
        t = np.deg2rad(90 + 12 * np.sin(k / 6))
        m = np.eye(4)
        m[:3, :3] = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]]) * PX_MM
        m[:3, 3] = [-18.0, -2.0 + 0.6 * k, -18.0]
        poses.append(m)
    return poses


def frame_of(m: np.ndarray) -> np.ndarray:
    r, c = np.mgrid[0:ROWS, 0:COLS]
    pts = np.stack([c, r, np.zeros_like(c), np.ones_like(c)], -1) @ m.T
    return field(pts[..., :3])


@pytest.mark.parametrize(("method", "interp", "tol"), [("pixel", "nearest", 1.5), ("pixel", "linear", 1.0),
                                                       ("voxel", "nearest", 0.5)])
def test_both_ways_reconstruct_a_known_field(method: str, interp: str, tol: float) -> None:
    comp = Compounder(GRID, "mean", method, interp)  # type: ignore[arg-type]
    for m in sweep():
        comp.add(frame_of(m), m)
    vol, seen = comp.volume()
    centres = np.asarray(GRID.origin_mm) + np.argwhere(seen) * GRID.spacing_mm[0]
    err = np.abs(vol[seen] - field(centres))
    assert seen.sum() > 10_000
    assert float(np.median(err)) < tol, float(np.median(err))  # nearest: half a voxel of the field's slope
    assert (vol[~seen] == 0).all()


def test_modes() -> None:
    m = sweep(1)[0]
    ones = np.ones((ROWS, COLS), np.float32)
    got = {}
    for mode in ("mean", "max", "latest", "confidence"):
        comp = Compounder(GRID, mode)  # type: ignore[arg-type]
        comp.add(10 * ones, m, weights=ones)
        comp.add(30 * ones, m, weights=3 * ones)
        comp.add(20 * ones, m, weights=0 * ones)
        vol, seen = comp.volume()
        assert seen.sum() > 1000
        got[mode] = set(np.round(vol[seen], 4).tolist())
    assert got == {"mean": {20.0}, "max": {30.0}, "latest": {20.0}, "confidence": {25.0}}
    with pytest.raises(ValueError, match="confidence map"):
        Compounder(GRID, "confidence").add(ones, m)


def test_frames_outside_the_grid_touch_nothing() -> None:
    m = sweep(1)[0].copy()
    m[:3, 3] += 500
    comp = Compounder(GRID)
    assert comp.add(np.ones((ROWS, COLS)), m) == 0 and not comp.volume()[1].any()


def test_stick_hole_filling_fills_gaps_between_data_only() -> None:
    vol = np.zeros((10, 30, 5), np.float32)
    seen = np.zeros(vol.shape, bool)
    for j, value in ((5, 10.0), (9, 30.0), (25, 50.0)):
        vol[:, j], seen[:, j] = value, True
    out, filled = fill_holes(vol, seen, max_length_vox=9)
    np.testing.assert_allclose(out[3, 5:10, 2], [10, 15, 20, 25, 30])  # linear along the stick
    assert not filled[:, 10:25].any()  # a 16-voxel gap is beyond the sticks' reach
    assert not filled[:, :5].any() and not filled[:, 26:].any()  # nothing outside the data


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"shape": (1, 50, 50)}, "degenerate"),
    ({"spacing_mm": (0.5, 0.0, 0.5)}, "positive"),
    ({"origin_mm": (0.0, float("nan"), 0.0)}, "not finite"),
    ({"shape": (2000, 2000, 2000)}, "over the limit"),
])
def test_degenerate_volume_of_interest_is_refused(kwargs: dict, match: str) -> None:
    args = {"origin_mm": (0.0, 0.0, 0.0), "spacing_mm": (0.5, 0.5, 0.5), "shape": (50, 50, 50)} | kwargs
    with pytest.raises(VolumeError, match=match):
        VolumeGrid(**args)


def test_bounding_grid_needs_points() -> None:
    with pytest.raises(VolumeError, match="no frame with a pose"):
        VolumeGrid.bounding(np.empty((0, 3)), (1.0, 1.0, 1.0))


def test_nrrd_reads_back_in_simpleitk_with_its_geometry(tmp_path: Path) -> None:
    sitk = pytest.importorskip("SimpleITK")
    grid = VolumeGrid((-12.5, 30.0, 7.25), (0.5, 0.75, 1.25), (6, 5, 4))
    vol = np.arange(np.prod(grid.shape), dtype=np.float32).reshape(grid.shape)
    path = write_nrrd(tmp_path / "v.nrrd", vol, grid)
    text = path.read_bytes()[:600].decode("latin-1")
    assert "space: left-posterior-superior" in text and "sizes: 6 5 4" in text
    img = sitk.ReadImage(str(path))
    assert img.GetSize() == grid.shape
    np.testing.assert_allclose(img.GetSpacing(), grid.spacing_mm)
    np.testing.assert_allclose(img.GetOrigin(), grid.origin_mm)
    np.testing.assert_allclose(np.array(img.GetDirection()).reshape(3, 3), np.eye(3))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(img).transpose(2, 1, 0), vol)  # ITK is [k, j, i]
    np.testing.assert_allclose(img.TransformIndexToPhysicalPoint((3, 2, 1)), (-11.0, 31.5, 8.5))
    back, grid_back, space = read_nrrd(path)
    assert grid_back == grid and space == "left-posterior-superior"
    np.testing.assert_array_equal(back, vol)


def _pose_msg(world_from_probe_mm: np.ndarray, stamp_ns: int) -> object:
    from scipy.spatial.transform import Rotation

    pose_cls, point_cls, quat_cls = (message_class(f"geometry_msgs/msg/{t}") for t in ("Pose", "Point", "Quaternion"))
    x, y, z, w = Rotation.from_matrix(world_from_probe_mm[:3, :3]).as_quat()
    p = world_from_probe_mm[:3, 3] / 1e3
    return PoseStamped(header=header(stamp_ns, "patient"), pose=pose_cls(
        position=point_cls(x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=quat_cls(x=x, y=y, z=z, w=w)))


def test_operator_compounds_posed_frames_skips_unposed_and_writes_nrrd(tmp_path: Path,
                                                                    caplog: pytest.LogCaptureFixture) -> None:
    probe_from_image = probe_from_image_linear(ROWS, COLS, PX_MM, PX_MM)
    info = UsImageInfo(header=header(0, "probe"), geometry="linear", axial_spacing_m=PX_MM / 1e3,
                       lateral_spacing_m=PX_MM / 1e3, depth_m=0.036, aperture_m=0.036, centre_frequency_hz=5e6,
                       steer_half_angle_deg=0.0)
    inputs: list[tuple[str, object]] = [("image", image_from_array(np.full((ROWS, COLS), 9, np.uint8), stamp_ns=0))]
    for k, sweep_pose in enumerate(sweep(20)):
        stamp = (k + 1) * 10_000_000
        along, down = sweep_pose[:3, 0] / PX_MM, sweep_pose[:3, 1] / PX_MM
        world_from_probe = np.eye(4)  # rigid: x along the array, z down the beam, y = z cross x
        world_from_probe[:3, :3] = np.column_stack([along, np.cross(down, along), down])
        world_from_probe[:3, 3] = sweep_pose[:3, 3] + along * PX_MM * (COLS - 1) / 2
        m = world_from_probe @ probe_from_image
        np.testing.assert_allclose(m[:3, :2], sweep_pose[:3, :2], atol=1e-12)
        inputs += [("probe_pose", _pose_msg(world_from_probe, stamp)), ("image_info", info),
                   ("image", image_from_array(np.clip(frame_of(m), 0, 255).astype(np.uint8), stamp_ns=stamp))]
    cfg = {"origin_mm": GRID.origin_mm, "spacing_mm": 0.8, "shape": GRID.shape, "nrrd_path": str(tmp_path / "v.nrrd")}
    with caplog.at_level("INFO"):
        out = run_operator(CompoundingOperator, inputs, config=cfg)
    assert "not compounded: no pose" in caplog.text
    assert "compounded 20 frames" in caplog.text and "skipped: {'no pose': 1}" in caplog.text
    slices = [msg for port, msg in out if port == "slice"]
    assert len(slices) == 1 and slices[0].encoding == "32FC1"
    assert array_from_image(slices[0]).shape == (GRID.shape[2], GRID.shape[0])
    vol, grid, _ = read_nrrd(tmp_path / "v.nrrd")
    assert grid == GRID and (vol > 0).mean() > 0.1
    seen = vol > 0
    centres = np.asarray(GRID.origin_mm) + np.argwhere(seen) * 0.8
    assert float(np.median(np.abs(vol[seen] - field(centres)))) < 2.0  # the poses put frames where they were


def test_operator_refuses_a_degenerate_volume_at_start() -> None:
    with pytest.raises(VolumeError, match="degenerate"):
        run_operator(CompoundingOperator, {"image": []}, config={"shape": (100, 0, 100)})
