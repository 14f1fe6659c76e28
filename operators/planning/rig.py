"""The rig's robot and emulator on a seed ch. 8 phantom instead of a lumbar subject.

The rig's operators build a ``Patient`` from their subject config; these subclasses reuse their
message handling unchanged and only swap what they simulate: the robot presses a flat soft layer
(the phantom's surface, ``simrig.tissue_contact.FlatTissue``) and the emulator renders the phantom
with the seed's probe (``ProbeGeometry.ch8_linear``).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from simrig.ops.robot_rig import RobotRig
from simrig.ops.us_emulator import UsEmulator
from sonoflow.operator import Context

PhantomName = Literal["square", "two_plates", "parallel_beams", "non_parallel_beams"]
MediumName = Literal["soft_tissue", "water"]


class _PhantomTruth:
    """What the robot publishes as ground truth for a phantom: which phantom in which medium."""

    def __init__(self, phantom: str, medium: str) -> None:
        self.phantom, self.medium = phantom, medium

    def ground_truth(self) -> dict[str, Any]:
        return {"phantom": self.phantom, "medium": self.medium, "source": "seed ch. 8, Fig. 8.1 / Table 8.1"}


class PhantomRobotRig(RobotRig):
    """The iiwa under force control on a phantom's flat surface (a soft layer of ``layer_mm``)."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        phantom: PhantomName = "square"
        medium: MediumName = "soft_tissue"
        layer_mm: float = Field(20.0, gt=1, le=100, description="soft layer the robot's contact model presses")
        physics_hz: int = Field(1000, gt=0)
        max_force_n: float = Field(20.0, gt=0, le=40)
        max_speed_mps: float = Field(0.05, gt=0, le=0.25)
        stale_after_ms: float = Field(80.0, gt=0)
        retract_after_ms: float = Field(1000.0, ge=0)
        start_xy_mm: tuple[float, float] = (0.0, -20.0)

    def setup(self, ctx: Context) -> None:
        from simrig.robot import RigConfig, RobotSim
        from simrig.safety import SafetyConfig
        from simrig.tissue_contact import FlatTissue

        cfg = ctx.config
        self.patient = _PhantomTruth(cfg.phantom, cfg.medium)
        safety = SafetyConfig(max_force_n=cfg.max_force_n, max_speed_mps=cfg.max_speed_mps,
                              stale_after_ns=round(cfg.stale_after_ms * 1e6),
                              retract_after_ns=round(cfg.retract_after_ms * 1e6))
        rig = RigConfig(physics_hz=cfg.physics_hz, safety=safety, noise_seed=int(ctx.rng.integers(0, 2**63)),
                        start_patient_xy_m=(cfg.start_xy_mm[0] / 1e3, cfg.start_xy_mm[1] / 1e3))
        self.sim = RobotSim(rig, FlatTissue(cfg.layer_mm / 1e3))
        self._published_truth = False
        self._mode = ""
        self._origin_ns = None


class PhantomUsEmulator(UsEmulator):
    """B-mode frames of a ch. 8 phantom with the seed's 2 MHz, 32.5 mm, 10 cm probe.

    ``reverberation_orders`` defaults to 0, as the evaluation renders (operators/planning/evaluate.py:
    with the emulator's reverberation the confidence maps stop marking the shadows)."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        phantom: PhantomName = "square"
        medium: MediumName = "soft_tissue"
        n_lines: int = Field(64, ge=16, le=1024)
        n_samples: int = Field(256, ge=64, le=4096)
        reverberation_orders: int = Field(0, ge=0, le=4)
        receiver_noise: bool = False
        vary_settings: bool = False
        gel_drying_per_min: float = Field(0.0, ge=0.0, le=1.0)

    def setup(self, ctx: Context) -> None:
        from simrig.ultrasound import ProbeGeometry, ch8_phantom

        cfg = ctx.config
        self.patient = ch8_phantom(cfg.phantom, cfg.medium)
        self.probe = ProbeGeometry.ch8_linear(n_lines=cfg.n_lines, n_samples=cfg.n_samples,
                                              reverberation_orders=cfg.reverberation_orders)
        self._first_stamp_ns = None
        self._world_from_probe = None
        self._force_n = 0.0
