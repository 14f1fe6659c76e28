"""The planner's energies (seed eq. 8.2-8.6) as pure functions of the pose weights.

Weights ``w(t)`` are the sigmoid of free logits (as the seed authors' code): they stay in (0, 1)
and the optimiser works on an unbounded vector.  Every energy returns its value and its gradient
with respect to the logits, so BFGS gets exact gradients (the absolute value of eq. 8.3 has a
subgradient at 0, which is all BFGS needs in practice).

``coverage`` is the matrix d(t, v) of eq. 8.1 (``geometry.coverage_matrix``), poses by voxels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import expit

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Coefficients:
    """c1..c5 of eq. 8.4-8.5; the seed's values (ch. 8.3.1): 1, 1, 1, 2, 500."""

    c1: float = 1.0
    c2: float = 1.0
    c3: float = 1.0
    c4: float = 2.0
    c5: float = 500.0


def voxel_coverage(coverage: F64, weights: F64) -> F64:
    """Weighted coverage of each voxel, sum over poses of d(t, v) w(t)."""
    return np.asarray(weights @ coverage, dtype=np.float64)


def volume_coverage_energy(logits: F64, coverage: F64, coef: Coefficients = Coefficients()) -> tuple[float, F64]:
    """E_VC of eq. 8.4 and its gradient over the logits:
    ``c1 exp(-sum_tv d w) + c2 sum_v |cov_v - mean_v cov| + c3 sum_t w``.

    The first term rewards coverage with diminishing returns, the second spreads it evenly over
    the voxels (eq. 8.3 as printed sums the signed deviations, which is identically 0; the
    authors' code takes their absolute value), the third keeps the weights from growing."""
    w = expit(logits)
    cov = voxel_coverage(coverage, w)
    total = float(cov.sum())
    n_vox = max(coverage.shape[1], 1)
    dev = cov - total / n_vox
    e1 = coef.c1 * np.exp(-total)
    energy = e1 + coef.c2 * float(np.abs(dev).sum()) + coef.c3 * float(w.sum())
    rows = coverage.sum(axis=1)
    sgn = np.sign(dev)
    grad_w = -e1 * rows + coef.c2 * (coverage @ sgn - rows * sgn.sum() / n_vox) + coef.c3
    return energy, grad_w * w * (1.0 - w)


def occlusion_penalty(candidates: F64, occluding: F64, sigma: tuple[float, float, float]) -> F64:
    """g_occ(t) of eq. 8.6: near 1 at a pose where the first sweep met occlusion, falling as a
    Gaussian away from it, per candidate.

    ``candidates`` and ``occluding`` are ``(n, 3)`` rows of (x, y, tilt); ``sigma`` per column.
    Eq. 8.6 multiplies Gaussians over (x, y); a product of Gaussians at several poses is one narrow
    Gaussian at their mean, which would leave the occluding poses themselves unpenalised, so this
    takes the nearest occluding pose (the maximum).  Tilt is a third axis (a pose at the same spot
    tilted by 20 degrees looks along another line): ``sigma[2] = inf`` gives the seed's (x, y) form."""
    if len(occluding) == 0:
        return np.zeros(len(candidates))
    s = np.asarray(sigma, dtype=np.float64)
    inv = np.where(np.isfinite(s), 1.0 / np.where(s > 0, s, 1.0), 0.0)
    diff = (candidates[:, None, :] - occluding[None, :, :]) * inv
    return np.asarray(np.exp(-0.5 * (diff**2).sum(axis=2)).max(axis=1), dtype=np.float64)


def rescan_cost(coverage: F64, covered: NDArray[np.bool_]) -> F64:
    """Per pose, how much it re-sees voxels already seen (the last term of eq. 8.5): the share of its
    coverage d(t, v) that falls on covered voxels, over the number of candidate poses.

    The seed does not say how the term is scaled; unscaled (a sum of d over voxels, ~20 for one
    plane here) c5 = 500 outweighs every gain and the optimiser drops all poses.  As a share per
    candidate, c5 = 500 weighs a pose that only re-sees at 500 / N: 0.4 at the seed's 1200
    candidates, the size of c3 and c4, a regulariser as the seed calls it."""
    total = coverage.sum(axis=1)
    seen = coverage[:, covered].sum(axis=1)
    share = np.divide(seen, total, out=np.zeros_like(total), where=total > 0)
    return np.asarray(share / max(coverage.shape[0], 1), dtype=np.float64)


def shadow_reduction_energy(logits: F64, coverage: F64, target: NDArray[np.bool_], penalty: F64, rescan: F64,
                            coef: Coefficients = Coefficients()) -> tuple[float, F64]:
    """E_ASR of eq. 8.5 and its gradient: E_VC over the target (occluded or unseen) voxels, plus
    ``c4 sum_t w g_occ`` (stay away from the poses that met the occlusion) and
    ``c5 sum_t w rescan`` (do not re-scan what is already seen)."""
    e_vc, grad = volume_coverage_energy(logits, coverage[:, target], coef)
    w = expit(logits)
    linear = coef.c4 * penalty + coef.c5 * rescan
    return e_vc + float(w @ linear), grad + linear * w * (1.0 - w)
