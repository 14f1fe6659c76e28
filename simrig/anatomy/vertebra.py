"""Lumbar vertebrae, sacrum, discs and the spinal canal: shapes drawn per vertebra and subject.

Each dimension of each vertebra is its own draw (log-normal around the level's mean, with the
published spread), times the subject's size factor (height with scatter,
``simrig.anatomy.population``).  So two vertebrae of one subject, or the same level of two
subjects, differ in proportions and not only in scale.

Level means (mm; L1..L5) and coefficients of variation, rounded from Panjabi et al., Spine 17
(1992) 299-306 (direct measurement, 60 vertebrae) and Zhou et al., Eur Spine J 9 (2000) 242-248
(CT, 126 vertebrae); disc heights from Amonoo-Kuofi, J Anat 175 (1991); facet angles from
Masharawi et al., Spine 29 (2004); ligamentum flavum thickness from Altinkaya et al., Acta
Radiol 52 (2011) (3-4 mm normal); the posterior epidural space from Bahk et al. (1998):

======================  =====================================  =====
dimension               L1    L2    L3    L4    L5             CV
======================  =====================================  =====
body width (endplate)   41    43    45    47    49             0.07
body depth              31    32.5  34    34.5  34             0.07
body height (post.)     25.5  26.5  27    26.5  25.5           0.07
canal width             22    22.5  23.5  24    26.5           0.08
canal depth (midline)   17.5  16.5  15.5  16    17             0.10
spinous length (tip     27    28    28    27    24             0.09
  to canal)
spinous height (cc)     22    24    24    22    18             0.10
spinous width           7     7.5   8     8.5   9.5            0.12
lamina thickness        5.5   5.5   6     6.5   7              0.12
lamina height (cc)      23    24    24    23    21             0.08
half interfacet width   11.5  12.5  14    16    19             0.09
half transverse span    35    40    45    43    44             0.07
pedicle width           8     8.5   10    12    16             0.12
facet angle to          26    32    38    44    48 (deg)       0.15
  sagittal (below)
disc height (below)     9.5   10.5  11.5  12    11 (L5-S1)     0.13
======================  =====================================  =====

T12 takes L1's values scaled by 0.95; the sacrum (S1) has its own: a median crest of four
tubercles over a dorsal plate, intermediate crests, the S1 body and a narrowing sacral canal.

Vertebra frame: origin at the tip of the spinous process, ``y`` cranial, ``z`` posterior.  The
spinous process points straight back whatever the tilt (its tip stays the most posterior point
of the vertebra); everything else tilts with the lordotic curve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from simrig.anatomy.population import SubjectDraw
from simrig.anatomy.primitives import Primitive, rounded
from simrig.anatomy.tissues import TissueId

FloatArray = NDArray[np.float64]

LEVELS: tuple[str, ...] = ("S1", "L5", "L4", "L3", "L2", "L1", "T12")
LUMBAR_LEVELS: tuple[str, ...] = ("L5", "L4", "L3", "L2", "L1")

# Priorities: later (higher) wins where solids overlap.
PRIORITY_DISC, PRIORITY_CANAL, PRIORITY_FLAVUM, PRIORITY_DURA, PRIORITY_CSF, PRIORITY_BONE = range(6)


@dataclass(frozen=True)
class VertebraShape:
    """Dimensions of one vertebra at the reference size (mm); see the module table."""

    body_width_mm: float
    body_depth_mm: float
    body_height_mm: float
    canal_width_mm: float
    canal_depth_mm: float
    spinous_length_mm: float
    spinous_height_mm: float
    spinous_width_mm: float
    lamina_thickness_mm: float
    lamina_height_mm: float
    facet_x_mm: float
    transverse_half_span_mm: float
    pedicle_width_mm: float
    facet_angle_deg: float
    disc_below_mm: float


# Rows: the fields of VertebraShape; columns L1..L5; last: the coefficient of variation.
_LUMBAR_TABLE: dict[str, tuple[tuple[float, float, float, float, float], float]] = {
    "body_width_mm": ((41.0, 43.0, 45.0, 47.0, 49.0), 0.07),
    "body_depth_mm": ((31.0, 32.5, 34.0, 34.5, 34.0), 0.07),
    "body_height_mm": ((25.5, 26.5, 27.0, 26.5, 25.5), 0.07),
    "canal_width_mm": ((22.0, 22.5, 23.5, 24.0, 26.5), 0.08),
    "canal_depth_mm": ((17.5, 16.5, 15.5, 16.0, 17.0), 0.10),
    "spinous_length_mm": ((27.0, 28.0, 28.0, 27.0, 24.0), 0.09),
    "spinous_height_mm": ((22.0, 24.0, 24.0, 22.0, 18.0), 0.10),
    "spinous_width_mm": ((7.0, 7.5, 8.0, 8.5, 9.5), 0.12),
    "lamina_thickness_mm": ((5.5, 5.5, 6.0, 6.5, 7.0), 0.12),
    "lamina_height_mm": ((23.0, 24.0, 24.0, 23.0, 21.0), 0.08),
    "facet_x_mm": ((11.5, 12.5, 14.0, 16.0, 19.0), 0.09),
    "transverse_half_span_mm": ((35.0, 40.0, 45.0, 43.0, 44.0), 0.07),
    "pedicle_width_mm": ((8.0, 8.5, 10.0, 12.0, 16.0), 0.12),
    "facet_angle_deg": ((26.0, 32.0, 38.0, 44.0, 48.0), 0.15),
    "disc_below_mm": ((9.5, 10.5, 11.5, 12.0, 11.0), 0.13),
}
# The sacrum's S1 segment (same fields; the spinous entries describe the median crest's S1
# tubercle, the disc entry is unused).  Canal: the sacral canal's triangle, narrower and flatter.
_SACRUM_MEANS = {
    "body_width_mm": 50.0, "body_depth_mm": 35.0, "body_height_mm": 30.0, "canal_width_mm": 28.0,
    "canal_depth_mm": 12.0, "spinous_length_mm": 16.0, "spinous_height_mm": 12.0, "spinous_width_mm": 7.0,
    "lamina_thickness_mm": 6.0, "lamina_height_mm": 20.0, "facet_x_mm": 21.0, "transverse_half_span_mm": 45.0,
    "pedicle_width_mm": 18.0, "facet_angle_deg": 50.0, "disc_below_mm": 0.0,
}
_SACRUM_CV = 0.08
_T12_FACTOR = 0.95
_T12_DISC_MM = 8.0
#: Cranio-caudal distance from the S1 upper endplate to the S1 tubercle (mm, reference size).
_S1_TUBERCLE_BELOW_ENDPLATE_MM = 12.0
#: The laminae and the flavum between them slope deeper laterally (the roof of the canal).
_LAMINA_SLOPE_DEG = 18.0
_LAMINA_SLOPE = math.tan(math.radians(_LAMINA_SLOPE_DEG))


@dataclass(frozen=True)
class Spine:
    """A subject's bone draws: shapes per level (``LEVELS`` order) and where the tips sit."""

    shapes: tuple[VertebraShape, ...]
    scales: tuple[float, ...]  # metres per reference millimetre / 1e-3: the subject's size factor
    spacings_m: tuple[float, ...]  # tip to tip, S1-L5 ... L1-T12
    tip_y_m: tuple[float, ...]
    disc_heights_m: tuple[float, ...]  # L5-S1, L4-L5, ..., T12-L1
    tip_x_m: tuple[float, ...]
    yaw_deg: tuple[float, ...]
    roll_deg: tuple[float, ...]
    depth_noise_m: tuple[float, ...]
    flavum_thickness_mm: tuple[float, ...]  # per joint, L5-S1 ... T12-L1
    epidural_mm: tuple[float, ...]  # posterior epidural space per level


