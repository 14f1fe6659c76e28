"""A parametric lumbar-spine subject for the simulated rig (seed 6.2.1, Fig. 6.1-6.2).

Everything is a pure function of an integer seed (and optional overrides of the three knobs of
:class:`SubjectParams`), so a sweep can be replayed bit for bit.  The pieces live in
``simrig.anatomy``: who the subject is (``population``: height, BMI, fat given BMI, size given
height, lordosis, acoustics, each drawn independently within published ranges), its bones and
canal (``vertebra``: per vertebra a spinous process, laminae, articular processes with the facet
joints, pedicles, transverse processes, body and disc; the canal with epidural fat, dura, CSF
and the ligamentum flavum; the sacrum with its median crest), the soft tissue (``soft_tissue``:
skin, fat with septa, thoracolumbar fascia, multifidus and erector spinae compartments,
supraspinous/interspinous ligaments) and the tissue table (``tissues``).  This module assembles
them and answers what the emulator (``simrig.ultrasound.Medium``) and the contact model
(``simrig.tissue_contact.TissueSurface``) ask.

Patient frame: origin on the skin midline at the S1 tubercle (the sacrum), ``y`` cranial along
the spine, ``z`` out of the back (prone; depth below the skin is ``-z``), ``x = y cross z``.
Units are metres unless a name says otherwise.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from simrig.anatomy.population import SubjectDraw, SubjectParams, draw_subject, fat_thickness_m
from simrig.anatomy.primitives import PrimitiveSet, set_where
from simrig.anatomy.soft_tissue import COLUMNS, LayerParams, SoftTissue
from simrig.anatomy.tissues import TISSUES, Tissue, TissueId, subject_tissues
from simrig.anatomy.vertebra import (
    LEVELS,
    LUMBAR_LEVELS,
    Placement,
    Spine,
    VertebraShape,
    draw_spine,
    joint_solids,
    lumbar_solids,
    rot_x,
    rot_y,
    rot_z,
    sacrum_solids,
)

__all__ = [
    "LEVELS",
    "LUMBAR_LEVELS",
    "SUPPORT_DEPTH_M",
    "TISSUES",
    "Patient",
    "SubjectDraw",
    "SubjectParams",
    "Tissue",
    "TissueId",
    "Vertebra",
    "draw_subject",
    "fat_thickness_m",
    "skin_bump_m",
    "tip_covers",
]

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]
LabelArray = NDArray[np.int8]
BoolArray = NDArray[np.bool_]

#: Bone further than this below the skin does not hold the soft tissue up: the deep muscle
#: acts as a soft support of this thickness (used by the contact model and the emulator).
SUPPORT_DEPTH_M = 0.050

_LIGAMENT_HALF_WIDTH_M = 0.0025  # the interspinous ligament fills most of the 6-9 mm between processes
_BUMP_SIGMA_X_M = 0.007
_BACK_RADIUS_M = 0.35
_SKIN_FOLLOWS_SPINE = 0.7
_TABLE_Y0_M, _TABLE_Y1_M, _TABLE_STEP_M = -0.25, 0.45, 2.5e-4
_FINE_STEP_M = 5e-5
_MARCH_STEP_M = 0.12 / 256
# Multifidus width at the fascia per level (mm, S1..T12) before the subject's factor.
_MULTIFIDUS_X_MM = (36.0, 34.0, 30.0, 26.0, 22.0, 19.0, 17.0)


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


PROMINENCE_LIMITS_M = (-0.004, 0.007)


def spinous_prominence_offsets_m(spine: Spine) -> tuple[float, ...]:
    """How much deeper each tip lies than a tip of the subject's mean lumbar spinous length.

    The vertebral bodies follow the smooth lordotic curve and each tip stands its own spinous
    length (tip to canal) behind its body, while the skin stays smooth over them: a short process
    ends deeper under more soft tissue and lifts the skin less.  L5's is the shortest (24 mm
    against 27-28 mm for L1-L4, Panjabi et al. 1992), which is why the seed found L5 "less
    prominent" and often missing from the force signal (ch. 6.3.2); the per-vertebra spread of
    the length (CV 0.09) makes any level of a subject weaker or stronger.  S1 (the sacral crest,
    not a spinous process) keeps 0.  Clipped to ``PROMINENCE_LIMITS_M``.
    """
    lumbar = [k for k, level in enumerate(LEVELS) if level in ("L1", "L2", "L3", "L4", "L5")]
    lengths_m = [1e-3 * spine.shapes[k].spinous_length_mm * spine.scales[k] for k in range(len(LEVELS))]
    mean_m = float(np.mean([lengths_m[k] for k in lumbar]))
    lo, hi = PROMINENCE_LIMITS_M
    return tuple(0.0 if k == 0 else float(np.clip(mean_m - lengths_m[k], lo, hi)) for k in range(len(LEVELS)))


#: Relief of a lumbar spinous tip of the subject's mean length above the line of the
#: interspinous saddles beside it: how far the skin would rise over it with no soft tissue in
#: between.  Argued estimate, drawn per subject: the supraspinous ligament spans tip to tip a few
#: millimetres above the interspinous ligament, and over lean backs the lumbar tips show as 2-3 mm
#: bumps of the skin (what the rig's former rule gave under 8 mm of fat) under about 10 mm of cover.
TIP_RELIEF_RANGE_M = (0.004, 0.006)
#: Width (Gaussian sigma) of the soft cover's low-pass per metre of cover.  Argued estimate,
#: range 0.4-0.8: the free surface of an elastic layer over a rigid relief of wavenumber k
#: follows it by about kh / sinh(kh) = 1 - (kh)^2 / 6 + ..., a Gaussian blur of sigma
#: h / sqrt(3) = 0.58 h to second order; the incompressible fat keeps the bump's area, so the
#: bump grows wider and lower under thicker cover.
COVER_SPREAD_PER_M = 0.58
#: A spinous tip's crown as a Gaussian relief: sigma = this x the process's cranio-caudal
#: height (the tip solid is 0.7 x that height long, and a rounded crown of half-length a is
#: about a Gaussian of sigma a / 2).
TIP_SIGMA_PER_HEIGHT = 0.175
#: Extra soft tissue over the L5 tip, drawn per subject (uniform).  Argued estimate from the
#: anatomy of the lumbosacral junction: the supraspinous ligament usually ends at L4 (73 %) or
#: L5 (22 %) (Heylings 1978, J Anat 125:127), and L5-S1 is bridged instead by the thick erector
#: spinae aponeurosis and multifidus tendons of the thoracolumbar composite (Bogduk & Macintosh
#: 1984; Willard et al. 2012, J Anat 221:507), with the lumbosacral fat in the hollow between the
#: posterior iliac spines; 0-4 mm more than over L1-L4 is taken.
L5_EXTRA_COVER_RANGE_M = (0.0, 0.004)


def skin_bump_m(relief_m: float, tip_sigma_m: float, cover_m: float) -> tuple[float, float]:
    """Height and width (Gaussian sigma, along the spine) of the skin bump over a spinous tip.

    A tip standing ``relief_m`` proud of its neighbours' interspinous saddles, with a crown of
    Gaussian width ``tip_sigma_m``, under ``cover_m`` of soft tissue (skin to tip): the cover
    blurs the relief with sigma ``COVER_SPREAD_PER_M * cover_m`` and keeps its area, so a small
    rounded tip under thick tissue makes a low, wide bump and one under a thin cover a sharp one.
    """
    if tip_sigma_m <= 0.0 or cover_m < 0.0:
        raise ValueError(f"tip_sigma_m must be positive and cover_m non-negative, got {tip_sigma_m}, {cover_m}")
    sigma = math.hypot(tip_sigma_m, COVER_SPREAD_PER_M * cover_m)
    return max(relief_m, 0.0) * tip_sigma_m / sigma, sigma


@dataclass(frozen=True)
class TipCovers:
    """Per level (``LEVELS`` order): the tip's depth below the skin, the extra cover in it, and
    the skin bump over it; ``relief_m`` the subject's drawn relief of a mean-length tip."""

    relief_m: float
    extra_cover_m: tuple[float, ...]
    depths_m: tuple[float, ...]
    bump_heights_m: tuple[float, ...]
    bump_sigmas_m: tuple[float, ...]


