"""The enhanced facet image for the clinician (seed ch. 6.2.3 and Fig. 6.12; issue 14 step 6).

What the seed says: "an enhanced image of the facet can be additionally computed and provided to
the sonographers to ease the injection", and Fig. 6.12 is captioned "the result of the facet
detection and facet enhancement for one sample test sweep". It names no formula, so this is ours,
built from the three things the localiser already has for a frame (its input channels and output):

1. **Scan conversion.** The frame (rows = samples along each line, columns = lines fanning out from
   the trapezoid's virtual apex) is resampled onto a Cartesian grid of the image plane in the probe
   frame (:func:`scan_convert`: column ``i`` at ``x = (i - (W - 1) / 2) dx``, row ``j`` at
   ``z = (j + 0.5) dz``), so a clinician sees true shapes and 3D Slicer can place the image with
   one matrix (``operators.bridges.igtl_out.image_to_probe_mm`` is exactly that grid). Outside the
   fan: 0.
2. **The facet region** (:func:`heat_region`): the localiser's heat map (its spatial softmax),
   scan-converted, widened by a Gaussian of ``region_sigma_m`` (the operator's default 4 mm: the
   localiser's mean in-plane error on the classifier's planes, docs/facets.md) and scaled to a peak
   of 1; under ``region_cutoff`` it is 0, so the rest of the image is the B-mode, bit for bit.
3. **Enhancement** (:func:`enhance_facet`): inside the region every pixel is pulled towards white by
   ``region * (lift + boost * bone)``, ``bone`` the bone probability map scaled to 1 at its peak in
   the region: the articular processes' echoes light up most, the tissue around them a little (the
   region shows even where no bone was found), and the grey order of the B-mode is kept (a
   monotone map per pixel), so the speckle the clinician reads is not replaced by a drawing.
4. **The estimate** as a white ring of ``marker_radius_m`` around the localiser's joint position.

The output is grey (mono8): the existing OpenIGTLink bridge sends mono8/mono16 IMAGEs, and Slicer
colours a scalar volume with its own lookup tables.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


class EnhancedImageError(ValueError):
    """Inputs the enhanced facet image cannot be made from; says which and why."""


@dataclass(frozen=True)
class Fan:
    """The scan geometry of a frame: lines start evenly over ``aperture_m`` on the face and point
    away from a virtual apex ``apex_distance_m`` behind it (inf: parallel lines, a linear probe);
    ``n_samples`` samples along each line over ``depth_m``, sample ``s`` at ``s depth / n_samples``."""

    aperture_m: float
    apex_distance_m: float
    depth_m: float
    n_samples: int

    def __post_init__(self) -> None:
        if not (self.aperture_m > 0 and self.depth_m > 0 and self.apex_distance_m > 0 and self.n_samples >= 2):
            raise EnhancedImageError(f"a fan needs a positive aperture, depth and apex distance and at least 2 "
                                     f"samples per line, got {self}")

    @classmethod
    def from_half_angle(cls, aperture_m: float, half_angle_deg: float, depth_m: float, n_samples: int) -> Fan:
        """From what ``UsImageInfo`` carries: the outer lines' angle (0: a linear probe)."""
        if not (0.0 <= half_angle_deg < 89.0):
            raise EnhancedImageError(f"steer_half_angle_deg must be in [0, 89), got {half_angle_deg}")
        apex = math.inf if half_angle_deg == 0 else (aperture_m / 2) / math.tan(math.radians(half_angle_deg))
        return cls(float(aperture_m), float(apex), float(depth_m), int(n_samples))

    def half_width_m(self) -> float:
        """The widest |x| the fan reaches (its outer lines at full depth)."""
        theta = math.atan(self.aperture_m / 2 / self.apex_distance_m)
        return self.aperture_m / 2 + self.depth_m * math.sin(theta)


@dataclass(frozen=True)
class Grid:
    """The Cartesian image-plane grid: ``rows`` x ``cols`` pixels of ``spacing_m`` (square)."""

    rows: int
    cols: int
    spacing_m: float

    @classmethod
    def covering(cls, fan: Fan, spacing_m: float) -> Grid:
        if not (math.isfinite(spacing_m) and spacing_m > 0):
            raise EnhancedImageError(f"spacing_m must be a positive number of metres, got {spacing_m}")
        half = math.ceil(fan.half_width_m() / spacing_m)
        return cls(rows=math.ceil(fan.depth_m / spacing_m), cols=2 * half + 1, spacing_m=float(spacing_m))

    def xz_m(self, row: F64 | float, col: F64 | float) -> tuple[F64, F64]:
        """Probe-frame (x, z) of a (sub)pixel."""
        c = np.asarray(col, dtype=np.float64)
        r = np.asarray(row, dtype=np.float64)
        return (c - (self.cols - 1) / 2) * self.spacing_m, (r + 0.5) * self.spacing_m

    def pixel(self, x_m: float, z_m: float) -> tuple[float, float]:
        """(row, col) of a probe-frame point."""
        return z_m / self.spacing_m - 0.5, x_m / self.spacing_m + (self.cols - 1) / 2


