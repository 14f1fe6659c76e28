"""Planner speed: objective evaluations, planning steps and a kinematic frame, beside the trivial
baseline (the plain perpendicular sweep, no planning) in the same run.

    .venv/bin/python benchmarks/bench_planning.py [--repeats 3] [--tilt-step 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.procfs import cpu_model
from operators.planning.evaluate import KinematicScanner
from operators.planning.geometry import ProbeModel, Voi, coverage_matrix, default_candidates, tilt_grid
from operators.planning.objectives import (
    occlusion_penalty,
    rescan_cost,
    shadow_reduction_energy,
    volume_coverage_energy,
)
from operators.planning.optimise import (
    minimise_weights,
    perpendicular_plan,
    shadow_reduction_plan,
    volume_coverage_plan,
)


def timed(fn: Callable[[], object], repeats: int) -> float:
    """Median seconds of ``repeats`` calls."""
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--tilt-step", type=float, default=5.0)
    args = ap.parse_args()
    voi, model = Voi(), ProbeModel()
    cand = default_candidates(voi, model, tilt_deg=tilt_grid(args.tilt_step))
    cov = coverage_matrix(cand, voi, model)
    a = np.full(len(cand), -5.0)
    occ = np.zeros(voi.n_voxels, bool)
    occ[voi.n_voxels // 2:] = True
    occluding = cand.take(np.arange(0, len(cand), 7))
    pen = occlusion_penalty(cand.as_array(), occluding.as_array(), (0.004, 0.004, 10.0))
    res = rescan_cost(cov, ~occ)
    rows: list[tuple[str, float]] = [
        ("baseline: perpendicular sweep plan (80 poses)",
         timed(lambda: perpendicular_plan(voi, 80), args.repeats * 20)),
        ("coverage matrix d(t, v), eq. 8.1", timed(lambda: coverage_matrix(cand, voi, model), args.repeats)),
        ("E_VC + gradient, eq. 8.4 (one evaluation)", timed(lambda: volume_coverage_energy(a, cov), args.repeats * 50)),
        ("E_ASR + gradient, eq. 8.5 (one evaluation)",
         timed(lambda: shadow_reduction_energy(a, cov, occ, pen, res), args.repeats * 50)),
        ("VC planning step (L-BFGS-B 300 it + selection)",
         timed(lambda: volume_coverage_plan(cand, cov), args.repeats)),
        ("VC weights with scipy BFGS (the authors' choice, 300 it)",
         timed(lambda: minimise_weights(lambda x: volume_coverage_energy(x, cov), len(cand), method="BFGS"), 1)),
        ("ASR planning step (L-BFGS-B 300 it + selection)",
         timed(lambda: shadow_reduction_plan(cand, cov, occ, ~occ, occluding), args.repeats)),
    ]
    scanner = KinematicScanner("square", "soft_tissue", n_lines=64, n_samples=256)
    ys = iter(np.linspace(-0.02, 0.02, 1000))
    rows.append(("kinematic frame: render 64x256 + confidence map",
                 timed(lambda: scanner.frame(0.0, float(next(ys)), 10.0), args.repeats * 3)))
    print(f"CPU: {cpu_model()}")
    print(f"{len(cand)} candidate poses (tilts every {args.tilt_step:g} deg), {voi.n_voxels} voxels {voi.shape}")
    print(f"{'what':60s} {'ms':>10s}")
    for name, s in rows:
        print(f"{name:60s} {1e3 * s:10.3f}")


if __name__ == "__main__":
    main()
