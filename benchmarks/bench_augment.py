"""Each augmentation on a 256x256 rig frame with its bone mask, on one core, beside the nearest
albumentations and usaugment transforms, in one run. Goal: ours at most 5 ms per call, so
augmentation never slows CPU training.

Run from the repository root: ``python benchmarks/bench_augment.py [--repeats 60] [--size 256]``.
The process is pinned to one CPU, OpenCV to one thread, scipy.fft to one worker. Every call draws fresh parameters
from a seeded generator (draw included). Columns: the fastest call (what the code costs on an idle
core) and the median (what it cost on this machine now, shared with other work).

The outside transforms are not the same operations (none of them models probe pressure, a
reverberation at twice the bone depth or a bone-versus-background SNR): they are the closest
stand-ins a user would otherwise reach for, at their defaults and p = 1. usaugment works on float
images in [0, 1] with a scan mask (all ones here); albumentations on uint8, as ours.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2
import numpy as np

from benchmarks.procfs import cpu_model
from operators.augment import REGISTRY, Transform, make_transform
from operators.augment.monogenic import local_energy

GOAL_MS = 5.0


def pin_one_core() -> int:
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    cv2.setNumThreads(1)
    return cpu


def rig_frame(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Subject 3, probe 45 mm cranial of the sacrum (spinous process, laminae), resized to size^2."""
    from simrig.render_cli import render_to_png

    with tempfile.TemporaryDirectory() as tmp:
        render_to_png(3, 45.0, "transverse", 10.0, Path(tmp) / "f.png", Path(tmp) / "m.png")
        image = np.asarray(cv2.imread(str(Path(tmp) / "f.png"), cv2.IMREAD_GRAYSCALE))
        mask = np.asarray(cv2.imread(str(Path(tmp) / "m.png"), cv2.IMREAD_GRAYSCALE))
    image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
    mask = cv2.resize(mask, (size, size), interpolation=cv2.INTER_NEAREST)
    return np.asarray(image), np.asarray(mask)


def draw_and_apply(t: Transform, image: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> Any:
    return t.apply(image, mask, t.draw(rng))


def timed(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.min(times)), 1e3 * float(np.median(times))


def outside_transforms(image: np.ndarray, mask: np.ndarray) -> dict[str, list[tuple[str, Callable[[], Any]]]]:
    """ours name -> [(label, call)] of the nearest albumentations / usaugment transforms."""
    out: dict[str, list[tuple[str, Callable[[], Any]]]] = {name: [] for name in REGISTRY}
    os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")  # no network check at import
    try:
        import albumentations as A
    except ImportError as exc:
        print(f"albumentations not installed ({exc}): its column is empty")
        return out

    def alb(t: Any) -> Callable[[], Any]:
        pipe = A.Compose([t], seed=0)
        return lambda: pipe(image=image, mask=mask)

    out["deformation"] += [("A.ElasticTransform(sigma=50)", alb(A.ElasticTransform(alpha=50, sigma=50, p=1.0))),
                           ("A.GridDistortion", alb(A.GridDistortion(p=1.0)))]
    out["snr"] += [("A.GaussNoise", alb(A.GaussNoise(p=1.0))), ("A.CLAHE", alb(A.CLAHE(p=1.0)))]
    out["rotation"] += [("A.Rotate(limit=10)", alb(A.Rotate(limit=10, p=1.0)))]
    out["translation"] += [("A.Affine(translate 0.2)", alb(A.Affine(
        translate_percent={"x": (-0.2, 0.2), "y": (-0.2, 0.2)}, p=1.0)))]
    out["scaling"] += [("A.Affine(scale 0.9-1.1)", alb(A.Affine(scale=(0.9, 1.1), p=1.0)))]
    out["shearing"] += [("A.Affine(shear 1 deg)", alb(A.Affine(shear={"x": (-1, 1), "y": (-1, 1)}, p=1.0)))]
    out["brightness"] += [("A.RandomBrightnessContrast(0.2, 0)", alb(A.RandomBrightnessContrast(
        brightness_limit=0.2, contrast_limit=0.0, p=1.0)))]
    out["hflip"] += [("A.HorizontalFlip", alb(A.HorizontalFlip(p=1.0)))]
    out["vflip"] += [("A.VerticalFlip", alb(A.VerticalFlip(p=1.0)))]
    try:
        from usaugment.albumentations import DepthAttenuation, GaussianShadow, HazeArtifact, SpeckleReduction
    except ImportError as exc:
        print(f"usaugment not installed ({exc}): its rows are missing")
        return out
    image01 = image.astype(np.float32) / 255.0
    scan = np.ones_like(image)

    def usa(t: Any) -> Callable[[], Any]:
        pipe = A.Compose([t], seed=0)
        return lambda: pipe(image=image01, mask=mask, scan_mask=scan)

    out["reverberation"] += [("usaugment.HazeArtifact", usa(HazeArtifact(p=1.0))),
                             ("usaugment.GaussianShadow", usa(GaussianShadow(p=1.0)))]
    out["snr"] += [("usaugment.SpeckleReduction", usa(SpeckleReduction(p=1.0))),
                   ("usaugment.DepthAttenuation", usa(DepthAttenuation(p=1.0)))]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument("--size", type=int, default=256)
    args = parser.parse_args()
    cpu = pin_one_core()
    image, mask = rig_frame(args.size)
    outside = outside_transforms(image, mask)
    versions = []
    for module in ("albumentations", "usaugment"):
        try:
            versions.append(f"{module} {__import__(module).__version__}")
        except (ImportError, AttributeError):
            import importlib.metadata as md

            try:
                versions.append(f"{module} {md.version(module)}")
            except md.PackageNotFoundError:
                versions.append(f"{module} not installed")
    print(f"CPU: {cpu_model()} (pinned to cpu {cpu}, one thread); image {args.size}x{args.size} uint8 rig frame "
          f"with bone mask; {args.repeats} calls each; numpy {np.__version__}, opencv {cv2.__version__}, "
          + ", ".join(versions) + "; load average {:.1f} {:.1f} {:.1f}".format(*os.getloadavg()))
    print()
    print(f"| transform | ours min ms | ours median ms | <= {GOAL_MS:g} ms | nearest outside transform | "
          "min ms | median ms |")
    print("|---|---:|---:|:-:|---|---:|---:|")
    for name in sorted(REGISTRY):
        t = make_transform(name, p=1.0)
        if name == "scaling":
            t = make_transform(name, scale=(0.9, 1.1))  # Table 7.1 fixes it at 1: time a real zoom
        ours = timed(partial(draw_and_apply, t, image, mask, np.random.default_rng(0)), args.repeats)
        rows: list[tuple[str, Callable[[], Any] | None]] = [*outside.get(name, [])] or [("(none)", None)]
        for i, (label, call) in enumerate(rows):
            theirs = timed(call, args.repeats) if call is not None else None
            head = (f"| {name} | {ours[0]:.2f} | {ours[1]:.2f} | {'yes' if ours[0] <= GOAL_MS else 'NO'} "
                    if i == 0 else "| | | | ")
            tail = f"| {label} | {theirs[0]:.2f} | {theirs[1]:.2f} |" if theirs else f"| {label} | | |"
            print(head + tail)
    print()
    img32 = image.astype(np.float32)
    for backend in ("scipy", "numpy"):
        best, median = timed(partial(local_energy, img32, backend=backend), args.repeats)
        print(f"local energy alone ({backend}.fft, float32): min {best:.2f} ms, median {median:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
