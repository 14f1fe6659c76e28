"""The experiment of seed ch. 8.3 (Tables 8.2-8.3, Fig. 8.2) on the rig's phantoms.

Per phantom and medium: the perpendicular sweep (the trivial baseline: a straight sweep, fixed
orientation, no planning), random poses (mean over seeds) and the volume coverage plan, each
alone and followed by the shadow reduction pass planned from its confidence maps.

Frames are rendered by the rig's emulator (``simrig.ultrasound.render_frame``) at kinematic probe
poses: the face centre on the phantom's surface, no robot and no physics (the flow
``flows/shadow_aware_scan.yaml`` runs the full loop).  Every frame gets its confidence map.

Metrics (the seed names them; it does not define them all, so these are ours):
- coverage: fraction of the volume-of-interest voxels covered, i.e. whose mean confidence in some
  frame reaches 0.4 (the seed measures coverage by eq. 8.1 on the acquired images);
- confidence: mean over voxels of the best per-frame mean confidence (0 where unseen);
- intensity: mean B-mode intensity (0-255) of the mean-compounded volume (1 mm voxels, holes
  filled) over the voxels below the shadowing structures that have data;
- combined: the same with confidence-weighted compounding (the seed: weighted compounding may
  alleviate the dark new occlusions the shadow pass brings into a mean);
- poses and scan time (``optimise.scan_time_s``: 20 mm/s, 20 deg/s, 0.2 s per pose).
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from operators.compounding.core import Compounder, VolumeGrid, fill_holes
from operators.planning.geometry import (
    F64,
    Orientation,
    ProbeModel,
    Voi,
    coverage_matrix,
    default_candidates,
    tilt_grid,
    world_from_probe,
)
from operators.planning.occlusion import VoxelConfidence
from operators.planning.optimise import (
    Plan,
    perpendicular_plan,
    random_plan,
    scan_time_s,
    shadow_reduction_plan,
    volume_coverage_plan,
)

Volume = tuple[NDArray[np.float32], NDArray[np.bool_]]


@dataclass(frozen=True)
class Profile:
    """How much of the experiment to run and at what resolution."""

    name: str
    phantoms: tuple[str, ...]
    media: tuple[str, ...]
    random_seeds: int
    n_lines: int
    n_samples: int
    tilt_step_deg: float = 5.0
    y_step_m: float = 0.004
    perpendicular_poses: int = 80
    random_poses: int = 80
    max_iter: int = 300


QUICK = Profile("quick", ("square",), ("soft_tissue",), random_seeds=2, n_lines=48, n_samples=192,
                tilt_step_deg=10.0, y_step_m=0.004, perpendicular_poses=40, random_poses=40, max_iter=150)
FULL = Profile("full", ("square", "two_plates", "parallel_beams", "non_parallel_beams"), ("soft_tissue", "water"),
               random_seeds=10, n_lines=64, n_samples=256)
METHODS = ("perpendicular", "random", "vc")


class KinematicScanner:
    """Frames (B-mode and confidence) of a phantom at kinematic poses, cached per pose.

    Reverberation is off by default: the emulator's mirror echoes of a phantom's top face cross its
    shadow as bright lines, which wall the shadow into compartments that a random walk fills with
    the confidence of their sides, so the maps stop marking the shadow (under the square, soft
    tissue, 0-60 mm: 0.83 under vs 0.81 beside with reverberation, 0.02 vs 0.19 without)."""

    def __init__(self, phantom_name: str, medium: str, *, n_lines: int, n_samples: int,
                 orientation: Orientation = "transverse", force_n: float = 5.0, speckle_seed: int = 0,
                 reverberation_orders: int = 0) -> None:
        from operators.confidence import ConfidenceMap, ConfidenceParams
        from simrig.ultrasound import ProbeGeometry, ch8_phantom

        self.phantom = ch8_phantom(phantom_name, medium, speckle_seed=speckle_seed)
        self.probe = ProbeGeometry.ch8_linear(n_lines=n_lines, n_samples=n_samples,
                                              reverberation_orders=reverberation_orders)
        self.model = ProbeModel(self.probe.aperture_m, self.probe.depth_m, self.probe.focal_depth_m)
        self.orientation: Orientation = orientation
        self.force_n = force_n
        self._confidence = ConfidenceMap(ConfidenceParams())
        self._cache: dict[tuple[float, float, float], tuple[NDArray[np.uint8], NDArray[np.float32], F64]] = {}
        self.rendered = 0

    @property
    def spacing_m(self) -> tuple[float, float]:
        return self.probe.sample_spacing_m, self.probe.line_pitch_m

    def frame(self, x_m: float, y_m: float, tilt_deg: float) -> tuple[NDArray[np.uint8], NDArray[np.float32], F64]:
        from operators.confidence import ConfidenceInputError
        from simrig.ultrasound import render_frame

        key = (round(x_m, 6), round(y_m, 6), round(tilt_deg, 4))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        pose = world_from_probe(x_m, y_m, tilt_deg, self.orientation)
        bmode = render_frame(self.phantom, pose, self.probe, force_n=self.force_n).bmode
        try:
            conf = self._confidence(bmode)
        except ConfidenceInputError:  # a black frame (no contact): nothing is seen
            conf = np.zeros(bmode.shape, np.float32)
        self.rendered += 1
        self._cache[key] = (bmode, conf, pose)
        return bmode, conf, pose


@dataclass
class Scan:
    """Frames of one or more passes: their voxel confidence and the compounded volumes."""

    voxels: VoxelConfidence
    mean: Compounder
    weighted: Compounder
    poses: list[tuple[float, float, float]] = field(default_factory=list)


def fine_grid(voi: Voi, spacing_mm: float = 1.0) -> VolumeGrid:
    lo = np.asarray(voi.lo_m) * 1e3
    shape = np.floor((np.asarray(voi.hi_m) - np.asarray(voi.lo_m)) * 1e3 / spacing_mm).astype(int)
    return VolumeGrid(tuple(float(v) for v in lo + spacing_mm / 2), (spacing_mm,) * 3,  # type: ignore[arg-type]
                      tuple(int(v) for v in shape))  # type: ignore[arg-type]


def new_scan(voi: Voi, grid: VolumeGrid) -> Scan:
    return Scan(VoxelConfidence(voi), Compounder(grid, "mean"), Compounder(grid, "confidence"))


def acquire(scan: Scan, scanner: KinematicScanner, plan: Plan) -> None:
    """Add the plan's frames to ``scan``."""
    from operators.compounding import probe_from_image_linear

    axial_m, lateral_m = scanner.spacing_m
    for x, y, t in plan.poses.as_array():
        bmode, conf, pose = scanner.frame(float(x), float(y), float(t))
        scan.voxels.add(conf, pose, axial_m, lateral_m, (float(x), float(y), float(t)))
        mm = pose.copy()
        mm[:3, 3] *= 1e3
        wfi = mm @ probe_from_image_linear(bmode.shape[0], bmode.shape[1], axial_m * 1e3, lateral_m * 1e3)
        scan.mean.add(bmode, wfi)
        scan.weighted.add(bmode, wfi, conf)
        scan.poses.append((float(x), float(y), float(t)))


