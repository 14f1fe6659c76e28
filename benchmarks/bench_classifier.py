"""Vertebra classifier inference per frame on the CPU: torch eager (the baseline) against faster paths.

One live frame at a time (batch 1), as the operator runs it: the emulator's 512 x 256 mono8 frame
resized to the input, normalised and classified.  Paths: eager NCHW (baseline), eager channels-last,
TorchScript traced and frozen (channels-last), ``torch.compile`` when it works here, and smaller or
larger inputs for the trade-off (96; the seed's 224).  The other two architectures at the same input,
and the weights file size of each storage, for the shipping choice.  Goal: at most 15 ms per frame.

    python benchmarks/bench_classifier.py                 # 2 threads, 40 frames per path
    python benchmarks/bench_classifier.py --threads 1 --frames 20 --no-compile
"""

from __future__ import annotations

import argparse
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

from operators.levels.classifier import DEFAULT_WEIGHTS, _grey_to_imagenet, build_model, load_classifier
from operators.levels.dataset import resize_frame
from operators.levels.train import cpu_model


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frames", type=int, default=40, help="frames timed per path")
    parser.add_argument("--size", type=int, default=128, help="the input size the shipped weights use")
    parser.add_argument("--no-compile", action="store_true", help="skip torch.compile")
    parser.add_argument("--no-others", action="store_true", help="skip DenseNet121 and VGG11-BN")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    print(f"CPU: {cpu_model()}; load average {os.getloadavg()[0]:.1f}; torch {torch.__version__}, "
          f"{args.threads} threads; python {platform.python_version()}")
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (512, 256), dtype=np.uint8) for _ in range(args.frames)]
    if DEFAULT_WEIGHTS.is_file():
        model, meta = load_classifier(DEFAULT_WEIGHTS)
        size = int(meta["input_size"])
        print(f"model: {DEFAULT_WEIGHTS.name} ({meta['arch']}, {size}x{size}, stored {meta.get('dtype')})")
    else:
        torch.manual_seed(0)
        model, size = build_model("resnet18").eval(), args.size
        print(f"model: resnet18 random init at {size}x{size} (no shipped weights; timing does not depend on them)")

    rows: list[tuple[str, float, float, float]] = []
    eager = frame_path(model, size, channels_last=False)
    rows.append((f"resnet18 {size} eager NCHW (baseline, operator)", *timed(eager, frames)))
    cl_model = build_model("resnet18").eval()
    cl_model.load_state_dict(model.state_dict())
    cl_model = cl_model.to(memory_format=torch.channels_last)
    operator_path = frame_path(cl_model, size, channels_last=True)
    rows.append((f"resnet18 {size} eager channels-last", *timed(operator_path, frames)))
    example = _grey_to_imagenet(torch.from_numpy(resize_frame(frames[0], size)[None])).contiguous(
        memory_format=torch.channels_last)
    with torch.inference_mode():
        traced = torch.jit.freeze(torch.jit.trace(cl_model, example))
    rows.append((f"resnet18 {size} TorchScript frozen, channels-last", *timed(frame_path(traced, size,
                                                                                         channels_last=True), frames)))
    if not args.no_compile:
        try:
            compiled = torch.compile(cl_model)
            run = frame_path(compiled, size, channels_last=True)
            run(frames[0])
            rows.append((f"resnet18 {size} torch.compile, channels-last", *timed(run, frames)))
        except Exception as exc:  # no C++ compiler, unsupported platform: report and go on
            print(f"torch.compile failed here: {type(exc).__name__}: {str(exc).splitlines()[0][:150]}")
    for other in (96, 224):
        m = build_model("resnet18").eval().to(memory_format=torch.channels_last)
        rows.append((f"resnet18 {other} eager channels-last", *timed(frame_path(m, other, channels_last=True),
                                                                     frames[: max(10, args.frames // 2)])))
    if not args.no_others:
        for arch in ("densenet121", "vgg11_bn"):
            m = build_model(arch).eval().to(memory_format=torch.channels_last)
            rows.append((f"{arch} {size} eager channels-last", *timed(frame_path(m, size, channels_last=True),
                                                                      frames[: max(10, args.frames // 4)])))
    base = rows[0][1]
    base_cpu = rows[0][3]
    print(f"\n{'path':52s} {'median ms':>10s} {'p90 ms':>8s} {'vs baseline':>12s} {'CPU ms':>8s} {'CPU vs base':>12s}")
    for name, med, p90, cpu in rows:
        print(f"{name:52s} {med:10.1f} {p90:8.1f} {base / med:11.2f}x {cpu:8.1f} {base_cpu / cpu:11.2f}x")
    print("goal: at most 15 ms per frame (30 Hz with room)")
    print("\nweights file sizes (parameters x bytes): ", end="")
    sizes = []
    for arch in ("resnet18", "densenet121", "vgg11_bn"):
        n = sum(p.numel() for p in build_model(arch).parameters())
        sizes.append(f"{arch} {n / 1e6:.1f} M params: {n * 4 / 1e6:.0f} MB fp32, {n * 2 / 1e6:.0f} MB fp16, "
                     f"{n / 1e6:.0f} MB int8")
    print("; ".join(sizes))


if __name__ == "__main__":
    main()
