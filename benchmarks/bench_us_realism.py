"""The emulator's images beside real ones: the same statistics, measured the same way, in one table.

Run from the repository root: ``python benchmarks/bench_us_realism.py [--real DIR] [--subjects N]``.
Real frames: PLUS's test data in ``../shared/data/real_us`` (a spine phantom, in-vivo bone, in-vivo
lumbar spine).  Ours: transverse frames over spinous tips and gaps and paramedian-sagittal frames
over the facets of a few subjects, each with its own session settings (gain, TGC, dynamic range,
gel), with receiver noise, scan converted to square pixels as a scanner displays them.  Also
printed: the same statistics for the emulator before this issue's work (``simrig/ultrasound.py`` at
git revision 6388e70, loaded from git as in ``bench_us_emulator.py``) on the same poses, so the
change is visible in one run.
See :mod:`simrig.us.realism` for how each statistic is found (no labels used, real or ours).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from benchmarks.bench_us_emulator import BEFORE_REV, load_before
from simrig.patient import Patient
from simrig.ultrasound import (
    ProbeGeometry,
    draw_session_settings,
    probe_pose,
    render_frame,
    scan_convert,
)
from simrig.us.realism import (
    bone_echo_stats,
    grey_histogram,
    homogeneous_patches,
    imaged_region,
    load_real,
    speckle_correlation_mm,
)
from sonoflow.procfs import cpu_model

DEFAULT_REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_us"


def our_frames(subjects: int, module: Any = None) -> tuple[list[np.ndarray], float]:
    """Scan-converted frames of ``subjects`` subjects (square pixels of the sample spacing), by
    the emulator now, or by ``module`` (the emulator before: its own probes, fixed settings)."""
    frames = []
    pixel_mm = 0.0
    for k in range(subjects):
        patient = Patient.from_seed(100 + k)
        truth = patient.ground_truth()
        for orientation, base in (("transverse", ProbeGeometry.linear()), ("paramedian_sagittal",
                                                                           ProbeGeometry.trapezoidal())):
            rng = np.random.default_rng(np.random.SeedSequence([100 + k, 0, 0x5E55]))
            probe: Any = draw_session_settings(base, rng)
            render, convert = render_frame, scan_convert
            if module is not None:
                probe = module.ProbeGeometry.linear() if orientation == "transverse" else (
                    module.ProbeGeometry.trapezoidal())
                render, convert = module.render_frame, module.scan_convert
            pixel_mm = probe.sample_spacing_m * 1e3
            ys = [truth["spinous_y_m"][lvl] for lvl in ("L5", "L4", "L3", "L2")]
            ys += [g["y_m"] for g in truth["gaps"][1:4]] if orientation == "transverse" else []
            for y in ys:
                pose = probe_pose(patient, y, orientation)
                frame = render(patient, pose, probe, force_n=5.0, noise_rng=np.random.default_rng(k))
                frames.append(convert(frame.bmode, probe))
    return frames, pixel_mm


def measure(frames: list[np.ndarray], spacing_mm: tuple[float, float]) -> dict[str, float]:
    """Mean of each statistic over frames (the region is found per frame group of one shape)."""
    by_shape: dict[tuple[int, ...], list[np.ndarray]] = {}
    for f in frames:
        by_shape.setdefault(f.shape, []).append(f)
    ax, lat, ratio, thick, cols = [], [], [], [], 0
    hist: dict[str, list[float]] = {}
    for group in by_shape.values():
        region = imaged_region(np.stack(group))
        for f in group:
            patches = homogeneous_patches(f, region, spacing_mm)
            a, b = speckle_correlation_mm(f, patches, spacing_mm)
            if np.isfinite(a):
                ax.append(a)
                lat.append(b)
            bone = bone_echo_stats(f, region, spacing_mm)
            if bone.columns:
                cols += bone.columns
                ratio.append(bone.shadow_to_tissue)
                if np.isfinite(bone.echo_thickness_mm):
                    thick.append(bone.echo_thickness_mm)
            for key, v in grey_histogram(f, patches).items():
                hist.setdefault(key, []).append(v)

    def mean(v: list[float]) -> float:
        return float(np.nanmean(v)) if v else float("nan")

    out = {"speckle axial mm": mean(ax), "speckle lateral mm": mean(lat), "shadow/tissue grey": mean(ratio),
           "bone echo mm": mean(thick), "bone columns": float(cols)}
    out.update({f"tissue grey {k}": mean(v) for k, v in hist.items()})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--real", type=Path, default=DEFAULT_REAL)
    parser.add_argument("--subjects", type=int, default=3)
    args = parser.parse_args()

    columns: list[tuple[str, dict[str, float]]] = []
    for seq in load_real(args.real):
        columns.append((f"real: {seq.name}", measure(list(seq.frames), seq.spacing_mm)))
    frames, pixel_mm = our_frames(args.subjects)
    columns.append(("ours (now)", measure(frames, (pixel_mm, pixel_mm))))
    before = load_before(BEFORE_REV)
    if before is not None:
        frames, pixel_mm = our_frames(args.subjects, before)
        columns.append((f"ours (before, {BEFORE_REV})", measure(frames, (pixel_mm, pixel_mm))))

    print(f"CPU: {cpu_model()}")
    print(f"real data: {args.real}; ours: {args.subjects} subjects, transverse (tips, gaps) and paramedian-sagittal")
    print("units: mm, grey levels 0-255 as displayed; speckle = autocorrelation FWHM in homogeneous tissue patches")
    print()
    keys = list(columns[0][1]) if columns else []
    width = max(len(n) for n, _ in columns) if columns else 10
    print(f"{'statistic':<22}" + "".join(f"{n:>{width + 2}}" for n, _ in columns))
    print("-" * (22 + (width + 2) * len(columns)))
    for key in keys:
        row = "".join(f"{c[key]:>{width + 2}.2f}" if key != "bone columns" else f"{c[key]:>{width + 2}.0f}"
                      for _, c in columns)
        print(f"{key:<22}{row}")
    print()
    print("Frequencies differ (ours 10 MHz L8-3; the real ones L9-4 ~5-6 MHz, C5-2 ~3.5 MHz, phantom probe")
    print("unknown): speckle grows with wavelength, so compare ours with the linear-array columns.")


if __name__ == "__main__":
    main()
