"""Facet frame classification in the guidance flow: P(facet joint in view) per sagittal frame.

The shipped facet classifier (``operators/facets/weights/facets-small.pt``, trained on the simulated
Dataset III at 64 x 64) runs on the frames the emulator rendered with its trapezoidal probe
(``image_info.geometry``); a transverse frame gets NaN, so the output has one sample per frame and
a consumer's stamp merge never waits for a sagittal frame that is not coming.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from sonoflow.errors import MessageError
from sonoflow.messages import Image, Sample, UsImageInfo, array_from_image, header, stamp_ns_of
from sonoflow.operator import Context, Operator, Yields

DEFAULT_WEIGHTS = str(Path(__file__).resolve().parents[1] / "facets" / "weights" / "facets-small.pt")


class FacetFrameClassifier(Operator):
    """``image`` + ``image_info`` in, ``probability`` of a facet joint out (NaN: not a sagittal frame)."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        weights: str = Field(DEFAULT_WEIGHTS, description="a facet classifier written by `sonoflow train facets`")
        threads: int = Field(1, ge=1)
        geometry: str = Field("trapezoidal", description="classify the frames of this probe mode only")

    inputs = {"image_info": UsImageInfo, "image": Image}
    outputs = {"probability": Sample}

    def setup(self, ctx: Context) -> None:
        import torch

        from operators.facets.train import load_facet_model

        torch.set_num_threads(ctx.config.threads)
        self.model, self.meta = load_facet_model(ctx.config.weights)
        self.size = int(self.meta["input_size"])
        self._geometry: dict[int, str] = {}
        self.classified = 0

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if port == "image_info":
            self._geometry[stamp_ns] = str(msg.geometry)
            return
        geometry = self._geometry.pop(stamp_ns, "")
        for old in [s for s in self._geometry if s < stamp_ns]:
            del self._geometry[old]
        value = math.nan
        if geometry == ctx.config.geometry:
            from operators.levels.classifier import predict
            from operators.levels.dataset import resize_frame

            try:
                pixels = resize_frame(array_from_image(msg), self.size)
            except (MessageError, ValueError) as exc:
                ctx.log.warning("frame at %d ns not classified: %s", stamp_ns, exc)
            else:
                value = float(predict(self.model, [pixels], size=self.size)[0])
                self.classified += 1
        yield "probability", Sample(header=header(stamp_ns, msg.header.frame_id), value=value)

    def status_fields(self) -> dict[str, Any]:
        return {"classified": self.classified}
