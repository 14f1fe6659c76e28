"""Image statistics measured the same way on emulated and real B-mode frames.

Used by ``benchmarks/bench_us_realism.py`` and ``python -m simrig.figures``; the real frames are
PLUS's test data in ``shared/data/real_us`` (MetaImage sequences, see its README).  Every
statistic works on displayed grey levels (what a classifier sees) and finds its regions
automatically, with no labels, so ours and the real ones are measured alike:

* speckle correlation length: full width at half maximum of the autocorrelation of the grey
  levels (mean removed) along depth and across, in mm, averaged over the most homogeneous
  bright tissue patches;
* shadow-to-tissue ratio: mean grey 2-12 mm below a bone echo over mean grey 2-12 mm above it,
  on the columns where a bone echo with a shadow is found;
* bone echo thickness: the depth FWHM of that echo above its local baseline, in mm;
* tissue grey levels: mean, standard deviation and percentiles over the homogeneous patches.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from operators.plus import sequence as plus_sequence

U8 = NDArray[np.uint8]


@dataclass(frozen=True)
class RealSequence:
    """Frames ``(n, rows, cols)`` of a MetaImage sequence and their pixel size (depth, lateral) in mm."""

    name: str
    frames: U8
    spacing_mm: tuple[float, float]


def read_metaimage(path: Path) -> tuple[dict[str, str], U8]:
    """Header fields and voxels ``(frames, rows, cols)`` of an 8-bit MetaImage (the PLUS reader's)."""
    header, voxels = plus_sequence.read_metaimage(path)
    if header.get("ElementType") != "MET_UCHAR":
        raise ValueError(f"{path}: only MET_UCHAR images are read, got {header.get('ElementType')}")
    return header, voxels.astype(np.uint8, copy=False)


def pixel_spacing_mm(config_xml: Path) -> tuple[float, float]:
    """(depth, lateral) mm per pixel from a PLUS config: the ImageToProbe calibration's column
    norms when it is active, else the scan converter's ``OutputImageSpacingMmPerPixel``."""
    text = re.sub(r"<!--.*?-->", "", Path(config_xml).read_text(errors="replace"), flags=re.S)
    m = re.search(r'From="Image"\s+To="Probe"\s+Matrix="([^"]+)"', text)
    if m:
        mat = np.array([float(v) for v in m.group(1).split()]).reshape(4, 4)
        return float(np.linalg.norm(mat[:3, 1])), float(np.linalg.norm(mat[:3, 0]))
    m = re.search(r'OutputImageSpacingMmPerPixel="([0-9.]+)\s+([0-9.]+)"', text)
    if not m:
        raise ValueError(f"{config_xml}: no pixel spacing found")
    return float(m.group(2)), float(m.group(1))


#: The real sequences and their PLUS configs.
REAL_SEQUENCES = (
    (
        "spine phantom (linear)",
        "SpinePhantomFreehand.igs.mha",
        "PlusDeviceSet_SpinePhantomFreehandReconstructionOnly.xml",
    ),
    ("in-vivo bone (L9-4)", "BoneUltrasound_L14.igs.mha", "BoneUltrasound_L14_config.xml"),
    ("in-vivo lumbar (C5-2)", "SpineUltrasound-Lumbar-C5-Trimmed.mha", "SpineUltrasound-Lumbar-C5_config.xml"),
)


def load_real(folder: Path) -> list[RealSequence]:
    """The real sequences found in ``folder`` (missing files are skipped)."""
    out = []
    for name, image, config in REAL_SEQUENCES:
        if (folder / image).exists() and (folder / config).exists():
            _, frames = read_metaimage(folder / image)
            out.append(RealSequence(name, frames, pixel_spacing_mm(folder / config)))
    return out


def imaged_region(frames: U8) -> NDArray[np.bool_]:
    """Pixels inside the imaged area: any frame shows echo there, and the area is not a thin
    overlay (opened with a 9-pixel square); the largest connected part."""
    lit = ndimage.binary_opening(frames.max(axis=0) > 8, structure=np.ones((9, 9), bool))
    lab, n = ndimage.label(lit)
    if n == 0:
        return lit
    sizes = ndimage.sum(lit, lab, index=np.arange(1, n + 1))
    return np.asarray(lab == 1 + int(np.argmax(sizes)))


def _fwhm(profile: NDArray[np.float64]) -> float:
    """Full width at half maximum (samples) of a symmetric autocorrelation given from lag 0."""
    p = profile / profile[0]
    below = np.flatnonzero(p < 0.5)
    if below.size == 0:
        return float(2 * p.size)
    k = int(below[0])
    # Linear interpolation of the crossing between lags k-1 and k.
    frac = (p[k - 1] - 0.5) / max(p[k - 1] - p[k], 1e-12)
    return float(2.0 * (k - 1 + frac))


def homogeneous_patches(image: U8, region: NDArray[np.bool_], spacing_mm: tuple[float, float],
                        size_mm: float = 4.0, count: int = 6) -> list[tuple[slice, slice]]:
    """The ``count`` most homogeneous bright patches of ``size_mm``: inside the region, mean grey
    in the upper half of the region's, no bright specular structure (max below the 99.5th
    percentile), smallest variation of the local mean (a 1 mm box filter) relative to the mean."""
    rows = max(8, round(size_mm / spacing_mm[0]))
    cols = max(8, round(size_mm / spacing_mm[1]))
    img = image.astype(np.float64)
    inside = img[region]
    if inside.size == 0:
        return []
    bright_cut = np.percentile(inside, 99.5)
    median = np.median(inside)
    box = (max(3, round(1.0 / spacing_mm[0])), max(3, round(1.0 / spacing_mm[1])))
    local = ndimage.uniform_filter(img, box)
    scored = []
    for r in range(0, image.shape[0] - rows, rows // 2):
        for c in range(0, image.shape[1] - cols, cols // 2):
            sl = (slice(r, r + rows), slice(c, c + cols))
            if not region[sl].all():
                continue
            patch = img[sl]
            mean = patch.mean()
            if mean < median or patch.max() >= bright_cut:
                continue
            scored.append((float(local[sl].std() / mean), sl))
    scored.sort(key=lambda t: t[0])
    chosen: list[tuple[slice, slice]] = []
    for _, sl in scored:
        if all(abs(sl[0].start - o[0].start) >= rows or abs(sl[1].start - o[1].start) >= cols for o in chosen):
            chosen.append(sl)
        if len(chosen) == count:
            break
    return chosen


def speckle_correlation_mm(image: U8, patches: list[tuple[slice, slice]],
                           spacing_mm: tuple[float, float]) -> tuple[float, float]:
    """Axial and lateral autocorrelation FWHM (mm) of the grey levels, mean over ``patches``."""
    ax, lat = [], []
    for sl in patches:
        p = image[sl].astype(np.float64)
        p -= p.mean()
        f = np.fft.rfft2(p, s=(2 * p.shape[0], 2 * p.shape[1]))
        acf = np.fft.irfft2(np.abs(f) ** 2, s=(2 * p.shape[0], 2 * p.shape[1]))
        if acf[0, 0] <= 0:
            continue
        ax.append(_fwhm(acf[: p.shape[0] // 2, 0]) * spacing_mm[0])
        lat.append(_fwhm(acf[0, : p.shape[1] // 2]) * spacing_mm[1])
    return (float(np.mean(ax)) if ax else float("nan"), float(np.mean(lat)) if lat else float("nan"))


@dataclass(frozen=True)
class BoneStats:
    columns: int  # columns with a bone echo and a shadow
    shadow_to_tissue: float  # mean grey 2-12 mm below the echo / 2-12 mm above it
    echo_thickness_mm: float  # median depth FWHM of the echo


def bone_echo_stats(image: U8, region: NDArray[np.bool_], spacing_mm: tuple[float, float]) -> BoneStats:
    """Bone echoes found column by column (no labels): the depth where the mean grey of the
    10 mm below (from 2 mm) falls furthest under that of the 10 mm above, accepted when the
    ratio is under 0.5 (a shadow); the echo is the brightest point within 2 mm of it.  Its
    thickness is the depth FWHM above the higher of the minima within 3 mm on either side,
    counted where the echo stands out (peak over 1.3 x the tissue above)."""
    sm = ndimage.gaussian_filter(image.astype(np.float64), (0.5 / spacing_mm[0], 0.5 / spacing_mm[1]))
    raw = image.astype(np.float64)
    d2, d12, d3 = round(2.0 / spacing_mm[0]), round(12.0 / spacing_mm[0]), round(3.0 / spacing_mm[0])
    top = round(3.0 / spacing_mm[0])
    ratios, widths = [], []
    for c in range(image.shape[1]):
        rows = np.flatnonzero(region[:, c])
        if rows.size < 2 * d12 + top + 2:
            continue
        r0, r1 = int(rows[0]), int(rows[-1])
        col = sm[:, c]
        csum = np.concatenate([[0.0], np.cumsum(raw[:, c])])
        ks = np.arange(r0 + top + d12, r1 - d12)
        if ks.size == 0:
            continue
        above = (csum[ks - d2] - csum[ks - d12]) / (d12 - d2)
        below = (csum[ks + d12] - csum[ks + d2]) / (d12 - d2)
        ok = above > 4.0
        if not ok.any():
            continue
        score = np.where(ok, above - below, -np.inf)
        i = int(np.argmax(score))
        if below[i] >= 0.5 * above[i]:
            continue
        ratios.append(below[i] / above[i])
        k0 = int(ks[i])
        k = k0 - d2 + int(np.argmax(col[k0 - d2 : k0 + d2 + 1]))
        if col[k] < 1.3 * above[i]:
            continue
        base = max(float(col[k - d3 : k + 1].min()), float(col[k : k + d3 + 1].min()))
        half = base + 0.5 * (col[k] - base)
        up, down = k, k
        while up > k - d3 and col[up] > half:
            up -= 1
        while down < k + d3 and col[down] > half:
            down += 1
        widths.append((down - up) * spacing_mm[0])
    if not ratios:
        return BoneStats(0, float("nan"), float("nan"))
    return BoneStats(len(ratios), float(np.mean(ratios)), float(np.median(widths)) if widths else float("nan"))


def grey_histogram(image: U8, patches: list[tuple[slice, slice]]) -> dict[str, float]:
    """Mean, standard deviation, 5th/50th/95th percentiles and the sd/mean ratio of the grey
    levels in ``patches``."""
    if not patches:
        return {k: float("nan") for k in ("mean", "sd", "p5", "p50", "p95", "sd/mean")}
    v = np.concatenate([image[sl].ravel() for sl in patches]).astype(np.float64)
    p5, p50, p95 = np.percentile(v, [5, 50, 95])
    return {"mean": float(v.mean()), "sd": float(v.std()), "p5": float(p5), "p50": float(p50), "p95": float(p95),
            "sd/mean": float(v.std() / max(v.mean(), 1e-9))}
