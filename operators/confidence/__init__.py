"""Confidence maps (Karamalis et al. 2012) as a streaming operator; the maths is in ``core``."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from operators.confidence.core import (
    ConfidenceInputError,
    ConfidenceMap,
    ConfidenceParams,
    confidence_map,
)
from sonoflow.messages import Image, array_from_image, image_from_array, stamp_ns_of
from sonoflow.operator import Context, Operator, Yields

__all__ = ["ConfidenceInputError", "ConfidenceMap", "ConfidenceMapOperator", "ConfidenceParams", "confidence_map"]


def grey(pixels: np.ndarray) -> np.ndarray:
    """A (rows, cols) grey image from mono or rgb(a) pixels (colour: the mean of r, g, b)."""
    return pixels if pixels.ndim == 2 else pixels[..., :3].mean(axis=2)


class ConfidenceMapOperator(Operator):
    """``image`` in, its confidence map out as a 32FC1 ``sensor_msgs/Image`` with the input's header.

    A frame that has no map (blank, constant) is skipped with a warning and counted in
    ``skipped``: publishing NaN or a made-up map would poison compounding and the planner.
    """

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        alpha: float = Field(2.0, ge=0, description="depth attenuation (Beer-Lambert), per image depth")
        beta: float = Field(90.0, gt=0, description="edge contrast of the random walk")
        gamma: float = Field(0.05, ge=0, description="penalty on horizontal and diagonal moves")
        sink: Literal["all", "mid", "min"] = "all"
        solver: Literal["cholmod", "pardiso"] = Field(
            "cholmod", description="cholmod (bundled with cvxopt, one core) or pardiso (MKL, optional: "
            "pip install -e '.[pardiso]'); the same map to 1e-6, each byte-reproducible on its own")
        threads: int = Field(1, ge=1, le=64, description="pardiso's threads per frame (its map's bytes "
                             "do not depend on it up to 2; cholmod ignores it)")

    inputs = {"image": Image}
    outputs = {"confidence": Image}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self._map = ConfidenceMap(ConfidenceParams(cfg.alpha, cfg.beta, cfg.gamma, cfg.sink),
                                  method=cfg.solver, threads=cfg.threads)
        self.skipped = 0

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        try:
            conf = self._map(grey(array_from_image(msg)))
        except ConfidenceInputError as exc:
            self.skipped += 1
            ctx.log.warning("frame at %s ns skipped (%d so far): %s", stamp_ns_of(msg), self.skipped, exc)
            return
        yield "confidence", image_from_array(conf, stamp_ns=stamp_ns_of(msg) or 0, frame_id=msg.header.frame_id)
