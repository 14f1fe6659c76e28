"""Vertebra classifier inference per frame on the CPU: torch eager (the baseline) against faster paths.

One live frame at a time (batch 1), as the operator runs it: the emulator's 512 x 256 mono8 frame
resized to the input, normalised and classified.  Paths: eager NCHW (baseline), eager channels-last,
TorchScript traced and frozen, TorchScript ``optimize_for_inference`` (BatchNorm folded, oneDNN),
``torch.compile`` when asked (``--compile``: over a minute to compile here), the int8 path the flow
runs (fbgemm, the shipped calibration), and smaller or larger inputs for the trade-off (96; the
seed's 224).  The other two architectures at the same input, and the weights file size of each
storage, for the shipping choice.  Goal: at most 15 ms per frame.

Each path runs at ``--threads`` (several: ``--threads 1,2``).  Wall time counts the other
processes' turns on a shared machine; CPU time (this process, all threads) does not, but it counts
OpenMP threads spinning for a core another process holds.  With ``--accuracy COHORT`` it also scores
float32 and int8 on the held-out subjects the shipped weights were scored on (their metadata).

    python benchmarks/bench_classifier.py --threads 1,2           # 40 frames per path
    python benchmarks/bench_classifier.py --threads 1 --frames 20 --no-others --accuracy datasets/spine
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from operators.levels.classifier import (
    DEFAULT_WEIGHTS,
    _grey_to_imagenet,
    build_model,
    calibration_path,
    load_classifier,
    load_int8,
    predict,
)
from operators.levels.dataset import resize_frame
from sonoflow.procfs import cpu_model


def timed(run: Callable[[np.ndarray], Any], frames: list[np.ndarray], warmup: int = 3) -> tuple[float, float, float]:
    """Median and 90th percentile wall ms per frame of ``run`` over ``frames`` (after ``warmup`` calls),
    and the median CPU ms of this process per frame (all threads): on a shared machine the wall time
    counts the other processes' turns too, the CPU time does not."""
    for f in frames[:warmup]:
        run(f)
    times, cpu = [], []
    for f in frames:
        t, c = time.perf_counter(), time.process_time()
        run(f)
        times.append((time.perf_counter() - t) * 1e3)
        cpu.append((time.process_time() - c) * 1e3)
    return statistics.median(times), float(np.percentile(times, 90)), statistics.median(cpu)


def frame_path(model: Any, size: int, *, channels_last: bool) -> Callable[[np.ndarray], Any]:
    import torch

    def run(frame: np.ndarray) -> Any:
        x = _grey_to_imagenet(torch.from_numpy(resize_frame(frame, size)[None]))
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            return torch.softmax(model(x), dim=1)[0, 1].item()

    return run