def tip_covers(draw: SubjectDraw, spine: Spine) -> TipCovers:
    """How deep each tip lies and how it lifts the skin (:func:`skin_bump_m`), from the subject's
    draws: skin, fat and supraspinous ligament, the per-level depth scatter, the prominence
    offsets, and the relief and L5's extra cover from their own stream (so nothing else moves)."""
    cover_rng = np.random.default_rng([draw.geometry_seed, 2])
    relief_m = float(cover_rng.uniform(*TIP_RELIEF_RANGE_M))
    l5_extra = float(cover_rng.uniform(*L5_EXTRA_COVER_RANGE_M))
    extra = tuple(l5_extra if level == "L5" else 0.0 for level in LEVELS)
    offsets = spinous_prominence_offsets_m(spine)
    d0 = draw.skin_thickness_m + draw.fat_thickness_m + draw.supraspinous_m
    min_depth = draw.skin_thickness_m + draw.fat_thickness_m + 0.0008
    depths = tuple(max(d0 + spine.depth_noise_m[k] + offsets[k] + extra[k], min_depth) for k in range(len(LEVELS)))
    heights, sigmas = [], []
    for k in range(len(LEVELS)):
        # S1: the median crest's tubercle stands about half as proud as a lumbar tip.
        relief = 0.5 * relief_m if k == 0 else relief_m - offsets[k]
        tip_sigma = TIP_SIGMA_PER_HEIGHT * 1e-3 * spine.shapes[k].spinous_height_mm * spine.scales[k]
        amp, sigma = skin_bump_m(relief, tip_sigma, depths[k])
        heights.append(amp)
        sigmas.append(sigma)
    return TipCovers(relief_m, extra, depths, tuple(heights), tuple(sigmas))


