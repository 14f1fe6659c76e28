"""Facet plane identification on held-out subjects (seed ch. 6.3.3): per joint, how far the chosen
plane is from the joint, beside a no-image baseline.

Per test sweep (one joint, one side) the classifier gives each frame a facet probability,
:func:`operators.facets.plane.identify_plane` picks the plane, and the error is the distance
along the array between the plane's central beam and the joint's centre: how far the probe would
have to move along the spine to have the joint under its centre (the seed's distance between the
detected and the labelled plane).  A joint counts as found within 5 mm (the seed: 37 of 40 at
2.08 +- 2.63 mm, 8.43 mm for the other 3).  A sweep with no facet run is a miss, with its reason.

Beside it, on the same sweeps:

- ``classifier, no gate``: the plane rule without the gate at 17.5 mm from the expected joint
  (the most confident run anywhere in the sweep, which may be a neighbouring joint's);
- ``prior (no image)``: the sweep's centre, where the robot expects the joint from the level count
  and the population's mean tip-to-joint offset (:func:`operators.facets.dataset.reference_table`);
- ``label ceiling``: the same plane rule on the ground-truth labels (what a perfect classifier
  would give; not a method, the rule's own error).
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from operators.facets.dataset import FacetSweep, along_offset_m, load_manifest, load_subject, split_entries
from operators.facets.plane import NoFacetPlane, identify_plane

WITHIN_M = 0.005
METHODS = ("classifier", "classifier, no gate", "prior (no image)", "label ceiling")


def bmi_group(bmi: float) -> str:
    """WHO groups: normal (< 25), overweight (25-30), obese (>= 30)."""
    if not math.isfinite(bmi) or bmi <= 0:
        raise ValueError(f"BMI {bmi} is not a BMI")
    return "<25" if bmi < 25 else ("25-30" if bmi < 30 else ">=30")


@dataclass(frozen=True)
class JointResult:
    subject: int
    bmi: float
    joint: str
    side: str
    method: str
    error_mm: float  # nan: no plane
    signed_mm: float  # + : joint cranial of the chosen plane's central beam
    out_of_plane_mm: float
    reason: str  # why there is no plane ("" when there is)

    @property
    def within(self) -> bool:
        return math.isfinite(self.error_mm) and self.error_mm <= WITHIN_M * 1000


def expected_position_m(sweep: FacetSweep) -> np.ndarray:
    """Where the robot expected the joint: the probe position at the sweep's centre."""
    k = int(np.argmin(np.abs(sweep.frame_pose[:, 1, 3] - float(sweep.info["centre_y_m"]))))
    return np.asarray(sweep.frame_pose[k, :3, 3], dtype=np.float64)


def score_sweep(sweep: FacetSweep, probability: np.ndarray, subject: int, bmi: float, method: str, *,
                gate: bool = True, **plane_args: Any) -> JointResult:
    """One joint's result from a sweep and per-frame facet probabilities; ``gate``: only runs near
    where the robot expected the joint (:func:`operators.facets.plane.identify_plane`)."""
    joint_m = np.asarray(sweep.info["joint_m"], dtype=np.float64)
    if gate:
        plane_args = {"expected_position_m": expected_position_m(sweep), **plane_args}
    try:
        plane = identify_plane(probability, sweep.frame_pose, **plane_args)
    except NoFacetPlane as exc:
        return JointResult(subject, bmi, sweep.info["joint"], sweep.info["side"], method, math.nan, math.nan,
                           math.nan, str(exc))
    return _result(plane.pose, joint_m, sweep, subject, bmi, method)


def _result(pose: np.ndarray, joint_m: np.ndarray, sweep: FacetSweep, subject: int, bmi: float,
            method: str) -> JointResult:
    signed = float(along_offset_m(pose[None], joint_m)[0])
    across = float(np.dot(joint_m - pose[:3, 3], pose[:3, 1]))
    return JointResult(subject, bmi, sweep.info["joint"], sweep.info["side"], method, abs(signed) * 1000,
                       signed * 1000, abs(across) * 1000, "")


def prior_result(sweep: FacetSweep, subject: int, bmi: float) -> JointResult:
    """The no-image plane: the sweep's frame nearest to its centre (where the robot expected the joint)."""
    k = int(np.argmin(np.abs(sweep.frame_pose[:, 1, 3] - float(sweep.info["centre_y_m"]))))
    return _result(sweep.frame_pose[k], np.asarray(sweep.info["joint_m"]), sweep, subject, bmi, METHODS[2])


