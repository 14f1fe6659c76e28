"""The skin as a compliant layer over bone, evaluated per physics step in Python.

PyBullet's own contact on heightfields and meshes chattered by 1.4-5 N and could invert the
vertebra signal (facts.md), so the probe face is sampled on a grid and each sample presses a
local soft-tissue column (a Winkler foundation) whose thickness ``h`` is the soft tissue over
bone at that point.  With strain ``s = penetration / h`` the pressure is
``p = E (exp(gamma s) - 1) / gamma``: soft at first, stiffening as the tissue compresses, and
stiffer where the tissue over bone is thin (the column stiffness is ``A E exp(gamma s) / h``).

The tangential force is minus the gradient of the stored elastic energy with respect to a
sideways shift of the probe, so sliding along a closed path does no net work (only friction
and damping dissipate).  It contains the skin-slope term ``-p A grad(skin_z)`` and a term from
the thickness gradient; both flip sign at a spinous process, which gives the two-lobed
tangential force of seed Fig. 6.6-6.8, larger at higher force and weaker over thicker tissue
(higher BMI).  Normal damping is Kelvin-Voigt (relaxation time ``viscous_time_s``); friction is
Coulomb, smoothed near zero speed.

The surfaces are anything with the three vectorised functions of :class:`TissueSurface`
(the real ``simrig.patient.Patient`` or the analytic phantoms below).  All quantities are in
the patient frame: origin on the skin midline at the sacrum, y cranial, z out of the back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from simrig import contact_kernels
from simrig.controller import Pose
from simrig.tissue_models import TissueState

FloatArray = NDArray[np.float64]

#: Transverse probe orientation in the patient frame (seed 6.2.1): the probe axis points into
#: the back (-z), the transducer array lies across the spine (probe x = -x patient) and probe y
#: runs cranially along the spine, the sweep direction.  A half turn about the y axis.
TRANSVERSE_QUAT_XYZW: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 0.0)


class TissueSurface(Protocol):
    """Patient geometry the contact model needs; functions are vectorised over points."""

    def skin_z_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray: ...

    def bone_depth_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray: ...

    def soft_tissue_thickness_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray: ...


# --------------------------------------------------------------------------- analytic phantoms


@dataclass(frozen=True)
class FlatTissue:
    """A flat skin at ``skin_height_m`` over a uniform soft layer: the calibration phantom."""

    thickness_m: float
    skin_height_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.thickness_m > 0.0:
            raise ValueError("thickness_m must be positive")

    def skin_z_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return np.full(np.broadcast(x_m, y_m).shape, self.skin_height_m, dtype=np.float64)

    def bone_depth_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return np.full(np.broadcast(x_m, y_m).shape, self.thickness_m, dtype=np.float64)

    def soft_tissue_thickness_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return self.bone_depth_m(x_m, y_m)


@dataclass(frozen=True)
class BumpTissue:
    """Gaussian bone ridges (spinous-process phantoms) under a soft layer.

    The bone top rises by ``bump_height_m`` at each ``bump_y_m`` (Gaussian of ``bump_sigma_m``
    along y, ``lateral_sigma_m`` across); the skin follows the bone by ``skin_follow`` (0: flat
    skin, 1: uniform thickness), so the tissue over each ridge is thinner by
    ``(1 - skin_follow) * bump_height_m``.
    """

    thickness_m: float = 0.020
    bump_y_m: tuple[float, ...] = (0.030, 0.065, 0.100)
    bump_height_m: float = 0.006
    bump_sigma_m: float = 0.008
    lateral_sigma_m: float = 0.015
    skin_follow: float = 0.4

    def __post_init__(self) -> None:
        if not self.thickness_m > self.bump_height_m * (1.0 - self.skin_follow):
            raise ValueError("bumps would pierce the skin")
        if not 0.0 <= self.skin_follow <= 1.0:
            raise ValueError("skin_follow must be within [0, 1]")

    def _bumps(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        total = np.zeros(np.broadcast(x, y).shape)
        for centre in self.bump_y_m:
            total = total + np.exp(-0.5 * ((y - centre) / self.bump_sigma_m) ** 2)
        lateral = np.exp(-0.5 * (x / self.lateral_sigma_m) ** 2)
        return np.asarray(self.bump_height_m * total * lateral, dtype=np.float64)

    def skin_z_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return np.asarray(self.skin_follow * self._bumps(x_m, y_m), dtype=np.float64)

    def bone_depth_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return np.asarray(self.thickness_m - (1.0 - self.skin_follow) * self._bumps(x_m, y_m), dtype=np.float64)

    def soft_tissue_thickness_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return self.bone_depth_m(x_m, y_m)


@dataclass(frozen=True, eq=False)
class _GridCells:
    """A gridded surface rearranged for one-gather bilinear lookups of skin and thickness together.

    Column ``ix * cells_y + iy`` of ``corners`` holds the cell's corner values in the row order
    (g00, g01, g10, g11; first index along x) x (skin, thickness), so one ``np.take`` fetches all
    eight per point with the points along the fast axis.
    """

    corners: FloatArray  # (8, cells)
    cells_y: int


@dataclass(frozen=True, eq=False)
class GriddedTissue:
    """Any surface sampled once on a regular grid and interpolated bilinearly afterwards.

    The contact model queries 225 points per physics step; a real ``Patient`` ray-marches its
    implicit bones for ``bone_depth_m`` (~80 ms for 225 points), so it is sampled here once.
    ``smoothing_m`` blurs the thickness field with a Gaussian: independent tissue columns
    (a Winkler foundation) know nothing of the shear that spreads load sideways, and the real
    thickness jumps (11 mm over a spinous process, 50 mm beside it) would otherwise reach the
    probe as force steps each time a row of face samples crosses an edge.  Outside the grid the
    edge values continue.
    """

    x0_m: float
    y0_m: float
    step_x_m: float
    step_y_m: float
    skin_grid_m: FloatArray  # (nx, ny)
    bone_grid_m: FloatArray
    thickness_grid_m: FloatArray

    @staticmethod
    def from_surface(
        surface: TissueSurface,
        x_range_m: tuple[float, float] = (-0.035, 0.035),
        y_range_m: tuple[float, float] = (-0.04, 0.30),
        step_x_m: float = 0.001,
        step_y_m: float = 0.0005,
        smoothing_m: float = 0.005,
    ) -> GriddedTissue:
        nx = round((x_range_m[1] - x_range_m[0]) / step_x_m) + 1
        ny = round((y_range_m[1] - y_range_m[0]) / step_y_m) + 1
        if nx < 2 or ny < 2:
            raise ValueError("grid needs at least 2 x 2 samples")
        xs = x_range_m[0] + step_x_m * np.arange(nx)
        ys = y_range_m[0] + step_y_m * np.arange(ny)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        skin = np.asarray(surface.skin_z_m(gx, gy), dtype=np.float64).reshape(nx, ny)
        bone = np.asarray(surface.bone_depth_m(gx, gy), dtype=np.float64).reshape(nx, ny)
        # A surface that derives its thickness from the bone depth (Patient) is not marched twice.
        from_bone = getattr(surface, "thickness_from_bone_depth_m", None)
        thick_m = from_bone(bone) if from_bone is not None else surface.soft_tissue_thickness_m(gx, gy)
        thick = np.asarray(thick_m, dtype=np.float64).reshape(nx, ny)
        bone = np.minimum(bone, 1.0)  # "no bone within reach" (inf) would poison interpolation
        if smoothing_m > 0.0:
            from scipy.ndimage import gaussian_filter

            sigma = (smoothing_m / step_x_m, smoothing_m / step_y_m)
            thick = np.asarray(gaussian_filter(thick, sigma, mode="nearest"), dtype=np.float64)
        return GriddedTissue(x_range_m[0], y_range_m[0], step_x_m, step_y_m, skin, bone, thick)

    def _interp(self, grid: FloatArray, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        nx, ny = grid.shape
        fx = np.clip((np.asarray(x_m, dtype=np.float64) - self.x0_m) / self.step_x_m, 0.0, nx - 1.0)
        fy = np.clip((np.asarray(y_m, dtype=np.float64) - self.y0_m) / self.step_y_m, 0.0, ny - 1.0)
        ix = np.minimum(fx.astype(np.int64), nx - 2)
        iy = np.minimum(fy.astype(np.int64), ny - 2)
        tx, ty = fx - ix, fy - iy
        g00, g10 = grid[ix, iy], grid[ix + 1, iy]
        g01, g11 = grid[ix, iy + 1], grid[ix + 1, iy + 1]
        return np.asarray((1 - tx) * ((1 - ty) * g00 + ty * g01) + tx * ((1 - ty) * g10 + ty * g11), dtype=np.float64)

    @cached_property
    def _cells(self) -> _GridCells:
        """The corner table behind :meth:`skin_and_thickness_m`, built on first use (~3 MB)."""
        nx, ny = self.skin_grid_m.shape
        fields = np.stack([self.skin_grid_m, self.thickness_grid_m])  # (2, nx, ny)
        corners = np.stack([fields[:, :-1, :-1], fields[:, :-1, 1:], fields[:, 1:, :-1], fields[:, 1:, 1:]])
        return _GridCells(np.ascontiguousarray(corners.reshape(8, (nx - 1) * (ny - 1))), ny - 1)

    def skin_and_thickness_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        """Skin height and soft-tissue thickness at the points, stacked as ``(2, *shape)``.

        The same bilinear interpolation and edge clamping as :meth:`skin_z_m` and
        :meth:`soft_tissue_thickness_m`, bit for bit, but the contact model asks for both fields
        at the same 225 points every physics step: doing the index arithmetic once and fetching
        all eight corner values with one gather replaces about forty small numpy calls.
        """
        nx, ny = self.skin_grid_m.shape
        cells = self._cells
        fx = np.minimum(np.maximum((x_m - self.x0_m) / self.step_x_m, 0.0), nx - 1.0)
        fy = np.minimum(np.maximum((y_m - self.y0_m) / self.step_y_m, 0.0), ny - 1.0)
        ix = np.minimum(fx.astype(np.int64), nx - 2)
        iy = np.minimum(fy.astype(np.int64), ny - 2)
        tx, ty = fx - ix, fy - iy
        g = np.take(cells.corners, ix * cells.cells_y + iy, axis=1)  # (8, *shape)
        uy = 1 - ty
        return np.asarray((1 - tx) * (uy * g[0:2] + ty * g[2:4]) + tx * (uy * g[4:6] + ty * g[6:8]), dtype=np.float64)

    def skin_z_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return self._interp(self.skin_grid_m, x_m, y_m)

    def bone_depth_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return self._interp(self.bone_grid_m, x_m, y_m)

    def soft_tissue_thickness_m(self, x_m: FloatArray, y_m: FloatArray) -> FloatArray:
        return self._interp(self.thickness_grid_m, x_m, y_m)


# --------------------------------------------------------------------------- contact model


@dataclass(frozen=True)
class ContactConfig:
    """Probe face and tissue material.  The face is the L8-3's footprint, about 40 x 10 mm."""

    face_width_m: float = 0.040  # along the probe x axis (transducer array)
    face_length_m: float = 0.010  # along the probe y axis (elevation)
    samples_x: int = 9
    samples_y: int = 5
    youngs_modulus_pa: float = 80e3  # effective (confined) modulus of the Winkler layer
    stiffening: float = 3.0  # gamma of the exponential stress-strain law
    min_thickness_m: float = 0.002
    viscous_time_s: float = 0.01  # Kelvin-Voigt relaxation time of the normal damping
    friction_coefficient: float = 0.08  # gel on skin
    friction_smoothing_mps: float = 0.002
    gradient_step_m: float = 0.0005

    def __post_init__(self) -> None:
        if self.samples_x < 1 or self.samples_y < 1:
            raise ValueError("need at least one face sample per axis")
        if self.youngs_modulus_pa <= 0.0 or self.stiffening <= 0.0:
            raise ValueError("tissue modulus and stiffening must be positive")


