"""The numba kernels of :mod:`simrig.contact_kernels` (imported on first use: numba takes a while to load).

Each repeats the numpy path of :func:`simrig.tissue_contact._realistic_contact` operation for
operation in float64, compiled without fastmath (no reassociation, no fused multiply-add), so
the bytes are the numpy path's.  ``expm1`` and every reduction (``@``, ``sum``) stay in numpy:
its SIMD ``expm1`` and OpenBLAS's dot products differ from the C library's and a plain loop in
the last bit now and then.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_OFF_X = (0.0, 1.0, -1.0, 0.0, 0.0)
_OFF_Y = (0.0, 0.0, 0.0, 1.0, -1.0)


@njit(cache=True, nogil=True)
def grid_strain(points: np.ndarray, d: float, lift_m: float, corners: np.ndarray, cells_y: int,
                x0_m: float, y0_m: float, step_x_m: float, step_y_m: float, nx: int, ny: int,
                min_thickness_m: float, gamma: float) -> tuple:
    """Skin and clamped thickness at the five gradient samples per face point (rows centre, +x,
    -x, +y, -y; :meth:`GriddedTissue.skin_and_thickness_m`), the penetration, the clamped strain
    and ``gamma * strain``; ``any_contact`` False means the rest is not to be used."""
    n = points.shape[0]
    skin = np.empty((5, n))
    thick = np.empty((5, n))
    fx_max = nx - 1.0
    fy_max = ny - 1.0
    for r in range(5):
        ox = d * _OFF_X[r]
        oy = d * _OFF_Y[r]
        for j in range(n):
            fx = (points[j, 0] + ox - x0_m) / step_x_m
            fy = (points[j, 1] + oy - y0_m) / step_y_m
            fx = min(max(fx, 0.0), fx_max)
            fy = min(max(fy, 0.0), fy_max)
            ix: int = min(int(fx), nx - 2)
            iy: int = min(int(fy), ny - 2)
            tx = fx - ix
            ty = fy - iy
            c = ix * cells_y + iy
            uy = 1 - ty
            ux = 1 - tx
            skin[r, j] = (ux * (uy * corners[0, c] + ty * corners[2, c])
                          + tx * (uy * corners[4, c] + ty * corners[6, c]))
            thick[r, j] = (ux * (uy * corners[1, c] + ty * corners[3, c])
                           + tx * (uy * corners[5, c] + ty * corners[7, c]))
    penetration = np.empty(n)
    s = np.empty(n)
    gamma_s = np.empty(n)
    any_contact = False
    for j in range(n):
        p = skin[0, j] + lift_m - points[j, 2]
        penetration[j] = p
        if p > 0.0:
            any_contact = True
    for r in range(5):
        for j in range(n):
            thick[r, j] = max(thick[r, j], min_thickness_m)
    for j in range(n):
        strain = penetration[j] / thick[0, j]
        s[j] = max(strain, 0.0)
        gamma_s[j] = gamma * s[j]
    return skin, thick, penetration, s, gamma_s, any_contact


@njit(cache=True, nogil=True)
def layer_terms(skin: np.ndarray, thick: np.ndarray, s: np.ndarray, gamma_s: np.ndarray, growth: np.ndarray,
                modulus: float, gamma: float, d: float) -> tuple:
    """Pressure, energy per strain, the thickness term, the stiffness and the skin and thickness
    gradients (rows d/dx, d/dy) of the layer law, from numpy's ``expm1(gamma_s)``."""
    n = s.shape[0]
    pressure = np.empty(n)
    energy = np.empty(n)
    thickness_term = np.empty(n)
    stiffness = np.empty(n)
    skin_grad = np.empty((2, n))
    thick_grad = np.empty((2, n))
    two_d = 2 * d
    gg = gamma * gamma
    for j in range(n):
        g = growth[j]
        pressure[j] = modulus * g / gamma
        energy[j] = modulus * (g - gamma_s[j]) / gg
        thickness_term[j] = energy[j] - s[j] * pressure[j]
        stiffness[j] = modulus * (g + 1.0)
        skin_grad[0, j] = (skin[1, j] - skin[2, j]) / two_d
        skin_grad[1, j] = (skin[3, j] - skin[4, j]) / two_d
        thick_grad[0, j] = (thick[1, j] - thick[2, j]) / two_d
        thick_grad[1, j] = (thick[3, j] - thick[4, j]) / two_d
    return pressure, energy, thickness_term, stiffness, skin_grad, thick_grad


@njit(cache=True, nogil=True)
def normal_per_sample(skin_grad: np.ndarray, point_vel: np.ndarray, lift_rate_mps: float, viscous_time_s: float,
                      stiffness_pa: np.ndarray, h: np.ndarray, total_pa: np.ndarray, contact: np.ndarray,
                      area_m2: float) -> np.ndarray:
    """Kelvin-Voigt damping on each sample's penetration rate and the normal force per sample
    (0 off the skin and where the layer would pull)."""
    n = h.shape[0]
    normal_each = np.empty(n)
    for j in range(n):
        rate = (skin_grad[0, j] * point_vel[j, 0] + skin_grad[1, j] * point_vel[j, 1]) - point_vel[j, 2] + lift_rate_mps
        viscous = (viscous_time_s * stiffness_pa[j]) * rate / h[j]
        normal_each[j] = max(area_m2 * (total_pa[j] + viscous), 0.0) if contact[j] else 0.0
    return normal_each
