"""The default autonomous sweep of seed section 6.2.3, as a pure function of sim time.

The probe starts at the sacrum in transverse orientation, the force ramps up to its setpoint
and settles, then the probe moves cranially up the spine at constant speed (12, 20 or 40 mm/s,
Table 6.1) under constant force: 10 N for BMI < 23, 15 N otherwise (section 6.2.5: higher BMI
needs 10-15 N for the vertebrae to show in the force).  Start and stop are smooth trapezoids,
the acceleration and deceleration the seed's drift filter (section 6.2.5) exists to remove.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from simrig.controller import matrix_to_quat, quat_to_matrix
from simrig.safety import ProbeCommand
from simrig.tissue_contact import TRANSVERSE_QUAT_XYZW, TissueSurface

FloatArray = NDArray[np.float64]

SEED_SPEEDS_MPS: tuple[float, ...] = (0.012, 0.020, 0.040)
SEED_FORCES_N: tuple[float, ...] = (2.0, 10.0, 15.0)
BMI_FORCE_THRESHOLD = 23.0


def default_force_n(bmi: float) -> float:
    """Sweep force for a subject: 10 N below BMI 23, 15 N at or above."""
    if not math.isfinite(bmi) or bmi <= 0.0:
        raise ValueError(f"BMI must be a positive number, got {bmi}")
    return 10.0 if bmi < BMI_FORCE_THRESHOLD else 15.0


@dataclass(frozen=True)
class SweepConfig:
    speed_mps: float = 0.020
    length_m: float = 0.20  # sacrum to above L1 at about 10 s (seed: ~10 s breath hold)
    force_n: float = 10.0
    start_patient_xy_m: tuple[float, float] = (0.0, 0.0)
    force_ramp_s: float = 0.5
    settle_s: float = 0.5
    acceleration_mps2: float = 0.1
    quat_patient_xyzw: tuple[float, float, float, float] = TRANSVERSE_QUAT_XYZW
    skin_chord_m: float | None = None
    """Pitch the probe so its array lies on the skin chord of this length (the array's own length,
    38 mm for the L8-3): on a lordotic back a level face lifts off at one end. None: hold the
    orientation fixed, as the seed's transverse sweeps do."""

    def __post_init__(self) -> None:
        if not self.speed_mps > 0.0 or not self.acceleration_mps2 > 0.0:
            raise ValueError("speed and acceleration must be positive")
        if not self.length_m >= 0.0 or not self.force_n > 0.0:
            raise ValueError("length must be non-negative and force positive")
        if self.force_ramp_s < 0.0 or self.settle_s < 0.0:
            raise ValueError("ramp and settle times must be non-negative")

    @staticmethod
    def for_subject(bmi: float, speed_mps: float = 0.020, length_m: float = 0.20) -> SweepConfig:
        """The seed's protocol for one subject: force from BMI, one of the seed speeds."""
        return SweepConfig(speed_mps=speed_mps, length_m=length_m, force_n=default_force_n(bmi))

    @staticmethod
    def for_patient(patient: SubjectSpine, speed_mps: float = 0.020, *, start_offset_m: float | None = None,
                    lateral_offset_m: float = 0.0, **kwargs: object) -> SweepConfig:
        """The seed's protocol fitted to a subject: start within 15 mm of S1 (the subject's own
        draw unless ``start_offset_m`` is given), run until past L1 and the gap above it
        (:func:`subject_sweep_span_m`), force from BMI."""
        offset = patient.draw.sweep_start_offset_m if start_offset_m is None else start_offset_m
        tips = tuple(v.spinous_y_m for v in patient.vertebrae)
        start, length = subject_sweep_span_m(offset, tips, patient.spacings_m,
                                             end_past_gap=patient.draw.sweep_end_past_gap)
        return SweepConfig(speed_mps=speed_mps, length_m=length, force_n=default_force_n(patient.params.bmi),
                           start_patient_xy_m=(lateral_offset_m, start), **kwargs)  # type: ignore[arg-type]


class SubjectSpine(Protocol):
    """What a subject-fitted sweep needs of a patient (``simrig.patient.Patient`` is one)."""

    @property
    def draw(self) -> Any: ...

    @property
    def vertebrae(self) -> Any: ...

    @property
    def spacings_m(self) -> tuple[float, ...]: ...

    @property
    def params(self) -> Any: ...


def subject_sweep_span_m(start_offset_m: float, tip_y_m: tuple[float, ...] | list[float],
                         spacings_m: tuple[float, ...] | list[float], *, end_past_gap: float) -> tuple[float, float]:
    """Start (y along the spine, m) and length of a sweep from S1 (+ offset) past L1.

    ``tip_y_m``: spinous tips S1, L5, ..., L1, T12; ``spacings_m``: tip to tip, S1-L5 ... L1-T12.
    The end is the middle of the T12-L1 gap plus ``end_past_gap`` L1-T12 spacings (the subject's
    draw, ``population.SWEEP_END_PAST_GAP_RANGE``), so the length follows the subject's spine, L1
    is always inside, and where the sweep ends does not say where L1 is.
    """
    start = float(start_offset_m)
    end = float(tip_y_m[5]) + (0.5 + float(end_past_gap)) * float(spacings_m[5])
    return start, end - start