@dataclass(frozen=True, eq=False)
class ContactResult:
    """Force of the tissue on the probe, patient frame, and where it acts."""

    force_patient_n: FloatArray
    point_patient_m: FloatArray
    normal_force_n: float
    max_penetration_m: float
    contact_fraction: float
    friction_patient_n: tuple[float, float] = (0.0, 0.0)  # the friction part of force_patient_n[:2]
    sticking: bool = False  # stick-slip friction: the skin moves with the probe

    @property
    def in_contact(self) -> bool:
        return self.normal_force_n > 0.0


NO_CONTACT = ContactResult(np.zeros(3), np.zeros(3), 0.0, 0.0, 0.0)


def face_samples_probe_m(config: ContactConfig) -> FloatArray:
    """Sample points on the probe face (z = 0 of the probe frame), shape (n, 3)."""

    def centres(width: float, count: int) -> FloatArray:
        step = width / count
        return np.asarray(-0.5 * width + step * (np.arange(count) + 0.5), dtype=np.float64)

    gx, gy = np.meshgrid(
        centres(config.face_width_m, config.samples_x),
        centres(config.face_length_m, config.samples_y),
        indexing="ij",
    )
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)


def layer_pressure_pa(strain: FloatArray, modulus_pa: float, stiffening: float) -> FloatArray:
    """``E (exp(gamma s) - 1) / gamma`` for ``s > 0``, else 0 (the tissue cannot pull)."""
    s = np.maximum(strain, 0.0)
    return np.asarray(modulus_pa * np.expm1(stiffening * s) / stiffening, dtype=np.float64)


