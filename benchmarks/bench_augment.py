"""Each augmentation on a 256x256 rig frame with its bone mask, on one core, beside the nearest
albumentations and usaugment transforms, in one run. Goal: ours at most 5 ms per call, so
augmentation never slows CPU training.

Run from the repository root: ``python benchmarks/bench_augment.py [--repeats 60] [--size 256]``.
The process is pinned to one CPU, OpenCV to one thread, scipy.fft to one worker. Every call draws
fresh parameters from a seeded generator (draw included). Columns: the median CPU time of a call
(process_time: what it costs on one core, not counting the time other processes held that core),
and the median wall time (what it took on this machine now, shared with other work). Ours and the
outside transforms run interleaved, call for call, so both see the same load.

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


def timed(fns: list[Callable[[], Any]], repeats: int) -> list[tuple[float, float]]:
    """(median CPU ms, median wall ms) of each of ``fns``, called in turn ``repeats`` times."""
    for fn in fns:
        for _ in range(3):
            fn()
    cpu: list[list[float]] = [[] for _ in fns]
    wall: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            c0, w0 = time.process_time(), time.perf_counter()
            fn()
            cpu[i].append(time.process_time() - c0)
            wall[i].append(time.perf_counter() - w0)
    return [(1e3 * float(np.median(c)), 1e3 * float(np.median(w))) for c, w in zip(cpu, wall, strict=True)]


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
    print(f"| transform | ours CPU ms | ours wall ms | CPU <= {GOAL_MS:g} ms | nearest outside transform | "
          "CPU ms | wall ms |")
    print("|---|---:|---:|:-:|---|---:|---:|")
    cases = [(name, make_transform(name, p=1.0)) for name in sorted(REGISTRY)]
    cases[[n for n, _ in cases].index("scaling")] = ("scaling", make_transform("scaling", scale=(0.9, 1.1)))
    half = make_transform("snr", le_downsample=2)
    cases.insert([n for n, _ in cases].index("snr") + 1, ("snr le_downsample=2", half))
    for name, t in cases:  # scaling: Table 7.1 fixes it at 1, so time a real zoom
        theirs = outside.get(name, [])
        ours, *others = timed([partial(draw_and_apply, t, image, mask, np.random.default_rng(0)),
                               *(call for _, call in theirs)], args.repeats)
        rows = [(label, f"{c:.2f} | {w:.2f}") for (label, _), (c, w) in zip(theirs, others, strict=True)]
        for i, (label, figures) in enumerate(rows or [("(none)", " | ")]):
            head = (f"| {name} | {ours[0]:.2f} | {ours[1]:.2f} | {'yes' if ours[0] <= GOAL_MS else 'NO'} "
                    if i == 0 else "| | | | ")
            print(f"{head}| {label} | {figures} |")
    print()
    img32 = image.astype(np.float32)
    backends = ("numpy", "scipy")
    figures = timed([partial(local_energy, img32, backend=b) for b in backends], args.repeats)
    for backend, (c, w) in zip(backends, figures, strict=True):
        print(f"local energy alone ({backend}.fft, float32, interleaved): CPU {c:.2f} ms, wall {w:.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
