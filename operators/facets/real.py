"""The bone probability map on real frames (issue 14: "must find the laminae" on the in-vivo lumbar frames).

No labels ship with ``shared/data/real_us/`` (PLUS's test data), so this is a look plus checks that
need no labels: :func:`real_bone_maps` crops each sequence to its imaged region, halves it (0.31 mm
pixels for the C5-2 lumbar frames, 0.17 mm for the L9-4 bone frames: the map's confidence solve on
a full 616 x 820 frame is needlessly fine), computes :func:`operators.facets.bone.bone_probability`
with ``smooth_sigma_m`` 0.3 mm (a real speckle grain spans several pixels), and
:func:`shadow_contrast` measures what the map claims: that what it lights has a shadow beneath.
:func:`figure` writes image beside map (``sonoflow evaluate facets-bone-real``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from operators.facets.bone import BoneMapParams, bone_probability

F64 = NDArray[np.float64]
REAL_PARAMS = BoneMapParams(shadow_offset_m=0.002, smooth_sigma_m=0.0003)
DOWNSAMPLE = 2
SEQUENCES = (("in-vivo lumbar (C5-2)", "SpineUltrasound-Lumbar-C5-Trimmed.mha", "SpineUltrasound-Lumbar-C5_config.xml"),
             ("in-vivo bone (L9-4)", "BoneUltrasound_L14.igs.mha", "BoneUltrasound_L14_config.xml"))


def default_data_dir() -> Path:
    """``shared/data/real_us`` beside the repository (the tests' convention)."""
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "real_us"


@dataclass(frozen=True, eq=False)
class RealBoneMap:
    name: str
    frame_index: int
    image: NDArray[np.uint8]  # cropped and downsampled, rows = depth
    region: NDArray[np.bool_]  # inside the imaged area
    probability: F64
    row_spacing_m: float


def real_bone_maps(data_dir: Path | str | None = None, frames: tuple[int, ...] = (0,),
                   params: BoneMapParams = REAL_PARAMS) -> list[RealBoneMap]:
    """The map of the given frame numbers of each in-vivo sequence in ``data_dir``; a clear error if none is there."""
    import cv2

    from operators.plus.sequence import read_metaimage
    from simrig.us.realism import imaged_region, pixel_spacing_mm

    folder = Path(data_dir) if data_dir is not None else default_data_dir()
    out = []
    for name, image_file, config in SEQUENCES:
        if not (folder / image_file).is_file() or not (folder / config).is_file():
            continue
        _, raw = read_metaimage(folder / image_file)
        seq = np.asarray(raw, dtype=np.uint8)
        region = imaged_region(seq)
        rows, cols = np.nonzero(region)
        box = (slice(rows.min(), rows.max() + 1), slice(cols.min(), cols.max() + 1))
        spacing_mm = pixel_spacing_mm(folder / config)
        row_spacing_m = float(spacing_mm[1]) * 1e-3 * DOWNSAMPLE
        for k in frames:
            if not 0 <= k < len(seq):
                raise IndexError(f"{image_file}: frame {k} of {len(seq)}")
            crop = np.asarray(seq[k][box], dtype=np.uint8)
            h, w = crop.shape[0] // DOWNSAMPLE, crop.shape[1] // DOWNSAMPLE
            small = np.asarray(cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA), dtype=np.uint8)
            inside = cv2.resize(region[box].astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
            p = bone_probability(small, row_spacing_m, params, col_spacing_m=float(spacing_mm[0]) * 1e-3 * DOWNSAMPLE)
            out.append(RealBoneMap(name, k, small, inside, np.where(inside, p, 0.0), row_spacing_m))
    if not out:
        raise FileNotFoundError(f"{folder}: none of {', '.join(s[1] for s in SEQUENCES)} (with its config) is there")
    return out


def intensity_baseline(m: RealBoneMap, sigma_px: float = 1.0) -> RealBoneMap:
    """The trivial map beside it: the grey level itself (Gaussian-smoothed), as a "probability"."""
    from dataclasses import replace

    from scipy import ndimage

    smooth = ndimage.gaussian_filter(m.image.astype(np.float64), sigma_px)
    return replace(m, probability=np.where(m.region, smooth / max(float(smooth.max()), 1e-12), 0.0))


def largest_component(mask: NDArray[np.bool_]) -> dict[str, float]:
    """The share of ``mask``'s pixels in its largest 8-connected part and that part's width (columns)."""
    from scipy import ndimage

    lab, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
    if n == 0:
        return {"share": 0.0, "width_px": 0.0}
    sizes = ndimage.sum(mask, lab, index=np.arange(1, n + 1))
    big = lab == 1 + int(np.argmax(sizes))
    cols = np.flatnonzero(big.any(axis=0))
    return {"share": float(sizes.max() / mask.sum()), "width_px": float(cols.max() - cols.min() + 1)}


def report_rows(maps: list[RealBoneMap]) -> list[dict[str, Any]]:
    """Per map and for the intensity baseline: :func:`shadow_contrast` and the top pixels' :func:`largest_component`."""
    rows = []
    for m in maps:
        for method, mm in (("bone probability", m), ("intensity (baseline)", intensity_baseline(m))):
            comp = largest_component(top_pixels(mm))
            rows.append({"sequence": m.name, "frame": m.frame_index, "method": method, **shadow_contrast(mm),
                         "largest_share": comp["share"], "largest_width_mm": comp["width_px"] * m.row_spacing_m * 1000})
    return rows


def top_pixels(m: RealBoneMap, fraction: float = 0.005) -> NDArray[np.bool_]:
    """The ``fraction`` of imaged pixels with the highest bone probability."""
    values = m.probability[m.region]
    return np.asarray(m.region & (m.probability >= np.quantile(values, 1.0 - fraction)), dtype=np.bool_)


def shadow_contrast(m: RealBoneMap, fraction: float = 0.005, band_m: tuple[float, float] = (0.003, 0.010)) -> dict[
        str, float]:
    """What the map claims, measured on the image: for its top ``fraction`` pixels, the mean grey at the pixel
    and in the band ``band_m`` below it (the shadow), against all imaged pixels at the same depths (the row's
    mean grey, so a darker depth does not count as a shadow).  ``shadow_ratio`` < 1: darker below than the
    image at that depth; ``echo_ratio`` > 1: brighter than the image at the pixel's depth."""
    img = m.image.astype(np.float64)
    inside = m.region
    counts = inside.sum(axis=1)
    row_mean = np.where(counts > 0, (img * inside).sum(axis=1) / np.maximum(counts, 1), np.nan)
    top = np.argwhere(top_pixels(m, fraction))
    a, b = (max(1, round(v / m.row_spacing_m)) for v in band_m)
    shadow, shadow_ref, echo, echo_ref = [], [], [], []
    for r, c in top:
        rr = np.arange(r + a, min(r + b + 1, img.shape[0]))
        rr = rr[inside[rr, c]]
        if rr.size == 0:
            continue
        shadow.append(img[rr, c].mean())
        shadow_ref.append(np.nanmean(row_mean[rr]))
        echo.append(img[r, c])
        echo_ref.append(row_mean[r])
    if not shadow:
        return {"pixels": 0.0, "shadow_ratio": float("nan"), "echo_ratio": float("nan")}
    return {"pixels": float(len(shadow)), "shadow_ratio": float(np.mean(shadow) / np.mean(shadow_ref)),
            "echo_ratio": float(np.mean(echo) / np.mean(echo_ref)),
            "top_depth_mm": float(np.median(top[:, 0]) * m.row_spacing_m * 1000)}


def figure(maps: list[RealBoneMap], out: Path | str) -> Path:
    """One row per map: the frame, the bone probability (scaled to its 99.9th percentile), and the frame
    with the top 0.5 % pixels in red.  PNG via OpenCV (no plotting library needed)."""
    import cv2

    rows: list[Any] = []
    height = 240
    for m in maps:
        scale = height / m.image.shape[0]
        size = (round(m.image.shape[1] * scale), height)
        grey = cv2.resize(m.image, size, interpolation=cv2.INTER_LINEAR)
        hi = float(np.quantile(m.probability[m.region], 0.999)) or 1.0
        scaled = np.clip(m.probability / hi * 255, 0, 255).astype(np.uint8)
        pm = cv2.resize(scaled, size, interpolation=cv2.INTER_LINEAR)
        over = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
        top = cv2.resize(top_pixels(m).astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
        over[top] = (0, 0, 255)
        tiles = [cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR), cv2.applyColorMap(pm, cv2.COLORMAP_INFERNO), over]
        row = np.concatenate([np.pad(t, ((0, 0), (0, 6), (0, 0)), constant_values=255) for t in tiles], axis=1)
        label = np.full((24, row.shape[1], 3), 255, np.uint8)
        cv2.putText(label, f"{m.name}, frame {m.frame_index}: image | bone probability | top 0.5 % in red",
                    (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([label, row]))
    width = max(r.shape[1] for r in rows)
    img = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows])
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"could not write {out}")
    return out
