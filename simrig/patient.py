"""A parametric lumbar-spine subject for the simulated rig (seed 6.2.1, Fig. 6.1-6.2).

Everything is a pure function of an integer seed and three subject parameters, so a sweep can
be replayed bit for bit.  Bones are implicit: each vertebra is a handful of rounded boxes in
its own frame (spinous process, laminae, articular processes with the facet joints between
neighbours, transverse processes, body) and the sacrum is a plate with a median crest.  Soft
tissue is layered below the skin (skin, subcutaneous fat, muscle) with the interspinous
ligament on the midline, which is what transverse and paramedian-sagittal views show.

Patient frame: origin on the skin midline at the S1 tubercle (the sacrum), ``y`` cranial along
the spine, ``z`` out of the back (prone; depth below the skin is ``-z``), ``x = y cross z``.
Units are metres unless a name says otherwise.

How the parameters act:

* ``height_m`` sets the vertebral spacing (about 2.15 % of height per lumbar segment) and the
  size of the vertebrae.
* ``bmi`` sets the subcutaneous fat (so the depth of the bones) and how much the spinous
  processes show on the skin (bumps that fade above BMI 28).
* ``lordosis_deg`` is the total bend of the lumbar curve between S1 and L1; it sets the dip of
  the back and the tilt of each vertebra.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import asdict, dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]
LabelArray = NDArray[np.int8]
BoolArray = NDArray[np.bool_]

#: Bone further than this below the skin does not hold the soft tissue up: the deep muscle
#: acts as a soft support of this thickness (used by the contact model and the emulator).
SUPPORT_DEPTH_M = 0.050

LEVELS: tuple[str, ...] = ("S1", "L5", "L4", "L3", "L2", "L1", "T12")
LUMBAR_LEVELS: tuple[str, ...] = ("L5", "L4", "L3", "L2", "L1")


class TissueId(IntEnum):
    """Row of :data:`TISSUES`; labels are stored as ``int8``."""

    GEL = 0
    AIR = 1
    SKIN = 2
    FAT = 3
    MUSCLE = 4
    LIGAMENT = 5
    BONE = 6
    CSF = 7


@dataclass(frozen=True)
class Tissue:
    """Acoustic properties of one tissue class.

    ``scatterer_density_mm3`` sets how many sub-resolution scatterers fill a voxel (few give
    partially developed speckle), ``scatterer_strength`` their amplitude relative to muscle.
    ``scatter_cell_m`` is the lattice the tissue-fixed scatterer field is drawn on, per patient
    axis; muscle cells are elongated along the fibres (cranio-caudal).  ``fascicle_contrast``
    (log-normal sigma) gives each fibre bundle of cross-section ``fascicle_cell_m`` its own
    brightness, constant along the fibres: the striations of a sagittal muscle view.
    """

    name: str
    impedance_mrayl: float
    sound_speed_m_s: float
    attenuation_db_cm_mhz: float
    scatterer_density_mm3: float
    scatterer_strength: float
    scatter_cell_m: tuple[float, float, float] = (1e-4, 1e-4, 1e-4)
    is_bone: bool = False
    fascicle_contrast: float = 0.0
    fascicle_cell_m: float = 8e-4


#: Literature values (Z = rho c); fat is hypoechoic, ligament hyperechoic, bone shadows by its
#: attenuation (20 dB/cm/MHz) more than by its reflection, the spinal canal (CSF) is anechoic.
TISSUES: tuple[Tissue, ...] = (
    Tissue("gel", 1.52, 1500.0, 0.02, 0.0, 0.0),
    Tissue("air", 0.0004, 343.0, 12.0, 0.0, 0.0),
    Tissue("skin", 1.65, 1600.0, 1.2, 5000.0, 1.5),
    Tissue("fat", 1.38, 1450.0, 0.5, 150.0, 0.4),
    Tissue("muscle", 1.70, 1580.0, 0.8, 5000.0, 1.0, (1e-4, 5e-4, 1e-4), fascicle_contrast=0.4, fascicle_cell_m=6e-4),
    Tissue("ligament", 1.75, 1620.0, 0.9, 5000.0, 1.8, (1e-4, 3e-4, 1e-4)),
    Tissue("bone", 7.80, 3500.0, 20.0, 5000.0, 1.0, is_bone=True),
    Tissue("csf", 1.51, 1515.0, 0.002, 0.0, 0.0),
)

# Lumbar vertebra template in its own frame (mm, for 37.5 mm spacing): origin at the tip of
# the spinous process, y cranial, z posterior.  (name, centre, half extents, rounding,
# rotation about x/y/z in degrees, bilateral).  Laminae slope deeper laterally and cranially
# (the shingles of the paramedian view).  The articular pillar is the pars plus, at each facet
# joint, the superior process of the vertebra below and the inferior process of the one above
# (built per joint from both neighbours, :data:`_FACET`); all are rounded so that a paramedian
# view shows humps.
_TEMPLATE_SPACING_M = 0.0375
_SPINOUS_HALF_Y_MM = 10.5
_LUMBAR_TEMPLATE: tuple[
    tuple[str, tuple[float, float, float], tuple[float, float, float], float, tuple[float, float, float], bool],
    ...,
] = (
    ("spinous", (0.0, 0.0, -14.0), (3.0, _SPINOUS_HALF_Y_MM, 12.5), 2.8, (0.0, 0.0, 0.0), False),
    ("spinous_tip", (0.0, 0.0, -3.0), (3.0, 5.5, 3.0), 2.8, (0.0, 0.0, 0.0), False),
    ("lamina", (9.5, -1.0, -24.0), (7.5, 9.5, 2.5), 1.5, (-20.0, 18.0, 0.0), True),
    ("pars", (14.5, 0.0, -26.5), (4.0, 6.5, 4.0), 3.5, (0.0, 0.0, 0.0), True),
    ("transverse", (27.0, 1.0, -31.0), (11.0, 4.5, 3.0), 2.0, (0.0, 0.0, 0.0), True),
    ("body", (0.0, 0.0, -62.0), (21.0, 14.0, 15.0), 4.0, (0.0, 0.0, 0.0), False),
)
# A facet joint between a lower and an upper vertebra, in the joint's frame (midway between
# their tips, ``z`` from the interpolated tip height): y in units of the segment spacing, the
# rest in template mm.  (x, y, z centre; x, y, z half extent; rounding)
_FACET_DEPTH_MM = 24.5
_FACET_X_MM = 14.5
_FACET: tuple[tuple[tuple[float, float, float], tuple[float, float, float], float], ...] = (
    ((1.0, -0.17, -1.0), (4.0, 0.21, 5.0), 4.0),  # superior articular process (lower vertebra)
    ((-1.0, 0.155, 0.5), (3.5, 0.20, 4.5), 3.5),  # inferior articular process (upper vertebra)
)
# The spinal canal between laminae and body, long enough to join its neighbours' (soft tissue:
# only where no bone is).
_CANAL = ((0.0, 0.0, -36.0), (8.0, 20.0, 8.0), 4.0)
# Sacrum in the frame of the S1 tubercle: median crest over a dorsal plate, caudal part narrower.
_SACRUM_CREST_TOP_Y_MM = 3.0
_SACRUM_TEMPLATE: tuple[
    tuple[str, tuple[float, float, float], tuple[float, float, float], float, tuple[float, float, float], bool],
    ...,
] = (
    ("crest_upper", (0.0, -12.0, -3.5), (3.5, 15.0, 3.5), 2.5, (0.0, 0.0, 0.0), False),
    ("crest_lower", (0.0, -45.0, -3.0), (3.0, 18.0, 3.0), 2.5, (0.0, 0.0, 0.0), False),
    ("plate_upper", (0.0, -8.0, -8.5), (32.0, 16.0, 3.0), 2.0, (0.0, 0.0, 0.0), False),
    ("plate_lower", (0.0, -44.0, -7.0), (20.0, 20.0, 3.0), 2.0, (0.0, 0.0, 0.0), False),
)
# Spacing of each segment relative to the mean: S1-L5, L5-L4, L4-L3, L3-L2, L2-L1, L1-T12.
_SEGMENT_FACTOR = (0.92, 1.0, 1.03, 1.03, 1.0, 0.95)
_SPACING_PER_HEIGHT = 0.0215
_SKIN_THICKNESS_M = 0.0018
_SUPRASPINOUS_M = 0.002
_LIGAMENT_HALF_WIDTH_M = 0.00175
_BUMP_SIGMA_Y_M = 0.006
_BUMP_SIGMA_X_M = 0.007
_BACK_RADIUS_M = 0.35
_SKIN_FOLLOWS_SPINE = 0.7
_TABLE_Y0_M, _TABLE_Y1_M, _TABLE_STEP_M = -0.25, 0.45, 2.5e-4
_FINE_STEP_M = 5e-5
_TILE = (16, 32)


def fat_thickness_m(bmi: float) -> float:
    """Subcutaneous fat over the lumbar spine: about 8 mm at BMI 21, 30 mm at BMI 38."""
    return max(0.002, 0.004 + 0.0013 * (bmi - 18.0))


def bump_height_m(bmi: float) -> float:
    """How far the spinous processes lift the skin: 3 mm when thin, none above BMI 28."""
    return 0.003 * min(max((28.0 - bmi) / 10.0, 0.0), 1.0)


def _rot_x(deg: float) -> FloatArray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(deg: float) -> FloatArray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(deg: float) -> FloatArray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _set_where(labels: LabelArray, value: LabelArray | np.int8, where: BoolArray) -> None:
    """``labels[where] = value`` in place, as int8 arithmetic (a few times faster than a masked copy)."""
    step = np.subtract(value, labels, dtype=np.int8)
    step *= where
    labels += step


def _arc_sag_m(y_m: FloatArray, chord_m: float, bend_deg: float) -> FloatArray:
    """Depth of a circular arc of total bend ``bend_deg`` below its chord [0, chord_m].

    Outside the chord the curve continues straight with half the end slope (the sacral hump
    caudally, the start of the thoracic kyphosis cranially).
    """
    half_angle = math.radians(bend_deg) / 2.0
    if half_angle < 1e-6 or chord_m <= 0.0:
        return np.zeros_like(y_m)
    half = chord_m / 2.0
    radius = half / math.sin(half_angle)
    yc = y_m - half
    inner = np.clip(yc, -half, half)
    sag = np.sqrt(radius * radius - inner * inner) - radius * math.cos(half_angle)
    outside = np.abs(yc) - half
    return np.where(outside > 0.0, -0.5 * math.tan(half_angle) * outside, sag)


@dataclass(frozen=True)
class SubjectParams:
    """The three knobs of a subject."""

    height_m: float
    bmi: float
    lordosis_deg: float

    def __post_init__(self) -> None:
        if not 1.2 <= self.height_m <= 2.3:
            raise ValueError(f"height_m {self.height_m} outside 1.2..2.3 m")
        if not 14.0 <= self.bmi <= 50.0:
            raise ValueError(f"bmi {self.bmi} outside 14..50")
        if not 0.0 <= self.lordosis_deg <= 80.0:
            raise ValueError(f"lordosis_deg {self.lordosis_deg} outside 0..80 degrees")


@dataclass(frozen=True)
class Vertebra:
    """One level: where its spinous process tip is and how it sits.

    ``spinous_depth_m`` is the depth of the tip below the (undeformed) skin directly above it,
    ``spinous_half_length_m`` the cranio-caudal half extent of its spinous process (the
    sacral crest for S1, measured cranially from the tubercle).
    """

    level: str
    spinous_y_m: float
    spinous_depth_m: float
    spinous_x_m: float
    tip_z_m: float
    tilt_rad: float
    scale: float
    spinous_half_length_m: float


def _subject_rng(seed: int) -> tuple[np.random.Generator, SubjectParams]:
    """The subject's generator and its default parameters, always drawn in the same order."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    height = float(np.clip(rng.normal(1.72, 0.09), 1.50, 2.00))
    bmi = float(np.clip(math.exp(rng.normal(math.log(24.0), 0.15)), 17.0, 40.0))
    lordosis = float(np.clip(rng.normal(35.0, 8.0), 15.0, 60.0))
    return rng, SubjectParams(height, bmi, lordosis)


