"""The optimisers of seed ch. 8.2 and the baselines they are compared with (ch. 8.3).

As the seed authors ran them (shared/notes/facts.md): pose weights through a sigmoid, minimised
with BFGS (``scipy.optimize.minimize``) from ``w = 1/N``; then poses taken in order of weight,
for volume coverage until every voxel's cumulative coverage reaches 0.3, for shadow reduction
until every target voxel is seen from two poses or the poses exceed three per target voxel.
Everything here is deterministic: the same inputs give the same plan.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize
from scipy.special import expit, logit

from operators.planning.geometry import F64, PlanningError, Poses, Voi
from operators.planning.objectives import (
    Coefficients,
    occlusion_penalty,
    rescan_cost,
    shadow_reduction_energy,
    volume_coverage_energy,
)

Energy = Callable[[F64], tuple[float, F64]]
DEFAULT_COEF = Coefficients()


@dataclass(frozen=True)
class Optimised:
    """Weights found and how the search went."""

    weights: F64
    energy_start: float
    energy_end: float
    iterations: int
    evaluations: int


def minimise_weights(energy: Energy, n_poses: int, *, max_iter: int = 300, method: str = "L-BFGS-B") -> Optimised:
    """Quasi-Newton descent over the logits from ``w = 1/N`` (the authors' start).

    The authors used BFGS; scipy's BFGS updates a dense inverse Hessian with two N x N matrix
    products per iteration (O(N^3)): 11 s for 450 candidate poses here against 1.5 s for its
    limited-memory form, L-BFGS-B, the default (``method="BFGS"`` gives the authors' choice)."""
    if method not in ("L-BFGS-B", "BFGS"):
        raise PlanningError(f"optimiser {method!r}: 'L-BFGS-B' or 'BFGS'")
    if n_poses < 1:
        raise PlanningError("no candidate poses to weigh")
    start = np.full(n_poses, float(logit(1.0 / max(n_poses, 2))))
    e0, _ = energy(start)
    res = minimize(energy, start, jac=True, method=method, options={"maxiter": max_iter, "gtol": 1e-6})
    return Optimised(np.asarray(expit(res.x), dtype=np.float64), float(e0), float(res.fun), int(res.nit),
                     int(res.nfev))


def rank(weights: F64) -> NDArray[np.int64]:
    """Pose indices by weight, highest first; ties by index (stable, so plans are reproducible)."""
    return np.argsort(-np.round(weights, 12), kind="stable").astype(np.int64)


def select_until_covered(coverage: F64, order: NDArray[np.int64], target: float = 0.3,
                         max_poses: int | None = None) -> NDArray[np.int64]:
    """Poses in ``order`` until every voxel that the candidates can reach to ``target`` has a
    cumulative coverage of ``target`` (voxels no set of candidates reaches are left out: no plan
    could satisfy them)."""
    reachable = coverage.sum(axis=0) >= target
    cum = np.zeros(coverage.shape[1])
    chosen: list[int] = []
    limit = len(order) if max_poses is None else min(max_poses, len(order))
    for t in order[:limit]:
        if np.all(cum[reachable] >= target):
            break
        chosen.append(int(t))
        cum += coverage[t]
    return np.asarray(chosen, dtype=np.int64)


def select_until_seen(coverage: F64, order: NDArray[np.int64], target: NDArray[np.bool_], *, views: int = 2,
                      per_voxel: int = 3) -> NDArray[np.int64]:
    """Poses in ``order`` until every target voxel is intersected by ``views`` chosen poses (those
    fewer candidates intersect are left out), or the poses exceed ``per_voxel`` per target voxel."""
    hits = coverage[:, target] > 0
    reachable = hits.sum(axis=0) >= views
    limit = min(per_voxel * int(target.sum()), len(order))
    count = np.zeros(hits.shape[1], dtype=np.int64)
    chosen: list[int] = []
    for t in order:
        if np.all(count[reachable] >= views) or len(chosen) >= limit:
            break
        if not hits[t].any():
            continue  # a pose that sees no target voxel adds nothing to this pass
        chosen.append(int(t))
        count += hits[t]
    return np.asarray(chosen, dtype=np.int64)


@dataclass(frozen=True)
class Plan:
    """Poses to visit (in visiting order) with the search that chose them."""

    poses: Poses
    method: str
    optimised: Optimised | None = None

    def __len__(self) -> int:
        return len(self.poses)


def volume_coverage_plan(candidates: Poses, coverage: F64, *, coef: Coefficients = DEFAULT_COEF,
                         target: float = 0.3, max_iter: int = 300) -> Plan:
    """The volume coverage optimiser (eq. 8.4): weights by BFGS, poses by weight until covered."""
    opt = minimise_weights(lambda a: volume_coverage_energy(a, coverage, coef), len(candidates), max_iter=max_iter)
    chosen = select_until_covered(coverage, rank(opt.weights), target)
    return Plan(order_path(candidates.take(chosen)), "vc", opt)


def shadow_reduction_plan(candidates: Poses, coverage: F64, target_voxels: NDArray[np.bool_],
                          covered_voxels: NDArray[np.bool_], occluding: Poses, *,
                          coef: Coefficients = DEFAULT_COEF, sigma: tuple[float, float, float] = (0.004, 0.004, 10.0),
                          max_iter: int = 300, views: int = 2) -> Plan:
    """The shadow reduction optimiser (eq. 8.5): weights favouring the target voxels (occluded or
    unseen after the first sweep), away from the poses that met the occlusion (eq. 8.6) and not
    re-scanning the covered voxels; poses by weight until each target voxel is seen twice."""
    if not target_voxels.any():
        return Plan(Poses(np.zeros(0), np.zeros(0), np.zeros(0)), "asr")
    penalty = occlusion_penalty(candidates.as_array(), occluding.as_array(), sigma)
    rescan = rescan_cost(coverage, covered_voxels)
    opt = minimise_weights(lambda a: shadow_reduction_energy(a, coverage, target_voxels, penalty, rescan, coef),
                           len(candidates), max_iter=max_iter)
    chosen = select_until_seen(coverage, rank(opt.weights), target_voxels, views=views)
    return Plan(order_path(candidates.take(chosen)), "asr", opt)


def perpendicular_plan(voi: Voi, n_poses: int = 80, x_m: float = 0.0) -> Plan:
    """The trivial baseline: one straight sweep along y over the box at a fixed orientation
    (no tilt), ``n_poses`` equally spaced (the seed's 80)."""
    if n_poses < 1:
        raise PlanningError("a sweep needs at least one pose")
    step = (voi.hi_m[1] - voi.lo_m[1]) / n_poses
    ys = np.asarray(voi.lo_m[1] + (np.arange(n_poses) + 0.5) * step, dtype=np.float64)
    return Plan(Poses(np.full(n_poses, x_m), ys, np.zeros(n_poses)), "perpendicular")


def random_plan(candidates: Poses, n_poses: int, rng: np.random.Generator) -> Plan:
    """The seed's random baseline: ``n_poses`` candidates drawn without replacement."""
    if not 1 <= n_poses <= len(candidates):
        raise PlanningError(f"random plan of {n_poses} poses from {len(candidates)} candidates")
    chosen = np.sort(rng.choice(len(candidates), size=n_poses, replace=False))
    return Plan(order_path(candidates.take(chosen)), "random")


def order_path(poses: Poses) -> Poses:
    """A short visiting order: grouped by x, then tilt, each group swept along y alternately up
    and down (a serpentine), the tilts of an x alternating too, so the robot never flies back."""
    if len(poses) == 0:
        return poses
    order: list[int] = []
    flip_y = False
    for xi, x in enumerate(np.unique(poses.x_m)):
        tilts = np.unique(poses.tilt_deg[poses.x_m == x])
        for tilt in (tilts if xi % 2 == 0 else tilts[::-1]):
            idx = np.flatnonzero((poses.x_m == x) & (poses.tilt_deg == tilt))
            idx = idx[np.argsort(poses.y_m[idx], kind="stable")]
            order.extend((idx[::-1] if flip_y else idx).tolist())
            flip_y = not flip_y
    return poses.take(order)


def scan_time_s(poses: Poses, *, speed_mps: float = 0.02, turn_deg_s: float = 20.0, dwell_s: float = 0.2) -> float:
    """Time to visit the poses in order: each move at ``speed_mps`` (the seed's sweep speed) or
    ``turn_deg_s``, whichever takes longer, plus ``dwell_s`` at each pose for its frames; a
    kinematic estimate (no acceleration limits, no force settling)."""
    if len(poses) == 0:
        return 0.0
    a = poses.as_array()
    step = np.diff(a, axis=0)
    move = np.maximum(np.hypot(step[:, 0], step[:, 1]) / speed_mps, np.abs(step[:, 2]) / turn_deg_s)
    return float(move.sum() + dwell_s * len(poses))


def mean_plan_coverage(coverage: F64) -> float:
    """Mean over voxels of min(1, summed coverage): how much of the box a set of poses reaches."""
    return float(np.minimum(coverage.sum(axis=0), 1.0).mean()) if coverage.size else 0.0