def below_structures(scanner: KinematicScanner, grid: VolumeGrid) -> NDArray[np.bool_]:
    """Fine-grid voxels under the phantom material (somewhere above them in their column), not in it."""
    from simrig.us.phantoms import CH8_PHANTOM

    axes = [(grid.origin_mm[a] + np.arange(grid.shape[a]) * grid.spacing_mm[a]) / 1e3 for a in range(3)]
    gx, gy, gz = np.meshgrid(*axes, indexing="ij")
    solid = scanner.phantom.tissue_labels_xyz(gx, gy, gz) == CH8_PHANTOM
    above = np.flip(np.maximum.accumulate(np.flip(solid, axis=2), axis=2), axis=2)  # solid at or above
    return np.asarray(above & ~solid)


def _region_mean(volume: NDArray[np.float32], filled: NDArray[np.bool_], region: NDArray[np.bool_]) -> float:
    vol, have = fill_holes(volume.astype(np.float32), filled)
    sel = region & have
    return float(vol[sel].mean()) if sel.any() else 0.0


@dataclass(frozen=True)
class Row:
    phantom: str
    medium: str
    method: str
    coverage: float
    confidence: float
    intensity: float
    combined: float
    poses: float
    scan_time_s: float


def measure(scan: Scan, region: NDArray[np.bool_], phantom: str, medium: str, method: str) -> Row:
    best = scan.voxels.best()
    mean_v, mean_f = scan.mean.volume()
    w_v, w_f = scan.weighted.volume()
    from operators.planning.geometry import Poses

    a = np.asarray(scan.poses, float).reshape(-1, 3)
    return Row(phantom, medium, method, float(scan.voxels.covered().mean()), float(best.mean()),
               _region_mean(mean_v, mean_f, region), _region_mean(w_v, w_f, region), float(len(a)),
               scan_time_s(Poses(a[:, 0], a[:, 1], a[:, 2])))