class Patient:
    """A subject: implicit bone geometry, layered soft tissue and the tissue table."""

    tissues: tuple[Tissue, ...] = TISSUES

    def __init__(self, params: SubjectParams, *, seed: int, rng: np.random.Generator | None = None):
        if rng is None:
            rng, _ = _subject_rng(seed)
        self.seed = int(seed)
        self.params = params
        self.skin_thickness_m = _SKIN_THICKNESS_M
        self.fat_thickness_m = fat_thickness_m(params.bmi)
        self.bump_height_m = bump_height_m(params.bmi)
        #: Soft-tissue layer law p = E (exp(g s) - 1) / g of the emulator's force -> indentation;
        #: E is the effective (laterally confined) modulus of a column, stiffer than the
        #: material modulus, so that 2 N indents about 1.5 mm over a spinous process.
        self.soft_tissue_modulus_pa = 120e3
        self.soft_tissue_stiffening = 3.0

        spacing0 = _SPACING_PER_HEIGHT * params.height_m
        spacing_noise = np.clip(rng.normal(0.0, 0.035, len(_SEGMENT_FACTOR)), -0.08, 0.08)
        spacings = [spacing0 * f * (1.0 + float(n)) for f, n in zip(_SEGMENT_FACTOR, spacing_noise, strict=True)]
        y_tips = np.concatenate([[0.0], np.cumsum(spacings)])
        depth_noise = rng.normal(0.0, 0.0008, len(LEVELS))
        x_noise = np.clip(rng.normal(0.0, 0.0008, len(LEVELS)), -0.002, 0.002)
        yaw_noise = np.clip(rng.normal(0.0, 2.0, len(LEVELS)), -5.0, 5.0)
        roll_noise = np.clip(rng.normal(0.0, 2.0, len(LEVELS)), -5.0, 5.0)
        scale_noise = np.clip(rng.normal(0.0, 0.03, len(LEVELS)), -0.06, 0.06)
        self.speckle_seed = int(rng.integers(0, 2**62))
        self.spacings_m = tuple(float(s) for s in spacings)

        # Curves along y, tabulated once so that the vectorised functions are a few interps.
        chord = float(y_tips[LEVELS.index("L1")])
        self._ygrid = np.arange(_TABLE_Y0_M, _TABLE_Y1_M + _TABLE_STEP_M / 2, _TABLE_STEP_M)
        spine_sag = _arc_sag_m(self._ygrid, chord, params.lordosis_deg)
        scales = spacing0 / _TEMPLATE_SPACING_M * (1.0 + scale_noise)
        bumps = np.zeros_like(self._ygrid)
        for k, y_v in enumerate(y_tips):
            amp = self.bump_height_m * (0.5 if k == 0 else 1.0)
            bumps += amp * np.exp(-0.5 * ((self._ygrid - y_v) / (_BUMP_SIGMA_Y_M * scales[k])) ** 2)
        self._skin_base = -_SKIN_FOLLOWS_SPINE * spine_sag
        self._bump = bumps
        self._xmid = np.interp(self._ygrid, y_tips, x_noise)
        self._skin_offset = 0.0
        self._skin_offset = float(self.skin_z_m(np.array([0.0]), np.array([0.0]))[0])
        slope = np.gradient(-spine_sag, self._ygrid)

        d0 = _SKIN_THICKNESS_M + self.fat_thickness_m + _SUPRASPINOUS_M
        min_depth = _SKIN_THICKNESS_M + self.fat_thickness_m + 0.0008
        vertebrae: list[Vertebra] = []
        centres: list[FloatArray] = []
        axes: list[FloatArray] = []
        halves: list[FloatArray] = []
        roundings: list[float] = []
        owners: list[int] = []
        prim_labels: list[int] = []
        lig_floor: list[float] = []
        frames: list[FloatArray] = []
        for k, level in enumerate(LEVELS):
            y_v = float(y_tips[k])
            x_v = float(x_noise[k])
            depth = max(d0 + float(depth_noise[k]), min_depth)
            tip_z = float(self.skin_z_m(np.array([x_v]), np.array([y_v]))[0]) - depth
            tilt = math.atan(float(np.interp(y_v if k else -0.025, self._ygrid, slope)))
            scale = float(scales[k])
            rot_v = _rot_x(math.degrees(tilt)) @ _rot_z(float(yaw_noise[k])) @ _rot_y(float(roll_noise[k]))
            tip = np.array([x_v, y_v, tip_z])
            template = _SACRUM_TEMPLATE if k == 0 else _LUMBAR_TEMPLATE
            parts = [(n, c, b, r, rot, bi, int(TissueId.BONE)) for n, c, b, r, rot, bi in template]
            if k > 0:
                parts.insert(0, ("canal", *_CANAL, (0.0, 0.0, 0.0), False, int(TissueId.CSF)))
            upright = _rot_z(float(yaw_noise[k])) @ _rot_y(float(roll_noise[k]))
            for name, c_mm, b_mm, r_mm, (ax, ay, az), bilateral, label in parts:
                # The spinous process points straight back whatever the tilt, so that its tip
                # stays the most posterior point of the vertebra.
                frame = upright if name.startswith("spinous") else rot_v
                for side in (1.0, -1.0) if bilateral else (1.0,):
                    c_local = np.array([side * c_mm[0], c_mm[1], c_mm[2]]) * 1e-3 * scale
                    rot = frame @ _rot_x(ax) @ _rot_y(side * ay) @ _rot_z(side * az)
                    centres.append(tip + frame @ c_local)
                    axes.append(rot)
                    halves.append(np.array(b_mm) * 1e-3 * scale)
                    roundings.append(r_mm * 1e-3 * scale)
                    owners.append(k)
                    prim_labels.append(label)
            half_len = (_SACRUM_CREST_TOP_Y_MM if k == 0 else _SPINOUS_HALF_Y_MM) * 1e-3 * scale
            vertebrae.append(Vertebra(level, y_v, depth, x_v, tip_z, tilt, scale, half_len))
            lig_floor.append(tip_z - 0.020 * scale)
            frames.append(rot_v)
        self.vertebrae: tuple[Vertebra, ...] = tuple(vertebrae)

        # Facet joints: the processes of both neighbours, placed from both, so they meet.
        self._facets: list[tuple[str, float, float]] = []
        for k in range(1, len(vertebrae)):
            lower, upper = vertebrae[k - 1], vertebrae[k]
            d = upper.spinous_y_m - lower.spinous_y_m
            s = 0.5 * (lower.scale + upper.scale)
            rot = _rot_x(math.degrees(0.5 * (lower.tilt_rad + upper.tilt_rad)))
            y_j = lower.spinous_y_m + 0.5 * d
            z_j = 0.5 * (lower.tip_z_m + upper.tip_z_m) - _FACET_DEPTH_MM * 1e-3 * s
            x_j = 0.5 * (lower.spinous_x_m + upper.spinous_x_m)
            for side in (1.0, -1.0):
                for (cx, cy, cz), (bx, by, bz), r_mm in _FACET:
                    local = np.array([side * (_FACET_X_MM + cx) * 1e-3 * s, cy * d, cz * 1e-3 * s])
                    centres.append(np.array([x_j, y_j, z_j]) + rot @ local)
                    axes.append(rot)
                    halves.append(np.array([bx * 1e-3 * s, by * d, bz * 1e-3 * s]))
                    roundings.append(r_mm * 1e-3 * s)
                    owners.append(k - 1)
                    prim_labels.append(int(TissueId.BONE))
            self._facets.append((f"{upper.level}-{lower.level}", y_j, _FACET_X_MM * 1e-3 * s))
        lig = np.interp(self._ygrid, y_tips, lig_floor)
        table = np.stack([self._skin_base - self._skin_offset, self._bump, self._xmid, lig])
        fine_y = np.arange(_TABLE_Y0_M, _TABLE_Y1_M + _FINE_STEP_M / 2, _FINE_STEP_M)
        self._fine_table = np.stack([np.interp(fine_y, self._ygrid, row) for row in table]).astype(np.float32)
        # The same, one row per y: what tissue_labels_xyz looks up (one gather for all four).
        self._fine_rows = np.ascontiguousarray(self._fine_table.T)

        self._centres = np.array(centres, dtype=np.float32)
        self._axes = np.array(axes, dtype=np.float32)
        half = np.array(halves)
        rnd = np.array(roundings)
        self._limits = (half - rnd[:, None]).astype(np.float32)
        self._r2 = (rnd * rnd).astype(np.float32)
        extent = np.einsum("pij,pj->pi", np.abs(np.array(axes)), half)
        self._lo = (np.array(centres) - extent - 1e-5).astype(np.float32)
        self._hi = (np.array(centres) + extent + 1e-5).astype(np.float32)
        self._owner = np.array(owners)
        # Soft primitives first so that bone, evaluated later, overrides them.
        self._prim_label = np.array(prim_labels, dtype=np.int8)
        order = np.argsort(self._prim_label == TissueId.BONE, kind="stable")
        self._order = order
        self._bone_prims = np.flatnonzero(self._prim_label == TissueId.BONE)

    # ----------------------------------------------------------------------------- builders

    @classmethod
    def from_seed(
        cls,
        seed: int,
        *,
        height_m: float | None = None,
        bmi: float | None = None,
        lordosis_deg: float | None = None,
    ) -> Patient:
        """A subject drawn from ``seed``; any parameter given overrides the drawn one.

        Overriding a parameter leaves every other random choice (per-vertebra variation,
        speckle) unchanged, so two subjects differing in one knob differ only by it.
        """
        rng, drawn = _subject_rng(seed)
        params = SubjectParams(
            drawn.height_m if height_m is None else float(height_m),
            drawn.bmi if bmi is None else float(bmi),
            drawn.lordosis_deg if lordosis_deg is None else float(lordosis_deg),
        )
        return cls(params, seed=seed, rng=rng)

    # ----------------------------------------------------------------------------- surfaces

    def skin_z_m(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        """Height of the undeformed skin above the patient origin, vectorised over (x, y)."""
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        base = np.interp(y, self._ygrid, self._skin_base)
        bump = np.interp(y, self._ygrid, self._bump)
        dx = x - np.interp(y, self._ygrid, self._xmid)
        z = base + bump * np.exp(-0.5 * (dx / _BUMP_SIGMA_X_M) ** 2) - x * x / (2.0 * _BACK_RADIUS_M)
        return np.asarray(z - self._skin_offset, dtype=np.float64)

    def bone_depth_m(self, x_m: ArrayLike, y_m: ArrayLike, *, max_depth_m: float = 0.12) -> FloatArray:
        """Depth from the skin down (-z) to the first bone; ``inf`` where none within reach.

        Marches down in 0.47 mm steps (every bone part is thicker than 2.5 mm) and bisects the
        entry to 2 um.  Rays are sorted into 4 mm cells first so that the bone culling works
        on compact bundles, and done 4096 at a time.
        """
        x, y = np.broadcast_arrays(np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64))
        shape = x.shape
        xf, yf = x.ravel(), y.ravel()
        cell = np.floor((xf - xf.min(initial=0.0)) / 0.004) * 1e6 + np.floor((yf - yf.min(initial=0.0)) / 0.004)
        order = np.argsort(cell, kind="stable")
        out = np.empty(xf.size)
        for start in range(0, xf.size, 4096):
            rays = order[start : start + 4096]
            out[rays] = self._bone_depth_sorted(xf[rays], yf[rays], max_depth_m)
        return np.asarray(out.reshape(shape), dtype=np.float64)

    def _bone_depth_sorted(self, xf: FloatArray, yf: FloatArray, max_depth_m: float) -> FloatArray:
        z0 = self.skin_z_m(xf, yf)
        n_steps = 256
        step = max_depth_m / n_steps
        depths = step * np.arange(1, n_steps + 1)
        shape2 = (xf.size, n_steps)
        px = np.broadcast_to(xf.astype(np.float32)[:, None], shape2).copy()
        py = np.broadcast_to(yf.astype(np.float32)[:, None], shape2).copy()
        pz = (z0[:, None] - depths[None, :]).astype(np.float32)
        inside = self._bone_inside(px, py, pz)
        hit = inside.any(axis=1)
        first = np.argmax(inside, axis=1)
        lo = first * step
        hi = (first + 1) * step
        x32, y32 = xf.astype(np.float32), yf.astype(np.float32)
        for _ in range(8):
            mid = 0.5 * (lo + hi)
            bone = self._bone_inside(x32, y32, (z0 - mid).astype(np.float32))
            hi = np.where(bone, mid, hi)
            lo = np.where(bone, lo, mid)
        return np.asarray(np.where(hit, hi, np.inf), dtype=np.float64)

    def soft_tissue_thickness_m(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        """Compressible tissue over bone, capped at :data:`SUPPORT_DEPTH_M` where bone is deep."""
        return np.minimum(self.bone_depth_m(x_m, y_m), SUPPORT_DEPTH_M)

    # ----------------------------------------------------------------------------- labels

    def tissue_labels(self, points_m: ArrayLike) -> LabelArray:
        """Tissue (a :class:`TissueId`) at each point of an ``(..., 3)`` array."""
        pts = np.asarray(points_m, dtype=np.float32)
        return self.tissue_labels_xyz(pts[..., 0], pts[..., 1], pts[..., 2])

    def tissue_labels_xyz(self, x_m: ArrayLike, y_m: ArrayLike, z_m: ArrayLike) -> LabelArray:
        """:meth:`tissue_labels` for coordinates given as three arrays of one shape.

        Points laid out as a 2-D grid (an image: ``(lines, samples)``) are culled in tiles,
        which is what makes a frame cheap; any layout gives the same labels.
        """
        xb, yb, zb = np.broadcast_arrays(x_m, y_m, z_m)
        shape = xb.shape
        if not shape:
            return self.tissue_labels_xyz(xb.reshape(1), yb.reshape(1), zb.reshape(1)).reshape(shape)
        x, y, z = (np.asarray(c, dtype=np.float32, order="C") for c in (xb, yb, zb))
        # The curves at each point's y, all four in one lookup (skin base, bump, midline x,
        # ligament floor: the columns of _fine_rows).
        curves = np.take(self._fine_rows, self._curve_rows(y), axis=0, mode="wrap")  # rows clipped in range
        dx = np.subtract(x, curves[..., 2])
        # Skin: the lordotic curve, the spinous bumps, the rounded back.
        if self.bump_height_m > 0.0:
            bump = dx * dx
            bump *= np.float32(-0.5 / _BUMP_SIGMA_X_M**2)
            np.exp(bump, out=bump)
            bump *= curves[..., 1]
            depth = np.add(curves[..., 0], bump, out=bump)
        else:
            depth = curves[..., 0].copy()
        back = x * x
        back *= np.float32(0.5 / _BACK_RADIUS_M)
        depth -= back
        depth -= z
        fat_bottom = np.float32(self.skin_thickness_m + self.fat_thickness_m)
        # MUSCLE=4, FAT=3, SKIN=2, AIR=1: count the layer boundaries above the point.
        labels = np.full(depth.shape, TissueId.MUSCLE, dtype=np.int8)
        below = np.less(depth, fat_bottom, out=np.empty(depth.shape, dtype=bool))
        labels -= below.view(np.int8)
        labels -= np.less(depth, np.float32(self.skin_thickness_m), out=below).view(np.int8)
        labels -= np.less(depth, 0.0, out=below).view(np.int8)
        # Interspinous ligament: the midline strip below the fat, down to the laminae.
        near = np.flatnonzero((np.abs(dx) < _LIGAMENT_HALF_WIDTH_M).ravel())
        if near.size:
            floor = curves.reshape(-1, 4)[near, 3]
            lig = (z.ravel()[near] > floor) & (depth.ravel()[near] >= fat_bottom)
            labels.reshape(-1)[near[lig]] = TissueId.LIGAMENT
        solid = self._primitive_labels(x, y, z, self._order)
        # Bone and canal replace the soft layers below the skin, never the air above it.
        np.greater_equal(depth, 0.0, out=below)
        below &= solid > 0
        _set_where(labels, solid, below)
        return labels

    def _curve_rows(self, y: Float32Array) -> NDArray[np.int32]:
        """Row of the 0.05 mm curve tables nearest to each ``y``."""
        t = (y - np.float32(_TABLE_Y0_M)) * np.float32(1.0 / _FINE_STEP_M) + np.float32(0.5)
        np.clip(t, 0.0, np.float32(self._fine_table.shape[1] - 1), out=t)
        return t.astype(np.int32)

    def _bone_inside(self, x: Float32Array, y: Float32Array, z: Float32Array) -> BoolArray:
        """Whether each point lies inside any bone primitive."""
        return self._primitive_labels(x, y, z, self._bone_prims) > 0

    def _primitive_labels(
        self, x: Float32Array, y: Float32Array, z: Float32Array, prims: NDArray[np.intp]
    ) -> LabelArray:
        """Label of the last of ``prims`` containing each point (0: none), culled per tile.

        The points are viewed as a 2-D grid cut into tiles; each primitive is tested only on
        the rectangle of tiles that may meet it (see :meth:`_tiles_meeting`).  The three
        coordinates are stacked so that each step of a test is one numpy call for all three.
        """
        shape = x.shape
        n_b = shape[-1] if len(shape) >= 1 else 1
        n_a = x.size // max(n_b, 1)
        ta, tb = min(n_a, _TILE[0]), min(n_b, _TILE[1])
        pad_a, pad_b = (-n_a) % ta, (-n_b) % tb
        ga, gb = (n_a + pad_a) // ta, (n_b + pad_b) // tb
        pts = np.empty((3, ga * ta, gb * tb), dtype=np.float32)
        for c, arr in enumerate((x, y, z)):
            g = arr.reshape(n_a, n_b)
            if pad_a or pad_b:
                g = np.pad(g, ((0, pad_a), (0, pad_b)), mode="edge")
            pts[c] = g
        # Tile bounds: across the rows of a tile first (whole contiguous rows), then along them.
        across = pts.reshape(3, ga, ta, gb * tb)
        lo = across.min(axis=2).reshape(3, ga, gb, tb).min(axis=3)
        hi = across.max(axis=2).reshape(3, ga, gb, tb).max(axis=3)
        out = np.zeros((ga * ta, gb * tb), dtype=np.int8)
        hit = self._tiles_meeting(prims, lo, hi)
        rows_hit, cols_hit = np.asarray(hit.any(axis=2)), np.asarray(hit.any(axis=1))
        r0, r1 = rows_hit.argmax(axis=1), ga - rows_hit[:, ::-1].argmax(axis=1)
        c0, c1 = cols_hit.argmax(axis=1), gb - cols_hit[:, ::-1].argmax(axis=1)
        for k in np.flatnonzero(rows_hit.any(axis=1)):
            p = int(prims[k])
            a = slice(int(r0[k]) * ta, int(r1[k]) * ta)
            b = slice(int(c0[k]) * tb, int(c1[k]) * tb)
            _set_where(out[a, b], self._prim_label[p], self._inside_primitive(p, pts[:, a, b]))
        return np.ascontiguousarray(out[:n_a, :n_b]).reshape(shape)

    def _tiles_meeting(self, prims: NDArray[np.intp], lo: Float32Array, hi: Float32Array) -> BoolArray:
        """``(prims, tiles_a, tiles_b)``: whether a tile with corners ``lo``, ``hi`` (``(3, a, b)``)
        may meet each primitive.

        Conservative (a tile that meets is never culled): bounding boxes, then the tile's
        bounding sphere against the primitive's box in the primitive's frame, with 10 um to spare
        for float32 rounding.  Primitives away from the whole grid are dropped first, so the
        per-tile tests run on the few that are near.
        """
        ga, gb = lo.shape[1:]
        hit = np.zeros((prims.size, ga, gb), dtype=bool)
        t_lo, t_hi = lo.reshape(3, -1).T, hi.reshape(3, -1).T  # (tiles, 3)
        p_lo, p_hi = self._lo[prims], self._hi[prims]
        meets = (p_lo <= t_hi.max(axis=0)) & (p_hi >= t_lo.min(axis=0))
        near = np.flatnonzero(meets[:, 0] & meets[:, 1] & meets[:, 2])
        if near.size == 0:
            return hit
        p = prims[near]
        ok = (t_lo <= p_hi[near, None, :]) & (t_hi >= p_lo[near, None, :])  # (near, tiles, 3)
        centre = 0.5 * (t_lo.astype(np.float64) + t_hi)
        radius = 0.5 * np.sqrt(np.square(t_hi.astype(np.float64) - t_lo).sum(axis=1)) + 1e-5
        centres, axes, half = self._cull_boxes
        local = np.abs(np.matmul(centre[None] - centres[p, None, :], axes[p]))
        local -= half[p, None, :]
        ok &= local <= radius[None, :, None]
        hit[near] = (ok[..., 0] & ok[..., 1] & ok[..., 2]).reshape(near.size, ga, gb)
        return hit

    @functools.cached_property
    def _cull_boxes(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Centres, axes and half extents of the primitives in float64, for :meth:`_tiles_meeting`."""
        half = self._limits.astype(np.float64) + np.sqrt(self._r2.astype(np.float64))[:, None]
        return self._centres.astype(np.float64), self._axes.astype(np.float64), half

    def _inside_primitive(self, p: int, pts: Float32Array) -> BoolArray:
        """Rounded box test of points stacked as ``(3, ...)``: inside iff the distance to the
        inner box is below the rounding.  Stacked, each step is one numpy call for all axes.

        The arithmetic is that of a per-axis loop: local coordinate ``a`` is
        ``dx r[0, a] + dy r[1, a] + dz r[2, a]`` (in that order), the squared distances are
        summed over the axes in order, so stacking changes no bit.  The distance beyond the
        inner box, ``max(v, 0)`` of ``v = |local| - limit``, is taken doubled as ``v + |v|``
        (exact; numpy's maximum against a scalar is several times slower than an add), so
        the sum is compared with ``4 r^2`` (scaling by 4 is exact too).
        """
        lead = (slice(None),) + (None,) * (pts.ndim - 1)
        d = pts - self._centres[p][lead]
        rot = self._axes[p]
        local = d[0] * rot[0][lead]
        part = d[1] * rot[1][lead]
        local += part
        np.multiply(d[2], rot[2][lead], out=part)
        local += part
        np.abs(local, out=local)
        local -= self._limits[p][lead]
        local += np.abs(local, out=part)
        local *= local
        total = np.add(local[0], local[1], out=part[0])
        total += local[2]
        return np.less(total, np.float32(4.0) * self._r2[p], out=np.empty(total.shape, dtype=bool))

    # ----------------------------------------------------------------------------- truth

    def vertebra_at(self, x_m: float, y_m: float) -> tuple[bool, str | None]:
        """Level nearest to ``y_m`` and whether a spinous process (or sacral crest) lies there."""
        del x_m  # the classification of seed Dataset I depends on the level along the spine only
        for v in self.vertebrae[1:]:
            if abs(y_m - v.spinous_y_m) <= v.spinous_half_length_m:
                return True, v.level
        sacrum = self.vertebrae[0]
        if -0.09 <= y_m <= sacrum.spinous_y_m + sacrum.spinous_half_length_m:
            return True, sacrum.level
        nearest = min(self.vertebrae, key=lambda v: abs(v.spinous_y_m - y_m))
        return False, nearest.level

    def ground_truth(self) -> dict[str, Any]:
        """Levels, spinous-process and gap positions: what a level-counting run is scored on."""
        vs = self.vertebrae
        gaps = []
        facets = [{"name": n, "y_m": y, "x_m": [x, -x]} for n, y, x in self._facets]
        for lower, upper in itertools.pairwise(vs):
            top = lower.spinous_y_m + lower.spinous_half_length_m
            bottom = upper.spinous_y_m - upper.spinous_half_length_m
            name = f"{upper.level}-{lower.level}"
            gaps.append({"name": name, "caudal": lower.level, "cranial": upper.level, "y_m": 0.5 * (top + bottom)})
        return {
            "seed": self.seed,
            "params": asdict(self.params),
            "levels": [v.level for v in vs],
            "spinous_y_m": {v.level: v.spinous_y_m for v in vs},
            "spinous_x_m": {v.level: v.spinous_x_m for v in vs},
            "spinous_depth_m": {v.level: v.spinous_depth_m for v in vs},
            "spacing_m": list(self.spacings_m),
            "gaps": gaps,
            "facet_joints": facets,
            "skin_thickness_m": self.skin_thickness_m,
            "fat_thickness_m": self.fat_thickness_m,
            "bump_height_m": self.bump_height_m,
        }
