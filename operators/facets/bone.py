"""A physics-based bone probability map (the facet localiser's second input channel, seed ch. 6.2.8).

The seed feeds its heat-map network "the Bone Probability Map" without defining it.  Here it is
what makes an echo bone in a B-mode image, with nothing learnt, so it applies to real frames too:
bone is a strong specular reflector that sound reaches, and it passes almost nothing on, so a
shadow lies beneath it.  Per pixel (rows = depth)

    P(r, c) = I(r, c) * C(r, c) * (1 - C(r + k, c)) * D(r, c)
    D(r, c) = clip(1 - mean(I(r + k .. r + k + b, c)) / I(r, c), 0, 1)

with ``I`` the intensity scaled to [0, 1] by the image's 99.5th percentile (clipped), ``C`` the
random-walk confidence map of seed ch. 8 (:class:`operators.confidence.core.ConfidenceMap`, Karamalis'
parameters), ``k`` the rows in ``shadow_offset_m`` of depth.  ``C(r)`` is high where sound still
arrives, ``1 - C(r + k)`` is high where almost none arrives just below: a bright pixel at the top of
a shadow; ``D`` says the shadow is dark in the image itself, ``b`` rows (``shadow_band_m``) below
the offset, against the pixel's own echo.  A bright pixel deep in the image (low ``C``) or one with
echoes continuing below it (a fascia: the random walk alone drops behind any strong edge, so ``C``
cannot tell the two apart, ``D`` can) scores lower; by how much depends on the echoes below: a
fascia as bright as the bone over speckle at a quarter of its grey scores 0.75 of the bone
(tests/unit/test_facets_bone.py).  ``D`` against the image's median grey instead of the pixel's
own echo suppresses such a fascia fully but lowers the rig AUC below to 0.896 (ties at zero).

Chosen on the rig's bone masks (64 x 64 frames of the medium facet set, subjects 11015 and 11018,
88 frames, pixel ROC AUC against the visible-bone mask): intensity alone 0.851, ``I (1 - C_below)``
0.883, ``I C (1 - C_below)`` 0.913 at a 3-pixel offset and 0.932 at 2 pixels (2 mm, the default),
with ``D`` over the 2 mm band below 0.953 (0.951 over 6 mm); Gaussian smoothing of the image
lowers it on these 1-pixel-thick masks (0.918 at sigma 0.7 px, without ``D``).
On all 440 test frames of that set (every 6th, ``sonoflow evaluate facets-bone``) the AUC is 0.925
against brightness's 0.813. :func:`mask_scores` measures it (tests/unit/test_facets_bone_rig.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from operators.confidence.core import ConfidenceMap, ConfidenceParams

F64 = NDArray[np.float64]
NORMALISE_PERCENTILE = 99.5


class BoneMapError(ValueError):
    """An image or spacing that has no bone probability map; says what was wrong."""


@dataclass(frozen=True)
class BoneMapParams:
    """``shadow_offset_m``: how far below a pixel its shadow is read; ``smooth_sigma_m``: Gaussian
    smoothing of the intensity before scaling (0: none; real frames at 0.15 mm pixels have speckle
    grains of several pixels, the rig's 64 x 64 frames about one)."""

    shadow_offset_m: float = 0.002
    shadow_band_m: float = 0.002
    smooth_sigma_m: float = 0.0
    confidence: ConfidenceParams = field(default_factory=ConfidenceParams)


def params_from_dict(d: dict[str, object]) -> BoneMapParams:
    """:class:`BoneMapParams` from its ``asdict`` (as weights metadata stores it)."""
    fields = dict(d)
    conf = fields.pop("confidence", {})
    return BoneMapParams(**fields, confidence=ConfidenceParams(**conf))  # type: ignore[arg-type]


_MAPS: dict[tuple[ConfidenceParams, str], ConfidenceMap] = {}


def _confidence(params: ConfidenceParams, method: str) -> ConfidenceMap:
    """One ConfidenceMap per parameter set: it keeps the factorisation of a shape between frames."""
    key = (params, method)
    if key not in _MAPS:
        _MAPS[key] = ConfidenceMap(params, method=method)  # type: ignore[arg-type]
    return _MAPS[key]


DEFAULT_PARAMS = BoneMapParams()


def bone_probability(image: NDArray[np.generic], row_spacing_m: float, params: BoneMapParams = DEFAULT_PARAMS, *,
                     col_spacing_m: float | None = None, method: str = "cholmod") -> F64:
    """``P`` (module docstring) of a grey ``image`` (rows = depth) with ``row_spacing_m`` metres of depth per
    row; float64 in [0, 1], same shape.  ``col_spacing_m`` (default the row spacing) only scales the smoothing."""
    img = np.asarray(image)
    if img.ndim != 2 or img.shape[0] < 4 or img.shape[1] < 1:
        raise BoneMapError(f"bone probability needs a 2-D grey image with at least 4 rows, got shape {img.shape}")
    if not (np.isfinite(row_spacing_m) and row_spacing_m > 0):
        raise BoneMapError(f"row_spacing_m must be a positive number of metres, got {row_spacing_m}")
    if params.shadow_offset_m <= 0 or params.shadow_band_m < 0 or params.smooth_sigma_m < 0:
        raise BoneMapError(f"shadow_offset_m must be positive, shadow_band_m and smooth_sigma_m not negative: {params}")
    f = img.astype(np.float64)
    if not np.isfinite(f).all():
        raise BoneMapError("image has NaN or infinite pixels")
    if f.max() == f.min():
        raise BoneMapError(f"image is constant ({f.flat[0]:g}): no echo, no bone")
    if params.smooth_sigma_m > 0:
        from scipy import ndimage

        cs = col_spacing_m if col_spacing_m is not None else row_spacing_m
        f = ndimage.gaussian_filter(f, (params.smooth_sigma_m / row_spacing_m, params.smooth_sigma_m / cs))
    f = f - f.min()
    scale = float(np.percentile(f, NORMALISE_PERCENTILE))
    intensity = np.clip(f / (scale if scale > 0 else float(f.max())), 0.0, 1.0)
    conf = np.clip(_confidence(params.confidence, method).map64(f), 0.0, 1.0)
    k = max(1, round(params.shadow_offset_m / row_spacing_m))
    below = np.vstack([conf[k:], np.repeat(conf[-1:], k, axis=0)])  # the last rows read the last row
    b = round(params.shadow_band_m / row_spacing_m)
    padded = np.vstack([intensity, np.repeat(intensity[-1:], k + b + 1, axis=0)])
    h = intensity.shape[0]
    under = np.mean([padded[k + j:k + j + h] for j in range(b + 1)], axis=0)
    dark = np.clip(1.0 - under / np.maximum(intensity, 1e-6), 0.0, 1.0)
    return np.asarray(intensity * conf * (1.0 - below) * dark, dtype=np.float64)


def depth_gradient(image: NDArray[np.generic]) -> F64:
    """The image gradient along depth (rows), central differences, of the image scaled to [0, 1] by
    its range: the third input channel of the localiser (the seed's "gradient along y")."""
    f = np.asarray(image, dtype=np.float64)
    span = float(f.max() - f.min())
    f = (f - f.min()) / span if span > 0 else np.zeros_like(f)
    return np.asarray(np.gradient(f, axis=0), dtype=np.float64)


def mask_scores(probability: F64, mask: NDArray[np.generic], *, threshold: float,
                tolerance_px: int = 1) -> dict[str, float]:
    """Pixel ROC AUC of ``probability`` against a bone ``mask`` (same shapes, stacked or single), and
    precision / recall at ``threshold`` with ``tolerance_px`` of slack (a detection counts when a mask
    pixel lies within that many pixels, a mask pixel is found when a detection does): the masks are
    one pixel thick and the echo is a pulse long."""
    from scipy import ndimage

    from operators.facets.evaluate import roc_auc

    p = np.asarray(probability, dtype=np.float64)
    m = np.asarray(mask).astype(bool)
    if p.shape != m.shape:
        raise BoneMapError(f"probability {p.shape} and mask {m.shape} differ in shape")
    p2 = p.reshape(-1, *p.shape[-2:])
    m2 = m.reshape(-1, *m.shape[-2:])
    size = 2 * tolerance_px + 1
    footprint = np.zeros((1, size, size), dtype=bool)
    footprint[0] = True
    det = p2 >= threshold
    near_mask = ndimage.binary_dilation(m2, structure=footprint) if tolerance_px > 0 else m2
    near_det = ndimage.binary_dilation(det, structure=footprint) if tolerance_px > 0 else det
    n_det, n_mask = int(det.sum()), int(m2.sum())
    return {"auc": roc_auc(m2.ravel(), p2.ravel()), "threshold": threshold, "tolerance_px": tolerance_px,
            "precision": float((det & near_mask).sum() / n_det) if n_det else float("nan"),
            "recall": float((m2 & near_det).sum() / n_mask) if n_mask else float("nan"),
            "bone_fraction": float(m2.mean()), "detected_fraction": float(det.mean())}
