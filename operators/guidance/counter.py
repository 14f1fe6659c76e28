"""The level count inside the guidance planner: the force and probability processors and the CPD
fusion of ``flows/spine_scan.yaml``, run in-process through ``sonoflow.host.OperatorHost``.

Why not as operators of the flow: the planner must wait for the fusion's final levels, and in sim
time a lagged feedback input holds each tick until the producer has published something stamped
within the lag.  The fusion publishes only as the probe moves along the spine (nothing while it
descends at the start or holds at the end) and its final only when its inputs end, so a planner
waiting on it with any lag shorter than those silences would stop the robot that the fusion waits
for (a deadlock); a longer lag would delay every run by that much.  Fed here from the planner's
own (lagged, continuous) pose, wrench and probability inputs, the same operator classes with the
same configuration see the sweep's messages in the same stamp order and give the same final levels.
"""

from __future__ import annotations

from typing import Any

from operators.levels.ops import ForceProcessor, LevelFusion, ProbabilityProcessor
from sonoflow.host import OperatorHost, Output

FORCE_CONFIG: dict[str, Any] = {"smooth_cutoff_hz": 1.0}
PROBABILITY_CONFIG: dict[str, Any] = {"sample_rate_hz": 13, "smooth_cutoff_hz": 1.0}
FUSION_CONFIG: dict[str, Any] = {"method": "cpd", "signals": "fusion", "live": False}
"""As flows/spine_scan.yaml (1 Hz low-pass, CPD on the fused signals); the live estimate is off
because nothing reads it and it is recomputed per grid point; the final does not depend on it."""


class LevelCounter:
    """Feed it the sweep's pose, wrench and probability messages; :meth:`finish` gives the levels."""

    def __init__(self, seed: int, *, force: dict[str, Any] | None = None,
                 probability: dict[str, Any] | None = None, fusion: dict[str, Any] | None = None) -> None:
        self.force = OperatorHost(ForceProcessor, operator_id="force", config=force or FORCE_CONFIG, seed=seed)
        self.probability = OperatorHost(ProbabilityProcessor, operator_id="probability",
                                        config=probability or PROBABILITY_CONFIG, seed=seed)
        # The clock inputs serve a fusion fed through a flow's merge; here nothing feeds or ends them.
        self.fusion = OperatorHost(LevelFusion, operator_id="fusion", config=fusion or FUSION_CONFIG, seed=seed,
                                   wired_inputs=[p for p in LevelFusion.inputs if not p.endswith("_clock")])
        for host in (self.force, self.probability, self.fusion):
            host.setup()
        self.statuses: list[dict[str, str]] = []
        self.finals: dict[str, Any] = {}
        self.levels: Any | None = None
        self.finished = False

    def pose(self, msg: Any) -> None:
        self._route("force", self.force.push("probe_pose", msg))
        self._route("probability", self.probability.push("probe_pose", msg))

    def wrench(self, msg: Any) -> None:
        self._route("force", self.force.push("wrench", msg))

    def probability_sample(self, msg: Any) -> None:
        self._route("probability", self.probability.push("probability", msg))

    def finish(self) -> Any | None:
        """End the sweep: zero-phase finals, then the fusion's final levels (None when there are none)."""
        if self.finished:
            return self.levels
        self.finished = True
        for name, host in (("force", self.force), ("probability", self.probability)):
            for port in host.wired_inputs:
                self._route(name, host.end_input(port))
            self._route(name, host.stop())
        for port in ("force", "probability"):
            self._fused(self.fusion.end_input(port))
        for name, msg in sorted(self.finals.items()):
            self._fused(self.fusion.push(f"{name}_final", msg))
        for port in ("force_final", "probability_final"):
            self._fused(self.fusion.end_input(port))
        self._fused(self.fusion.stop())
        return self.levels

    def _route(self, name: str, outputs: list[Output]) -> None:
        for port, msg in outputs:
            if port == "spatial":
                self._fused(self.fusion.push(name, msg))
            elif port == "final":
                self.finals[name] = msg
            elif port == "status":
                self._status(name, msg)

    def _fused(self, outputs: list[Output]) -> None:
        for port, msg in outputs:
            if port == "levels" and msg.final:
                self.levels = msg
            elif port == "status":
                self._status("fusion", msg)

    def _status(self, name: str, msg: Any) -> None:
        self.statuses.append({"operator": name, "severity": str(msg.severity), "code": str(msg.code),
                              "detail": str(msg.detail)})
