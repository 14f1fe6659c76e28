"""CPU time per emulator stage, numba kernels beside the numpy path, frame by frame in turn.

Run from the repository root: ``python benchmarks/profile_us_stages.py [--frames N] [--case 0|1]``.
One thread.  Each stage function is wrapped with a CPU-time counter (``time.process_time``:
little changed by other processes on a shared machine); stages nest (``scanline_properties``
holds the label lookup and the display grid), so the rows do not add up to the total.  Both
paths render the same poses alternately (A B A B ...) in this process; "numpy" is
``SIMRIG_US_KERNELS=numpy`` (simrig/us/kernels.py).  "anatomy" is the medium's
``tissue_labels_xyz`` (simrig/patient.py, not the emulator).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import simrig.us.echo as echo  # noqa: E402
import simrig.us.properties as properties  # noqa: E402
import simrig.us.render as render  # noqa: E402
from simrig.patient import Patient  # noqa: E402
from simrig.ultrasound import ProbeGeometry, draw_session_settings, probe_pose  # noqa: E402
from simrig.us import kernels  # noqa: E402
from sonoflow.procfs import cpu_model  # noqa: E402

#: (module, function, row name): the stages as render_frame calls them.
STAGES = [
    (render, "scanline_properties", "1 scanline_properties"),
    (properties, "undeformed_labels", "  undeformed label grid"),
    (Patient, "tissue_labels_xyz", "    anatomy (tissue_labels_xyz)"),
    (properties, "_display_frame", "  display grid + speckle (kernels)"),
    (properties, "_display_block", "  display grid + speckle (numpy)"),
    (properties, "extra_push_m", "  extra push (force)"),
    (properties, "line_coupling", "  coupling"),
    (render, "echo_amplitudes", "2 echo_amplitudes"),
    (echo, "_echo_frame", "  echo chain (kernels)"),
    (echo, "_echo_block", "  echo chain (numpy)"),
    (echo, "mix_side_slices", "  elevation side slices"),
    (echo, "_add_reverberation", "  reverberation"),
    (render, "_add_electronic_noise", "3 receiver noise"),
    (render, "apply_psf", "3 PSF (OpenCV axial, FFT lateral)"),
    (render, "envelope", "4 envelope"),
    (render, "_log_compress_in_place", "4 log compression"),
    (render, "_assemble", "  frame assembly (mask, transpose)"),
]


def _wrap(acc: dict[str, float], owner: Any, name: str, row: str) -> None:
    fn: Callable[..., Any] = getattr(owner, name)

    def timed(*args: Any, **kwargs: Any) -> Any:
        t = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[row] += time.process_time() - t

    setattr(owner, name, timed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--case", type=int, default=0, choices=(0, 1), help="0 linear transverse, 1 trapezoid")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    if not kernels.enabled():
        sys.exit("numba is not installed (or SIMRIG_US_KERNELS=numpy): nothing to compare")

    acc: dict[str, float] = defaultdict(float)
    for owner, name, row in STAGES:
        _wrap(acc, owner, name, row)
    patient = Patient.from_seed(args.seed)
    truth = patient.ground_truth()
    y0, y1 = truth["spinous_y_m"]["L5"], truth["spinous_y_m"]["L1"]
    session = np.random.default_rng(np.random.SeedSequence([args.seed, 0, 0x5E55]))
    cases = [(ProbeGeometry.linear(), "transverse"), (ProbeGeometry.trapezoidal(), "paramedian_sagittal")]
    probes = [draw_session_settings(base, session) for base, _ in cases]  # the benchmark's session draws
    probe, orientation = probes[args.case], cases[args.case][1]
    n = max(args.frames, 2)
    poses = [probe_pose(patient, y0 + (y1 - y0) * k / (n - 1), orientation) for k in range(n)]

    per_path: dict[str, dict[str, list[float]]] = {"kernels": defaultdict(list), "numpy": defaultdict(list)}
    for k in range(-1, n):  # k = -1 warms both paths (tables, compiled code)
        for path in ("kernels", "numpy"):
            os.environ["SIMRIG_US_KERNELS"] = "numba" if path == "kernels" else "numpy"
            acc.clear()
            t = time.process_time()
            j = max(k, 0)
            render.render_frame(patient, poses[j], probe, force_n=5.0, noise_rng=np.random.default_rng(j))
            if k >= 0:
                per_path[path]["total"].append(time.process_time() - t)
                for row, seconds in acc.items():
                    per_path[path][row].append(seconds)
    os.environ.pop("SIMRIG_US_KERNELS")

    print(f"CPU: {cpu_model()}; load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"subject seed {args.seed}, {orientation}, {probe.n_lines} x {probe.n_samples}, realism on; "
          f"{n} frames per path, median CPU ms per frame")
    head = f"{'stage':<40} {'numpy':>8} {'kernels':>8}"
    print(head)
    print("-" * len(head))
    for row in ["total"] + [r for _, _, r in STAGES]:
        cells = [per_path[p].get(row) for p in ("numpy", "kernels")]
        if not any(cells):
            continue
        text = [f"{statistics.median(c) * 1e3:>8.2f}" if c else f"{'-':>8}" for c in cells]
        print(f"{row:<40} {text[0]} {text[1]}")


if __name__ == "__main__":
    main()
