"""Frames per second of the ultrasound emulator: before this issue's realism work, now, and the
per-scanline reference, on the same subject in the same process.

Run from the repository root: ``python benchmarks/bench_us_emulator.py [--frames N] [--before REV]``.
One thread (BLAS/OpenMP pinned before numpy is imported).  "now" runs the numba kernels of
``simrig/us/kernels.py`` when numba is installed; "now, numpy path" is the same code with them
off (``SIMRIG_US_KERNELS=numpy``), the same bytes.  "before" is ``simrig/ultrasound.py`` at
git revision ``--before`` (default: the last revision before the split into ``simrig/us/``),
loaded from git into this process; it renders the same poses.  The paths are timed frame by frame
in turn (A B A B ...), so a machine whose speed drifts (other processes, clock) slows them alike,
and timed twice: CPU time of this process (what the frame costs, little changed by other
processes on a shared machine) and wall time; frames/s is from the CPU time.
"Labels" is the part of a frame spent in the medium's ``tissue_labels_xyz`` (the anatomy, not the
emulator), measured on the "now" path.
"start" is the whole emulator (``simrig/``) at git revision ``--start`` (default: the revision
before the speed work of issue 9), run in a worker process from a copy of that tree; it renders
the same poses, frame by frame in turn with the others, and reports its own CPU time.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402
from types import ModuleType  # noqa: E402
from typing import Any  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from simrig.patient import Patient  # noqa: E402
from simrig.ultrasound import (  # noqa: E402
    ProbeGeometry,
    draw_session_settings,
    probe_pose,
    render_frame,
    render_frame_reference,
)
from simrig.us import kernels  # noqa: E402
from sonoflow.procfs import cpu_model  # noqa: E402

#: The emulator before the issue-9 work (the commit before ``simrig/us/`` existed).
BEFORE_REV = "6388e70"
#: The emulator before its speed work (cell-grid anatomy lookup, OpenCV axial filter).
START_REV = "aca9dab"

#: The worker that renders with another revision's ``simrig``: the same subject, session draws
#: and poses as :func:`main`; reads "case frame" lines, answers the CPU seconds of each render.
_WORKER = """
import os, sys, time
for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[v] = "1"
sys.path.insert(0, os.getcwd())
import numpy as np
from simrig.patient import Patient
from simrig.ultrasound import ProbeGeometry, draw_session_settings, probe_pose, render_frame
seed, n = int(sys.argv[1]), int(sys.argv[2])
patient = Patient.from_seed(seed)
truth = patient.ground_truth()
y0, y1 = truth["spinous_y_m"]["L5"], truth["spinous_y_m"]["L1"]
session = np.random.default_rng(np.random.SeedSequence([seed, 0, 0x5E55]))
cases = []
for base, orientation in ((ProbeGeometry.linear(), "transverse"), (ProbeGeometry.trapezoidal(), "paramedian_sagittal")):
    probe = draw_session_settings(base, session)
    cases.append((probe, [probe_pose(patient, y0 + (y1 - y0) * k / max(n - 1, 1), orientation) for k in range(n)]))
print("ready", flush=True)
for line in sys.stdin:
    c, k = (int(v) for v in line.split())
    probe, poses = cases[c]
    t = time.process_time()
    render_frame(patient, poses[k], probe, force_n=5.0, noise_rng=np.random.default_rng(k))
    print(time.process_time() - t, flush=True)