def scanline_pixel(x_m: F64, z_m: F64, rows: int, cols: int, fan: Fan) -> tuple[F64, F64]:
    """(row, col) in a ``rows`` x ``cols`` beam-space frame of ``fan`` (the full frame, or one
    area-resized from it) of probe-frame points: the line through the point and the apex, and the
    distance along it. Agrees with ``operators.facets.heatmap.probe_to_pixel`` for a square frame."""
    x = np.asarray(x_m, dtype=np.float64)
    z = np.asarray(z_m, dtype=np.float64)
    theta = np.arctan2(x, z + fan.apex_distance_m) if math.isfinite(fan.apex_distance_m) else np.zeros_like(x)
    x0 = x - z * np.tan(theta)
    d = z / np.cos(theta)
    col = (x0 / fan.aperture_m + 0.5) * cols - 0.5
    row = (d + 0.5 * fan.depth_m / fan.n_samples) * rows / fan.depth_m - 0.5
    return row, col


@lru_cache(maxsize=8)
def _remap_tables(fan: Fan, grid: Grid, rows: int, cols: int) -> tuple[NDArray[np.float32], NDArray[np.float32],
                                                                       NDArray[np.bool_]]:
    """Where each grid pixel reads the beam-space frame (cv2.remap's maps) and whether it is inside
    the fan; the same for every frame of a probe mode, so computed once (read-only)."""
    rr, cc = np.mgrid[0:grid.rows, 0:grid.cols]
    x, z = grid.xz_m(rr, cc)
    row, col = scanline_pixel(x, z, rows, cols, fan)
    inside = (row >= -0.5) & (row <= rows - 0.5) & (col >= -0.5) & (col <= cols - 0.5)
    tables = (np.clip(col, 0, cols - 1).astype(np.float32), np.clip(row, 0, rows - 1).astype(np.float32), inside)
    for t in tables:
        t.flags.writeable = False
    return tables