def roc_auc(labels: np.ndarray, score: np.ndarray) -> float:
    """Area under the ROC curve (ties counted half): 0.5 is chance, whatever the class balance."""
    y = np.asarray(labels).astype(bool)
    s = np.asarray(score, dtype=np.float64)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    # average ranks over ties
    _, start, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    for a, c in zip(start, counts, strict=True):
        ranks[order[a:a + c]] = a + 0.5 * (c - 1)
    return float((ranks[y].sum() - n_pos * (n_pos - 1) / 2) / (n_pos * n_neg))


def summarise(results: Sequence[JointResult]) -> dict[str, Any]:
    err = np.array([r.error_mm for r in results], dtype=np.float64)
    found = np.isfinite(err)
    within = np.array([r.within for r in results])
    rest = err[found & ~within]
    return {"joints": len(results), "within": int(within.sum()), "no_plane": int((~found).sum()),
            "mean_mm": float(err[found].mean()) if found.any() else math.nan,
            "within_mean_mm": float(err[within].mean()) if within.any() else math.nan,
            "within_sd_mm": float(err[within].std()) if within.any() else math.nan,
            "rest_mean_mm": float(rest.mean()) if rest.size else math.nan}


LOC_METHODS = ("heatmap, classifier plane", "heatmap, true plane", "mean offset, classifier plane",
               "mean offset, true plane", "mean offset, prior (no image)")
"""Joint localisation: the heat-map U-Net on the centre frame of the classifier's plane (the method) and
of the true labels' plane (its own error), and the trivial in-plane answer (the training joints' mean
position in the probe frame) on each of those planes and on the no-image prior's frame.  The image is
the plane's centre frame, mapped through that frame's own pose."""


@dataclass(frozen=True)
class LocalisationResult:
    subject: int
    bmi: float
    joint: str
    side: str
    method: str
    error_mm: float  # 3-D distance from the joint centre (nan: no plane)
    in_plane_mm: float  # distance from the joint's projection onto the image plane
    along_mm: float  # along the array only (comparable to the plane-only table)
    out_of_plane_mm: float  # the joint's distance from the image plane (no in-plane method removes it)
    row: float  # the answer's pixel in the frame (nan for the mean offset)
    col: float
    reason: str

    @property
    def within(self) -> bool:
        return math.isfinite(self.error_mm) and self.error_mm <= WITHIN_M * 1000


def _localised(sweep: FacetSweep, k: int, position_m: np.ndarray, pixel: tuple[float, float], subject: int,
               bmi: float, method: str) -> LocalisationResult:
    from operators.facets.heatmap import joint_in_probe_m

    pose = sweep.frame_pose[k]
    joint_m = np.asarray(sweep.info["joint_m"], dtype=np.float64)
    j = joint_in_probe_m(pose, joint_m)
    a = joint_in_probe_m(pose, position_m)
    return LocalisationResult(subject, bmi, sweep.info["joint"], sweep.info["side"], method,
                              float(np.linalg.norm(position_m - joint_m)) * 1000,
                              float(math.hypot(a[0] - j[0], a[2] - j[2])) * 1000, abs(float(a[0] - j[0])) * 1000,
                              abs(float(j[1])) * 1000, pixel[0], pixel[1], "")


def localise_sweep(sweep: FacetSweep, probability: np.ndarray, subject: int, bmi: float, model: Any,
                   meta: dict[str, Any], size: int) -> list[LocalisationResult]:
    """The :data:`LOC_METHODS` on one sweep, given the classifier's per-frame facet ``probability``."""
    from operators.facets.bone import params_from_dict
    from operators.facets.heatmap import FrameGeometry, localise

    g = FrameGeometry.from_probe(sweep.info["probe"], size)
    bone = params_from_dict(meta["bone_map"])
    mean = meta["train_mean_joint_probe_m"]
    frames: dict[str, int | str] = {}
    for key, p in (("classifier", probability), ("true", sweep.frame_label.astype(np.float64))):
        try:
            plane = identify_plane(p, sweep.frame_pose, expected_position_m=expected_position_m(sweep))
            frames[key] = plane.centre_index
        except NoFacetPlane as exc:
            frames[key] = str(exc)
    frames["prior"] = int(np.argmin(np.abs(sweep.frame_pose[:, 1, 3] - float(sweep.info["centre_y_m"]))))
    out = []
    for method, key, heat in ((LOC_METHODS[0], "classifier", True), (LOC_METHODS[1], "true", True),
                              (LOC_METHODS[2], "classifier", False), (LOC_METHODS[3], "true", False),
                              (LOC_METHODS[4], "prior", False)):
        k = frames[key]
        if isinstance(k, str):
            nan = math.nan
            out.append(LocalisationResult(subject, bmi, sweep.info["joint"], sweep.info["side"], method, nan, nan, nan,
                                          nan, nan, nan, k))
            continue
        pose = sweep.frame_pose[k]
        if heat:
            position, pixel = localise(model, sweep.frames[k], pose, g, bone)
        else:
            position = pose[:3, :3] @ np.array([float(mean["x"]), 0.0, float(mean["z"])]) + pose[:3, 3]
            pixel = (math.nan, math.nan)
        out.append(_localised(sweep, k, np.asarray(position, dtype=np.float64), pixel, subject, bmi, method))
    return out


