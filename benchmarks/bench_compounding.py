"""Compounding 256x256 frames into a 200^3 grid: ours (pixel-based nearest, mean, votes summed in a
small local grid per frame) beside the plain numpy scatter (transform every pixel, ``bincount`` over
the whole volume per frame), in one run; also our trilinear and voxel-based paths and the other
modes. Goal: at least 100 frames/s on 2 cores.

Run from the repository root: ``python benchmarks/bench_compounding.py [--frames 100]``.
The sweep: frames 0.3 mm/pixel, 0.4 mm apart, tilting +-10 degrees, over a 0.4 mm grid; both
methods see the same frames and must give the same mean volume (the check column).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from benchmarks.procfs import cpu_model
from operators.compounding.core import Compounder, VolumeGrid

GRID = VolumeGrid((-40.0, -5.0, -40.0), (0.4, 0.4, 0.4), (200, 200, 200))
ROWS = COLS = 256


def sweep(n: int) -> list[np.ndarray]:
    """world_from_image of ``n`` frames of a freehand-like sweep along y."""
    poses = []
    for k in range(n):
        tilt, yaw = np.deg2rad(90 + 10 * np.sin(k / 10)), np.deg2rad(3)
        rx = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        m = np.eye(4)
        m[:3, :3] = rz @ rx * 0.3
        m[:3, 3] = [-38.0, -2.0 + 0.4 * k, -38.0]
        poses.append(m)
    return poses


class NumpyScatter:
    """The baseline: every pixel through the 4x4, nearest voxel, ``bincount`` into the whole grid."""

    def __init__(self, grid: VolumeGrid) -> None:
        self.grid = grid
        self.n = int(np.prod(grid.shape))
        self.sum = np.zeros(self.n)
        self.count = np.zeros(self.n)
        r, c = np.mgrid[0:ROWS, 0:COLS]
        self.pixels = np.stack([c.ravel(), r.ravel(), np.zeros(r.size), np.ones(r.size)])

    def add(self, image: np.ndarray, world_from_image: np.ndarray) -> None:
        lin, vals = self.votes(image, world_from_image)
        self.sum += np.bincount(lin, vals, self.n)
        self.count += np.bincount(lin, minlength=self.n)

    def add_at(self, image: np.ndarray, world_from_image: np.ndarray) -> None:
        """The same with ``np.add.at`` (unbuffered scatter) instead of a grid-sized bincount."""
        lin, vals = self.votes(image, world_from_image)
        np.add.at(self.sum, lin, vals)
        np.add.at(self.count, lin, 1.0)

    def votes(self, image: np.ndarray, world_from_image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        vox = (np.linalg.inv(self.grid.world_from_voxel) @ world_from_image @ self.pixels)[:3]
        ijk = np.rint(vox).astype(np.int64)
        shape = np.array(self.grid.shape)[:, None]
        ok = ((ijk >= 0) & (ijk < shape)).all(axis=0)
        return np.ravel_multi_index(ijk[:, ok], self.grid.shape), image.ravel()[ok].astype(np.float64)

    def volume(self) -> np.ndarray:
        return np.divide(self.sum, self.count, out=np.zeros(self.n), where=self.count > 0).reshape(self.grid.shape)


def rate(add, images, poses, finish) -> float:  # type: ignore[no-untyped-def]
    """Frames per second, reading the volume out at the end included."""
    t = time.perf_counter()
    for image, pose in zip(images, poses, strict=True):
        add(image, pose)
    finish()
    return len(poses) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=100)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (ROWS, COLS)).astype(np.uint8) for _ in range(args.frames)]
    poses = sweep(args.frames)
    print(f"CPU: {cpu_model()}")
    print(f"{args.frames} frames {ROWS}x{COLS} into {GRID.shape} voxels of {GRID.spacing_mm[0]} mm (frames/s)")
    base = NumpyScatter(GRID)
    fps_base = rate(base.add, images, poses, base.volume)
    base_at = NumpyScatter(GRID)
    fps_at = rate(base_at.add_at, images, poses, base_at.volume)
    ours = Compounder(GRID, "mean", "pixel", "nearest")
    fps_ours = rate(ours.add, images, poses, ours.volume)
    got, ref = ours.volume()[0], base.volume()
    differ = float(np.mean(np.abs(got - ref) > 1e-3 * 255))
    print(f"{'baseline: plain numpy scatter (bincount over the grid), mean':62s} {fps_base:7.1f}")
    print(f"{'baseline: plain numpy scatter (np.add.at), mean':62s} {fps_at:7.1f}")
    print(f"{'ours: pixel-based nearest, mean':62s} {fps_ours:7.1f}   voxels differing: {differ:.1e}"
          " (float32 rounding at half-voxel ties)")
    fps_base = max(fps_base, fps_at)
    for label, mode, method, interp in [("ours: pixel-based nearest, max", "max", "pixel", "nearest"),
                                        ("ours: pixel-based nearest, latest", "latest", "pixel", "nearest"),
                                        ("ours: pixel-based trilinear (PLUS LINEAR), mean", "mean", "pixel", "linear"),
                                        ("ours: voxel-based distance-weighted, r = 1 voxel", "mean", "voxel",
                                         "nearest")]:
        comp = Compounder(GRID, mode, method, interp)  # type: ignore[arg-type]
        n = args.frames if method == "pixel" and interp == "nearest" else max(10, args.frames // 5)
        print(f"{label:62s} {rate(comp.add, images[:n], poses[:n], comp.volume):7.1f}")
    print(f"speed-up over the faster baseline: {fps_ours / fps_base:.1f}x; goal 100 frames/s: "
          f"{'met' if fps_ours >= 100 else 'NOT met'}")


if __name__ == "__main__":
    main()