def _draw_shape(rng: np.random.Generator, means: dict[str, float], cvs: dict[str, float]) -> VertebraShape:
    z = np.clip(rng.standard_normal(len(means)), -2.5, 2.5)
    values = {k: means[k] * math.exp(cvs[k] * float(zk)) for k, zk in zip(means, z, strict=True)}
    return VertebraShape(**values)


def draw_spine(draw: SubjectDraw) -> Spine:
    """The bone draws of a subject: independent per dimension, per vertebra and per subject."""
    rng = np.random.default_rng(draw.geometry_seed)
    names = [f.name for f in fields(VertebraShape)]
    cvs = {k: _LUMBAR_TABLE[k][1] for k in names}
    shapes: list[VertebraShape] = [_draw_shape(rng, _SACRUM_MEANS, dict.fromkeys(names, _SACRUM_CV))]
    for level in LEVELS[1:]:
        col = ("L1", "L2", "L3", "L4", "L5").index(level) if level != "T12" else 0
        means = {k: _LUMBAR_TABLE[k][0][col] * (_T12_FACTOR if level == "T12" else 1.0) for k in names}
        if level == "T12":
            means["disc_below_mm"] = _T12_DISC_MM
        shapes.append(_draw_shape(rng, means, cvs))
    n = len(LEVELS)
    tip_x = np.clip(rng.normal(0.0, 0.0008, n), -0.002, 0.002)
    yaw = np.clip(rng.normal(0.0, 2.0, n), -5.0, 5.0)
    roll = np.clip(rng.normal(0.0, 2.0, n), -5.0, 5.0)
    depth_noise = np.clip(rng.normal(0.0, 0.0008, n), -0.002, 0.002)
    flavum = rng.uniform(2.5, 4.5, n - 1)
    epidural = rng.uniform(3.0, 6.0, n)
    size = draw.size_factor
    # Tip-to-tip spacing from the bodies and discs between them (mm at the reference size).
    spacing_mm = [shapes[1].body_height_mm / 2 + shapes[1].disc_below_mm + _S1_TUBERCLE_BELOW_ENDPLATE_MM]
    for k in range(2, n):
        lower, upper = shapes[k - 1], shapes[k]
        spacing_mm.append(0.5 * (lower.body_height_mm + upper.body_height_mm) + upper.disc_below_mm)
    spacings = [size * 1e-3 * s for s in spacing_mm]
    tips = np.concatenate([[0.0], np.cumsum(spacings)])
    return Spine(
        shapes=tuple(shapes),
        scales=tuple([size] * n),
        spacings_m=tuple(float(s) for s in spacings),
        tip_y_m=tuple(float(t) for t in tips),
        disc_heights_m=tuple(size * 1e-3 * shapes[k].disc_below_mm for k in range(1, n)),
        tip_x_m=tuple(float(v) for v in tip_x),
        yaw_deg=tuple(float(v) for v in yaw),
        roll_deg=tuple(float(v) for v in roll),
        depth_noise_m=tuple(float(v) for v in depth_noise),
        flavum_thickness_mm=tuple(float(v) for v in flavum),
        epidural_mm=tuple(float(v) for v in epidural),
    )


