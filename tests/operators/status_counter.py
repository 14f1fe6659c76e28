"""An operator with status fields of its own, for testing that they reach the board and the file."""

from __future__ import annotations

from typing import Any

from sonoflow.messages import Sample
from sonoflow.operator import Context, Operator


class SignCounter(Operator):
    """Counts the samples it is fed by sign, in its status fields (like the robot's refusals)."""

    inputs = {"signal": Sample}

    def setup(self, ctx: Context) -> None:
        self.by_sign: dict[str, int] = {}
        self.last = ""

    def on_input(self, port: str, msg: Any, ctx: Context) -> None:
        sign = "negative" if msg.value < 0 else "positive"
        self.by_sign[sign] = self.by_sign.get(sign, 0) + 1
        self.last = f"{sign}: {msg.value:.3f}"

    def status_fields(self) -> dict[str, Any]:
        return {"samples": dict(sorted(self.by_sign.items())), "last": self.last}