def summarise_localisation(results: Sequence[LocalisationResult]) -> dict[str, Any]:
    def mean(values: list[float]) -> float:
        v = np.array(values, dtype=np.float64)
        v = v[np.isfinite(v)]
        return float(v.mean()) if v.size else math.nan

    return {"joints": len(results), "within": sum(r.within for r in results),
            "no_plane": sum(not math.isfinite(r.error_mm) for r in results),
            "mean_mm": mean([r.error_mm for r in results]), "in_plane_mm": mean([r.in_plane_mm for r in results]),
            "in_plane_within": sum(math.isfinite(r.in_plane_mm) and r.in_plane_mm <= WITHIN_M * 1000
                                   for r in results),
            "along_mm": mean([r.along_mm for r in results]),
            "out_of_plane_mm": mean([r.out_of_plane_mm for r in results])}


def evaluate(root: Path, weights: Path, *, split: str = "test", progress: Callable[[str], None] | None = None,
             threads: int = 1, heatmap_weights: Path | None = None) -> dict[str, Any]:
    """Every method on every sweep of ``split``; the frame accuracy of the classifier there; with
    ``heatmap_weights``, the joint localisation methods (:data:`LOC_METHODS`) as ``localisation``."""
    import torch

    from operators.facets.train import load_facet_model
    from operators.levels.classifier import predict
    from operators.levels.train import cpu_model, scores

    say = progress or (lambda _: None)
    start = time.perf_counter()
    torch.set_num_threads(threads)
    model, meta = load_facet_model(weights)
    manifest = load_manifest(root)
    size = int(meta["input_size"])
    if size != int(manifest["settings"]["size"]):
        raise ValueError(f"{weights}: input size {size}, but {root}'s frames are {manifest['settings']['size']}")
    heat: tuple[Any, dict[str, Any]] | None = None
    if heatmap_weights is not None:
        from operators.facets.heatmap import load_heatmap_model

        heat = load_heatmap_model(heatmap_weights)
        if int(heat[1]["input_size"]) != size:
            raise ValueError(f"{heatmap_weights}: input size {heat[1]['input_size']}, the frames are {size}")
    results: list[JointResult] = []
    located: list[LocalisationResult] = []
    labels, probs = [], []
    entries = split_entries(root, split)
    trained = {int(s) for m in (meta, heat[1] if heat else {}) for key in ("train_subjects", "val_subjects")
               for s in m.get("data", {}).get(key, [])}
    seen = sorted(trained & {int(e["seed"]) for e in entries})
    for entry in entries:
        subject = load_subject(Path(root) / entry["file"])
        bmi = float(entry["bmi"])
        for sweep in subject.sweeps.values():
            p = predict(model, sweep.frames, size=size)
            labels.append(sweep.frame_label.astype(np.int64))
            probs.append(p)
            results.append(score_sweep(sweep, p, subject.seed, bmi, METHODS[0]))
            results.append(score_sweep(sweep, p, subject.seed, bmi, METHODS[1], gate=False))
            results.append(prior_result(sweep, subject.seed, bmi))
            results.append(score_sweep(sweep, sweep.frame_label.astype(np.float64), subject.seed, bmi, METHODS[3]))
            if heat is not None:
                located += localise_sweep(sweep, p, subject.seed, bmi, heat[0], heat[1], size)
        say(f"subject {subject.seed} (BMI {bmi:.1f}): {len(subject.sweeps)} sweeps")
    frame_scores = scores(np.concatenate(labels), np.concatenate(probs))
    frame_scores["auc"] = roc_auc(np.concatenate(labels), np.concatenate(probs))
    return {"results": results, "frames": frame_scores, "weights": str(weights), "arch": meta["arch"],
            "data": str(root), "split": split, "cpu": cpu_model(), "wall_s": time.perf_counter() - start,
            "seen_subjects": seen,
            "localisation": located, "heatmap_weights": str(heatmap_weights) if heatmap_weights else None}


def _fmt(v: float, digits: int = 2) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{digits}f}"


