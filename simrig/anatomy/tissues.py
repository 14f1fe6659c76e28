"""Tissue classes and their acoustic properties, with per-subject draws.

Labels are ``int8`` rows of the tissue table.  The first eight rows keep their historic numbers
(the emulator and recordings rely on them); the lumbar structures a real image shows were added
after them.

Sources for the values (speed of sound c, impedance Z = rho c, attenuation alpha at 1 MHz, with
alpha ~ f): Duck, *Physical Properties of Tissue* (1990); Goss, Johnston & Dunn, JASA 64 (1978)
and 68 (1980) (compilations); Culjat et al., Ultrasound Med Biol 36 (2010), Table 1 (fat c
1450-1478 m/s, alpha 0.48-0.63; muscle c 1547-1590 m/s, alpha 0.7-1.3 (across fibres, Topp &
O'Brien 2000); skin c 1600-1650, alpha 1.0-2.5; cortical bone Z 6-7.8 MRayl, alpha 14-22).
Scatter strengths are relative to muscle and follow the textbook echogenicities of a lumbar
scan (Karmakar & Chin, *Spinal Sonography*, 2017): fascia, ligamentum flavum and dura
hyperechoic, fat hypoechoic with bright septa, CSF anechoic, disc hypo- to isoechoic.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import IntEnum

import numpy as np


class TissueId(IntEnum):
    """Row of :data:`TISSUES`; labels are stored as ``int8``."""

    GEL = 0
    AIR = 1
    SKIN = 2
    FAT = 3
    MUSCLE = 4  # deep and lateral muscle (psoas, quadratus lumborum): no compartment of its own
    LIGAMENT = 5  # supraspinous and interspinous ligaments
    BONE = 6
    CSF = 7
    DISC = 8
    LIGAMENTUM_FLAVUM = 9
    DURA = 10
    FASCIA = 11  # thoracolumbar fascia and the intermuscular septa
    MULTIFIDUS = 12
    ERECTOR_SPINAE = 13
    FAT_SEPTUM = 14  # fibrous septa in the subcutaneous fat (the superficial fascia)


@dataclass(frozen=True)
class Tissue:
    """Acoustic properties of one tissue class.

    ``scatterer_density_mm3`` sets how many sub-resolution scatterers fill a voxel (few give
    partially developed speckle), ``scatterer_strength`` their amplitude relative to muscle.
    ``scatter_cell_m`` is the lattice the tissue-fixed scatterer field is drawn on, per patient
    axis; muscle cells are elongated along the fibres (cranio-caudal).  ``fascicle_contrast``
    (log-normal sigma) gives each fibre bundle of cross-section ``fascicle_cell_m`` its own
    brightness, constant along the fibres: the striations of a sagittal muscle view.
    ``fibre_dir_xyz`` is the fibre direction in the patient frame for a renderer that can
    orient its texture ((0, 0, 0): isotropic); the cells above are its axis-aligned version.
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
    fibre_dir_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)


# Multifidus fascicles run caudo-laterally from the spinous processes (about 15-20 degrees off
# the cranio-caudal axis in a posterior view; Macintosh & Bogduk 1986), erector spinae nearly
# cranio-caudally; in sagittal views both give the striated texture.
_MULTIFIDUS_DIR = (0.28, 0.96, 0.0)
_ERECTOR_DIR = (0.0, 1.0, 0.0)