def _average(rows: list[Row]) -> Row:
    first = rows[0]
    vals = {k: float(np.mean([getattr(r, k) for r in rows]))
            for k in ("coverage", "confidence", "intensity", "combined", "poses", "scan_time_s")}
    return replace(first, **vals)  # type: ignore[arg-type]


@dataclass
class Outcome:
    rows: list[Row]
    volumes: dict[tuple[str, str, str], Volume]
    frames_rendered: int
    seconds: float


def run_phantom(phantom: str, medium: str, profile: Profile, *, seed: int = 0,
                log: Callable[[str], None] = print) -> Outcome:
    """All methods, with and without the shadow pass, on one phantom in one medium."""
    t0 = time.perf_counter()
    voi = Voi()
    scanner = KinematicScanner(phantom, medium, n_lines=profile.n_lines, n_samples=profile.n_samples)
    model = scanner.model
    candidates = default_candidates(voi, model, y_step_m=profile.y_step_m,
                                    tilt_deg=tilt_grid(profile.tilt_step_deg))
    cov = coverage_matrix(candidates, voi, model)
    grid = fine_grid(voi)
    region = below_structures(scanner, grid)
    vc_plan = volume_coverage_plan(candidates, cov, max_iter=profile.max_iter)
    firsts: list[tuple[str, int, Plan]] = [("perpendicular", 0, perpendicular_plan(voi, profile.perpendicular_poses))]
    for k in range(profile.random_seeds):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC8, k]))
        firsts.append(("random", k, random_plan(candidates, profile.random_poses, rng)))
    firsts.append(("vc", 0, vc_plan))
    rows: dict[str, list[Row]] = {}
    volumes: dict[tuple[str, str, str], Volume] = {}
    for method, k, plan in firsts:
        scan = new_scan(voi, grid)
        acquire(scan, scanner, plan)
        rows.setdefault(method, []).append(measure(scan, region, phantom, medium, method))
        if k == 0:
            volumes[(phantom, medium, method)] = scan.weighted.volume()
        vox = scan.voxels
        asr = shadow_reduction_plan(candidates, cov, ~vox.covered(), vox.covered(), vox.occluding_poses(),
                                    max_iter=profile.max_iter)
        acquire(scan, scanner, asr)
        rows.setdefault(method + " + ASR", []).append(measure(scan, region, phantom, medium, method + " + ASR"))
        if k == 0:
            volumes[(phantom, medium, method + " + ASR")] = scan.weighted.volume()
    order = [m for base in METHODS for m in (base, base + " + ASR")]
    out = [_average(rows[m]) for m in order]
    seconds = time.perf_counter() - t0
    log(f"{phantom} / {medium}: {scanner.rendered} frames rendered, {seconds:.1f} s")
    return Outcome(out, volumes, scanner.rendered, seconds)


COLUMNS = ("phantom", "medium", "method", "coverage", "confidence", "intensity", "combined", "poses", "scan_time_s")


def markdown(rows: list[Row]) -> str:
    head = "| phantom | medium | method | avg. coverage | avg. confidence | avg. intensity | combined intensity " \
           "| poses | scan time (s) |\n|---|---|---|---:|---:|---:|---:|---:|---:|\n"
    body = "".join(f"| {r.phantom} | {r.medium} | {r.method} | {r.coverage:.3f} | {r.confidence:.3f} | "
                   f"{r.intensity:.2f} | {r.combined:.2f} | {r.poses:.1f} | {r.scan_time_s:.1f} |\n" for r in rows)
    return head + body