# --------------------------------------------------------------------------- rotations


def rot_x(deg: float) -> FloatArray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(deg: float) -> FloatArray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(deg: float) -> FloatArray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- solids


@dataclass(frozen=True)
class Placement:
    """Where a vertebra sits: its tip (patient frame) and frames: ``tilted`` with the lordotic
    curve, ``upright`` (the spinous process points straight back) and ``tip`` (the tip's crown
    follows the skin above it, so the tip is the point nearest the skin)."""

    level: str
    tip_m: FloatArray
    tilted: FloatArray
    upright: FloatArray
    scale_m_per_mm: float
    tip: FloatArray | None = None


def _both_sides(prim: Primitive) -> list[Primitive]:
    """A right-side solid and its mirror image about the vertebra's own mid-plane."""
    return [prim, prim.mirrored()]


def _in_frame(name: str, label: int, priority: int, place: Placement, frame: FloatArray,
              centre_mm: tuple[float, float, float], half_mm: tuple[float, float, float],
              radii_mm: tuple[float, float, float], local_rot: FloatArray | None = None,
              bilateral: bool = False) -> list[Primitive]:
    """Solids given in a vertebra's frame (mm, before scaling), placed in the patient frame.

    Bilateral solids are mirrored in the vertebra frame (x -> -x) before placing, so a rotated
    vertebra keeps its two sides symmetric about its own mid-plane.
    """
    s = place.scale_m_per_mm
    rot = np.eye(3) if local_rot is None else local_rot
    c = np.array(centre_mm) * s
    out = []
    mirror = np.diag([-1.0, 1.0, 1.0])
    for side in (1.0, -1.0) if bilateral else (1.0,):
        m = np.eye(3) if side > 0 else mirror
        c_side, r_side = m @ c, m @ rot @ m
        out.append(rounded(name, label, priority, place.tip_m + frame @ c_side, frame @ r_side,
                           np.array(half_mm) * s, np.array(radii_mm) * s))
    return out


