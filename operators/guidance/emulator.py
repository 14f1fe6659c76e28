"""The ultrasound emulator with the probe's mode following its orientation: linear when transverse,
steered trapezoidal when paramedian-sagittal (seed ch. 6.2.2/6.2.4: the L8-3's two modes).

``simrig.ops.us_emulator.UsEmulator`` fixes its geometry in ``setup`` (``probe: linear |
trapezoidal``), so one emulator cannot give both views of the guidance.  This subclass builds
both probes and picks one per frame from the pose: the array (probe x) nearer the patient's x is
a transverse view, nearer y (along the spine) a sagittal one.  Each mode has its own session
settings (gain, TGC, dynamic range, gel) drawn as the parent draws them, the sagittal one from the
next session number.  Nothing else changes: the frames, masks, labels and ``image_info`` (whose
``geometry`` says the mode) are the parent's.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field

from simrig.ops.us_emulator import UsEmulator
from simrig.ultrasound import ProbeGeometry, draw_session_settings, probe_pose, render_frame
from simrig.us import kernels
from sonoflow.operator import Context, Yields


def is_sagittal(world_from_probe: np.ndarray) -> bool:
    """True when the probe's array runs more along the spine (patient y) than across it (x)."""
    axis = np.asarray(world_from_probe)[:3, 0]
    return bool(abs(axis[1]) > abs(axis[0]))


class GuidanceUsEmulator(UsEmulator):
    """``UsEmulator`` with ``probe: linear`` for transverse poses and a trapezoidal probe for sagittal ones."""

    class Config(UsEmulator.Config):
        sagittal_n_lines: int = Field(128, ge=16, le=1024, description="the facet dataset's full profile")
        sagittal_n_samples: int = Field(256, ge=64, le=4096)
        sagittal_half_angle_deg: float = Field(20.0, gt=0, lt=45)

    def setup(self, ctx: Context) -> None:
        super().setup(ctx)
        cfg = ctx.config
        trapezoid = ProbeGeometry.trapezoidal(half_angle_deg=cfg.sagittal_half_angle_deg, n_lines=cfg.sagittal_n_lines,
                                              n_samples=cfg.sagittal_n_samples, depth_m=cfg.depth_mm / 1000)
        if cfg.vary_settings:
            subject_seed = cfg.subject.seed if cfg.subject.seed is not None else ctx.seed
            rng = np.random.default_rng(np.random.SeedSequence([int(subject_seed) % 2**63, cfg.session + 1, 0x5E55]))
            trapezoid = draw_session_settings(trapezoid, rng)
        self._probes = {False: self.probe, True: trapezoid}
        if kernels.enabled():  # the trapezoidal tables now, not on the first sagittal frame (no noise draw)
            y_m = self.patient.ground_truth()["spinous_y_m"]["L3"]
            render_frame(self.patient, probe_pose(self.patient, y_m, "paramedian_sagittal"), trapezoid, force_n=2.0)

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        if port == "frame_tick" and self._world_from_probe is not None:
            self.probe = self._probes[is_sagittal(self._world_from_probe)]
        yield from super().on_input(port, msg, ctx) or ()
