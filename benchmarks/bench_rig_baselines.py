"""Two trivial baselines on held-out simulated subjects: if either solves the task, the rig is too easy.

Issue 9's check.  On real backs neither works: the seed's ResNet18 reached 0.93 frame accuracy
(Table 6.3), force-only peak detection found 0.04 of the levels (Table 6.4).  On today's rig (before
issue 9) the rule below classified 98 % of frames and the band-pass found 5/5 levels in every case.

(a) **Shadow-box rule**: the fraction of black pixels (B-mode <= ``BLACK_LEVEL``) in a 3 mm wide,
    7 mm deep box under the spinous tip, at a fixed threshold, classifies each frame as vertebra or
    gap.  The box is put where the ground truth says the tip is (an oracle, as the issue measured it);
    (a') puts it at the image centre and at one depth learnt with the threshold, as a user could.
    The threshold is the best one on the robot-sweep frames of separate training subjects,
    then applied to the frames of the held-out subjects' sweeps (13 frames/s, the seed's rate).  Labels from
    ``Patient.vertebra_at``.
(b) **Band-pass force peaks**: the tangential force Fy of a robot sweep (sacrum -> L1, the seed's
    protocol: 20 mm/s, 10 N below BMI 23 else 15 N), sampled at the flow's 100 Hz, band-passed
    0.2-1.2 Hz (2nd-order Butterworth, zero phase), normalised to [0, 1], peaks above 0.5 at least
    15 mm apart (the seed's detector: threshold 0.5, minimum distance).  A level L5..L1 is *found*
    when a peak lies within 15 mm of its spinous tip (each peak counts once); *right* by the
    seed's rule: the level's segment (between the gap midpoints) and the predicted one (between
    the midpoints of consecutive peaks, the k-th peak being the k-th level) overlap by IoU > 0.5.

Per subject the table also prints each level's band-passed, detector-normalised height at its tip
(``level_heights``: L5..L1, 1 = the sweep's largest swing) and the band-passed swing in the move's
first 0.5 s beside the whole move's (the breakaway off the sacrum), so a change of the force
profile shows level by level.  ``--rig realistic_no_aging`` is the realistic rig without the
dwell's ageing of static friction.

Everything runs in-process (no flow): ``RobotSim`` with ``RigConfig.realistic`` (or ``--rig ideal``),
the patient from ``Patient.from_seed``, frames from ``simrig.ultrasound.render_frame``.

    python benchmarks/bench_rig_baselines.py --quick            # 2 held-out subjects, ~2-4 min
    python benchmarks/bench_rig_baselines.py                    # 10 held-out subjects
    python benchmarks/bench_rig_baselines.py --ablation --quick # which mechanism does what (force)
    python benchmarks/bench_rig_baselines.py --figure docs/figures/force_profiles.png --subjects 0
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from simrig.ft_sensor import ForceSensorSpec
from simrig.patient import Patient
from simrig.robot import RigConfig, RobotSim
from simrig.sweep import SweepConfig, sweep_command, sweep_duration_ns
from simrig.tissue_contact import GriddedTissue
from simrig.tissue_models import TissueRealism
from sonoflow.procfs import cpu_model

FloatArray = NDArray[np.float64]

HELD_OUT_SEEDS = tuple(range(9000, 9010))
TRAINING_SEEDS = (8000, 8001)
LEVELS = ("L5", "L4", "L3", "L2", "L1")
BLACK_LEVEL = 8  # of 255: "black" in the display
BOX_WIDTH_M = 0.003
BOX_DEPTH_M = 0.007
BOX_GAP_M = 0.001  # the box starts this far below the (indented) tip
BLIND_DEPTHS_M = tuple(0.001 * d for d in range(4, 41))  # the blind box's candidate top depths
FORCE_HZ = 100  # the flow's wrench rate
FRAME_HZ = 13  # the seed's frame rate (Dataset I-II, L8-3 at 13 Hz)
BAND_HZ = (0.2, 1.2)
PEAK_MIN_DISTANCE_M = 0.015
PEAK_TOLERANCE_M = 0.015  # under half the smallest lumbar spacing: a peak cannot serve two levels
SPEED_MPS = 0.020


# --------------------------------------------------------------------------- the sweep


@dataclass(frozen=True, eq=False)
class Sweep:
    seed: int
    bmi: float
    force_n: float
    t_s: FloatArray  # at FORCE_HZ, moving phase only
    y_m: FloatArray
    fy_n: FloatArray
    fz_n: FloatArray
    frames: list[tuple[FloatArray, float]]  # (anatomy_from_probe 4x4, true normal force) at FRAME_HZ
    slips: int
    wall_s: float
    steps: int


def rig_config(kind: str, seed: int) -> RigConfig:
    """``realistic``: the seed's ATI Gamma on a real back; ``ideal``: the rig before issue 9; the
    rest switch on one mechanism each (for ``--ablation``)."""
    off = TissueRealism.off()
    real = TissueRealism()
    gamma = ForceSensorSpec.ati_gamma()
    configs = {
        "ideal": RigConfig(),
        "realistic": RigConfig.realistic("ati_gamma", noise_seed=seed),
        "realistic_iiwa": RigConfig.realistic("iiwa_torque", noise_seed=seed),
        "realistic_breathing": RigConfig.realistic("ati_gamma", noise_seed=seed, breathing=True),
        "sensor_gamma_only": RigConfig(force_sensor=gamma, noise_seed=seed),
        "sensor_iiwa_only": RigConfig(force_sensor=ForceSensorSpec.iiwa_torque(), noise_seed=seed),
        "friction_only": RigConfig(tissue=replace(off, friction=real.friction), noise_seed=seed),
        "friction_uniform_only": RigConfig(
            tissue=replace(off, friction=replace(real.friction, dryness_std=0.0, dryness_trend=0.0)), noise_seed=seed
        ),
        "viscoelastic_only": RigConfig(tissue=replace(off, viscoelastic=real.viscoelastic), noise_seed=seed),
        "stiffness_only": RigConfig(tissue=replace(off, stiffness=real.stiffness), noise_seed=seed),
        # sensitivity, not a default: gel drying towards the top of the literature range for dry skin
        "realistic_dry_gel": RigConfig(
            force_sensor=gamma, noise_seed=seed,
            tissue=replace(real, friction=replace(real.friction, kinetic_dry=0.5, dryness_std=0.35)),
        ),
        # the start without the dwell's ageing of static friction (the rig before the breakaway model)
        "realistic_no_aging": RigConfig(
            force_sensor=gamma, noise_seed=seed,
            tissue=replace(real, friction=replace(real.friction, aging_range=(0.0, 0.0))),
        ),
        "realistic_uniform_gel": RigConfig(
            force_sensor=gamma, noise_seed=seed,
            tissue=replace(real, friction=replace(real.friction, dryness_std=0.0, dryness_trend=0.0)),
        ),
    }
    if kind not in configs:
        raise SystemExit(f"unknown rig {kind!r}: one of {', '.join(configs)}")
    return configs[kind]


def sweep_length_m(patient: Patient) -> float:
    """Sacrum to 20 mm past the L1 tip: L1 always inside."""
    l1 = next(v for v in patient.vertebrae if v.level == "L1")
    return float(l1.spinous_y_m) + 0.020


_GRIDS: dict[int, GriddedTissue] = {}


def grid_of(seed: int, patient: Patient) -> GriddedTissue:
    if seed not in _GRIDS:
        end = sweep_length_m(patient) + 0.04
        _GRIDS[seed] = GriddedTissue.from_surface(patient, x_range_m=(-0.03, 0.03), y_range_m=(-0.04, end),
                                                  step_x_m=0.002)
    return _GRIDS[seed]


def run_sweep(seed: int, patient: Patient, kind: str, frames: bool) -> Sweep:
    surface = grid_of(seed, patient)
    cfg = SweepConfig.for_patient(patient, SPEED_MPS)  # the flow's: start within 15 mm of S1, past L1
    force_n = cfg.force_n
    rows: list[tuple[float, float, float, float]] = []
    shots: list[tuple[FloatArray, float]] = []
    start_move_s = cfg.force_ramp_s + cfg.settle_s
    with RobotSim(rig_config(kind, seed), surface) as sim:
        steps = sweep_duration_ns(cfg) // sim.step_ns
        every = 1000 // FORCE_HZ
        frame_every_ns = round(1e9 / FRAME_HZ)
        next_frame_ns = round(start_move_s * 1e9)
        start = time.perf_counter()
        for _ in range(steps):
            sim.submit_command(sweep_command(sim.sim_time_ns, 0, cfg, surface))
            sim.step(1)
            now_ns = sim.sim_time_ns
            if sim.step_count % every == 0 and now_ns >= start_move_s * 1e9:
                w = sim.probe_wrench().force_n
                rows.append((now_ns / 1e9, float(sim.anatomy_from_probe().position_m[1]), float(w[1]), float(w[2])))
            if frames and now_ns >= next_frame_ns:
                next_frame_ns += frame_every_ns
                shots.append((sim.anatomy_from_probe().matrix, sim.contact().normal_force_n))
        wall = time.perf_counter() - start
        state = sim.tissue_state
        slips = state.skin.slip_events if state is not None and state.skin is not None else 0
    r = np.array(rows)
    return Sweep(seed, patient.params.bmi, force_n, r[:, 0], r[:, 1], r[:, 2], r[:, 3], shots, slips, wall, steps)


# --------------------------------------------------------------------------- (b) band-pass peaks


def band_passed(fy_n: FloatArray, fs_hz: float = FORCE_HZ) -> FloatArray:
    from scipy.signal import butter, sosfiltfilt

    sos = butter(2, BAND_HZ, btype="bandpass", fs=fs_hz, output="sos")
    return np.asarray(sosfiltfilt(sos, fy_n - fy_n.mean()), dtype=np.float64)


def force_peaks_m(sweep: Sweep) -> FloatArray:
    """Probe positions of the detected peaks (seed's detector on the band-passed Fy)."""
    from scipy.signal import find_peaks

    signal = band_passed(sweep.fy_n)
    span = float(np.ptp(signal))
    norm = (signal - signal.min()) / span if span > 0 else signal * 0.0
    distance = max(1, round(PEAK_MIN_DISTANCE_M / SPEED_MPS * FORCE_HZ))
    peaks, _ = find_peaks(norm, height=0.5, distance=distance)
    return np.asarray(sweep.y_m[peaks], dtype=np.float64)


def level_heights(patient: Patient, sweep: Sweep) -> tuple[float, ...]:
    """Per level L5..L1: the highest band-passed, detector-normalised Fy within
    ``PEAK_TOLERANCE_M`` of its spinous tip (1 = the sweep's largest swing, 0.5 the detector's
    threshold); what the lead compares before and after a change of the force profile."""
    signal = band_passed(sweep.fy_n)
    span = float(np.ptp(signal))
    norm = (signal - signal.min()) / span if span > 0 else signal * 0.0
    tips = patient.ground_truth()["spinous_y_m"]
    out = []
    for name in LEVELS:
        near = np.abs(sweep.y_m - tips[name]) <= PEAK_TOLERANCE_M
        out.append(float(norm[near].max()) if near.any() else 0.0)
    return tuple(out)


def _right_by_iou(candidates: list[float], bounds: list[float], top: float) -> int:
    """Levels L5..L1 whose segment overlaps the predicted one by IoU > 0.5 (the k-th candidate
    peak being the k-th level, segments between the midpoints of consecutive peaks)."""
    right = 0
    for k in range(len(LEVELS)):
        if k >= len(candidates):
            break
        lo = 0.5 * (candidates[k - 1] + candidates[k]) if k > 0 else candidates[k] - 0.5 * (bounds[1] - bounds[0])
        hi = 0.5 * (candidates[k] + candidates[k + 1]) if k + 1 < len(candidates) else top
        t_lo, t_hi = bounds[k], bounds[k + 1]
        inter = max(0.0, min(hi, t_hi) - max(lo, t_lo))
        union = max(hi, t_hi) - min(lo, t_lo)
        right += union > 0 and inter / union > 0.5
    return right


def level_scores(patient: Patient, peaks_m: FloatArray) -> tuple[int, int, int, int]:
    """(found within tolerance, right by the seed's IoU > 0.5 rule told where the sacrum ends,
    right by the seed's rule as a run has it, false peaks)."""
    truth = patient.ground_truth()
    tips = [truth["spinous_y_m"][name] for name in LEVELS]
    unused = list(peaks_m)
    found = 0
    for tip in tips:
        if not unused:
            break
        nearest = min(unused, key=lambda p: abs(p - tip))
        if abs(nearest - tip) <= PEAK_TOLERANCE_M:
            found += 1
            unused.remove(nearest)
    gaps = {g["name"]: g["y_m"] for g in truth["gaps"]}
    bounds = [gaps["L5-S1"], gaps["L4-L5"], gaps["L3-L4"], gaps["L2-L3"], gaps["L1-L2"]]
    top = tips[-1] + 0.5 * (tips[-1] - tips[-2])  # above L1: half a spacing
    bounds.append(top)
    # told: the first detected peak above the sacrum (past the L5-S1 gap's caudal half) is L5
    told = sorted(p for p in peaks_m if p > 0.5 * (truth["spinous_y_m"]["S1"] + gaps["L5-S1"]))
    # as run: the sweep starts on S1 (within 15 mm) and every peak advances one level (seed ch. 6.3.2)
    return found, _right_by_iou(told, bounds, top), _right_by_iou(sorted(peaks_m), bounds, top), len(unused)


# --------------------------------------------------------------------------- (a) shadow box


def shadow_fraction(frame: Any, patient: Patient, pose: FloatArray, probe: Any) -> float:
    """Black fraction in the box under the spinous tip of the level nearest the probe."""
    y = float(pose[1, 3])
    nearest = min(patient.vertebrae, key=lambda v: abs(v.spinous_y_m - y))
    dz, dx = frame.pixel_spacing_m  # (depth per row, lateral per column)
    n_rows, n_cols = frame.bmode.shape
    # the column over the spinous process: probe x runs along -patient x (transverse)
    x_probe = float(np.dot(pose[:3, 0], np.array([nearest.spinous_x_m, y, 0.0]) - pose[:3, 3]))
    col = round((x_probe + 0.5 * probe.aperture_m) / dx - 0.5)
    centre = min(max(col, 0), n_cols - 1)
    indent = float(np.asarray(frame.indentation_m)[centre]) if np.size(frame.indentation_m) == n_cols else 0.0
    top = nearest.spinous_depth_m - indent + BOX_GAP_M
    r0, r1 = round(top / dz), round((top + BOX_DEPTH_M) / dz)
    half = max(1, round(0.5 * BOX_WIDTH_M / dx))
    box = frame.bmode[max(r0, 0):min(r1, n_rows), max(centre - half, 0):min(centre + half + 1, n_cols)]
    return float(np.mean(box <= BLACK_LEVEL)) if box.size else 0.0


def blind_fractions(frame: Any) -> FloatArray:
    """Black fraction in the same box at the image's centre column, for each top depth of
    ``BLIND_DEPTHS_M``: the rule without being told where the tip is (a user's trivial method)."""
    dz, dx = frame.pixel_spacing_m
    n_rows, n_cols = frame.bmode.shape
    centre, half = n_cols // 2, max(1, round(0.5 * BOX_WIDTH_M / dx))
    strip = frame.bmode[:, max(centre - half, 0):min(centre + half + 1, n_cols)] <= BLACK_LEVEL
    out = []
    for top in BLIND_DEPTHS_M:
        r0, r1 = round(top / dz), round((top + BOX_DEPTH_M) / dz)
        box = strip[max(r0, 0):min(r1, n_rows)]
        out.append(float(np.mean(box)) if box.size else 0.0)
    return np.array(out)


def frames_of(patient: Patient,
              poses: list[tuple[FloatArray, float]]) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """The frames as the flow's emulator renders them (``UsEmulator`` defaults): this subject's
    session settings (gain, TGC, dynamic range, gel) and receiver noise, both seeded from it."""
    from simrig.ultrasound import ProbeGeometry, draw_session_settings, render_frame

    session_rng = np.random.default_rng(np.random.SeedSequence([patient.seed % 2**63, 0, 0x5E55]))
    probe = draw_session_settings(ProbeGeometry.linear(), session_rng)  # as UsEmulator.setup draws it
    noise_rng = np.random.default_rng(np.random.SeedSequence([patient.seed % 2**63, 0x4015E]))
    fractions, blind, labels = [], [], []
    for pose, force_n in poses:
        frame = render_frame(patient, pose, probe, force_n=max(force_n, 0.0), noise_rng=noise_rng)
        fractions.append(shadow_fraction(frame, patient, pose, probe))
        blind.append(blind_fractions(frame))
        labels.append(patient.vertebra_at(float(pose[0, 3]), float(pose[1, 3]))[0])
    return np.array(fractions), np.array(blind).reshape(-1, len(BLIND_DEPTHS_M)), np.array(labels, dtype=bool)


def best_threshold(fractions: FloatArray, labels: NDArray[np.bool_]) -> tuple[float, float]:
    candidates = np.unique(np.concatenate([[0.0, 1.0], fractions]))
    mids = 0.5 * (candidates[1:] + candidates[:-1])
    accs = [float(np.mean((fractions > t) == labels)) for t in mids]
    k = int(np.argmax(accs))
    return float(mids[k]), accs[k]


# --------------------------------------------------------------------------- figure


FIGURE_CASES = ((9100, 19.0), (9101, 27.0), (9102, 35.0))


def figure_sweep(task: tuple[int, float, str]) -> Sweep:
    seed, bmi, kind = task
    return run_sweep(seed, Patient.from_seed(seed, bmi=bmi), kind, frames=False)


def write_figure(path: Path, kind: str, jobs: int = 2) -> None:
    """Fy along the spine for three subjects of different BMI (raw grey, band-passed colour),
    spinous tips marked, one panel each; cv2 only."""
    import cv2

    tasks = [(seed, bmi, kind) for seed, bmi in FIGURE_CASES]
    if jobs > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(jobs) as pool:
            sweeps = pool.map(figure_sweep, tasks, chunksize=1)
    else:
        sweeps = [figure_sweep(t) for t in tasks]
    width, panel_h, margin = 1200, 260, 60
    img = np.full((panel_h * len(tasks) + 40, width, 3), 255, np.uint8)
    for row, ((seed, bmi), sweep) in enumerate(zip(FIGURE_CASES, sweeps, strict=True)):
        patient = Patient.from_seed(seed, bmi=bmi)
        y_mm = sweep.y_m * 1e3
        y_max = sweep_length_m(patient) * 1e3
        raw = sweep.fy_n - np.median(sweep.fy_n)
        bp = band_passed(sweep.fy_n)
        scale = max(float(np.percentile(np.abs(raw), 99)), 0.5)
        top = 20 + row * panel_h
        mid = top + panel_h // 2

        def px(y: float, v: float, mid: int = mid, scale: float = scale, y_max: float = y_max) -> tuple[int, int]:
            x = margin + int((y / y_max) * (width - 2 * margin))
            return x, int(mid - v / scale * (panel_h / 2 - 25))

        cv2.line(img, (margin, mid), (width - margin, mid), (200, 200, 200), 1)
        for tick_mm in range(0, int(y_max) + 1, 50):
            x, _ = px(float(tick_mm), 0.0)
            cv2.line(img, (x, mid - 4), (x, mid + 4), (120, 120, 120), 1)
            cv2.putText(img, f"{tick_mm}", (x + 2, mid + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (120, 120, 120), 1)
        for v in patient.vertebrae:
            x, _ = px(v.spinous_y_m * 1e3, 0.0)
            if margin <= x <= width - margin:
                cv2.line(img, (x, top + 15), (x, top + panel_h - 15), (180, 220, 180), 1)
                cv2.putText(img, v.level, (x - 10, top + panel_h - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (40, 120, 40), 1)
        for series, colour, thick in ((raw, (160, 160, 160), 1), (bp, (200, 80, 20), 2)):
            pts = np.array([px(a, b) for a, b in zip(y_mm, series, strict=True)], np.int32)
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, thick, cv2.LINE_AA)
        for peak in force_peaks_m(sweep):
            x, y = px(peak * 1e3, float(np.interp(peak, sweep.y_m, bp)))
            cv2.circle(img, (x, y), 5, (0, 0, 220), 2)
        label = (f"seed {seed}, BMI {bmi:.0f}, {sweep.force_n:.0f} N, {kind}: Fy (probe on patient) raw - median "
                 f"(grey), 0.2-1.2 Hz band-pass (blue), peaks (red); +-{scale:.2f} N full scale")
        cv2.putText(img, label, (margin, top + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "position along the spine from the sacrum (mm) ->", (margin, img.shape[0] - 8),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)
    print(f"wrote {path}")


# --------------------------------------------------------------------------- main


@dataclass(frozen=True, eq=False)
class Result:
    kind: str
    seed: int
    bmi: float
    force_n: float
    found: int
    right: int
    right_run: int
    false: int
    slips: int
    us_per_step: float
    fractions: FloatArray  # baseline (a), per frame (empty without frames)
    blind: FloatArray  # baseline (a'), per frame and top depth
    labels: NDArray[np.bool_]
    heights: tuple[float, ...] = ()  # level_heights, L5..L1
    start_n: float = 0.0  # band-passed swing in the first 0.5 s of the move (breakaway), N peak to peak
    largest_n: float = 0.0  # band-passed swing of the whole move, N peak to peak


def evaluate(task: tuple[str, int, bool]) -> Result:
    """One subject's sweep on one rig: both baselines' raw figures (run in a worker process)."""
    kind, seed, frames = task
    patient = Patient.from_seed(seed)
    sweep = run_sweep(seed, patient, kind, frames)
    found, right, right_run, false = level_scores(patient, force_peaks_m(sweep))
    empty = (np.zeros(0), np.zeros((0, len(BLIND_DEPTHS_M))), np.zeros(0, dtype=bool))
    fr, blind, lab = frames_of(patient, sweep.frames) if frames else empty
    bp = band_passed(sweep.fy_n)
    first = sweep.t_s <= sweep.t_s[0] + 0.5
    return Result(kind, seed, sweep.bmi, sweep.force_n, found, right, right_run, false, sweep.slips,
                  sweep.wall_s / sweep.steps * 1e6, fr, blind, lab, level_heights(patient, sweep),
                  float(np.ptp(bp[first])), float(np.ptp(bp)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 held-out subjects (default 10)")
    parser.add_argument("--subjects", type=int, default=None, help="how many held-out subjects")
    parser.add_argument("--rig", default="realistic", help="realistic (default), ideal, realistic_iiwa, ...")
    parser.add_argument("--ablation", action="store_true", help="band-pass baseline per mechanism (no frames)")
    parser.add_argument("--no-frames", action="store_true", help="skip baseline (a)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (one sweep each)")
    parser.add_argument("--figure", type=Path, default=None, help="also write Fy along the spine (PNG)")
    args = parser.parse_args()
    count = args.subjects if args.subjects is not None else (2 if args.quick else 10)
    seeds = HELD_OUT_SEEDS[:count]
    print(f"CPU: {cpu_model()}; python {platform.python_version()}; {args.jobs} worker processes")
    print(f"held-out subjects: seeds {seeds[0] if seeds else '-'}..{seeds[-1] if seeds else '-'} ({len(seeds)}); "
          f"training (threshold of the rule): {TRAINING_SEEDS}")

    kinds = [args.rig]
    if args.ablation:
        kinds = ["ideal", "sensor_iiwa_only", "viscoelastic_only", "stiffness_only", "friction_only", "realistic",
                 "realistic_iiwa", "realistic_breathing", "realistic_dry_gel", "realistic_no_aging"]
    do_frames = not args.no_frames and not args.ablation and bool(seeds)
    tasks = [(args.rig, s, True) for s in TRAINING_SEEDS] if do_frames else []
    tasks += [(kind, s, do_frames and kind == args.rig) for kind in kinds for s in seeds]
    start = time.perf_counter()
    if args.jobs > 1 and len(tasks) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            results = pool.map(evaluate, tasks, chunksize=1)
    else:
        results = [evaluate(t) for t in tasks]
    print(f"{len(tasks)} sweeps in {time.perf_counter() - start:.0f} s")
    training = results[: len(TRAINING_SEEDS)] if do_frames else []
    held_out = results[len(training):]
    threshold, blind_depth, blind_threshold = None, 0, 0.0
    if training:
        fractions = np.concatenate([r.fractions for r in training])
        labels = np.concatenate([r.labels for r in training])
        threshold, train_acc = best_threshold(fractions, labels)
        print(f"(a) threshold {threshold:.3f} (black <= {BLACK_LEVEL}/255) from {labels.size} frames of the "
              f"training subjects' sweeps, training accuracy {train_acc:.3f}")
        blind = np.concatenate([r.blind for r in training])
        fits = [best_threshold(blind[:, j], labels) for j in range(len(BLIND_DEPTHS_M))]
        blind_depth = int(np.argmax([acc for _, acc in fits]))
        blind_threshold = fits[blind_depth][0]
        print(f"(a') blind box: top depth {BLIND_DEPTHS_M[blind_depth] * 1e3:.0f} mm, threshold {blind_threshold:.3f}, "
              f"training accuracy {fits[blind_depth][1]:.3f}")

    print(f"\n{'rig':22s} {'seed':>5s} {'BMI':>5s} {'N':>4s} {'found':>6s} {'right':>6s} {'as run':>6s} {'false':>6s} "
          f"{'slips':>6s} {'frames':>7s} {'acc':>6s} {'us/step':>8s}  L5 L4 L3 L2 L1 height, start/whole swing N")
    frame_hits, frame_total, subject_accs, blind_hits = 0, 0, [], 0
    for r in held_out:
        acc_text, n_text = "", ""
        if r.labels.size and threshold is not None:
            hits = int(np.sum((r.fractions > threshold) == r.labels))
            frame_hits += hits
            frame_total += r.labels.size
            subject_accs.append(hits / r.labels.size)
            blind_hits += int(np.sum((r.blind[:, blind_depth] > blind_threshold) == r.labels))
            acc_text, n_text = f"{hits / r.labels.size:6.3f}", f"{r.labels.size:7d}"
        print(f"{r.kind:22s} {r.seed:5d} {r.bmi:5.1f} {r.force_n:4.0f} {r.found:4d}/5 {r.right:4d}/5 "
              f"{r.right_run:4d}/5 {r.false:6d} "
              f"{r.slips:6d} {n_text:>7s} {acc_text:>6s} {r.us_per_step:8.0f}  "
              + " ".join(f"{h:.2f}" for h in r.heights) + f"  {r.start_n:.2f}/{r.largest_n:.2f}")
    print("\nsummary (fraction of the 5 levels L5..L1 over all held-out subjects; goal: at most 0.8 found)")
    for kind in kinds:
        arr = np.array([(r.found, r.right, r.false, r.right_run) for r in held_out if r.kind == kind], dtype=float)
        if arr.size:
            print(f"  (b) {kind:22s} found {arr[:, 0].sum() / (5 * len(arr)):.2f}, right (IoU > 0.5) told where "
                  f"the sacrum ends {arr[:, 1].sum() / (5 * len(arr)):.2f}, as run from the start "
                  f"{arr[:, 3].sum() / (5 * len(arr)):.2f}, false peaks per sweep {arr[:, 2].mean():.1f}")
            hts = np.array([r.heights for r in held_out if r.kind == kind])
            print(f"      band-passed height at the tip (1 = largest swing; detector threshold 0.5): "
                  f"L5 mean {hts[:, 0].mean():.2f} (min {hts[:, 0].min():.2f}), L4-L1 mean {hts[:, 1:].mean():.2f} "
                  f"(min {hts[:, 1:].min():.2f}); below 0.5: L5 {int(np.sum(hts[:, 0] < 0.5))}/{len(hts)}, "
                  f"L4-L1 {int(np.sum(hts[:, 1:] < 0.5))}/{4 * len(hts)}")
    if frame_total:
        print(f"  (a) shadow-box rule on {frame_total} sweep frames: accuracy {frame_hits / frame_total:.3f} "
              f"(per subject {min(subject_accs):.3f}..{max(subject_accs):.3f}; goal: at most 0.85)")
        print(f"  (a') the same box at the image centre and one depth for all (no ground truth): accuracy "
              f"{blind_hits / frame_total:.3f}")
    if args.figure is not None:
        write_figure(args.figure, args.rig, args.jobs)


if __name__ == "__main__":
    main()