_DURA_THICKNESS_M = 0.45e-3


def _with_csf(dura: list[Primitive], name: str) -> list[Primitive]:
    """The dural sac as a membrane about 0.45 mm thick holding CSF (one test for both)."""
    return [p.with_core(int(TissueId.CSF), _DURA_THICKNESS_M, PRIORITY_CSF, name) for p in dura]


def lumbar_solids(place: Placement, shape: VertebraShape, epidural_mm: float, dural_reach_mm: float) -> list[Primitive]:
    """Bone and canal contents of one lumbar (or T12) vertebra.

    ``dural_reach_mm`` is how far cranially and caudally the canal contents extend from the tip
    (half the spacing plus an overlap), so that neighbours' canals join into one tube.
    """
    v, b = shape, int(TissueId.BONE)
    lvl = place.level
    canal_post = -v.spinous_length_mm  # posterior wall of the canal at the midline
    canal_c = canal_post - v.canal_depth_mm / 2
    body_c = canal_post - v.canal_depth_mm - v.body_depth_mm / 2
    tilt, up = place.tilted, place.upright
    t = v.lamina_thickness_mm
    out: list[Primitive] = []
    # Spinous process: a hatchet-shaped plate from the laminae to the tip, its posterior border
    # thickened mediolaterally (the tip the probe rides over).
    plate_half_z = (v.spinous_length_mm - t) / 2 + 2.0
    half_h = 0.45 * v.spinous_height_mm
    crown = up if place.tip is None else place.tip
    out += _in_frame(f"{lvl} spinous", b, PRIORITY_BONE, place, crown, (0.0, 0.5, -plate_half_z - 2.5),
                     (v.spinous_width_mm * 0.38, half_h, plate_half_z),
                     (v.spinous_width_mm * 0.38, 4.0, 3.0), rot_x(4.0))
    out += _in_frame(f"{lvl} spinous tip", b, PRIORITY_BONE, place, crown, (0.0, 0.0, -4.0),
                     (v.spinous_width_mm * 0.55, 0.78 * half_h, 4.0), (v.spinous_width_mm * 0.55, 0.78 * half_h, 4.0))
    # Laminae: from the spinous base out under the articular pillar (into the pars), sloping deeper laterally
    # (the roof of the canal) and cranially (the shingles of a paramedian view).
    lam_x = 0.5 * v.facet_x_mm + 1.0
    lam_tilt = 22.0
    lift = 0.5 * v.lamina_height_mm * math.sin(math.radians(lam_tilt))  # its cranial edge on the canal wall
    out += _in_frame(f"{lvl} lamina", b, PRIORITY_BONE, place, tilt,
                     (lam_x, 2.0, canal_post + t / 2 + lift - _LAMINA_SLOPE * lam_x),
                     (lam_x + 5.0, v.lamina_height_mm / 2, t / 2), (2.5, 4.0, t / 2),
                     rot_y(_LAMINA_SLOPE_DEG) @ rot_x(-lam_tilt), bilateral=True)
    # Articular pillar (pars interarticularis), the root of both articular processes.
    out += _in_frame(f"{lvl} pars", b, PRIORITY_BONE, place, tilt, (v.facet_x_mm + 0.5, 0.0, canal_post + 5.0),
                     (4.5, 7.0, 5.0), (4.0, 5.0, 4.0), bilateral=True)
    # Pedicles join the pillar to the body; transverse processes stick out from their junction.
    ped_x = v.canal_width_mm / 2 + v.pedicle_width_mm / 2 - 1.0
    out += _in_frame(f"{lvl} pedicle", b, PRIORITY_BONE, place, tilt,
                     (ped_x, 4.0, canal_post - v.canal_depth_mm / 2 + 1.0),
                     (v.pedicle_width_mm / 2, 7.5, v.canal_depth_mm / 2 + 4.0), (v.pedicle_width_mm / 2, 5.0, 4.0),
                     bilateral=True)
    tp_len = v.transverse_half_span_mm - v.facet_x_mm
    out += _in_frame(f"{lvl} transverse", b, PRIORITY_BONE, place, tilt,
                     (v.facet_x_mm + tp_len / 2, 4.0, canal_post - 3.0), (tp_len / 2 + 2.0, 4.5, 3.0), (3.0, 4.0, 3.0),
                     rot_z(-8.0), bilateral=True)
    # Vertebral body: an oval cylinder with rounded endplate rims.
    out += _in_frame(f"{lvl} body", b, PRIORITY_BONE, place, tilt, (0.0, 1.0, body_c),
                     (v.body_width_mm / 2, v.body_height_mm / 2, v.body_depth_mm / 2),
                     (0.6 * v.body_width_mm / 2, 3.0, 0.6 * v.body_depth_mm / 2))
    # Canal: epidural fat around the dural sac; the sac (dura) holds the CSF.  The sac sits
    # against the front of the canal, the posterior epidural space behind it.
    reach = dural_reach_mm
    out += _in_frame(f"{lvl} canal", int(TissueId.FAT), PRIORITY_CANAL, place, tilt, (0.0, 1.0, canal_c),
                     (v.canal_width_mm / 2, reach, v.canal_depth_mm / 2),
                     (0.45 * v.canal_width_mm, 0.3 * reach, 0.45 * v.canal_depth_mm))
    sac_depth = max(v.canal_depth_mm - epidural_mm - 0.5, 6.0)
    sac_c = canal_post - epidural_mm - sac_depth / 2
    sac_half = (max(v.canal_width_mm / 2 - 3.0, 5.0), reach, sac_depth / 2)
    out += _with_csf(_in_frame(f"{lvl} dura", int(TissueId.DURA), PRIORITY_DURA, place, tilt, (0.0, 1.0, sac_c),
                               sac_half, (0.8 * sac_half[0], 0.3 * reach, 0.8 * sac_half[2])), f"{lvl} csf")
    return out


