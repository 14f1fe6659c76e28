"""Tissue-label lookup per ultrasound frame: what the emulator asks of the patient.

The emulator calls ``tissue_labels_xyz`` on every sample of every frame (256 lines x 576
samples for the L8-3, in blocks of 64 lines), so the lookup is a fixed share of the 60 frames/s
budget.  This script builds those point arrays for a few views (the geometry of
:func:`frame_calls`, independent of the emulator's own code and speed) and times the lookup
alone.

    python benchmarks/bench_patient.py --seed 7 --repeat 15
    python benchmarks/bench_patient.py --baseline /tmp/patient_before.py   # an older patient.py, same arrays

The figure is the fastest of the repeats (the least disturbed by other load on the machine).
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from simrig.patient import Patient
from simrig.ultrasound import probe_pose
from sonoflow.procfs import cpu_model

#: The L8-3 frame the emulator labels: 256 lines over 38 mm, 576 samples of 0.125 mm (72 mm),
#: asked for in blocks of 64 lines (``simrig.ultrasound``'s _BLOCK_LINES).
N_LINES, APERTURE_M, N_SAMPLES, SAMPLE_M, BLOCK_LINES = 256, 0.038, 576, 0.000125, 64


def frame_calls(world_from_probe: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The point arrays of one frame, as the emulator asks for them: lines along probe x, samples
    along the beam (probe z) from the face; float32 like the emulator's."""
    rot, origin = world_from_probe[:3, :3], world_from_probe[:3, 3]
    lateral = (np.arange(N_LINES) - (N_LINES - 1) / 2) * (APERTURE_M / N_LINES)
    depth = (np.arange(N_SAMPLES) + 0.5) * SAMPLE_M
    pts = origin[None, None, :] + lateral[:, None, None] * rot[:, 0] + depth[None, :, None] * rot[:, 2]
    pts = pts.astype(np.float32)
    return [tuple(np.ascontiguousarray(pts[a : a + BLOCK_LINES, :, c]) for c in range(3))  # type: ignore[misc]
            for a in range(0, N_LINES, BLOCK_LINES)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--baseline", type=Path, default=None,
                        help="a patient.py (e.g. from git history) to time on the same arrays")
    args = parser.parse_args()
    baseline = None
    if args.baseline is not None:
        spec = importlib.util.spec_from_file_location("baseline_patient", args.baseline)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules["baseline_patient"] = module  # dataclasses look their module up
        spec.loader.exec_module(module)
        baseline = module.Patient.from_seed(args.seed)
    patient = Patient.from_seed(args.seed)
    truth = patient.ground_truth()
    gap = next(g["y_m"] for g in truth["gaps"] if g["name"] == "L3-L4")
    views = [
        ("transverse, L3 tip", truth["spinous_y_m"]["L3"], "transverse"),
        ("transverse, L3-L4 gap", gap, "transverse"),
        ("transverse, sacrum", -0.02, "transverse"),
        ("paramedian sagittal, L3", truth["spinous_y_m"]["L3"], "paramedian_sagittal"),
    ]
    print(f"CPU: {cpu_model()}; subject seed {args.seed}: {patient.params}")
    print(f"label lookup per 256x576 frame (ms, fastest of {args.repeat}); baseline: {args.baseline}")
    print(f"{'view':28s} {'calls':>5s} {'samples':>8s} {'ms/frame':>9s} {'baseline':>9s}")
    totals, base_totals = [], []
    for name, y_m, orientation in views:
        calls = frame_calls(np.asarray(probe_pose(patient, y_m, orientation)))
        ms = _time_ms(patient, calls, args.repeat)
        totals.append(ms)
        base = ""
        if baseline is not None:
            base_ms = _time_ms(baseline, calls, args.repeat)
            base_totals.append(base_ms)
            base = f"{base_ms:9.2f}"
        print(f"{name:28s} {len(calls):5d} {sum(c[0].size for c in calls):8d} {ms:9.2f} {base}")
    base = f"{statistics.mean(base_totals):9.2f}" if base_totals else ""
    print(f"{'mean':28s} {'':5s} {'':8s} {statistics.mean(totals):9.2f} {base}")


def _time_ms(patient: Any, calls: list[tuple[np.ndarray, np.ndarray, np.ndarray]], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for x, y, z in calls:
            patient.tissue_labels_xyz(x, y, z)
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


if __name__ == "__main__":
    main()
