"""Regenerate the emulator figures of ``docs/rig.md``: ``python -m simrig.figures --out docs/figures``.

* ``frames_grid.png``: transverse frames over the sacrum, the L4-L5 gap and the L4 spinous tip,
  and a paramedian-sagittal frame over the L4-L5 facets, for three subjects of different BMI,
  each with its own session settings (gain, TGC, dynamic range, gel) and receiver noise.
* ``real_vs_ours.png``: PLUS's real frames (spine phantom, in-vivo bone, in-vivo lumbar) beside
  ours, all resampled to 0.12 mm per pixel so speckle grain and echo thickness compare by eye.
* ``before_after.png``: one pose rendered by the emulator as it was before the realism work
  (ideal beam, one plane, per-line compression, fixed settings) and as it is, at 2 N and 15 N.
* ``ch8_phantoms.png``: the four phantoms of seed Fig. 8.1 in the soft-tissue-like and water
  media of Table 8.1, under the chapter's 2 MHz linear probe.

Everything is a function of fixed seeds: the same command gives the same PNGs.  Written with
OpenCV (``cv2.imwrite``); no plotting library.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from simrig.patient import Patient
from simrig.ultrasound import (
    CH8_PHANTOMS,
    ProbeGeometry,
    ch8_phantom,
    draw_session_settings,
    probe_pose,
    render_frame,
    scan_convert,
)
from simrig.us.realism import load_real

U8 = NDArray[np.uint8]
#: Subjects of the grid: (seed, BMI).
SUBJECTS = ((3, 20.0), (8, 28.0), (13, 36.0))
DISPLAY_MM = 0.12  # mm per pixel of the comparison figure
REAL_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "real_us"


def plain_probe(probe: ProbeGeometry) -> ProbeGeometry:
    """The emulator before the realism work: ideal beam, one plane, per-line compression."""
    return replace(
        probe, apodization_widening=1.0, side_lobe_energy_db=-300.0, side_lobe_sigma_m=0.0,
        display_filter_samples=0.0, elevation_aperture_m=0.0, support_spread=0.0, fractional_bandwidth=0.6,
        rx_f_number=1.5,
    )


def _label(img: U8, text: str) -> U8:
    out = np.ascontiguousarray(img.copy())
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, 255, 1, cv2.LINE_AA)
    return out


def _fit(img: U8, height: int, width: int | None = None) -> U8:
    """``img`` scaled to ``height`` rows, padded (black) or cropped to ``width`` columns."""
    scale = height / img.shape[0]
    resized = cv2.resize(img, (max(1, round(img.shape[1] * scale)), height), interpolation=cv2.INTER_AREA)
    if width is None:
        return np.asarray(resized, dtype=np.uint8)
    out = np.zeros((height, width), dtype=np.uint8)
    w = min(width, resized.shape[1])
    x0 = (width - w) // 2
    c0 = (resized.shape[1] - w) // 2
    out[:, x0 : x0 + w] = resized[:, c0 : c0 + w]
    return out


def _grid(rows: list[list[U8]], gap: int = 4) -> U8:
    height = max(t.shape[0] for r in rows for t in r)
    widths = [max(r[c].shape[1] for r in rows if c < len(r)) for c in range(max(len(r) for r in rows))]
    out = []
    for r in rows:
        tiles = []
        for c, w in enumerate(widths):
            tile = r[c] if c < len(r) else np.zeros((height, w), np.uint8)
            pad = np.zeros((height, w), np.uint8)
            pad[: tile.shape[0], : tile.shape[1]] = tile
            tiles.append(pad)
            tiles.append(np.full((height, gap), 40, np.uint8))
        out.append(np.hstack(tiles[:-1]))
        out.append(np.full((gap, out[-1].shape[1]), 40, np.uint8))
    return np.vstack(out[:-1])


def _frame(patient: Patient, y_m: float, orientation: str, probe: ProbeGeometry, force_n: float, seed: int) -> U8:
    pose = probe_pose(patient, y_m, orientation)
    frame = render_frame(patient, pose, probe, force_n=force_n, noise_rng=np.random.default_rng(seed))
    return scan_convert(frame.bmode, probe)


def frames_grid() -> U8:
    rows = []
    for seed, bmi in SUBJECTS:
        patient = Patient.from_seed(seed, bmi=bmi)
        truth = patient.ground_truth()
        session = np.random.default_rng(np.random.SeedSequence([seed, 0, 0x5E55]))
        linear = draw_session_settings(ProbeGeometry.linear(), session)
        trapezoid = draw_session_settings(ProbeGeometry.trapezoidal(), session)
        gap = next(g["y_m"] for g in truth["gaps"] if g["name"] == "L4-L5")
        cells = [
            (-0.02, "transverse", linear, "sacrum"),
            (gap, "transverse", linear, "L4-L5 gap"),
            (truth["spinous_y_m"]["L4"], "transverse", linear, "L4 tip"),
            (gap, "paramedian_sagittal", trapezoid, "paramedian L4-L5"),
        ]
        row = []
        for y, orientation, probe, name in cells:
            img = _frame(patient, y, orientation, probe, 5.0, seed)
            row.append(_label(_fit(img, 360), f"BMI {bmi:.0f}, {name}"))
        rows.append(row)
    return _grid(rows)


def _to_display(img: U8, spacing_mm: tuple[float, float]) -> U8:
    fy, fx = spacing_mm[0] / DISPLAY_MM, spacing_mm[1] / DISPLAY_MM
    return np.asarray(cv2.resize(img, None, fx=fx, fy=fy, interpolation=cv2.INTER_AREA), dtype=np.uint8)


def _crop_lit(img: U8) -> U8:
    ys, xs = np.nonzero(img > 8)
    if ys.size == 0:
        return img
    return img[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]


def real_vs_ours(real_dir: Path) -> U8:
    real = []
    for seq in load_real(real_dir):
        img = _to_display(seq.frames[len(seq.frames) // 2], seq.spacing_mm)
        real.append(_label(_fit(_crop_lit(img), 400, 420), f"real: {seq.name}"))
    patient = Patient.from_seed(8, bmi=26.0)
    truth = patient.ground_truth()
    session = np.random.default_rng(np.random.SeedSequence([8, 0, 0x5E55]))
    linear = draw_session_settings(ProbeGeometry.linear(), session)
    trapezoid = draw_session_settings(ProbeGeometry.trapezoidal(), session)
    px = (linear.sample_spacing_m * 1e3,) * 2
    ours = [
        _label(_fit(_to_display(_frame(patient, truth["spinous_y_m"]["L3"], "transverse", linear, 5.0, 1), px), 400,
                    420), "ours: transverse L3 tip"),
        _label(_fit(_to_display(_frame(patient, truth["gaps"][2]["y_m"], "paramedian_sagittal", trapezoid, 5.0, 1),
                                px), 400, 420), "ours: paramedian"),
        _label(_fit(_to_display(_frame(patient, truth["gaps"][2]["y_m"], "transverse", linear, 5.0, 1), px), 400, 420),
               "ours: transverse gap"),
    ]
    return _grid([real, ours] if real else [ours])


def before_after() -> U8:
    patient = Patient.from_seed(5, bmi=19.0)
    y = patient.ground_truth()["spinous_y_m"]["L3"]
    probe = draw_session_settings(ProbeGeometry.linear(), np.random.default_rng(np.random.SeedSequence([5, 0, 0x5E55])))
    rows = []
    for name, p in (("before", plain_probe(ProbeGeometry.linear())), ("now", probe)):
        rows.append([_label(_fit(_frame(patient, y, "transverse", p, f, 2), 360), f"{name}, {f:.0f} N")
                     for f in (2.0, 15.0)])
    return _grid(rows)


def ch8_phantoms() -> U8:
    probe = ProbeGeometry.ch8_linear()
    rows = []
    for medium in ("soft_tissue", "water"):
        row = []
        for name in CH8_PHANTOMS:
            pose = np.diag([-1.0, 1.0, -1.0, 1.0])
            pose[1, 3] = CH8_PHANTOMS[name][0].centre_m[1]  # over the first primitive (the shallower plate)
            frame = render_frame(ch8_phantom(name, medium), pose, probe, force_n=2.0,
                                 noise_rng=np.random.default_rng(0))
            short = {"two_plates": "plates", "parallel_beams": "parallel", "non_parallel_beams": "non-par."}
            row.append(_label(_fit(scan_convert(frame.bmode, probe), 300),
                              f"{short.get(name, name)}, {'water' if medium == 'water' else 'soft'}"))
        rows.append(row)
    return _grid(rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("docs/figures"))
    parser.add_argument("--real", type=Path, default=REAL_DIR)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, make in (("frames_grid", frames_grid), ("real_vs_ours", lambda: real_vs_ours(args.real)),
                       ("before_after", before_after), ("ch8_phantoms", ch8_phantoms)):
        path = args.out / f"{name}.png"
        if not cv2.imwrite(str(path), make()):
            raise OSError(f"could not write {path}")
        print(path)


if __name__ == "__main__":
    main()