def sacrum_solids(place: Placement, shape: VertebraShape, rng: np.random.Generator,
                  epidural_mm: float) -> list[Primitive]:
    """The sacrum, frame at the S1 tubercle: median crest (four tubercles on a ridge) over the
    dorsal plate, intermediate crests, S1 body and the sacral canal (the dural sac ends at S2)."""
    v, b = shape, int(TissueId.BONE)
    tilt = place.tilted
    out: list[Primitive] = []
    # Tubercles S1..S4: spacing and prominence drawn per subject (S1 and S2 the largest).
    gaps = 18.0 * np.exp(0.1 * np.clip(rng.standard_normal(3), -2.5, 2.5))
    ys = np.concatenate([[0.0], -np.cumsum(gaps)])
    heights = np.array([1.0, 0.9, 0.75, 0.6]) * np.exp(0.12 * np.clip(rng.standard_normal(4), -2.5, 2.5))
    for k, (y, h) in enumerate(zip(ys, heights, strict=True)):
        out += _in_frame(f"S1 crest tubercle {k + 1}", b, PRIORITY_BONE, place, tilt, (0.0, float(y), -3.5 * h),
                         (3.5, 6.0 * h, 3.5 * h), (3.5, 5.5 * h, 3.5 * h))
    out += _in_frame("S1 crest", b, PRIORITY_BONE, place, tilt, (0.0, float(ys[-1]) / 2, -5.0),
                     (2.8, -float(ys[-1]) / 2 + 4.0, 2.8), (2.8, 3.0, 2.8))
    plate_z = -5.5 - v.lamina_thickness_mm / 2
    out += _in_frame("S1 plate", b, PRIORITY_BONE, place, tilt, (0.0, -8.0, plate_z),
                     (v.facet_x_mm + 12.0, 17.0, v.lamina_thickness_mm / 2), (8.0, 6.0, v.lamina_thickness_mm / 2))
    out += _in_frame("S1 plate lower", b, PRIORITY_BONE, place, tilt, (0.0, -44.0, plate_z + 1.0),
                     (22.0, 22.0, v.lamina_thickness_mm / 2), (10.0, 8.0, v.lamina_thickness_mm / 2))
    out += _in_frame("S1 intermediate crest", b, PRIORITY_BONE, place, tilt, (12.0, -22.0, -6.0),
                     (2.5, 26.0, 2.5), (2.5, 6.0, 2.5), bilateral=True)
    canal_post = -v.spinous_length_mm
    canal_c = canal_post - v.canal_depth_mm / 2
    out += _in_frame("S1 canal", int(TissueId.FAT), PRIORITY_CANAL, place, tilt, (0.0, -8.0, canal_c),
                     (v.canal_width_mm / 2, 30.0, v.canal_depth_mm / 2),
                     (0.45 * v.canal_width_mm, 4.0, 0.45 * v.canal_depth_mm))
    sac_depth = max(v.canal_depth_mm - min(epidural_mm, 4.0), 5.0)
    sac = (v.canal_width_mm / 2 - 4.0, 16.0, sac_depth / 2)
    sac_c = canal_post - v.canal_depth_mm + sac_depth / 2
    out += _with_csf(_in_frame("S1 dura", int(TissueId.DURA), PRIORITY_DURA, place, tilt, (0.0, 6.0, sac_c), sac,
                               (0.8 * sac[0], 6.0, 0.8 * sac[2])), "S1 csf")
    body_c = canal_post - v.canal_depth_mm - v.body_depth_mm / 2
    body_y = _S1_TUBERCLE_BELOW_ENDPLATE_MM - v.body_height_mm / 2
    out += _in_frame("S1 body", b, PRIORITY_BONE, place, tilt, (0.0, body_y, body_c),
                     (v.body_width_mm / 2, v.body_height_mm / 2, v.body_depth_mm / 2),
                     (0.6 * v.body_width_mm / 2, 3.0, 0.6 * v.body_depth_mm / 2))
    return out


