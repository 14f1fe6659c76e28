"""A PNG grid of augmentations: per transform, the original and several draws, bone outlined."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from operators.augment.base import Compose, Mask, NoBonePolicy, Transform
from operators.augment.deformation import DeformationParams, effective_d_probe_px

CAPTION_PX = 18
OUTLINE_BGR = (0, 220, 255)


def _to_u8(image: NDArray[Any]) -> NDArray[np.uint8]:
    if image.dtype == np.uint8:
        return np.asarray(image, np.uint8)
    values = image.astype(np.float64)
    lo, hi = float(values.min()), float(values.max())
    return np.zeros(image.shape, np.uint8) if hi <= lo else np.rint((values - lo) * (255 / (hi - lo))).astype(np.uint8)


def tile(image: NDArray[np.generic], mask: Mask, caption: str, height_px: int) -> NDArray[np.uint8]:
    """The image in colour, the mask's outline drawn on it, scaled to ``height_px``, a caption above."""
    bgr = cv2.cvtColor(_to_u8(image), cv2.COLOR_GRAY2BGR)
    scale = height_px / image.shape[0]
    width_px = max(1, round(image.shape[1] * scale))
    bgr = cv2.resize(bgr, (width_px, height_px), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    if mask is not None and (mask > 0).any():
        small = cv2.resize((mask > 0).astype(np.uint8), (width_px, height_px), interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(small, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(bgr, contours, -1, OUTLINE_BGR, 1)
    head = np.full((CAPTION_PX, width_px, 3), 32, np.uint8)
    font_scale = 0.4
    while font_scale > 0.2 and cv2.getTextSize(caption, cv2.FONT_HERSHEY_SIMPLEX, font_scale, 1)[0][0] > width_px - 6:
        font_scale -= 0.02
    cv2.putText(head, caption, (3, CAPTION_PX - 5), cv2.FONT_HERSHEY_SIMPLEX, font_scale, (240, 240, 240), 1,
                cv2.LINE_AA)
    return np.vstack([head, bgr])


def grid_figure(image: NDArray[np.generic], mask: Mask, transforms: Sequence[Transform], draws: int,
                rng: np.random.Generator, *, on_no_bone: NoBonePolicy = "error", height_px: int = 256
                ) -> tuple[NDArray[np.uint8], list[str]]:
    """Rows = transforms, columns = original + ``draws`` draws; also the skip notes."""
    from operators.augment.cli import describe

    rows, notes = [], []
    for t in transforms:
        cells = [tile(image, mask, f"original ({t.name})", height_px)]
        compose = Compose((t,), on_no_bone)
        for _ in range(draws):
            d = compose.draw(rng)
            result = compose.apply(image, mask, d)
            caption = describe(d[0].params) or t.name
            if isinstance(d[0].params, DeformationParams) and mask is not None and (mask > 0).any():
                applied = effective_d_probe_px(mask > 0, d[0].params.d_probe_px, d[0].params.max_strain)
                if applied < d[0].params.d_probe_px:
                    caption += f" ({applied:.3g} applied)"
            if result.skipped:
                notes.append(f"skipped {t.name}: {result.skipped[0][1]}")
                caption = "skipped: no bone"
            cells.append(tile(result.image, result.mask, caption, height_px))
        gap = np.zeros((cells[0].shape[0], 4, 3), np.uint8)
        row = [cells[0]]
        for c in cells[1:]:
            row += [gap, c]
        rows.append(np.hstack(row))
    width = max(r.shape[1] for r in rows)
    padded = [np.pad(r, ((0, 4), (0, width - r.shape[1]), (0, 0))) for r in rows]
    return np.vstack(padded), notes