def scan_convert(frame: NDArray[np.generic], fan: Fan, grid: Grid) -> tuple[F64, NDArray[np.bool_]]:
    """``frame`` (beam space, any resolution of ``fan``) on ``grid``, bilinear; and the mask of the
    grid pixels inside the fan (0 outside)."""
    import cv2

    f = np.asarray(frame)
    if f.ndim != 2 or min(f.shape) < 2:
        raise EnhancedImageError(f"a frame is 2-D (rows, cols) with at least 2 of each, got shape {f.shape}")
    f64 = f.astype(np.float64)
    if not np.isfinite(f64).all():
        raise EnhancedImageError("frame has NaN or infinite values")
    map_x, map_y, inside = _remap_tables(fan, grid, int(f.shape[0]), int(f.shape[1]))
    out = cv2.remap(f64, map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.where(inside, out, 0.0), inside


def heat_region(heat: F64, spacing_m: float, *, sigma_m: float = 0.004, cutoff: float = 0.05) -> F64:
    """The facet region from a (scan-converted) heat map: widened by a Gaussian of ``sigma_m``,
    scaled to a peak of 1, 0 under ``cutoff``. All zero for a heat map with nothing in it."""
    import cv2

    h = np.asarray(heat, dtype=np.float64)
    if h.ndim != 2:
        raise EnhancedImageError(f"a heat map is 2-D, got shape {h.shape}")
    if not np.isfinite(h).all() or (h < 0).any():
        raise EnhancedImageError("a heat map holds finite non-negative values (a spatial softmax)")
    if not (0 <= cutoff < 1) or sigma_m < 0:
        raise EnhancedImageError(f"cutoff must be in [0, 1) and sigma_m not negative, got {cutoff}, {sigma_m}")
    if sigma_m > 0:
        h = np.asarray(cv2.GaussianBlur(h, (0, 0), sigmaX=sigma_m / spacing_m, borderType=cv2.BORDER_CONSTANT),
                       dtype=np.float64)
    peak = float(h.max())
    if peak <= 0:
        return np.zeros_like(h)
    region = h / peak
    region[region < cutoff] = 0.0
    return region


def enhance_facet(bmode: NDArray[np.generic], bone: F64, region: F64, *, lift: float = 0.3, boost: float = 0.7,
                  marker_px: tuple[float, float] | None = None, marker_radius_px: float = 10.0) -> U8:
    """The enhanced image (uint8) of a grey ``bmode`` (uint8 range) with its ``bone`` probability
    map and the facet ``region`` (0-1), all the same shape: ``B + region (lift + boost bone_n)
    (255 - B)``; a white ring around ``marker_px`` (row, col) when given. Pixels where ``region``
    is 0 and off the ring are the B-mode's."""
    import cv2

    b = np.asarray(bmode, dtype=np.float64)
    if b.ndim != 2:
        raise EnhancedImageError(f"the B-mode is 2-D, got shape {b.shape}")
    for name, a in (("bone", bone), ("region", region)):
        if np.shape(a) != b.shape:
            raise EnhancedImageError(f"{name} map has shape {np.shape(a)}, the B-mode {b.shape}: they must match")
        if not np.isfinite(a).all() or (np.asarray(a) < 0).any() or (np.asarray(a) > 1 + 1e-9).any():
            raise EnhancedImageError(f"{name} map must hold values in [0, 1]")
    if not (np.isfinite(b).all() and b.min() >= 0 and b.max() <= 255):
        raise EnhancedImageError(f"the B-mode must be grey in [0, 255], got [{b.min():g}, {b.max():g}]")
    if not (lift >= 0 and boost >= 0 and lift + boost <= 1):
        raise EnhancedImageError(f"lift and boost must be non-negative with lift + boost <= 1, got {lift}, {boost}")
    r = np.asarray(region, dtype=np.float64)
    bone_in = np.asarray(bone, dtype=np.float64) * (r > 0)
    peak = float(bone_in.max())
    bone_n = bone_in / peak if peak > 0 else bone_in
    out = b + r * (lift + boost * bone_n) * (255.0 - b)
    pixels = np.clip(np.rint(out), 0, 255).astype(np.uint8)
    if marker_px is not None:
        row, col = marker_px
        if not (math.isfinite(row) and math.isfinite(col)):
            raise EnhancedImageError(f"marker position must be finite, got {marker_px}")
        cv2.circle(pixels, (round(col), round(row)), max(1, round(marker_radius_px)), 255, thickness=1,
                   lineType=cv2.LINE_8)
    return pixels


@dataclass(frozen=True, eq=False)
class EnhancedFrame:
    """The enhanced image on ``grid`` and where the joint is in it (None: no estimate drawn)."""

    pixels: U8
    grid: Grid
    joint_px: tuple[float, float] | None
    joint_xz_m: tuple[float, float] | None


def enhanced_facet_frame(frame: NDArray[np.generic], bone: F64 | None, heat: F64 | None,
                         joint_xz_m: tuple[float, float] | None, fan: Fan, *, spacing_m: float = 0.0003,
                         region_sigma_m: float = 0.004, region_cutoff: float = 0.05, lift: float = 0.3,
                         boost: float = 0.7, marker_radius_m: float = 0.003) -> EnhancedFrame:
    """One frame end to end: ``frame`` (beam space, uint8 grey), ``bone`` and ``heat`` (beam space of
    the same fan at the localiser's resolution; ``heat`` None: no region, the scan-converted B-mode
    alone, and ``bone`` is not read: it may be None) and the joint's probe-frame (x, z) from the
    localiser (None: no ring)."""
    grid = Grid.covering(fan, spacing_m)
    bmode, inside = scan_convert(frame, fan, grid)
    if heat is None:  # nothing to enhance: the bone map is not needed
        region = bone_c = np.zeros_like(bmode)
    elif bone is None:
        raise EnhancedImageError("a heat map needs the bone probability map of the same frame")
    else:
        bone_c = np.clip(scan_convert(bone, fan, grid)[0], 0.0, 1.0)
        region = heat_region(scan_convert(heat, fan, grid)[0], spacing_m, sigma_m=region_sigma_m,
                             cutoff=region_cutoff) * inside
    marker = grid.pixel(*joint_xz_m) if joint_xz_m is not None else None
    pixels = enhance_facet(np.clip(bmode, 0, 255), bone_c, region, lift=lift, boost=boost, marker_px=marker,
                           marker_radius_px=marker_radius_m / spacing_m)
    return EnhancedFrame(pixels, grid, marker, joint_xz_m)