"""


class StartWorker:
    """The emulator at another git revision, in its own process (None from :meth:`start` if git
    or the revision is missing)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc

    @classmethod
    def start(cls, rev: str, seed: int, n: int) -> StartWorker | None:
        folder = tempfile.mkdtemp()
        try:
            tar = subprocess.run(["git", "archive", rev, "simrig"], cwd=ROOT, capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", folder], input=tar, check=True)
        except (OSError, subprocess.CalledProcessError):
            return None
        proc = subprocess.Popen([sys.executable, "-c", _WORKER, str(seed), str(n)], cwd=folder, text=True,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        assert proc.stdout is not None
        if proc.stdout.readline().strip() != "ready":
            proc.kill()
            return None
        return cls(proc)

    def render(self, case: int, k: int) -> float:
        """CPU seconds the worker spent on one frame."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(f"{case} {k}\n")
        self.proc.stdin.flush()
        return float(self.proc.stdout.readline())

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


def load_before(rev: str) -> ModuleType | None:
    """``simrig/ultrasound.py`` at ``rev`` as a module (None if git or the revision is missing)."""
    try:
        src = subprocess.run(["git", "show", f"{rev}:simrig/ultrasound.py"], cwd=ROOT, capture_output=True,
                             check=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp()) / "ultrasound_before.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("ultrasound_before", path)
    if spec is None or spec.loader is None:
        return None
    module = importlib.util.module_from_spec(spec)
    sys.modules["ultrasound_before"] = module
    spec.loader.exec_module(module)
    return module


class _CountingMedium:
    """A medium that times its ``tissue_labels_xyz`` calls (everything else passes through)."""

    def __init__(self, medium: Any) -> None:
        self._m = medium
        self.seconds = 0.0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._m, name)

    def tissue_labels_xyz(self, *args: Any) -> Any:
        t = time.perf_counter()
        out = self._m.tissue_labels_xyz(*args)
        self.seconds += time.perf_counter() - t
        return out


def _numba_version() -> str:
    """``numba X`` with the compiled kernels on, else why not (simrig/us/kernels.py)."""
    if not kernels.enabled():
        return "numba kernels off (numpy path)"
    import numba

    return f"numba {numba.__version__} kernels"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=40, help="frames per path and case")
    parser.add_argument("--reference-frames", type=int, default=1, help="reference frames per case")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--before", default=BEFORE_REV, help="git revision of the 'before' emulator")
    parser.add_argument("--start", default=START_REV, help="git revision of the 'start' emulator ('' to skip)")
    args = parser.parse_args()

    before = load_before(args.before)
    worker = StartWorker.start(args.start, args.seed, max(args.frames, 1)) if args.start else None
    patient = Patient.from_seed(args.seed)
    truth = patient.ground_truth()
    y0, y1 = truth["spinous_y_m"]["L5"], truth["spinous_y_m"]["L1"]
    session = np.random.default_rng(np.random.SeedSequence([args.seed, 0, 0x5E55]))
    cases = [
        ("linear, transverse", ProbeGeometry.linear(), "transverse", "linear"),
        ("trapezoid, paramedian", ProbeGeometry.trapezoidal(), "paramedian_sagittal", "trapezoidal"),
    ]
    print(f"CPU: {cpu_model()}; python {sys.version.split()[0]}, numpy {np.__version__}, "
          f"{_numba_version()}; "
          f"load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print(f"subject seed {args.seed}; one thread; 256 scanlines x 512 samples; 5 N; poses stepped along L5..L1;")
    print("realism on: side lobes, elevation slices, session gain/TGC/dynamic range, dry gel, receiver noise")
    print()
    head = (f"{'case':<24} {'path':<26} {'frames':>6} {'CPU ms':>8} {'wall ms':>8} {'frames/s':>9} "
            f"{'labels ms':>10}")
    print(head)
    print("-" * len(head))
    for case, (name, base, orientation, kind) in enumerate(cases):
        probe = draw_session_settings(base, session)
        n = max(args.frames, 1)
        poses = [probe_pose(patient, y0 + (y1 - y0) * k / max(n - 1, 1), orientation) for k in range(n)]
        counting = _CountingMedium(patient)
        plain = replace(probe, side_lobe_energy_db=-300.0, elevation_aperture_m=0.0, gel_dryness=0.0)

        def now(k: int, medium: Any = counting, probe: ProbeGeometry = probe, poses: list = poses) -> object:
            return render_frame(medium, poses[k], probe, force_n=5.0, noise_rng=np.random.default_rng(k))

        def now_plain(k: int, probe: ProbeGeometry = plain, poses: list = poses) -> object:
            return render_frame(patient, poses[k], probe, force_n=5.0, noise_rng=np.random.default_rng(k))

        def now_numpy(k: int, probe: ProbeGeometry = probe, poses: list = poses) -> object:
            os.environ["SIMRIG_US_KERNELS"] = "numpy"
            try:
                return render_frame(patient, poses[k], probe, force_n=5.0, noise_rng=np.random.default_rng(k))
            finally:
                os.environ.pop("SIMRIG_US_KERNELS")

        paths: list[tuple[str, Callable[[int], object]]] = [("now (realism on)", now)]
        if kernels.enabled():
            paths.append(("now, numpy path (no numba)", now_numpy))
        if before is not None:
            old_probe = before.ProbeGeometry.linear() if kind == "linear" else before.ProbeGeometry.trapezoidal()

            def then(k: int, probe: Any = old_probe, poses: list = poses) -> object:
                assert before is not None
                return before.render_frame(patient, poses[k], probe, force_n=5.0, noise_rng=np.random.default_rng(k))

            paths.append((f"before ({args.before})", then))
        if worker is not None:
            def start(k: int, case: int = case) -> float:
                assert worker is not None
                return worker.render(case, k)

            paths.append((f"start ({args.start})", start))
        paths.append(("now, side lobes/elev. off", now_plain))
        for _, render in paths:  # warm the caches (tables, PSF)
            render(0)
        counting.seconds = 0.0
        times: list[list[float]] = [[] for _ in paths]
        walls: list[list[float]] = [[] for _ in paths]
        for k in range(n):
            for p, (path, render) in enumerate(paths):
                c, t = time.process_time(), time.perf_counter()
                own = render(k)
                # The worker's frames are timed in the worker (this process only waits).
                times[p].append(float(own) if path.startswith("start") else time.process_time() - c)  # type: ignore[arg-type]
                walls[p].append(time.perf_counter() - t)
        labels_ms = counting.seconds / n * 1e3  # wall time inside the anatomy's lookup
        for p, (path, _) in enumerate(paths):
            med, wall = statistics.median(times[p]), statistics.median(walls[p])
            lab = f"{labels_ms:>10.1f}" if p == 0 else f"{'':>10}"
            print(f"{name if p == 0 else '':<24} {path:<26} {n:>6} {med * 1e3:>8.1f} {wall * 1e3:>8.1f} "
                  f"{1.0 / med:>9.1f} {lab}")
        stride = max(n // max(args.reference_frames, 1), 1)
        ref_t = []
        for k in range(0, n, stride)[: max(args.reference_frames, 1)]:
            c = time.process_time()
            ref = render_frame_reference(patient, poses[k], probe, force_n=5.0, noise_rng=np.random.default_rng(k))
            ref_t.append(time.process_time() - c)
            fast = render_frame(patient, poses[k], probe, force_n=5.0, noise_rng=np.random.default_rng(k))
            diff = np.abs(fast.bmode.astype(int) - ref.bmode.astype(int))
        med = statistics.median(ref_t)
        print(f"{'':<24} {'reference (per line)':<26} {len(ref_t):>6} {med * 1e3:>8.1f} {'':>8} {1.0 / med:>9.2f}")
        print(f"{'':<24} agreement fast vs reference: mean |diff| {diff.mean():.3f} grey levels, max {diff.max()}, "
              f"{(diff > 2).mean() * 100:.3f} % of pixels differ by more than 2")
    if worker is not None:
        worker.close()
    print()
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print("goal: >= 60 frames/s for 'now (realism on)' on one core of a 2.0 GHz Xeon")


if __name__ == "__main__":
    main()