@dataclass(frozen=True)
class Vertebra:
    """One level: where its spinous process tip is and how it sits.

    ``spinous_depth_m`` is the depth of the tip below the (undeformed) skin directly above it,
    ``spinous_half_length_m`` the cranio-caudal half extent of its spinous process (the
    sacral crest for S1, measured cranially from the tubercle); ``scale`` the subject's size
    factor, ``shape`` the drawn dimensions (``simrig.anatomy.vertebra``).
    """

    level: str
    spinous_y_m: float
    spinous_depth_m: float
    spinous_x_m: float
    tip_z_m: float
    tilt_rad: float
    scale: float
    spinous_half_length_m: float
    shape: VertebraShape | None = None


class Patient:
    """A subject: implicit bone geometry, layered soft tissue and its own tissue table."""

    def __init__(self, params: SubjectParams, *, seed: int, draw: SubjectDraw | None = None):
        draw = replace(draw_subject(seed) if draw is None else draw, params=params)
        self.seed = int(seed)
        self.params = params
        self.draw = draw
        self.female = draw.female
        self.tissues: tuple[Tissue, ...] = subject_tissues(draw.acoustics)
        self.skin_thickness_m = draw.skin_thickness_m
        self.fat_thickness_m = draw.fat_thickness_m
        #: Soft-tissue layer law p = E (exp(g s) - 1) / g of the emulator's force -> indentation;
        #: E is the effective (laterally confined) modulus of a column, stiffer than the
        #: material modulus, so that 2 N indents about 1.5 mm over a spinous process.
        self.soft_tissue_modulus_pa = 120e3
        self.soft_tissue_stiffening = 3.0
        self.speckle_seed = draw.speckle_seed
        spine = draw_spine(draw)
        self.spine: Spine = spine
        self.spacings_m = spine.spacings_m
        soft_rng = np.random.default_rng([draw.geometry_seed, 1])

        # Curves along y, tabulated once so that the vectorised functions are a few interps.
        y_tips = np.array(spine.tip_y_m)
        chord = float(y_tips[LEVELS.index("L1")])
        self._ygrid = np.arange(_TABLE_Y0_M, _TABLE_Y1_M + _TABLE_STEP_M / 2, _TABLE_STEP_M)
        spine_sag = _arc_sag_m(self._ygrid, chord, params.lordosis_deg)
        s_mm = [1e-3 * s for s in spine.scales]  # metres per reference millimetre, per level
        self.prominence_offsets_m = spinous_prominence_offsets_m(spine)
        tips = tip_covers(draw, spine)
        self.tip_relief_m = tips.relief_m
        #: Soft tissue over each tip beyond the subject's skin, fat and supraspinous ligament.
        self.extra_cover_m = tips.extra_cover_m
        tip_depths = tips.depths_m
        bumps = np.zeros_like(self._ygrid)
        for y_v, amp, sigma in zip(y_tips, tips.bump_heights_m, tips.bump_sigmas_m, strict=True):
            bumps += amp * np.exp(-0.5 * ((self._ygrid - y_v) / sigma) ** 2)
        amps = tips.bump_heights_m
        #: Height of the skin bump over each tip (``LEVELS`` order).
        self.tip_bump_heights_m = tuple(amps)
        self.bump_height_m = amps[LEVELS.index("L3")]
        self._skin_base = -_SKIN_FOLLOWS_SPINE * spine_sag
        self._bump = bumps
        self._xmid = np.interp(self._ygrid, y_tips, spine.tip_x_m)
        self._skin_offset = 0.0
        self._skin_offset = float(self.skin_z_m(np.array([0.0]), np.array([0.0]))[0])
        slope = np.gradient(-spine_sag, self._ygrid)

        vertebrae: list[Vertebra] = []
        places: list[Placement] = []
        for k, level in enumerate(LEVELS):
            y_v, x_v = float(y_tips[k]), spine.tip_x_m[k]
            depth = tip_depths[k]
            tip_z = float(self.skin_z_m(np.array([x_v]), np.array([y_v]))[0]) - depth
            tilt = math.atan(float(np.interp(y_v if k else -0.025, self._ygrid, slope)))
            upright = rot_z(spine.yaw_deg[k]) @ rot_y(spine.roll_deg[k])
            tilted = rot_x(math.degrees(tilt)) @ upright
            h = 1e-3
            skin_slope = float(np.diff(self.skin_z_m(np.array([x_v, x_v]), np.array([y_v - h, y_v + h])))[0]) / (2 * h)
            crown = rot_x(math.degrees(math.atan(skin_slope))) @ upright
            places.append(Placement(level, np.array([x_v, y_v, tip_z]), tilted, upright, s_mm[k], crown))
            shape = spine.shapes[k]
            half_len = (6.0 if k == 0 else 0.45 * shape.spinous_height_mm) * s_mm[k]
            vertebrae.append(Vertebra(level, y_v, depth, x_v, tip_z, tilt, spine.scales[k], half_len, shape))
        self.vertebrae: tuple[Vertebra, ...] = tuple(vertebrae)

        prims = sacrum_solids(places[0], spine.shapes[0], soft_rng, spine.epidural_mm[0])
        for k in range(1, len(LEVELS)):
            longer = max(spine.spacings_m[k - 1], spine.spacings_m[min(k, len(spine.spacings_m) - 1)])
            reach_mm = 0.25 * longer / s_mm[k] + 5.0
            prims += lumbar_solids(places[k], spine.shapes[k], spine.epidural_mm[k], reach_mm)
        self._facets: list[tuple[str, float, float]] = []
        for k in range(1, len(LEVELS)):
            lower, upper = places[k - 1], places[k]
            prims += joint_solids(lower, upper, spine.shapes[k - 1], spine.shapes[k], spine.flavum_thickness_mm[k - 1],
                                  0.5 * (spine.epidural_mm[k - 1] + spine.epidural_mm[k]))
            fx_mm = 0.5 * (spine.shapes[k - 1].facet_x_mm + spine.shapes[k].facet_x_mm) + 0.5
            fx = fx_mm * 0.5 * (s_mm[k - 1] + s_mm[k])
            self._facets.append((f"{upper.level}-{lower.level}", 0.5 * (lower.tip_m[1] + upper.tip_m[1]), fx))
        self.solids = PrimitiveSet(prims)
        self._bone_prims = self.solids.where(int(TissueId.BONE))

        # Soft-tissue tables along y (see simrig.anatomy.soft_tissue.COLUMNS).
        # The interspinous ligament reaches down to the canal; the flavum (a solid) overrides its foot.
        lig_floor = [v.tip_z_m - s.spinous_length_mm * m for v, s, m in zip(vertebrae, spine.shapes, s_mm, strict=True)]
        deep = [v.spinous_depth_m + (s.spinous_length_mm + 8.0) * m
                for v, s, m in zip(vertebrae, spine.shapes, s_mm, strict=True)]
        mf_factor = float(soft_rng.uniform(0.75, 1.25))
        mf_x = [mf_factor * w * m for w, m in zip(_MULTIFIDUS_X_MM, s_mm, strict=True)]
        es_x = float(soft_rng.uniform(0.060, 0.080)) * spine.scales[3]
        fat = self.fat_thickness_m
        # Fat septa: a superficial one at 30-50 % of the fat, a deeper one parallel to it at 60-80 %.
        frac1, frac2 = float(soft_rng.uniform(0.30, 0.50)), float(soft_rng.uniform(0.60, 0.80))
        amp = float(soft_rng.uniform(0.0003, 0.0010))
        wavelength = float(soft_rng.uniform(0.025, 0.060))
        phase = float(soft_rng.uniform(0.0, 2.0 * math.pi))
        wave = np.clip(amp * np.sin(2.0 * math.pi * self._ygrid / wavelength + phase), -0.2 * fat, 0.2 * fat)
        septum1 = self.skin_thickness_m + frac1 * fat + wave if fat >= 0.006 else np.full_like(self._ygrid, np.inf)
        septum2_below = (frac2 - frac1) * fat if fat >= 0.012 else math.inf
        table = np.stack([
            self._skin_base - self._skin_offset,
            self._bump,
            self._xmid,
            np.interp(self._ygrid, y_tips, lig_floor),
            septum1,
            np.interp(self._ygrid, y_tips, mf_x),
            np.interp(self._ygrid, y_tips, deep),
        ])
        assert table.shape[0] == len(COLUMNS)
        fine_y = np.arange(_TABLE_Y0_M, _TABLE_Y1_M + _FINE_STEP_M / 2, _FINE_STEP_M)
        fine = np.stack([np.interp(fine_y, self._ygrid, row) for row in table]).astype(np.float32)
        layers = LayerParams(
            skin_m=self.skin_thickness_m,
            fat_m=self.fat_thickness_m,
            fascia_m=float(soft_rng.uniform(0.0008, 0.0015)),
            septum_half_m=float(soft_rng.uniform(0.00015, 0.0003)),
            multifidus_slope=float(soft_rng.uniform(0.25, 0.45)),
            ligament_half_width_m=_LIGAMENT_HALF_WIDTH_M,
            bump_sigma_x_m=_BUMP_SIGMA_X_M,
            back_radius_m=_BACK_RADIUS_M,
            erector_x_m=es_x,
            septum2_below_m=septum2_below,
        )
        self.soft = SoftTissue(layers, _TABLE_Y0_M, _FINE_STEP_M, fine)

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

        Overriding a parameter leaves every other random choice (fat residual, bone shapes,
        acoustics, speckle) unchanged, so two subjects differing in one knob differ only by it
        and what depends on it.
        """
        draw = draw_subject(seed, height_m=height_m, bmi=bmi, lordosis_deg=lordosis_deg)
        return cls(draw.params, seed=seed, draw=draw)

    # ----------------------------------------------------------------------------- surfaces

    def skin_z_m(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        """Height of the undeformed skin above the patient origin, vectorised over (x, y)."""
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        base = np.interp(y, self._ygrid, self._skin_base)
        bump = np.interp(y, self._ygrid, self._bump)
        dx = x - np.interp(y, self._ygrid, self._xmid)
        profile = np.maximum(1.0 - (dx / (2.5 * _BUMP_SIGMA_X_M)) ** 2, 0.0) ** 3  # soft_tissue.bump_profile
        z = base + bump * profile - x * x / (2.0 * _BACK_RADIUS_M)
        return np.asarray(z - self._skin_offset, dtype=np.float64)

    def bone_depth_m(self, x_m: ArrayLike, y_m: ArrayLike, *, max_depth_m: float = 0.12) -> FloatArray:
        """Depth from the skin down (-z) to the first bone; ``inf`` where none within reach.

        Marches down in steps of at most 0.47 mm (every bone part is thicker than 4 mm; a coarser
        0.8 mm step was tried and skipped a rounded rim on 0.05 % of rays) and bisects the entry
        to 2 um.  Rays are sorted into 4 mm cells first so that the bone culling works
        on compact bundles, and done 1024 at a time (each ray's depth is the same whatever its
        bundle; 4096 made bundles span two strips of cells and took 2-3x longer on a contact grid).
        """
        x, y = np.broadcast_arrays(np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64))
        shape = x.shape
        xf, yf = x.ravel(), y.ravel()
        cell = np.floor((xf - xf.min(initial=0.0)) / 0.004) * 1e6 + np.floor((yf - yf.min(initial=0.0)) / 0.004)
        order = np.argsort(cell, kind="stable")
        out = np.empty(xf.size)
        for start in range(0, xf.size, 1024):
            rays = order[start : start + 1024]
            out[rays] = self._bone_depth_sorted(xf[rays], yf[rays], max_depth_m)
        return np.asarray(out.reshape(shape), dtype=np.float64)

    def _bone_depth_sorted(self, xf: FloatArray, yf: FloatArray, max_depth_m: float) -> FloatArray:
        z0 = self.skin_z_m(xf, yf)
        n_steps = max(math.ceil(max_depth_m / _MARCH_STEP_M - 1e-9), 1)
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
        for _ in range(8):  # 0.47 mm / 2**8
            mid = 0.5 * (lo + hi)
            bone = self._bone_inside(x32, y32, (z0 - mid).astype(np.float32))
            hi = np.where(bone, mid, hi)
            lo = np.where(bone, lo, mid)
        return np.asarray(np.where(hit, hi, np.inf), dtype=np.float64)

    def soft_tissue_thickness_m(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        """Compressible tissue over bone, capped at :data:`SUPPORT_DEPTH_M` where bone is deep."""
        return self.thickness_from_bone_depth_m(self.bone_depth_m(x_m, y_m))

    @staticmethod
    def thickness_from_bone_depth_m(bone_depth_m: FloatArray) -> FloatArray:
        """:meth:`soft_tissue_thickness_m` from depths :meth:`bone_depth_m` already gave: a caller
        that needs both (``GriddedTissue.from_surface``) marches the rays once."""
        return np.asarray(np.minimum(bone_depth_m, SUPPORT_DEPTH_M), dtype=np.float64)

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
        x, y, z = (np.asarray(c, dtype=np.float32, order="C") for c in (x_m, y_m, z_m))
        if not x.shape == y.shape == z.shape:  # broadcast only when needed (it copies)
            x, y, z = (np.ascontiguousarray(c) for c in np.broadcast_arrays(x, y, z))
        shape = x.shape
        if not shape:
            return self.tissue_labels_xyz(x.reshape(1), y.reshape(1), z.reshape(1)).reshape(shape)
        labels, depth = self.soft.labels(x, y, z)
        solid = self.solids.labels_all(x, y, z)
        # Bone, canal and disc replace the soft layers below the skin, never the air above it.
        below = np.greater_equal(depth, 0.0)
        below &= solid > 0
        set_where(labels, solid, below)
        return labels

    def part_names(self, points_m: ArrayLike) -> list[str]:
        """Which solid ("L3 lamina", "L4-L5 ligamentum flavum", ...) holds each ``(n, 3)`` point
        ("" for soft tissue); slow, for tests and figures."""
        return self.solids.names_at(np.asarray(points_m, dtype=np.float64))

    def _bone_inside(self, x: Float32Array, y: Float32Array, z: Float32Array) -> BoolArray:
        """Whether each point lies inside any bone primitive."""
        return self.solids.labels_at(x, y, z, self._bone_prims) > 0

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
            "female": self.female,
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
            "spinous_half_length_m": {v.level: v.spinous_half_length_m for v in vs},
        }
