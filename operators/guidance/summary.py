"""The guidance flow's sink: what each stage did, against the simulated patient's ground truth.

Reads the planner's per-tick ``stage`` (its last message carries the guidance report), the robot's
probe pose and the facet classifier's per-frame probability.  At the end it finds the facet plane
of each sagittal sweep (``operators.facets.plane.identify_plane``, gated on the joint the robot
expected) and writes one JSON (``path``, what ``sonoflow run ... --summary PATH`` sets): the levels
found and their errors (``operators.levels.summary.report_of``), the target, the servo's outcome
and its error before and after against the true spinous process or gap, the facet plane per side
and its distance along the spine from the true joint beside the no-image prior's, and the reason
for every stage that failed.  The ground truth is the subject's (``SubjectConfig``), as the rig's.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from operators.facets.plane import FacetPlaneError, identify_plane
from operators.guidance.planner import GuidanceStatus
from operators.levels.ops import pose_arrays
from operators.levels.summary import report_of
from simrig.ops.common import SubjectConfig
from sonoflow.messages import PoseStamped, Sample, header, stamp_ns_of
from sonoflow.operator import Context, Operator, Yields


def target_truth(truth: dict[str, Any], target: str | None, kind: str | None) -> list[float] | None:
    """(x, y) of the true target: a vertebra's spinous tip, a gap's midpoint between its two tips."""
    if not target or kind not in ("vertebra", "gap"):
        return None
    names = target.split("-")
    try:
        xs = [float(truth["spinous_x_m"][n]) for n in names]
        ys = [float(truth["spinous_y_m"][n]) for n in names]
    except KeyError:
        return None
    return [float(np.mean(xs)), float(np.mean(ys))]


def facet_result(probability: list[float], poses: list[np.ndarray], sweep: dict[str, Any],
                 joints: dict[tuple[str, str], np.ndarray]) -> dict[str, Any]:
    """The plane of one sagittal sweep and its distance along the array from the true joint."""
    from operators.facets.dataset import along_offset_m

    out: dict[str, Any] = {"side": sweep["side"], "joint": sweep["joint"], "frames": len(probability),
                           "facet_frames": int(sum(p >= 0.5 for p in probability))}
    truth = joints.get((str(sweep["joint"]), str(sweep["side"])))
    expected = np.asarray(sweep["expected_joint_m"], dtype=np.float64)
    if truth is not None and poses:
        prior_pose = poses[int(np.argmin([abs(float(m[1, 3]) - expected[1]) for m in poses]))].copy()
        prior_pose[:3, 3] = expected
        out["prior_error_mm"] = round(abs(float(along_offset_m(prior_pose[None], truth)[0])) * 1e3, 3)
        out["truth_joint_m"] = [float(v) for v in truth]
    try:
        plane = identify_plane(probability, np.asarray(poses).reshape(len(poses), 4, 4), expected_position_m=expected)
    except FacetPlaneError as exc:
        out["reason"] = f"no facet plane on the {sweep['side']}: {exc}"
        return out
    out.update({"position_m": [float(v) for v in plane.pose[:3, 3]], "run": [plane.start, plane.stop],
                "score": round(plane.score, 4), "mean_probability": round(plane.mean_probability, 4)})
    if truth is not None:
        out["error_mm"] = round(abs(float(along_offset_m(plane.pose[None], truth)[0])) * 1e3, 3)
        out["within_5mm"] = out["error_mm"] <= 5.0
    return out


REPORT_KEYS = frozenset({"target", "target_kind", "joint", "outcome", "reason", "failed_stage", "stages",
                         "target_estimate_m", "servo", "sagittal", "count"})


def _report_of_json(text: str) -> dict[str, Any] | None:
    """The planner's report from its last stage message; None when the text is not one."""
    try:
        report = json.loads(text)
    except ValueError:
        return None
    if not isinstance(report, dict) or not report.keys() >= REPORT_KEYS:
        return None
    return report


