"""Who the simulated subjects are: independent draws of each trait within published ranges.

Every subject is a pure function of an integer seed.  The seed is split into independent
streams (``numpy.random.SeedSequence.spawn``): the three knobs of :class:`SubjectParams`, the
residual traits (sex, fat given BMI, vertebra size given height, skin, acoustics), the bone
shapes (``simrig.anatomy.vertebra``) and the scan's start.  Overriding a knob therefore leaves
every other draw as it was, and adding a draw to one stream moves nothing in the others.

Traits and sources (ranges are the truncation limits):

=====================  ==========================================  ==============================
trait                  model                                        source
=====================  ==========================================  ==============================
sex                    female with probability 0.5
height                 normal, male 1.77 +- 0.07 m, female          NCD-RisC, eLife 5 (2016):
                       1.64 +- 0.065 m; 1.50-2.00 m                 European adults born 1970-90
BMI                    log-normal, median 25.5, sigma 0.17;         WHO Europe / NHANES 2017-18
                       17-40 (about 17 % above 30, 2 % above 35)    adult distributions
lordosis (prone)       normal 38 +- 9 deg, 15-65 deg                standing L1-S1 50 +- 10
                                                                    (Roussouly et al. 2005),
                                                                    flatter prone
fat over L3-L4         mean 5 + 1.1 (BMI - 18) mm (x 1.2 female)    skin-to-epidural depth
                       x log-normal residual sigma 0.25; 2-45 mm    17.8 + 0.98 BMI mm (Ravi et
                                                                    al. 2011), 3.7-4.4 cm normal,
                                                                    5.2-5.9 cm obese (Lee & Kim
                                                                    2004); supraspinous-to-
                                                                    epidural depth independent
                                                                    of BMI (Bahk et al. 1998)
vertebra size          height / 1.72 m x log-normal sigma 0.045     lumbar length vs stature
                       (spacing then correlates ~0.75 with height)  r 0.6-0.8 (e.g. Tibbetts 1981)
skin (dermis) at L3    1.5-2.5 mm uniform                           Laurent et al. 2007 (back)
supraspinous lig.      1.5-3.0 mm uniform                           Karmakar & Chin 2017
tissue acoustics       see ``simrig.anatomy.tissues``               Duck 1990, Culjat et al. 2010
scan start             uniform within 15 mm of the S1 tubercle
skin over the tips     relief 4-6 mm, L5 extra cover 0-4 mm;        ``simrig.patient.skin_bump_m``
                       bump blurred and kept in area by the cover    (sources and estimates there)
=====================  ==========================================  ==============================

``python -m simrig.anatomy.population --n 200 --out docs/population.md`` writes the table of a
drawn population (what ``docs/population.md`` holds).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simrig.anatomy.tissues import ACOUSTIC_RANGES, SubjectAcoustics

HEIGHT_LIMITS_M = (1.50, 2.00)
BMI_LIMITS = (17.0, 40.0)
LORDOSIS_LIMITS_DEG = (15.0, 65.0)
FAT_LIMITS_M = (0.002, 0.045)
FAT_RESIDUAL_SIGMA = 0.25
SIZE_RESIDUAL_SIGMA = 0.045
REFERENCE_HEIGHT_M = 1.72
SWEEP_START_SPREAD_M = 0.015
SWEEP_END_PAST_GAP_RANGE = (0.3, 0.95)
"""How far past the middle of the T12-L1 gap a subject's sweep ends, in L1-T12 spacings: at least
0.3 (about 10 mm), so L1 and the gap above it are seen whole even through a few mm of elevation
slice; at most 0.95, short of the middle of the T11-T12 gap, past which T11 (not modelled) would
come into view. Drawn, not fixed: with a fixed margin the sweep's end gave L1's position away (a
TCN on a zero input named every level, docs/levels.md)."""
_FEMALE_FAT_FACTOR = 1.2


@dataclass(frozen=True)
class SubjectParams:
    """The three knobs of a subject (the rest of it is drawn from its seed)."""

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


def fat_thickness_m(bmi: float, *, female: bool = False, residual_z: float = 0.0) -> float:
    """Subcutaneous fat over the lumbar spine (skin to thoracolumbar fascia) at a BMI.

    With ``residual_z = 0`` the population median: about 8 mm at BMI 21 and 27 mm at BMI 38 for
    a man; the residual (a standard normal score) spreads subjects of one BMI log-normally, as
    the 4-7 mm residual spread of skin-to-epidural depth at a given BMI does (Cha et al. 2011).
    """
    median = 0.005 + 0.0011 * (bmi - 18.0)
    if female:
        median *= _FEMALE_FAT_FACTOR
    value = max(median, 0.002) * math.exp(FAT_RESIDUAL_SIGMA * residual_z)
    return float(min(max(value, FAT_LIMITS_M[0]), FAT_LIMITS_M[1]))


@dataclass(frozen=True)
class SubjectDraw:
    """Everything random about one subject except the bone shapes (``geometry_seed``)."""

    seed: int
    params: SubjectParams
    female: bool
    fat_residual_z: float
    size_residual_z: float
    skin_thickness_m: float
    supraspinous_m: float
    acoustics: SubjectAcoustics
    speckle_seed: int
    geometry_seed: int
    sweep_start_offset_m: float
    sweep_end_past_gap: float

    @property
    def fat_thickness_m(self) -> float:
        return fat_thickness_m(self.params.bmi, female=self.female, residual_z=self.fat_residual_z)

    @property
    def size_factor(self) -> float:
        """Linear size of the vertebrae relative to the reference (1.72 m) skeleton."""
        return self.params.height_m / REFERENCE_HEIGHT_M * math.exp(SIZE_RESIDUAL_SIGMA * self.size_residual_z)


def _truncated_normal(rng: np.random.Generator, mean: float, sd: float, lo: float, hi: float) -> float:
    """A normal draw redrawn until inside [lo, hi] (no pile-up at the limits, unlike a clip)."""
    for _ in range(1000):
        value = float(rng.normal(mean, sd))
        if lo <= value <= hi:
            return value
    return float(np.clip(mean, lo, hi))


def draw_subject(
    seed: int,
    *,
    height_m: float | None = None,
    bmi: float | None = None,
    lordosis_deg: float | None = None,
) -> SubjectDraw:
    """The subject of ``seed``; a knob given overrides the drawn one and changes nothing else."""
    knobs, traits, geometry, scan = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4))
    female = bool(knobs.random() < 0.5)
    h_mean, h_sd = (1.64, 0.065) if female else (1.77, 0.07)
    drawn_height = _truncated_normal(knobs, h_mean, h_sd, *HEIGHT_LIMITS_M)
    drawn_bmi = math.exp(_truncated_normal(knobs, math.log(25.5), 0.17, *(math.log(b) for b in BMI_LIMITS)))
    drawn_lordosis = _truncated_normal(knobs, 38.0, 9.0, *LORDOSIS_LIMITS_DEG)
    params = SubjectParams(
        drawn_height if height_m is None else float(height_m),
        drawn_bmi if bmi is None else float(bmi),
        drawn_lordosis if lordosis_deg is None else float(lordosis_deg),
    )
    fat_z = _truncated_normal(traits, 0.0, 1.0, -3.0, 3.0)
    size_z = _truncated_normal(traits, 0.0, 1.0, -3.0, 3.0)
    skin = float(traits.uniform(0.0015, 0.0025))
    supraspinous = float(traits.uniform(0.0015, 0.0030))
    acoustics = SubjectAcoustics.draw(traits)
    speckle_seed = int(traits.integers(0, 2**62))
    return SubjectDraw(
        seed=int(seed),
        params=params,
        female=female,
        fat_residual_z=fat_z,
        size_residual_z=size_z,
        skin_thickness_m=skin,
        supraspinous_m=supraspinous,
        acoustics=acoustics,
        speckle_seed=speckle_seed,
        geometry_seed=int(geometry.integers(0, 2**62)),
        sweep_start_offset_m=float(scan.uniform(-SWEEP_START_SPREAD_M, SWEEP_START_SPREAD_M)),
        sweep_end_past_gap=float(scan.uniform(*SWEEP_END_PAST_GAP_RANGE)),  # after the start: it keeps its draw
    )


# --------------------------------------------------------------------------- the population table


def population_rows(n: int, first_seed: int = 0) -> dict[str, np.ndarray]:
    """Per-subject figures of seeds ``first_seed .. first_seed + n - 1`` (no image rendering)."""
    from simrig.anatomy.vertebra import draw_spine  # the bone draws, without building the label tables
    from simrig.patient import tip_covers
    from simrig.sweep import subject_sweep_span_m

    cols: dict[str, list[float]] = {k: [] for k in (
        "height_m", "bmi", "female", "lordosis_deg", "fat_mm", "skin_mm", "l3_tip_depth_mm",
        "spacing_mm", "l1_y_mm", "sweep_start_mm", "sweep_length_mm", "sweep_end_past_l1_mm", "l3_canal_width_mm",
        "l3_spinous_length_mm", "l3_skin_to_canal_mm", "l4_l5_disc_mm", "l3_skin_bump_mm", "l5_skin_bump_mm",
        "l5_over_l3_bump", "l5_extra_cover_mm", "l5_minus_l3_tip_depth_mm", *ACOUSTIC_RANGES)}
    for seed in range(first_seed, first_seed + n):
        d = draw_subject(seed)
        spine = draw_spine(d)
        start, length = subject_sweep_span_m(d.sweep_start_offset_m, spine.tip_y_m, spine.spacings_m,
                                             end_past_gap=d.sweep_end_past_gap)
        l3 = spine.shapes[3]
        row = {
            "height_m": d.params.height_m, "bmi": d.params.bmi, "female": float(d.female),
            "lordosis_deg": d.params.lordosis_deg, "fat_mm": 1e3 * d.fat_thickness_m,
            "skin_mm": 1e3 * d.skin_thickness_m,
            "l3_tip_depth_mm": 1e3 * (d.skin_thickness_m + d.fat_thickness_m + d.supraspinous_m),
            "spacing_mm": 1e3 * float(np.mean(spine.spacings_m[1:5])), "l1_y_mm": 1e3 * spine.tip_y_m[5],
            "sweep_start_mm": 1e3 * start, "sweep_length_mm": 1e3 * length,
            "sweep_end_past_l1_mm": 1e3 * (start + length - spine.tip_y_m[5]),
            "l3_canal_width_mm": l3.canal_width_mm * spine.scales[3],
            "l3_spinous_length_mm": l3.spinous_length_mm * spine.scales[3],
            "l3_skin_to_canal_mm": 1e3 * (d.skin_thickness_m + d.fat_thickness_m + d.supraspinous_m)
            + l3.spinous_length_mm * spine.scales[3],
            "l4_l5_disc_mm": 1e3 * spine.disc_heights_m[2],
        }
        tips = tip_covers(d, spine)  # LEVELS order: S1, L5, L4, L3, ...
        row.update({
            "l3_skin_bump_mm": 1e3 * tips.bump_heights_m[3], "l5_skin_bump_mm": 1e3 * tips.bump_heights_m[1],
            "l5_over_l3_bump": tips.bump_heights_m[1] / tips.bump_heights_m[3] if tips.bump_heights_m[3] > 0 else 0.0,
            "l5_extra_cover_mm": 1e3 * tips.extra_cover_m[1],
            "l5_minus_l3_tip_depth_mm": 1e3 * (tips.depths_m[1] - tips.depths_m[3]),
        })
        row.update({k: getattr(d.acoustics, k) for k in ACOUSTIC_RANGES})
        for k, v in row.items():
            cols[k].append(float(v))
    return {k: np.array(v) for k, v in cols.items()}


def population_markdown(n: int, first_seed: int = 0) -> str:
    rows = population_rows(n, first_seed)
    lines = [
        "# The simulated population",
        "",
        f"Seeds {first_seed}..{first_seed + n - 1}, drawn by `simrig.anatomy.population.draw_subject` "
        "(regenerate: `python -m simrig.anatomy.population "
        f"--n {n} --out docs/population.md`). Models and sources: the docstrings of "
        "`simrig/anatomy/population.py`, `simrig/anatomy/vertebra.py` and `simrig/anatomy/tissues.py`.",
        "",
        "Each subject carries, per vertebra (L5..T12), a spinous process with a thickened tip, laminae, "
        "pars, pedicles, transverse processes and an oval body; per joint the facet joints (superior and "
        "inferior articular processes with a cleft at the facet angle), the ligamentum flavum and the disc; "
        "the canal with epidural fat, dura and CSF; the sacrum with four median-crest tubercles. Soft "
        "tissue: skin, fat with septa, thoracolumbar fascia, multifidus and erector spinae with a septum, "
        "supraspinous and interspinous ligaments. Tissue ids and acoustics: `simrig.anatomy.tissues`. "
        "Every dimension of every vertebra is its own draw (see `simrig/anatomy/vertebra.py`).",
        "",
        "| trait | mean | SD | min | 5 % | 95 % | max |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for k, v in rows.items():
        q5, q95 = np.percentile(v, [5, 95])
        lines.append(f"| {k} | {v.mean():.3f} | {v.std():.3f} | {v.min():.3f} | {q5:.3f} | {q95:.3f} | {v.max():.3f} |")
    corr = np.corrcoef
    lines += [
        "",
        "| relation | value |",
        "|---|---:|",
        f"| correlation fat vs BMI | {corr(rows['fat_mm'], rows['bmi'])[0, 1]:.3f} |",
        f"| correlation L3 tip depth vs BMI | {corr(rows['l3_tip_depth_mm'], rows['bmi'])[0, 1]:.3f} |",
        f"| correlation mean spacing vs height | {corr(rows['spacing_mm'], rows['height_m'])[0, 1]:.3f} |",
        f"| subjects with the L5 skin bump below half of L3's | {np.mean(rows['l5_over_l3_bump'] < 0.5):.3f} |",
        f"| subjects with the L5 skin bump under 0.5 mm | {np.mean(rows['l5_skin_bump_mm'] < 0.5):.3f} |",
        f"| subjects with BMI > 30 | {np.mean(rows['bmi'] > 30):.3f} |",
        f"| subjects with BMI > 35 | {np.mean(rows['bmi'] > 35):.3f} |",
        f"| subjects with L1 beyond the sweep end | "
        f"{np.mean(rows['l1_y_mm'] > rows['sweep_start_mm'] + rows['sweep_length_mm']):.3f} |",
        "",
        "Beside published figures: skin to the posterior epidural space at L3-L4 (here: skin, fat, "
        "supraspinous ligament and the L3 spinous length), MRI, Lee & Kim 2004: normal weight 37-44 mm, "
        "overweight 43-49 mm, obese 52-59 mm.",
        "",
        "| BMI group | subjects | skin to canal at L3, mean (mm) | SD |",
        "|---|---:|---:|---:|",
    ]
    depth = rows["l3_skin_to_canal_mm"]
    for label, lo, hi in (("< 25", 0.0, 25.0), ("25-30", 25.0, 30.0), (">= 30", 30.0, 99.0)):
        sel = (rows["bmi"] >= lo) & (rows["bmi"] < hi)
        if sel.any():
            lines.append(f"| {label} | {int(sel.sum())} | {depth[sel].mean():.1f} | {depth[sel].std():.1f} |")
    lines += [
        "",
        "Sources (details in the docstrings): NCD-RisC 2016 (height); WHO Europe / NHANES (BMI); "
        "Roussouly et al. 2005 (lordosis); Ravi et al. 2011, Lee & Kim 2004, Bahk et al. 1998, "
        "Cha et al. 2011 (depth of fat and epidural space vs BMI); Panjabi et al. 1992, Zhou et al. 2000 "
        "(vertebra dimensions); Amonoo-Kuofi 1991 (disc heights); Duck 1990, Goss et al. 1978/1980, "
        "Culjat et al. 2010 (acoustics).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Print (or write) the table of a drawn population.")
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    text = population_markdown(args.n, args.first_seed)
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
