"""What the emulator renders: the :class:`Medium` protocol and calibration phantoms (seed ch. 5, ch. 8)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from simrig.patient import TISSUES, Tissue, TissueId
from simrig.us._util import FloatArray, LabelArray


class Medium(Protocol):
    """What the emulator needs of a subject or phantom (``simrig.patient.Patient`` is one)."""

    @property
    def tissues(self) -> tuple[Tissue, ...]: ...

    @property
    def speckle_seed(self) -> int: ...

    @property
    def soft_tissue_modulus_pa(self) -> float: ...

    @property
    def soft_tissue_stiffening(self) -> float: ...

    def skin_z_m(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray: ...

    def tissue_labels_xyz(self, x_m: ArrayLike, y_m: ArrayLike, z_m: ArrayLike) -> LabelArray: ...

    def vertebra_at(self, x_m: float, y_m: float) -> tuple[bool, str | None]: ...



@dataclass(frozen=True)
class PhantomBox:
    """An axis-aligned block of one tissue inside a :class:`Phantom` (patient-frame metres)."""

    label: int
    lo_m: tuple[float, float, float]
    hi_m: tuple[float, float, float]



@dataclass(frozen=True)
class Phantom:
    """A flat-topped calibration phantom: background tissue with blocks, surface at ``z = 0``.

    The default modulus is effectively rigid (no compression) so that depths are exact; give
    ``soft_tissue_modulus_pa`` a tissue value to test compression.
    """

    background: int = int(TissueId.MUSCLE)
    boxes: tuple[PhantomBox, ...] = ()
    tissues: tuple[Tissue, ...] = TISSUES
    speckle_seed: int = 0
    soft_tissue_modulus_pa: float = 1e12
    soft_tissue_stiffening: float = 3.0
    surface_z_m: float = 0.0
    above_label: int = int(TissueId.AIR)

    def skin_z_m(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        shape = np.broadcast(np.asarray(x_m), np.asarray(y_m)).shape
        return np.full(shape, self.surface_z_m, dtype=np.float64)

    def tissue_labels(self, points_m: ArrayLike) -> LabelArray:
        pts = np.asarray(points_m, dtype=np.float64)
        return self.tissue_labels_xyz(pts[..., 0], pts[..., 1], pts[..., 2])

    def tissue_labels_xyz(self, x_m: ArrayLike, y_m: ArrayLike, z_m: ArrayLike) -> LabelArray:
        x, y, z = np.broadcast_arrays(np.asarray(x_m), np.asarray(y_m), np.asarray(z_m))
        labels = np.full(x.shape, self.background, dtype=np.int8)
        for box in self.boxes:
            (x0, y0, z0), (x1, y1, z1) = box.lo_m, box.hi_m
            inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1) & (z >= z0) & (z < z1)
            labels[inside] = box.label
        labels[z > self.surface_z_m] = self.above_label
        return labels

    def vertebra_at(self, x_m: float, y_m: float) -> tuple[bool, str | None]:
        return False, None



def homogeneous_tissue(
    attenuation_db_cm_mhz: float = 0.5,
    sound_speed_m_s: float = 1540.0,
    density_mm3: float = 5000.0,
) -> tuple[Tissue, ...]:
    """The tissue table with MUSCLE replaced by a speckle-phantom material (isotropic cells)."""
    table = list(TISSUES)
    table[TissueId.MUSCLE] = Tissue(
        "phantom", 1.60, sound_speed_m_s, attenuation_db_cm_mhz, density_mm3, 1.0, (1e-4, 1e-4, 1e-4)
    )
    return tuple(table)