class GuidanceSummary(Operator):
    """Collects the guidance's stages, poses and facet probabilities; writes the summary at the end."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        subject: SubjectConfig = SubjectConfig()
        path: str | None = Field(None, description="write the summary as JSON here (sonoflow run --summary PATH)")

    inputs = {"probe_pose": PoseStamped, "stage": GuidanceStatus, "facet": Sample}
    outputs = {"summary": GuidanceStatus}

    def setup(self, ctx: Context) -> None:
        self.seed = ctx.seed
        self.patient = ctx.config.subject.build(ctx.seed)
        self._pose: np.ndarray | None = None
        self._stage = ""
        self._report: dict[str, Any] | None = None
        self._frames: dict[str, tuple[list[float], list[np.ndarray]]] = {}
        self._last_ns = 0
        self._stage_counts: dict[str, int] = {}

    def on_input(self, port: str, msg: Any, ctx: Context) -> None:
        stamp_ns = stamp_ns_of(msg) or 0
        self._last_ns = max(self._last_ns, stamp_ns)
        if port == "probe_pose":
            pose = pose_arrays(msg)
            if pose is not None:
                m = np.eye(4)
                m[:3, :3], m[:3, 3] = pose[1], pose[0]
                self._pose = m
        elif port == "stage":
            self._stage = str(msg.stage)
            self._stage_counts[self._stage] = self._stage_counts.get(self._stage, 0) + 1
            if msg.json:
                self._report = _report_of_json(msg.json)
                if self._report is None:
                    ctx.log.warning("stage at %d ns: its json is not a guidance report: ignored", stamp_ns)
        elif self._stage.startswith("sagittal_") and math.isfinite(msg.value) and self._pose is not None:
            probs, poses = self._frames.setdefault(self._stage.removeprefix("sagittal_"), ([], []))
            probs.append(float(msg.value))
            poses.append(self._pose.copy())

    def summary(self) -> dict[str, Any]:
        from operators.facets.dataset import joint_centres

        truth = self.patient.ground_truth()
        report = self._report
        out: dict[str, Any] = {
            "seed": self.seed,
            "subject": {"seed": truth["seed"], **{k: round(float(v), 4) for k, v in truth["params"].items()}},
            "sim_time_s": self._last_ns / 1e9,
        }
        if report is None:
            out.update({"outcome": "no_report", "reasons": ["the planner ended without its report (stopped early?)"],
                        "last_stage": self._stage})
            return out
        reasons = [f"{report['failed_stage']}: {report['reason']}"] if report["reason"] else []
        count = report.get("count")
        estimate = SimpleNamespace(**count) if count else None
        levels = report_of(estimate, json.dumps(truth, default=float), {})
        out.update({"target": report["target"], "target_kind": report["target_kind"], "joint": report["joint"],
                    "outcome": report["outcome"], "stages": report["stages"],
                    "stage_ticks": dict(sorted(self._stage_counts.items())), "levels": levels,
                    "levels_found": [str(v) for v in (count or {}).get("levels", [])]})
        true_xy = target_truth(truth, report["target"], report["target_kind"])
        target: dict[str, Any] = {"truth_xy_m": true_xy, "estimate_m": report["target_estimate_m"]}
        if true_xy is not None and report["target_estimate_m"] is not None:
            target["count_error_mm"] = {
                "lateral": round((report["target_estimate_m"][0] - true_xy[0]) * 1e3, 3),
                "along": round((report["target_estimate_m"][1] - true_xy[1]) * 1e3, 3)}
        out["target_position"] = target
        servo = dict(report["servo"])
        if true_xy is not None and "final_base_m" in servo:
            servo["truth_error_mm"] = {"lateral": round((servo["final_base_m"][0] - true_xy[0]) * 1e3, 3),
                                       "along": round((servo["final_base_m"][1] - true_xy[1]) * 1e3, 3)}
        out["servo"] = servo
        joints = {(j.name, j.side): j.position_m for j in joint_centres(self.patient)}
        facets = {}
        for sweep in report["sagittal"]:
            probs, poses = self._frames.get(sweep["side"], ([], []))
            result = facet_result(probs, poses, sweep, joints)
            facets[sweep["side"]] = result
            if "reason" in result:
                reasons.append(f"facets: {result['reason']}")
        out["facets"] = facets
        out["reasons"] = reasons
        return out

    def on_stop(self, ctx: Context) -> Yields:
        result = self.summary()
        ctx.log.info("guidance %s: target %s, levels %s, servo %s, facets %s%s", result.get("outcome"),
                     result.get("target"), ", ".join(result.get("levels_found", [])),
                     result.get("servo", {}).get("outcome"),
                     {k: v.get("error_mm", v.get("reason")) for k, v in result.get("facets", {}).items()},
                     "; " + " | ".join(result["reasons"]) if result.get("reasons") else "")
        if ctx.config.path:
            Path(ctx.config.path).parent.mkdir(parents=True, exist_ok=True)
            Path(ctx.config.path).write_text(json.dumps(result, indent=2, sort_keys=True) + "\n", encoding="utf-8")
            ctx.log.info("wrote %s", ctx.config.path)
        yield "summary", GuidanceStatus(header=header(self._last_ns, "patient"), stage=str(result.get("outcome")),
                                        target=str(result.get("target", "")),
                                        reason=" | ".join(result.get("reasons", [])),
                                        lateral_error_m=math.nan, along_error_m=math.nan,
                                        json=json.dumps(result, sort_keys=True))