def markdown(report: dict[str, Any], command: str = "") -> str:
    results: list[JointResult] = report["results"]
    groups = sorted({bmi_group(r.bmi) for r in results})
    f = report["frames"]
    lines = [f"# Facet plane identification ({report['split']} subjects)", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    lines += [f"Weights {report['weights']} ({report['arch']}), data {report['data']}; {report['cpu']}; "
              f"{report['wall_s']:.0f} s.", "",
              f"Frames: accuracy {f['accuracy']:.3f} on {f['frames']} frames (majority class {f['majority']:.3f}), "
              f"ROC AUC {_fmt(f['auc'], 3)} (chance 0.5); confusion [[TN, FP], [FN, TP]] {f['confusion']}.", ""]
    if report.get("seen_subjects"):
        lines += [f"**Not held out**: {len(report['seen_subjects'])} of these subjects trained or selected the "
                  f"weights ({', '.join(map(str, report['seen_subjects'][:6]))}"
                  f"{', ...' if len(report['seen_subjects']) > 6 else ''}).", ""]
    lines += ["| method | BMI group | joints | within 5 mm | no plane | mean (mm) | within: mean +- sd (mm) | "
              "rest: mean (mm) |", "|---|---|---|---|---|---|---|---|"]
    for method in METHODS:
        for group in ["all", *groups]:
            rows = [r for r in results if r.method == method and (group == "all" or bmi_group(r.bmi) == group)]
            if not rows:
                continue
            s = summarise(rows)
            lines.append(f"| {method} | {group} | {s['joints']} | {s['within']}/{s['joints']} | {s['no_plane']} | "
                         f"{_fmt(s['mean_mm'])} | {_fmt(s['within_mean_mm'])} +- {_fmt(s['within_sd_mm'])} | "
                         f"{_fmt(s['rest_mean_mm'])} |")
    lines += ["", "Seed (ch. 6.3.3, 4 real subjects): 37/40 within 5 mm at 2.08 +- 2.63 mm, 8.43 mm for the rest."]
    located: list[LocalisationResult] = report.get("localisation") or []
    if located:
        lines += ["", f"## Joint localisation on the plane (heat-map weights {report['heatmap_weights']})", "",
                  "Errors from the labelled joint centre: 3-D, in the image plane, along the array only (the "
                  "plane-only table's measure), and the joint's own distance from the image plane (no in-plane "
                  "method removes it).", "",
                  "| method | BMI group | joints | 3-D within 5 mm | no plane | 3-D mean (mm) | in-plane mean (mm) | "
                  "in-plane within 5 mm | along array mean (mm) | out of plane mean (mm) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for method in LOC_METHODS:
            for group in ["all", *groups]:
                lrows = [r for r in located if r.method == method and (group == "all" or bmi_group(r.bmi) == group)]
                if not lrows:
                    continue
                s = summarise_localisation(lrows)
                lines.append(f"| {method} | {group} | {s['joints']} | {s['within']}/{s['joints']} | {s['no_plane']} | "
                             f"{_fmt(s['mean_mm'])} | {_fmt(s['in_plane_mm'])} | {s['in_plane_within']}/{s['joints']} "
                             f"| {_fmt(s['along_mm'])} | {_fmt(s['out_of_plane_mm'])} |")
    misses = [r for r in results if r.method == METHODS[0] and r.reason]
    if misses:
        lines += ["", "Sweeps without a facet plane (classifier):"]
        lines += [f"- subject {r.subject} {r.joint} {r.side}: {r.reason}" for r in misses]
    return "\n".join(lines) + "\n"


def write_localisation_csv(path: Path, results: Sequence[LocalisationResult]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["subject", "bmi", "bmi_group", "joint", "side", "method", "error_mm", "in_plane_mm", "along_mm",
                    "out_of_plane_mm", "row", "col", "within_5mm", "reason"])
        for r in results:
            w.writerow([r.subject, round(r.bmi, 2), bmi_group(r.bmi), r.joint, r.side, r.method, _fmt(r.error_mm, 3),
                        _fmt(r.in_plane_mm, 3), _fmt(r.along_mm, 3), _fmt(r.out_of_plane_mm, 3), _fmt(r.row, 2),
                        _fmt(r.col, 2), int(r.within), r.reason])


def write_csv(path: Path, results: Sequence[JointResult]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["subject", "bmi", "bmi_group", "joint", "side", "method", "error_mm", "signed_mm",
                    "out_of_plane_mm", "within_5mm", "reason"])
        for r in results:
            w.writerow([r.subject, round(r.bmi, 2), bmi_group(r.bmi), r.joint, r.side, r.method, _fmt(r.error_mm, 3),
                        _fmt(r.signed_mm, 3), _fmt(r.out_of_plane_mm, 3), int(r.within), r.reason])