def paths(model: Any, size: int, frames: list[np.ndarray], args: argparse.Namespace
          ) -> list[tuple[str, float, float, float]]:
    """The timed rows at the current thread count, the baseline first."""
    import torch

    rows: list[tuple[str, float, float, float]] = []
    rows.append((f"resnet18 {size} float32 eager NCHW (baseline)", *timed(frame_path(model, size, channels_last=False),
                                                                        frames)))
    cl_model = copy.deepcopy(model).to(memory_format=torch.channels_last)
    rows.append((f"resnet18 {size} float32 eager channels-last", *timed(frame_path(cl_model, size, channels_last=True),
                                                                      frames)))
    example = _grey_to_imagenet(torch.from_numpy(resize_frame(frames[0], size)[None])).contiguous()
    with torch.inference_mode():
        frozen = torch.jit.freeze(torch.jit.trace(copy.deepcopy(model), example))
        optimized = torch.jit.optimize_for_inference(torch.jit.trace(copy.deepcopy(model), example))
    rows.append((f"resnet18 {size} TorchScript frozen", *timed(frame_path(frozen, size, channels_last=False), frames)))
    rows.append((f"resnet18 {size} TorchScript optimize_for_inference",
                 *timed(frame_path(optimized, size, channels_last=False), frames)))
    if args.compile:
        try:
            compiled = torch.compile(copy.deepcopy(model))
            run = frame_path(compiled, size, channels_last=False)
            run(frames[0])
            rows.append((f"resnet18 {size} torch.compile", *timed(run, frames)))
        except Exception as exc:  # no C++ compiler, unsupported platform: report and go on
            print(f"torch.compile failed here: {type(exc).__name__}: {str(exc).splitlines()[0][:150]}")
    if calibration_path(DEFAULT_WEIGHTS).is_file():
        q = load_int8(DEFAULT_WEIGHTS)
        rows.append((f"resnet18 {size} int8 fbgemm (flow, operator)", *timed(frame_path(q, size, channels_last=False),
                                                                           frames)))
    if not args.no_others:
        for other in (96, 224):
            m = build_model("resnet18").eval()
            rows.append((f"resnet18 {other} float32 eager (untrained)",
                         *timed(frame_path(m, other, channels_last=False), frames[: max(10, args.frames // 2)])))
        for arch in ("densenet121", "vgg11_bn"):
            m = build_model(arch).eval()
            rows.append((f"{arch} {size} float32 eager (untrained)", *timed(frame_path(m, size, channels_last=False),
                                                                         frames[: max(10, args.frames // 4)])))
    return rows


def accuracy(root: Path, model: Any, size: int, meta: dict[str, Any]) -> None:
    """float32 and int8 frame accuracy on the held-out subjects, beside the majority class."""
    from operators.levels.dataset import load_frames

    subjects = meta["test"]["subjects"]
    test = load_frames(root, seeds=subjects)
    p32 = predict(model, test.frames, size=size)
    p8 = predict(load_int8(DEFAULT_WEIGHTS, model, meta), test.frames, size=size)
    majority = max(np.mean(test.labels), 1 - np.mean(test.labels))
    print(f"\nheld-out subjects {subjects} of {root}: {len(test.labels)} frames; majority class {majority:.3f}")
    print(f"{'path':10s} {'accuracy':>9s} " + " ".join(f"{s:>6d}" for s in subjects))
    for name, p in (("float32", p32), ("int8", p8)):
        per = [np.mean((p[test.subjects == s] >= 0.5) == test.labels[test.subjects == s]) for s in subjects]
        print(f"{name:10s} {np.mean((p >= 0.5) == test.labels):9.3f} " + " ".join(f"{a:6.3f}" for a in per))
    d = np.abs(p8 - p32)
    print(f"int8 - float32 probability: max abs {d.max():.4f}, mean {d.mean():.4f}, 99th percentile "
          f"{np.percentile(d, 99):.4f}; decisions differ on {int(np.sum((p8 >= 0.5) != (p32 >= 0.5)))} frames")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", default="1,2", help="torch threads, comma-separated")
    parser.add_argument("--frames", type=int, default=40, help="frames timed per path")
    parser.add_argument("--size", type=int, default=128, help="input size without shipped weights")
    parser.add_argument("--compile", action="store_true", help="also torch.compile (over a minute here)")
    parser.add_argument("--no-others", action="store_true", help="skip the other inputs and architectures")
    parser.add_argument("--accuracy", type=Path, metavar="COHORT", help="score float32 and int8 on its test subjects")
    args = parser.parse_args()

    import torch

    print(f"CPU: {cpu_model()}; load average {os.getloadavg()[0]:.1f}; torch {torch.__version__}; "
          f"python {platform.python_version()}")
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (512, 256), dtype=np.uint8) for _ in range(args.frames)]
    if DEFAULT_WEIGHTS.is_file():
        model, meta = load_classifier(DEFAULT_WEIGHTS)
        size = int(meta["input_size"])
        print(f"model: {DEFAULT_WEIGHTS.name} ({meta['arch']}, {size}x{size}, stored {meta.get('dtype')})")
    else:
        torch.manual_seed(0)
        model, size, meta = build_model("resnet18").eval(), args.size, {}
        print(f"model: resnet18 random init at {size}x{size} (no shipped weights; timing does not depend on them)")

    for threads in [int(t) for t in args.threads.split(",")]:
        torch.set_num_threads(threads)
        rows = paths(model, size, frames, args)
        base, base_cpu = rows[0][1], rows[0][3]
        print(f"\n{threads} thread(s), load average {os.getloadavg()[0]:.1f} after")
        print(f"{'path':52s} {'median ms':>10s} {'p90 ms':>8s} {'vs baseline':>12s} {'CPU ms':>8s} "
              f"{'CPU vs base':>12s}")
        for name, med, p90, cpu in rows:
            print(f"{name:52s} {med:10.1f} {p90:8.1f} {base / med:11.2f}x {cpu:8.1f} {base_cpu / cpu:11.2f}x")
    print("goal: at most 15 ms per frame (30 Hz with room)")
    if args.accuracy is not None and meta:
        torch.set_num_threads(int(args.threads.split(",")[0]))
        accuracy(args.accuracy, model, size, meta)
    print("\nweights file sizes (parameters x bytes): ", end="")
    sizes = []
    for arch in ("resnet18", "densenet121", "vgg11_bn"):
        n = sum(p.numel() for p in build_model(arch).parameters())
        sizes.append(f"{arch} {n / 1e6:.1f} M params: {n * 4 / 1e6:.0f} MB fp32, {n * 2 / 1e6:.0f} MB fp16, "
                     f"{n / 1e6:.0f} MB int8")
    print("; ".join(sizes))


if __name__ == "__main__":
    main()
