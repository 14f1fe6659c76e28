"""The compounded volume's slice as a PNG at the end of a flow (what the flow ends with besides the NRRD)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from sonoflow.messages import Image, array_from_image
from sonoflow.operator import Context, Operator


class SlicesPng(Operator):
    """Keeps the newest ``slice`` and writes it, scaled to 0-255, to ``path`` when the inputs end."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        path: str = "out/shadow-scan.png"
        scale: int = 4

    inputs = {"slice": Image}

    def setup(self, ctx: Context) -> None:
        self._last: np.ndarray | None = None

    def on_input(self, port: str, msg: Any, ctx: Context) -> None:
        self._last = np.array(array_from_image(msg), dtype=np.float32)

    def on_stop(self, ctx: Context) -> None:
        import cv2

        if self._last is None:
            ctx.log.warning("no slice received: %s not written", ctx.config.path)
            return
        img = np.nan_to_num(self._last, nan=0.0, posinf=0.0, neginf=0.0)  # a NaN pixel must not blank the PNG
        if img.size == 0:
            ctx.log.warning("the last slice has no pixels (%s): %s not written", "x".join(map(str, img.shape)),
                            ctx.config.path)
            return
        top = float(img.max())
        scaled = np.zeros(img.shape) if top <= 0 else img * (255.0 / top)
        out = np.clip(scaled, 0, 255).astype(np.uint8)
        s = ctx.config.scale
        big = cv2.resize(out, (out.shape[1] * s, out.shape[0] * s), interpolation=cv2.INTER_NEAREST)
        path = Path(ctx.config.path)
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), big)
        ctx.log.info("wrote %s", path)