def layer_energy_j_per_m3(strain: FloatArray, modulus_pa: float, stiffening: float) -> FloatArray:
    """Strain energy density, the integral of the pressure over strain."""
    s = np.maximum(strain, 0.0)
    g = stiffening
    return np.asarray(modulus_pa * (np.expm1(g * s) - g * s) / (g * g), dtype=np.float64)


#: Offsets (in units of ``gradient_step_m``) of the five surface samples per face point:
#: centre, +x, -x, +y, -y, for the central-difference gradients.
_GRADIENT_OFFSETS_X = np.array([0.0, 1.0, -1.0, 0.0, 0.0])[:, None]
_GRADIENT_OFFSETS_Y = np.array([0.0, 0.0, 0.0, 1.0, -1.0])[:, None]
_Y_ROWS = np.array([0.0, 1.0, -1.0])[:, None]  # centre, +y, -y: where a profile along y is needed


def _skin_and_thickness(surface: TissueSurface, x_m: FloatArray, y_m: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Skin height and thickness at the points (any shape): a :class:`GriddedTissue` answers
    both in one pass, any other surface gets one vectorised call per function."""
    if isinstance(surface, GriddedTissue):
        skin, thick = surface.skin_and_thickness_m(x_m, y_m)
        return skin, thick
    shape = x_m.shape
    x, y = x_m.ravel(), y_m.ravel()
    skin = np.asarray(surface.skin_z_m(x, y), dtype=np.float64).reshape(shape)
    thick = np.asarray(surface.soft_tissue_thickness_m(x, y), dtype=np.float64).reshape(shape)
    return skin, thick


def tissue_contact(
    surface: TissueSurface,
    patient_from_probe: Pose,
    linear_velocity_patient_mps: FloatArray,
    angular_velocity_patient_rad_s: FloatArray,
    config: ContactConfig,
    face_probe_m: FloatArray | None = None,
    state: TissueState | None = None,
) -> ContactResult:
    """Contact force of the tissue on the probe face for one instant; pure numpy.

    Penetration is measured along the patient z axis (the columns are vertical), velocities
    are those of the probe tip frame.  ``face_probe_m`` lets a caller reuse the sample grid.
    This runs every physics step (1 kHz) on 45 face samples, so it is written for few numpy
    calls: each costs about a microsecond whatever its size.

    ``state`` (a :class:`simrig.tissue_models.TissueState`, advanced by the caller with
    ``begin_step``) adds a real back's disturbances: breathing lifts the skin, the modulus
    varies along the spine, the tissue relaxes (its memory is updated here, so call once per
    physics step) and friction sticks and slips.  Without it the result is the pure function of
    the instant it always was.
    """
    if state is not None and state.realism.any_enabled:
        return _realistic_contact(surface, patient_from_probe, linear_velocity_patient_mps,
                                  angular_velocity_patient_rad_s, config, face_probe_m, state)
    face = face_samples_probe_m(config) if face_probe_m is None else face_probe_m
    n = face.shape[0]
    area_m2 = config.face_width_m * config.face_length_m / n
    points = patient_from_probe.apply(face)
    x, y, z = points.T
    d = config.gradient_step_m
    # One surface query for all samples, rows centre, +x, -x, +y, -y (x - d is x + (-d), exactly).
    skin, thick = _skin_and_thickness(surface, x + d * _GRADIENT_OFFSETS_X, y + d * _GRADIENT_OFFSETS_Y)
    penetration = skin[0] - z
    contact = penetration > 0.0
    if not contact.any():
        return NO_CONTACT
    thick = np.maximum(thick, config.min_thickness_m)
    h = thick[0]
    strain = penetration / h
    modulus, gamma = config.youngs_modulus_pa, config.stiffening
    # Where there is no contact the strain is <= 0 and both laws give 0: one clamped strain
    # serves the pressure, the energy and the stiffness (layer_pressure_pa and
    # layer_energy_j_per_m3 inline, sharing their expm1).
    s = np.maximum(strain, 0.0)
    gamma_s = gamma * s
    growth = np.expm1(gamma_s)
    pressure = modulus * growth / gamma
    energy_per_strain = modulus * (growth - gamma_s) / (gamma * gamma)
    skin_grad = (skin[1::2] - skin[2::2]) / (2 * d)  # rows: d/dx, d/dy
    thick_grad = (thick[1::2] - thick[2::2]) / (2 * d)

    # Elastic tangential force: -dU/d(shift) with U = sum A h w(s).
    thickness_term = energy_per_strain - s * pressure  # d(h w(s))/dh at fixed penetration
    tangential = np.dot(skin_grad, pressure) + np.dot(thick_grad, thickness_term)
    tangential_x, tangential_y = (-area_m2 * tangential).tolist()

    # Kelvin-Voigt normal damping on the penetration rate of each sample; the point velocity
    # v + w x r as one product with the cross-product matrix of w.
    wx, wy, wz = angular_velocity_patient_rad_s.tolist()
    rel = points - patient_from_probe.position_m
    point_vel = np.dot(rel, np.array([[0.0, wz, -wy], [-wz, 0.0, wx], [wy, -wx, 0.0]])) + linear_velocity_patient_mps
    penetration_rate = (skin_grad * point_vel[:, :2].T).sum(axis=0) - point_vel[:, 2]
    stiffness_pa = modulus * np.exp(gamma_s)
    viscous_pa = (config.viscous_time_s * stiffness_pa) * penetration_rate / h
    normal_each = np.where(contact, np.maximum(area_m2 * (pressure + viscous_pa), 0.0), 0.0)
    normal_n = float(normal_each.sum())
    if normal_n <= 0.0:
        return NO_CONTACT

    slide_x, slide_y = float(linear_velocity_patient_mps[0]), float(linear_velocity_patient_mps[1])
    speed = math.hypot(slide_x, slide_y)
    smoothing = math.hypot(speed, config.friction_smoothing_mps)
    friction_n = -config.friction_coefficient * normal_n  # times the smoothed slide direction
    force = np.array(
        [tangential_x + friction_n * slide_x / smoothing, tangential_y + friction_n * slide_y / smoothing, normal_n],
        dtype=np.float64,
    )
    return ContactResult(
        force_patient_n=force,
        point_patient_m=np.dot(normal_each, points) / normal_n,
        normal_force_n=normal_n,
        max_penetration_m=float(penetration.max()),
        contact_fraction=float(np.count_nonzero(contact)) / n,
    )


def _realistic_contact(
    surface: TissueSurface,
    patient_from_probe: Pose,
    linear_velocity_patient_mps: FloatArray,
    angular_velocity_patient_rad_s: FloatArray,
    config: ContactConfig,
    face_probe_m: FloatArray | None,
    state: TissueState,
) -> ContactResult:
    """:func:`tissue_contact` with a real back's state: the same layer law and energy gradient,
    plus the breathing lift, the modulus profile (and its gradient in the energy), the
    viscoelastic memory and stick-slip friction (see :mod:`simrig.tissue_models`)."""
    face = face_samples_probe_m(config) if face_probe_m is None else face_probe_m
    n = face.shape[0]
    area_m2 = config.face_width_m * config.face_length_m / n
    points = patient_from_probe.apply(face)
    x, y, z = points.T
    d = config.gradient_step_m
    lift_m, lift_rate_mps = state.surface_lift()
    modulus, gamma = config.youngs_modulus_pa, config.stiffening
    kernels = None
    if isinstance(surface, GriddedTissue) and contact_kernels.enabled():
        # the same arithmetic fused into three compiled calls (same bytes; expm1 and the sums stay numpy's)
        kernels = contact_kernels.impl()
        cells = surface._cells
        nx, ny = surface.skin_grid_m.shape
        skin, thick, penetration, s, gamma_s, any_contact = kernels.grid_strain(
            points, d, lift_m, cells.corners, cells.cells_y, surface.x0_m, surface.y0_m, surface.step_x_m,
            surface.step_y_m, nx, ny, config.min_thickness_m, gamma)
        if not any_contact:
            state.release()
            return NO_CONTACT
        contact = penetration > 0.0
        h = thick[0]
        growth = np.expm1(gamma_s)
        pressure, energy_per_strain, thickness_term, stiffness_pa, skin_grad, thick_grad = kernels.layer_terms(
            skin, thick, s, gamma_s, growth, modulus, gamma, d)
    else:
        skin, thick = _skin_and_thickness(surface, x + d * _GRADIENT_OFFSETS_X, y + d * _GRADIENT_OFFSETS_Y)
        penetration = skin[0] + lift_m - z
        contact = penetration > 0.0
        if not contact.any():
            state.release()  # the tissue memory stays: cells account for their unloading when next touched
            return NO_CONTACT
        thick = np.maximum(thick, config.min_thickness_m)
        h = thick[0]
        strain = penetration / h
        s = np.maximum(strain, 0.0)
        gamma_s = gamma * s
        growth = np.expm1(gamma_s)
        pressure = modulus * growth / gamma
        energy_per_strain = modulus * (growth - gamma_s) / (gamma * gamma)
        skin_grad = (skin[1::2] - skin[2::2]) / (2 * d)
        thick_grad = (thick[1::2] - thick[2::2]) / (2 * d)
        thickness_term = energy_per_strain - s * pressure
        stiffness_pa = modulus * (growth + 1.0)  # d(pressure)/d(strain)
    energy_grad_y = 0.0
    if state.stiffness_enabled:
        m3 = state.modulus_factor(y + d * _Y_ROWS)  # rows: centre, +y, -y (the profile runs along y)
        m = m3[0]
        energy_grad_y = float(np.dot((m3[1] - m3[2]) / (2 * d), h * energy_per_strain))
        pressure = m * pressure
        thickness_term = m * thickness_term
        stiffness_pa = m * stiffness_pa
    # pressure is 0 wherever the face is off the skin (the strain is clamped), so it feeds the memory as is
    if state.viscoelastic_enabled:
        total_pa = pressure + np.where(contact, state.viscous_pressure_pa(x, y, pressure), 0.0)
    else:
        total_pa = pressure
    # the memory acts on the face like the elastic pressure: through the skin slope
    tangential = np.dot(skin_grad, total_pa) + np.dot(thick_grad, thickness_term)
    tangential_x, tangential_y = (-area_m2 * tangential).tolist()
    tangential_y -= area_m2 * energy_grad_y

    wx, wy, wz = angular_velocity_patient_rad_s.tolist()
    rel = points - patient_from_probe.position_m
    point_vel = np.dot(rel, np.array([[0.0, wz, -wy], [-wz, 0.0, wx], [wy, -wx, 0.0]])) + linear_velocity_patient_mps
    if kernels is not None:
        normal_each = kernels.normal_per_sample(skin_grad, point_vel, lift_rate_mps, config.viscous_time_s,
                                                stiffness_pa, h, total_pa, contact, area_m2)
    else:
        penetration_rate = (skin_grad * point_vel[:, :2].T).sum(axis=0) - point_vel[:, 2] + lift_rate_mps
        viscous_pa = (config.viscous_time_s * stiffness_pa) * penetration_rate / h
        normal_each = np.where(contact, np.maximum(area_m2 * (total_pa + viscous_pa), 0.0), 0.0)
    normal_n = float(normal_each.sum())
    if normal_n <= 0.0:
        state.release()
        return NO_CONTACT

    slide_x, slide_y = float(linear_velocity_patient_mps[0]), float(linear_velocity_patient_mps[1])
    sticking = False
    if state.friction_enabled:
        centre_y_m = float(patient_from_probe.position_m[1])
        friction_x, friction_y = state.friction_force_n(slide_x, slide_y, normal_n, centre_y_m)
        sticking = state.skin is not None and state.skin.sticking
    else:
        speed = math.hypot(slide_x, slide_y)
        smoothing = math.hypot(speed, config.friction_smoothing_mps)
        coulomb = -config.friction_coefficient * normal_n
        friction_x, friction_y = coulomb * slide_x / smoothing, coulomb * slide_y / smoothing
    force = np.array([tangential_x + friction_x, tangential_y + friction_y, normal_n], dtype=np.float64)
    return ContactResult(
        force_patient_n=force,
        point_patient_m=np.dot(normal_each, points) / normal_n,
        normal_force_n=normal_n,
        max_penetration_m=float(penetration.max()),
        contact_fraction=float(np.count_nonzero(contact)) / n,
        friction_patient_n=(friction_x, friction_y),
        sticking=sticking,
    )
