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


def evaluate(root: Path, weights: Path, *, split: str = "test", progress: Callable[[str], None] | None = None,
             threads: int = 1) -> dict[str, Any]:
    """Every method on every sweep of ``split``; the frame accuracy of the classifier there."""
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
    results: list[JointResult] = []
    labels, probs = [], []
    for entry in split_entries(root, split):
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
        say(f"subject {subject.seed} (BMI {bmi:.1f}): {len(subject.sweeps)} sweeps")
    frame_scores = scores(np.concatenate(labels), np.concatenate(probs))
    frame_scores["auc"] = roc_auc(np.concatenate(labels), np.concatenate(probs))
    return {"results": results, "frames": frame_scores, "weights": str(weights), "arch": meta["arch"],
            "data": str(root), "split": split, "cpu": cpu_model(), "wall_s": time.perf_counter() - start}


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
              f"ROC AUC {_fmt(f['auc'], 3)} (chance 0.5); confusion [[TN, FP], [FN, TP]] {f['confusion']}.", "",
              "| method | BMI group | joints | within 5 mm | no plane | mean (mm) | within: mean +- sd (mm) | "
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
    misses = [r for r in results if r.method == METHODS[0] and r.reason]
    if misses:
        lines += ["", "Sweeps without a facet plane (classifier):"]
        lines += [f"- subject {r.subject} {r.joint} {r.side}: {r.reason}" for r in misses]
    return "\n".join(lines) + "\n"


def write_csv(path: Path, results: Sequence[JointResult]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["subject", "bmi", "bmi_group", "joint", "side", "method", "error_mm", "signed_mm",
                    "out_of_plane_mm", "within_5mm", "reason"])
        for r in results:
            w.writerow([r.subject, round(r.bmi, 2), bmi_group(r.bmi), r.joint, r.side, r.method, _fmt(r.error_mm, 3),
                        _fmt(r.signed_mm, 3), _fmt(r.out_of_plane_mm, 3), int(r.within), r.reason])