def planned_span_m(patient: SubjectSpine, start_offset_mm: float | None,
                   length_mm: float | None) -> tuple[float, float]:
    """Start and length (m) of a planner's sweep from its ``start_offset_mm`` and ``length_mm``:
    no length runs the subject's own span (from its drawn start, past L1); a given length starts on
    S1 unless an offset is given too."""
    if start_offset_mm is not None:
        start_m = start_offset_mm / 1000
    else:
        start_m = patient.draw.sweep_start_offset_m if length_mm is None else 0.0
    if length_mm is None:
        tips = tuple(v.spinous_y_m for v in patient.vertebrae)
        return start_m, subject_sweep_span_m(start_m, tips, patient.spacings_m,
                                             end_past_gap=patient.draw.sweep_end_past_gap)[1]
    return start_m, length_mm / 1000


@dataclass(frozen=True, eq=False)
class SweepSetpoint:
    phase: str  # "ramp", "settle", "move", "done"
    position_patient_m: FloatArray
    velocity_patient_mps: FloatArray
    quat_patient_xyzw: FloatArray
    force_n: float
    progress_m: float


def _motion_profile(t_s: float, cfg: SweepConfig) -> tuple[float, float, float]:
    """Distance (m), speed (m/s) and total time (s) of the trapezoidal move at ``t_s``."""
    v, a, length = cfg.speed_mps, cfg.acceleration_mps2, cfg.length_m
    if length == 0.0:
        return 0.0, 0.0, 0.0
    ramp_d = v * v / (2.0 * a)
    if 2.0 * ramp_d > length:  # never reaches cruise speed: triangular profile
        v = math.sqrt(a * length)
        ramp_d = length / 2.0
    ramp_t = v / a
    cruise_t = (length - 2.0 * ramp_d) / v
    total_t = 2.0 * ramp_t + cruise_t
    t = min(max(t_s, 0.0), total_t)
    if t < ramp_t:
        return 0.5 * a * t * t, a * t, total_t
    if t < ramp_t + cruise_t:
        return ramp_d + v * (t - ramp_t), v, total_t
    rest = total_t - t
    return length - 0.5 * a * rest * rest, a * rest, total_t


def on_skin_chord(surface: TissueSurface, x_m: float, y_m: float, quat_xyzw: FloatArray,
                  chord_m: float) -> FloatArray:
    """``quat_xyzw`` pitched about the probe's elevation axis so that its array axis (probe x) runs
    along the skin chord of ``chord_m`` centred at (x, y): the slope a rigid array sees, smoothed
    over the bumps of the spinous processes that a point normal would follow."""
    rotation = quat_to_matrix(quat_xyzw)
    along = rotation[:2, 0] / np.linalg.norm(rotation[:2, 0])
    half = 0.5 * chord_m * along
    ends = np.asarray(surface.skin_z_m(np.array([x_m + half[0], x_m - half[0]]),
                                       np.array([y_m + half[1], y_m - half[1]])), dtype=np.float64)
    x_axis = np.array([along[0], along[1], (ends[0] - ends[1]) / chord_m])
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.array([rotation[0, 1], rotation[1, 1], 0.0])  # elevation stays level: only the pitch changes
    y_axis -= y_axis.dot(x_axis) * x_axis
    y_axis /= np.linalg.norm(y_axis)
    out = np.column_stack([x_axis, y_axis, np.cross(x_axis, y_axis)])
    return np.asarray(matrix_to_quat(out), dtype=np.float64)


def sweep_duration_ns(cfg: SweepConfig) -> int:
    """Sim time from the first setpoint until the probe stops at the end of the sweep."""
    _, _, move_t = _motion_profile(0.0, cfg)
    return round((cfg.force_ramp_s + cfg.settle_s + move_t) * 1e9)


def sweep_setpoint(t_ns: int, cfg: SweepConfig, surface: TissueSurface | None = None) -> SweepSetpoint:
    """Target of the sweep at ``t_ns`` after its start (z on the skin when a surface is given)."""
    t_s = t_ns / 1e9
    move_s = t_s - cfg.force_ramp_s - cfg.settle_s
    if t_s < cfg.force_ramp_s:
        phase = "ramp"
        force = cfg.force_n * max(t_s, 0.0) / cfg.force_ramp_s
    else:
        force = cfg.force_n
        phase = "settle" if move_s < 0.0 else "move"
    distance, speed, move_total = _motion_profile(move_s, cfg)
    if move_s >= move_total and phase == "move":
        phase = "done"
    x, y0 = cfg.start_patient_xy_m
    y = y0 + distance
    z = 0.0
    quat = np.asarray(cfg.quat_patient_xyzw, dtype=np.float64)
    if surface is not None:
        z = float(np.asarray(surface.skin_z_m(np.array([x]), np.array([y])), dtype=np.float64)[0])
        if cfg.skin_chord_m is not None:
            quat = on_skin_chord(surface, x, y, quat, cfg.skin_chord_m)
    return SweepSetpoint(
        phase=phase,
        position_patient_m=np.array([x, y, z], dtype=np.float64),
        velocity_patient_mps=np.array([0.0, speed if phase == "move" else 0.0, 0.0]),
        quat_patient_xyzw=quat,
        force_n=force,
        progress_m=distance,
    )


def sweep_command(t_ns: int, start_ns: int, cfg: SweepConfig, surface: TissueSurface | None = None) -> ProbeCommand:
    """The sweep setpoint at sim time ``t_ns`` (sweep begun at ``start_ns``), stamped ``t_ns``."""
    point = sweep_setpoint(t_ns - start_ns, cfg, surface)
    return ProbeCommand(t_ns, point.position_patient_m, point.quat_patient_xyzw, point.force_n)