def write_csv(path: Path, rows: list[Row]) -> None:
    with path.open("w", newline="", encoding="utf-8") as handle:
        w = csv.writer(handle)
        w.writerow(COLUMNS)
        for r in rows:
            w.writerow([r.phantom, r.medium, r.method, f"{r.coverage:.4f}", f"{r.confidence:.4f}",
                        f"{r.intensity:.3f}", f"{r.combined:.3f}", f"{r.poses:.1f}", f"{r.scan_time_s:.2f}"])


def slices_png(path: Path, volumes: dict[tuple[str, str, str], Volume]) -> None:
    """Fig. 8.2 style: per phantom/medium a row, per method a transverse (x-z) slice through the
    middle of the box, of the confidence-weighted compounded volume (holes filled), depth down."""
    import cv2

    keys = sorted({(p, m) for p, m, _ in volumes})
    methods = [m for base in METHODS for m in (base, base + " + ASR")]
    tiles: list[NDArray[np.uint8]] = []
    for p, med in keys:
        row = []
        for method in methods:
            vol, have = volumes.get((p, med, method), (None, None))
            if vol is None or have is None:
                continue
            v, _ = fill_holes(np.asarray(vol, np.float32), have)
            sl = v[:, v.shape[1] // 2, ::-1].T  # rows: depth from the surface down; cols: x
            img = cv2.resize(np.clip(sl, 0, 255).astype(np.uint8), (sl.shape[1] * 4, sl.shape[0] * 4),
                             interpolation=cv2.INTER_NEAREST)
            img = cv2.copyMakeBorder(img, 18, 2, 2, 2, cv2.BORDER_CONSTANT, value=255)
            cv2.putText(img, method, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.38, 0, 1, cv2.LINE_AA)
            row.append(img)
        strip = np.hstack(row)
        label = np.full((16, strip.shape[1]), 255, np.uint8)
        cv2.putText(label, f"{p} / {med}", (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.42, 0, 1, cv2.LINE_AA)
        tiles.append(np.vstack([label, strip]))
    width = max(t.shape[1] for t in tiles)
    padded = [np.asarray(cv2.copyMakeBorder(t, 0, 0, 0, width - t.shape[1], cv2.BORDER_CONSTANT, value=255))
              for t in tiles]
    cv2.imwrite(str(path), np.vstack(padded))


def run(profile: Profile, out_dir: Path, *, seed: int = 0, log: Callable[[str], None] = print) -> tuple[list[Row], str]:
    """Every phantom and medium of the profile; writes shadow.md, shadow.csv and shadow.png."""
    out_dir.mkdir(parents=True, exist_ok=True)
    rows: list[Row] = []
    volumes: dict[tuple[str, str, str], Volume] = {}
    t0 = time.perf_counter()
    frames = 0
    for phantom in profile.phantoms:
        for medium in profile.media:
            got = run_phantom(phantom, medium, profile, seed=seed, log=log)
            rows.extend(got.rows)
            volumes.update(got.volumes)
            frames += got.frames_rendered
    seconds = time.perf_counter() - t0
    table = markdown(rows)
    note = (f"Profile {profile.name}: {len(profile.phantoms)} phantom(s) x {len(profile.media)} medium(s), random "
            f"= mean of {profile.random_seeds} seeds of {profile.random_poses} poses, perpendicular "
            f"{profile.perpendicular_poses} poses, frames {profile.n_lines} lines x {profile.n_samples} samples, "
            f"tilts every {profile.tilt_step_deg:g} deg; {frames} frames rendered in {seconds:.0f} s.\n")
    (out_dir / "shadow.md").write_text("# Shadow-aware scan planning (seed Tables 8.2-8.3 protocol)\n\n"
                                       + note + "\n" + table, encoding="utf-8")
    write_csv(out_dir / "shadow.csv", rows)
    slices_png(out_dir / "shadow.png", volumes)
    return rows, note + "\n" + table