def joint_solids(lower: Placement, upper: Placement, lower_shape: VertebraShape, upper_shape: VertebraShape,
                 flavum_mm: float, epidural_mm: float) -> list[Primitive]:
    """What joins two vertebrae: the facet joints (the lower's superior and the upper's inferior
    articular processes, a cleft between them), the ligamentum flavum and the disc.

    Placed in a joint frame midway between the tips (tilt averaged), from both vertebrae's
    dimensions so the parts meet.  The facet cleft runs in the axial plane at the facet angle
    to the sagittal plane, opening backwards (the V of the two joints).
    """
    name = f"{upper.level}-{lower.level}"
    d_m = float(upper.tip_m[1] - lower.tip_m[1])
    s = 0.5 * (lower.scale_m_per_mm + upper.scale_m_per_mm)
    d_mm = d_m / s
    tilt = 0.5 * (lower.tilted + upper.tilted)
    u, _, vt = np.linalg.svd(tilt)
    frame = u @ vt  # nearest rotation to the mean of the two frames
    mid = 0.5 * (lower.tip_m + upper.tip_m)
    place = Placement(name, mid, frame, frame, s)
    lo_s, up_s = lower_shape, upper_shape
    spin_len = 0.5 * (lo_s.spinous_length_mm + up_s.spinous_length_mm)
    canal_post = -spin_len
    b = int(TissueId.BONE)
    out: list[Primitive] = []
    fx = 0.5 * (lo_s.facet_x_mm + up_s.facet_x_mm) + 0.5
    angle = lo_s.facet_angle_deg
    n_ax = np.array([math.cos(math.radians(angle)), 0.0, -math.sin(math.radians(angle))])  # lateral-anterior normal
    joint_z = canal_post + 7.5
    cleft = 0.6
    processes = (("superior articular", 1.0, -0.14, 2.6), ("inferior articular", -1.0, 0.14, 2.4))
    for proc, sign, y_frac, half_t in processes:
        c = np.array([fx, y_frac * d_mm, joint_z]) + sign * (cleft + half_t) * n_ax
        owner = lower.level if sign > 0 else upper.level
        out += _in_frame(f"{owner} {proc}", b, PRIORITY_BONE, place, frame, (float(c[0]), float(c[1]), float(c[2])),
                         (half_t, 0.22 * d_mm, 6.0), (half_t, 4.0, 4.5), rot_y(angle), bilateral=True)
    # Ligamentum flavum: from lamina to lamina across the interlaminar window, in the V of the
    # laminae (thicker laterally), its front on the canal's back wall.
    lf_x = 0.5 * fx + 0.5
    out += _in_frame(f"{name} ligamentum flavum", int(TissueId.LIGAMENTUM_FLAVUM), PRIORITY_FLAVUM, place, frame,
                     (lf_x, 0.0, canal_post + flavum_mm / 2 - _LAMINA_SLOPE * lf_x - 0.5),
                     (lf_x + 0.8, 0.36 * d_mm, flavum_mm / 2), (1.5, 3.0, flavum_mm / 2), rot_y(_LAMINA_SLOPE_DEG),
                     bilateral=True)
    # The canal between the two vertebrae's own pieces, in the mean frame, so the tube bends smoothly.
    cw = 0.5 * (lo_s.canal_width_mm + up_s.canal_width_mm)
    cd = 0.5 * (lo_s.canal_depth_mm + up_s.canal_depth_mm)
    out += _in_frame(f"{name} canal", int(TissueId.FAT), PRIORITY_CANAL, place, frame, (0.0, 1.0, canal_post - cd / 2),
                     (cw / 2, 0.3 * d_mm + 3.0, cd / 2), (0.45 * cw, 3.0, 0.45 * cd))
    sac_d = max(cd - epidural_mm - 0.5, 6.0)
    sac = (max(cw / 2 - 3.0, 5.0), 0.3 * d_mm + 3.0, sac_d / 2)
    sac_c = canal_post - epidural_mm - sac_d / 2
    out += _with_csf(_in_frame(f"{name} dura", int(TissueId.DURA), PRIORITY_DURA, place, frame, (0.0, 1.0, sac_c), sac,
                               (0.8 * sac[0], 3.0, 0.8 * sac[2])), f"{name} csf")
    # Disc: between the bodies, a little proud of their rims (bone wins inside the bodies).
    body_c = (canal_post - 0.5 * (lo_s.canal_depth_mm + up_s.canal_depth_mm)
              - 0.25 * (lo_s.body_depth_mm + up_s.body_depth_mm))
    width = 0.5 * (lo_s.body_width_mm + up_s.body_width_mm) + 1.0
    depth = 0.5 * (lo_s.body_depth_mm + up_s.body_depth_mm) + 1.0
    out += _in_frame(f"{name} disc", int(TissueId.DISC), PRIORITY_DISC, place, frame, (0.0, 1.0, body_c),
                     (width / 2, 0.5 * d_mm - 6.0, depth / 2), (0.6 * width / 2, 2.0, 0.6 * depth / 2))
    return out
