"""What the emulator renders: the :class:`Medium` protocol and calibration phantoms (seed ch. 5, ch. 8)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from simrig.patient import TISSUES, Tissue, TissueId
from simrig.us._util import BoolArray, FloatArray, LabelArray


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
class PhantomPrimitive:
    """A rotated block of one tissue: centre, half extents and rotation (degrees about the
    patient z, then y, then x axes, applied to the block's own frame), patient-frame metres.

    Why: the planning chapter's phantoms (seed Fig. 8.1) include two non-parallel beams, which
    axis-aligned boxes cannot make."""

    label: int
    centre_m: tuple[float, float, float]
    half_m: tuple[float, float, float]
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def inside(self, x: FloatArray, y: FloatArray, z: FloatArray) -> BoolArray:
        rz, ry, rx = (math.radians(a) for a in self.rotation_deg)
        cz, sz, cy, sy, cx, sx = math.cos(rz), math.sin(rz), math.cos(ry), math.sin(ry), math.cos(rx), math.sin(rx)
        rot_z = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
        rot_y = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
        rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
        world_from_box = rot_z @ rot_y @ rot_x
        d = [np.asarray(x) - self.centre_m[0], np.asarray(y) - self.centre_m[1], np.asarray(z) - self.centre_m[2]]
        inside = np.ones(np.shape(d[0]), dtype=bool)
        for axis in range(3):  # box coordinate = world_from_box.T @ d
            local = world_from_box[0, axis] * d[0] + world_from_box[1, axis] * d[1] + world_from_box[2, axis] * d[2]
            inside &= np.abs(local) < self.half_m[axis]
        return inside


@dataclass(frozen=True)
class Phantom:
    """A flat-topped calibration phantom: background tissue with blocks, surface at ``z = 0``.

    The default modulus is effectively rigid (no compression) so that depths are exact; give
    ``soft_tissue_modulus_pa`` a tissue value to test compression.
    """

    background: int = int(TissueId.MUSCLE)
    boxes: tuple[PhantomBox | PhantomPrimitive, ...] = ()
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
            if isinstance(box, PhantomPrimitive):
                labels[box.inside(x, y, z)] = box.label
                continue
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


# --------------------------------------------------------------------------- seed ch. 8

#: Seed Table 8.1 (the planning chapter's ImFusion simulation): (impedance, speed of sound,
#: attenuation).  The table prints impedances of 0.149 and 0.163 for water and soft tissue
#: under "MRayl", a tenth of the physical 1.49 and 1.63 MRayl: read as units of 10 MRayl (the
#: ratios, which set every reflection, are as printed).  Attenuation in dB/cm/MHz.
TABLE_8_1: dict[str, tuple[float, float, float]] = {
    "phantom": (6.12, 3600.0, 7.9),
    "water": (1.49, 1492.0, 0.019),
    "soft_tissue": (1.63, 1540.0, 0.54),
}

#: Labels the ch. 8 tissue table adds after the standard rows.
CH8_PHANTOM, CH8_WATER, CH8_SOFT = len(TISSUES), len(TISSUES) + 1, len(TISSUES) + 2


#: Scatter of the water-like medium relative to the soft-tissue-like one (amplitude, -20 dB).
#: The seed's simulation speckles every medium ("a generative model to simulate speckle", ch. 8.3.1):
#: its water rows (Table 8.2) reach coverage 0.75-0.97 and need tissue signal under the phantoms,
#: where an anechoic medium leaves a random walk nothing but depth (0.32-0.72 here before). A real
#: tank is anechoic (``ch8_tissues(water_scatter=0.0)``), as Table 8.3's robot run (coverage 0.43).
CH8_WATER_SCATTER = 0.1


def ch8_tissues(water_scatter: float = CH8_WATER_SCATTER) -> tuple[Tissue, ...]:
    """The standard tissue table plus the three materials of seed Table 8.1.

    The phantom material is "highly reflective, comparable with bone" (ch. 8.3.1): a bone
    (``is_bone``: its surface is specular, it shadows).  The water-like medium scatters
    ``water_scatter`` times as strongly as the soft-tissue-like one (:data:`CH8_WATER_SCATTER`);
    the soft-tissue-like medium scatters like muscle without fibres."""
    if not 0.0 <= water_scatter <= 1.0:
        raise ValueError(f"water_scatter is an amplitude relative to soft tissue in [0, 1], got {water_scatter}")
    z, c, a = TABLE_8_1["phantom"]
    phantom = Tissue("ch8_phantom", z, c, a, 5000.0, 1.0, is_bone=True)
    z, c, a = TABLE_8_1["water"]
    water = Tissue("ch8_water", z, c, a, 5000.0 if water_scatter > 0 else 0.0, water_scatter, (1e-4, 1e-4, 1e-4))
    z, c, a = TABLE_8_1["soft_tissue"]
    soft = Tissue("ch8_soft_tissue", z, c, a, 5000.0, 1.0, (1e-4, 1e-4, 1e-4))
    return (*TISSUES, phantom, water, soft)


def shadow_loss_db(thickness_m: float, material: str = "phantom", medium: str = "soft_tissue",
                   f_mhz: float = 2.0) -> float:
    """Two-way echo loss behind a layer of ``material`` in ``medium`` (Table 8.1): attenuation both
    ways plus the amplitude transmission ``1 - R`` of its two faces, each passed down and back.
    Why: a layer shadows only if this exceeds the speckle's distance from the display floor."""
    z1, _, _ = TABLE_8_1[medium]
    z2, _, a = TABLE_8_1[material]
    r = ((z2 - z1) / (z2 + z1)) ** 2
    return 2.0 * a * f_mhz * thickness_m * 100.0 - 2.0 * 20.0 * math.log10(1.0 - r)


#: The four phantoms of seed Fig. 8.1, as rotated blocks of the phantom material (metres, the
#: surface at z = 0, y along the sweep, x along the array).  The figure gives shapes, not sizes:
#: these fit the planner's 8 x 10 x 6 voxel volume (32 x 40 x 60 mm) under the 32.5 mm probe.
#: Why these sizes: the seed's Table 8.2 finds the intensity under its plates and beams (5-15) as
#: low as under its square (21), i.e. full shadows. Under Table 8.1 a layer loses
#: ``shadow_loss_db``: 3 mm of it 16.6 dB (a grey speckle, not a shadow, at the 50-72 dB display
#: range), 6 mm 26 dB (the speckle mean goes below the display floor). And the beams run along
#: the array (x), across the sweep: the seed's tilt (about the array axis) lets a plane pass under
#: a beam only then (along the sweep a beam lies in every tilted plane), and a beam along the
#: image at 2 MHz casts a full-width shadow, where one across it (5 mm, at a lateral beam width of
#: about 3 mm) is filled from the sides. They are 10 mm wide along the sweep: the elevation beam
#: (a few mm at depth) half-lights the 1.5 mm next to each edge (0.57 there under a 6 mm beam), so
#: a narrower beam leaves no 4 mm voxel row of the planner's grid in full shadow.
CH8_PHANTOMS: dict[str, tuple[PhantomPrimitive, ...]] = {
    "square": (PhantomPrimitive(CH8_PHANTOM, (0.0, 0.0, -0.040), (0.010, 0.010, 0.010)),),
    "two_plates": (
        PhantomPrimitive(CH8_PHANTOM, (0.0, -0.012, -0.030), (0.014, 0.008, 0.003)),
        PhantomPrimitive(CH8_PHANTOM, (0.0, 0.012, -0.050), (0.014, 0.008, 0.003)),
    ),
    "parallel_beams": (
        PhantomPrimitive(CH8_PHANTOM, (0.0, -0.010, -0.035), (0.030, 0.005, 0.003)),
        PhantomPrimitive(CH8_PHANTOM, (0.0, 0.010, -0.035), (0.030, 0.005, 0.003)),
    ),
    "non_parallel_beams": (
        PhantomPrimitive(CH8_PHANTOM, (0.0, -0.010, -0.035), (0.030, 0.005, 0.003), (12.0, 0.0, 0.0)),
        PhantomPrimitive(CH8_PHANTOM, (0.0, 0.010, -0.045), (0.030, 0.005, 0.003), (-12.0, 8.0, 0.0)),
    ),
}


def ch8_phantom(name: str, medium: str = "soft_tissue", *, speckle_seed: int = 0,
                water_scatter: float = CH8_WATER_SCATTER) -> Phantom:
    """One of seed Fig. 8.1's phantoms (:data:`CH8_PHANTOMS`) in water or the soft-tissue-like
    medium of Table 8.1 (rigid: a phantom does not compress)."""
    if name not in CH8_PHANTOMS:
        raise ValueError(f"phantom {name!r}: one of {sorted(CH8_PHANTOMS)}")
    background = {"water": CH8_WATER, "soft_tissue": CH8_SOFT}.get(medium)
    if background is None:
        raise ValueError(f"medium {medium!r}: 'water' or 'soft_tissue'")
    return Phantom(
        background=background, boxes=CH8_PHANTOMS[name], tissues=ch8_tissues(water_scatter), speckle_seed=speckle_seed
    )
