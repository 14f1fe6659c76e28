"""The vertebra classifier on the guidance flow's transverse frames only.

The guidance emulator renders sagittal (trapezoidal) frames too; the level classifier would skip
each with a warning (another size).  Here a frame whose ``image_info.geometry`` is not the linear
probe's is passed over quietly: a ``status`` message (state ``skipped``) still goes out for it,
so a consumer that waits on the classifier in stamp order (the planner) is never held back.
"""

from __future__ import annotations

from typing import Any

from operators.levels.classifier import OperatorStatus, VertebraClassifier
from sonoflow.messages import Image, UsImageInfo, header, stamp_ns_of
from sonoflow.operator import Context, Yields


class TransverseVertebraClassifier(VertebraClassifier):
    """``VertebraClassifier`` on the frames of the linear (transverse) probe; others skipped quietly."""

    inputs = {"image_info": UsImageInfo, "image": Image}

    def setup(self, ctx: Context) -> None:
        super().setup(ctx)
        self._geometry: dict[int, str] = {}
        self.not_transverse = 0

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if port == "image_info":
            self._geometry[stamp_ns] = str(msg.geometry)
            return
        geometry = self._geometry.pop(stamp_ns, "linear")
        for old in [s for s in self._geometry if s < stamp_ns]:
            del self._geometry[old]
        if geometry != "linear":
            self.not_transverse += 1
            yield "status", OperatorStatus(header=header(stamp_ns, msg.header.frame_id), state="skipped",
                                           detail=f"{geometry} frame: not a transverse view", skipped=self.skipped)
            return
        yield from super().on_input(port, msg, ctx) or ()

    def status_fields(self) -> dict[str, Any]:
        return {"not_transverse": self.not_transverse}
