"""Frames per second of the ultrasound emulator, fast path against the per-scanline reference.

Run from the repository root: ``python benchmarks/bench_us_emulator.py [--frames N]``.
Both paths render the same frames of the same subject in the same process on one thread
(BLAS/OpenMP pinned before numpy is imported), and the table says how far apart they are.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from simrig.patient import Patient  # noqa: E402
from simrig.ultrasound import (  # noqa: E402
    Frame,
    ProbeGeometry,
    probe_pose,
    render_frame,
    render_frame_reference,
)


def _time_frames(render: Callable[[int], Frame], count: int) -> list[float]:
    out = []
    for k in range(count):
        start = time.perf_counter()
        render(k)
        out.append(time.perf_counter() - start)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=60, help="fast-path frames per case")
    parser.add_argument("--reference-frames", type=int, default=2, help="reference frames per case")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()

    patient = Patient.from_seed(args.seed)
    truth = patient.ground_truth()
    y0 = truth["spinous_y_m"]["L5"]
    y1 = truth["spinous_y_m"]["L1"]
    cases = [
        ("linear, transverse sweep", ProbeGeometry.linear(), "transverse"),
        ("trapezoid, paramedian", ProbeGeometry.trapezoidal(), "paramedian_sagittal"),
    ]
    print(f"subject seed {args.seed}: {patient.params}")
    print("one thread; 256 scanlines x 512 samples; 2 N; poses stepped along L5..L1")
    print()
    header = f"{'case':<26} {'path':<10} {'frames':>6} {'ms/frame (median)':>18} {'frames/s':>9} {'speed-up':>9}"
    print(header)
    print("-" * len(header))
    for name, probe, orientation in cases:
        assert probe.n_lines == 256 and probe.n_samples == 512
        n_fast = max(args.frames, 1)
        poses = [probe_pose(patient, y0 + (y1 - y0) * k / max(n_fast - 1, 1), orientation) for k in range(n_fast)]
        render_frame(patient, poses[0], probe, force_n=2.0)  # warm the caches (tables, PSF)

        def fast(k: int, probe: ProbeGeometry = probe, poses: list[np.ndarray] = poses) -> Frame:
            return render_frame(patient, poses[k], probe, force_n=2.0)

        stride = n_fast // max(args.reference_frames, 1)

        def reference(
            k: int, probe: ProbeGeometry = probe, poses: list[np.ndarray] = poses, stride: int = stride
        ) -> Frame:
            return render_frame_reference(patient, poses[k * stride], probe, force_n=2.0)

        t_fast = statistics.median(_time_frames(fast, n_fast))
        t_ref = statistics.median(_time_frames(reference, max(args.reference_frames, 1)))
        a = render_frame(patient, poses[0], probe, force_n=2.0).bmode.astype(int)
        b = render_frame_reference(patient, poses[0], probe, force_n=2.0).bmode.astype(int)
        diff = np.abs(a - b)
        n_ref = args.reference_frames
        print(f"{name:<26} {'fast':<10} {n_fast:>6} {t_fast * 1e3:>18.1f} {1.0 / t_fast:>9.1f} {t_ref / t_fast:>8.0f}x")
        print(f"{'':<26} {'reference':<10} {n_ref:>6} {t_ref * 1e3:>18.1f} {1.0 / t_ref:>9.2f} {'1x':>9}")
        print(
            f"{'':<26} agreement: mean |diff| {diff.mean():.3f} grey levels, max {diff.max()}, "
            f"{(diff > 2).mean() * 100:.3f} % of pixels differ by more than 2"
        )
    print()
    print("goal: >= 60 frames/s for the fast path")


if __name__ == "__main__":
    main()