#: Population means (see the module docstring for the ranges); :func:`subject_tissues` draws a
#: subject's own values around them.
TISSUES: tuple[Tissue, ...] = (
    Tissue("gel", 1.52, 1500.0, 0.02, 0.0, 0.0),
    Tissue("air", 0.0004, 343.0, 12.0, 0.0, 0.0),
    Tissue("skin", 1.65, 1600.0, 1.2, 5000.0, 1.5),
    Tissue("fat", 1.38, 1450.0, 0.5, 150.0, 0.4),
    Tissue("muscle", 1.70, 1580.0, 0.8, 5000.0, 1.0, (1e-4, 5e-4, 1e-4), fascicle_contrast=0.4,
           fascicle_cell_m=6e-4, fibre_dir_xyz=_ERECTOR_DIR),
    Tissue("ligament", 1.75, 1620.0, 0.9, 5000.0, 1.8, (1e-4, 3e-4, 1e-4), fibre_dir_xyz=(0.0, 1.0, 0.0)),
    Tissue("bone", 7.80, 3500.0, 20.0, 5000.0, 1.0, is_bone=True),
    Tissue("csf", 1.51, 1515.0, 0.002, 0.0, 0.0),
    # Annulus fibrosus: fibrocartilage, c 1550-1650 m/s, alpha 1-2 (Duck 1990, cartilage and tendon rows).
    Tissue("disc", 1.72, 1600.0, 1.2, 3000.0, 0.6),
    # Elastin-rich, the brightest soft structure of the interlaminar window (Grau et al. 2001).
    Tissue("ligamentum_flavum", 1.78, 1650.0, 1.2, 5000.0, 2.2, (1e-4, 3e-4, 1e-4), fibre_dir_xyz=(0.0, 1.0, 0.0)),
    # Dura mater: collagen sheet, with the arachnoid the posterior and anterior "complex" lines.
    Tissue("dura", 1.75, 1630.0, 1.2, 5000.0, 2.5),
    # Dense collagen; c and alpha as tendon (Duck 1990: c 1650-1750, alpha 1-5 along fibres).
    Tissue("fascia", 1.80, 1660.0, 1.5, 5000.0, 2.2, (3e-4, 3e-4, 1e-4)),
    Tissue("multifidus", 1.70, 1580.0, 0.9, 5000.0, 0.9, (1e-4, 5e-4, 1e-4), fascicle_contrast=0.5,
           fascicle_cell_m=5e-4, fibre_dir_xyz=_MULTIFIDUS_DIR),
    Tissue("erector_spinae", 1.70, 1580.0, 0.8, 5000.0, 1.05, (1e-4, 6e-4, 1e-4), fascicle_contrast=0.35,
           fascicle_cell_m=7e-4, fibre_dir_xyz=_ERECTOR_DIR),
    Tissue("fat_septum", 1.62, 1540.0, 0.8, 3000.0, 1.6, (3e-4, 3e-4, 1e-4)),
)

# Densities (g/cm^3) that make Z = rho c for the drawn speeds (Duck 1990: fat 0.92-0.95,
# muscle 1.04-1.07, skin 1.02-1.1).
_RHO_FAT, _RHO_MUSCLE, _RHO_SKIN = 0.935, 1.06, 1.05

#: Per-subject ranges (uniform draws), from the sources above.
ACOUSTIC_RANGES: dict[str, tuple[float, float]] = {
    "fat_sound_speed_m_s": (1440.0, 1480.0),
    "fat_attenuation_db_cm_mhz": (0.45, 0.65),
    "muscle_sound_speed_m_s": (1560.0, 1600.0),
    "muscle_attenuation_db_cm_mhz": (0.6, 1.2),
    "skin_attenuation_db_cm_mhz": (1.0, 2.0),
}


@dataclass(frozen=True)
class SubjectAcoustics:
    """One subject's tissue acoustics, drawn within :data:`ACOUSTIC_RANGES`."""

    fat_sound_speed_m_s: float
    fat_attenuation_db_cm_mhz: float
    muscle_sound_speed_m_s: float
    muscle_attenuation_db_cm_mhz: float
    skin_attenuation_db_cm_mhz: float

    @staticmethod
    def draw(rng: np.random.Generator) -> SubjectAcoustics:
        u = rng.random(len(ACOUSTIC_RANGES))
        values = [lo + float(f) * (hi - lo) for f, (lo, hi) in zip(u, ACOUSTIC_RANGES.values(), strict=True)]
        return SubjectAcoustics(*values)


def subject_tissues(acoustics: SubjectAcoustics) -> tuple[Tissue, ...]:
    """:data:`TISSUES` with a subject's fat, muscle (all compartments) and skin values."""
    a = acoustics
    table = list(TISSUES)
    table[TissueId.FAT] = replace(table[TissueId.FAT], sound_speed_m_s=a.fat_sound_speed_m_s,
                                  impedance_mrayl=_RHO_FAT * a.fat_sound_speed_m_s / 1000.0,
                                  attenuation_db_cm_mhz=a.fat_attenuation_db_cm_mhz)
    for k in (TissueId.MUSCLE, TissueId.MULTIFIDUS, TissueId.ERECTOR_SPINAE):
        table[k] = replace(table[k], sound_speed_m_s=a.muscle_sound_speed_m_s,
                           impedance_mrayl=_RHO_MUSCLE * a.muscle_sound_speed_m_s / 1000.0,
                           attenuation_db_cm_mhz=a.muscle_attenuation_db_cm_mhz
                           + (table[k].attenuation_db_cm_mhz - TISSUES[TissueId.MUSCLE].attenuation_db_cm_mhz))
    table[TissueId.SKIN] = replace(table[TissueId.SKIN], attenuation_db_cm_mhz=a.skin_attenuation_db_cm_mhz,
                                   impedance_mrayl=_RHO_SKIN * table[TissueId.SKIN].sound_speed_m_s / 1000.0)
    return tuple(table)
