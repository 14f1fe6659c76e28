"""The stream operators of level counting: force and probability signals along the spine, and the fusion.

``ForceProcessor``: wrench + probe pose -> the causal force signal per wrench (``signal``), the same
resampled along the spine (``spatial``) and, when the sweep ends, the zero-phase version over the
whole sweep (``final``). ``ProbabilityProcessor``: the classifier's per-frame probability + probe
pose -> the same three. ``LevelFusion``: the spatial signals -> the levels along the spine, live
and final (``levels``). The maths is in the sibling modules; these classes adapt messages to it.

A sample is placed along the spine with the probe pose at its stamp, interpolated between the
poses around it; samples wait until a pose at or after their stamp has arrived (the wrench and
the pose of a tick share a stamp; a frame's probability falls between two 100 Hz poses). What
cannot be used (NaN, no pose, a rate far from the configured one, a sweep too short for the
zero-phase filter, no level found) is published on ``status`` and logged, and the operator goes on.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from operators.levels.cpd import FIRST_LEVEL, MIN_DISTANCE_SAMPLES, THRESHOLD, cpd_levels, fuse_sum
from operators.levels.force import (
    DRIFT_CUTOFF_HZ,
    SMOOTH_CUTOFF_HZ,
    ForceChain,
    RunningMinMax,
    SmoothChain,
    normalise,
    process_force,
    process_probability,
    tangential_force_n,
)
from operators.levels.labels import CLASSES, SIGNAL_CHANNELS, VERTEBRAE, LevelSegment, segments_from_classes
from operators.levels.spatial import SPINE_AXIS, PoseTrack, SpatialResampler, resample_along_spine
from operators.levels.tracker import ConstantVelocityTracker
from sonoflow.messages import (
    Point,
    PoseStamped,
    Sample,
    WrenchStamped,
    header,
    message_class,
    stamp_ns_of,
)
from sonoflow.operator import Context, Operator, Yields

SpatialSample: Any = message_class("sonoflow_msgs/msg/SpatialSample")
SpatialSignal: Any = message_class("sonoflow_msgs/msg/SpatialSignal")
LevelEstimate: Any = message_class("sonoflow_msgs/msg/LevelEstimate")
SignalStatus: Any = message_class("sonoflow_msgs/msg/SignalStatus")

PATIENT_FRAME = "patient"
MIN_FINAL_SAMPLES = 10
"""The zero-phase filter pads 3x its length (9 samples for 2nd order): fewer is no sweep."""
_RATE_TOLERANCE = 0.5


def rotation_from_quat_xyzw(x: float, y: float, z: float, w: float) -> np.ndarray:
    """patient_from_probe rotation of a unit quaternion (normalised here)."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def pose_arrays(msg: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """(position (3,), rotation (3, 3)) of a PoseStamped; None when NaN or a zero quaternion."""
    p, o = msg.pose.position, msg.pose.orientation
    position = np.array([p.x, p.y, p.z], dtype=np.float64)
    quat = (float(o.x), float(o.y), float(o.z), float(o.w))
    if not (np.all(np.isfinite(position)) and all(math.isfinite(q) for q in quat)) or math.hypot(*quat) < 1e-9:
        return None
    return position, rotation_from_quat_xyzw(*quat)


def status_msg(stamp_ns: int, severity: str, code: str, detail: str) -> Any:
    return SignalStatus(header=header(stamp_ns, PATIENT_FRAME), severity=severity, code=code, detail=detail)


class _Reporter:
    """Publishes the first problem of each kind (severity and code) on ``status`` and logs it;
    counts the rest, and says how many there were when the sweep ends."""

    def __init__(self, ctx: Context, name: str) -> None:
        self.ctx, self.name = ctx, name
        self.counts: dict[str, int] = {}

    def __call__(self, stamp_ns: int, severity: str, code: str, detail: str) -> list[tuple[str, Any]]:
        key = code if severity == "warning" else f"{code} ({severity})"
        self.counts[key] = self.counts.get(key, 0) + 1
        if self.counts[key] > 1:
            return []
        log = self.ctx.log.error if severity == "error" else self.ctx.log.warning
        log("%s: %s at %d ns: %s (further ones counted)", self.name, code, stamp_ns, detail)
        return [("status", status_msg(stamp_ns, severity, code, detail))]

    def summary(self, stamp_ns: int) -> list[tuple[str, Any]]:
        repeated = {k: v for k, v in self.counts.items() if v > 1}
        if not repeated:
            return []
        detail = ", ".join(f"{k}: {v}" for k, v in sorted(repeated.items()))
        self.ctx.log.warning("%s: problems over the sweep: %s", self.name, detail)
        return [("status", status_msg(stamp_ns, "warning", "summary", detail))]


def final_signal_problem(msg: Any) -> str | None:
    """What makes a final SpatialSignal unusable (None: nothing): a grid point per value, finite."""
    n = len(msg.values)
    lengths = {"x_m": len(msg.x_m), "z_m": len(msg.z_m)}
    if any(length != n for length in lengths.values()):
        return f"{n} values but " + ", ".join(f"{k} has {v}" for k, v in lengths.items())
    if not (math.isfinite(msg.spacing_m) and msg.spacing_m > 0):
        return f"spacing_m {msg.spacing_m} is not a positive number"
    for name in ("values", "x_m", "z_m"):
        bad = np.flatnonzero(~np.isfinite(np.asarray(getattr(msg, name), dtype=np.float64)))
        if bad.size:
            return f"{name}[{bad[0]}] is {getattr(msg, name)[bad[0]]}"
    return None


class ProcessorConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    sample_rate_hz: float = Field(100.0, gt=0, description="rate of the input samples; the filters are designed for it")
    smooth_cutoff_hz: float = Field(SMOOTH_CUTOFF_HZ, gt=0, description="the 2nd-order low-pass of the signal")
    order: int = Field(2, ge=1, le=8)
    spacing_mm: float = Field(1.0, gt=0, le=20, description="grid spacing along the spine")
    final: bool = Field(True, description="publish the zero-phase signal over the whole sweep when it ends")

    @model_validator(mode="after")
    def _below_nyquist(self) -> ProcessorConfig:
        if self.smooth_cutoff_hz >= self.sample_rate_hz / 2:
            raise ValueError(f"smooth_cutoff_hz {self.smooth_cutoff_hz} must be below Nyquist "
                             f"({self.sample_rate_hz / 2} Hz)")
        return self


@dataclass
class _Sweep:
    """Everything a processor kept of the sweep, for the zero-phase version at the end."""

    stamps_ns: list[int] = field(default_factory=list)
    values: list[float] = field(default_factory=list)
    points: list[np.ndarray] = field(default_factory=list)


class _SignalProcessor(Operator):
    """Shared by the force and probability processors: pose pairing, causal chain, space, final."""

    signal_name: ClassVar[str] = ""
    value_port: ClassVar[str] = ""

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.track = PoseTrack()
        self.pending: deque[tuple[int, Any]] = deque()
        self.chain = self._chain(cfg)
        self.running = RunningMinMax()
        self.resampler = SpatialResampler(cfg.spacing_mm / 1000.0)
        self.sweep = _Sweep()
        self.report = _Reporter(ctx, self.signal_name)
        self._rate_hz = float(cfg.sample_rate_hz)
        self._last_stamp_ns: int | None = None

    # --- per signal ------------------------------------------------------------------------
    def _chain(self, cfg: Any) -> Any:
        raise NotImplementedError

    def _reading(self, msg: Any) -> Any:
        """The input's payload to keep until a pose places it, or None when it is not usable."""
        raise NotImplementedError

    def _scalar(self, reading: Any, stamp_ns: int) -> float:
        raise NotImplementedError

    def _live_value(self, filtered: float) -> float:
        raise NotImplementedError

    def _final_values(self, raw: np.ndarray, cfg: Any) -> tuple[np.ndarray, np.ndarray]:
        """(normalised values, raw filtered) of the whole sweep, zero phase."""
        raise NotImplementedError

    # --- stream ----------------------------------------------------------------------------
    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        stamp_ns = stamp_ns_of(msg) or 0
        if port == "probe_pose":
            pose = pose_arrays(msg)
            if pose is None:
                yield from self.report(stamp_ns, "warning", "bad_pose", "probe pose with NaN or a zero quaternion: "
                                       "ignored")
                return
            try:
                self.track.add(stamp_ns, *pose)
            except ValueError as exc:
                yield from self.report(stamp_ns, "warning", "pose_order", str(exc))
                return
            yield from self._flush(ctx, until_ns=stamp_ns)
            return
        reading = self._reading(msg)
        if reading is None:
            yield from self.report(stamp_ns, "warning", "nan_input",
                                   f"{self.value_port} with a non-finite value: skipped, the filters keep their state")
            return
        yield from self._check_rate(stamp_ns)
        self.pending.append((stamp_ns, reading))
        if len(self.track) == 0 and len(self.pending) == round(2 * self._rate_hz):
            yield from self.report(stamp_ns, "warning", "no_pose",
                                   f"{len(self.pending)} {self.value_port} samples (2 s) and no probe pose yet: they "
                                   "wait for one to place them along the spine")
        if self.track.covers(stamp_ns):
            yield from self._flush(ctx, until_ns=self.track.latest_ns or stamp_ns)

    def _check_rate(self, stamp_ns: int) -> Yields:
        last, self._last_stamp_ns = self._last_stamp_ns, stamp_ns
        if last is None:
            return
        period_ns = 1e9 / self._rate_hz
        dt = stamp_ns - last
        if abs(dt - period_ns) > _RATE_TOLERANCE * period_ns:
            yield from self.report(stamp_ns, "warning", "irregular_rate",
                                   f"{self.value_port} {dt / 1e6:.1f} ms after the previous one; the filters assume "
                                   f"{self._rate_hz:g} Hz ({period_ns / 1e6:.1f} ms)")

    def _flush(self, ctx: Context, *, until_ns: int | None) -> Yields:
        while self.pending and (until_ns is None or self.pending[0][0] <= until_ns):
            stamp_ns, reading = self.pending.popleft()
            yield from self._place(stamp_ns, reading)

    def _place(self, stamp_ns: int, reading: Any) -> Yields:
        x = self._scalar(reading, stamp_ns)
        filtered = self.chain.step(x)
        value = self._live_value(filtered)
        point = self.track.position_at(stamp_ns)
        self.sweep.stamps_ns.append(stamp_ns)
        self.sweep.values.append(x)
        self.sweep.points.append(point)
        yield "signal", Sample(header=header(stamp_ns, PATIENT_FRAME), value=value)
        spacing = self.resampler.spacing_m
        for index, (raw_i, px, py, pz) in self.resampler.push(float(point[SPINE_AXIS]), [filtered, *point]):
            yield "spatial", SpatialSample(
                header=header(stamp_ns, PATIENT_FRAME), signal=self.signal_name, index=index, spacing_m=spacing,
                position_m=index * spacing, point=Point(x=float(px), y=float(py), z=float(pz)),
                value=self._live_value_of_raw(float(raw_i)), raw=float(raw_i),
            )

    def _live_value_of_raw(self, raw: float) -> float:
        raise NotImplementedError

    def on_stop(self, ctx: Context) -> Yields:
        last_ns = self.sweep.stamps_ns[-1] if self.sweep.stamps_ns else (self._last_stamp_ns or 0)
        if self.pending:
            if len(self.track) == 0:
                yield from self.report(self.pending[-1][0], "error", "no_pose",
                                       f"{len(self.pending)} {self.value_port} samples and no probe pose: nothing "
                                       "placed along the spine")
                self.pending.clear()
            else:  # the last samples outlived the last pose: placed at it
                yield from self._flush(ctx, until_ns=None)
                last_ns = self.sweep.stamps_ns[-1]
        if ctx.config.final:
            yield from self._final(ctx, last_ns)
        yield from self.report.summary(last_ns)

    def _final(self, ctx: Context, stamp_ns: int) -> Yields:
        cfg = ctx.config
        n = len(self.sweep.values)
        if n < MIN_FINAL_SAMPLES:
            yield from self.report(stamp_ns, "error", "too_short",
                                   f"{n} {self.value_port} samples placed: a zero-phase signal needs at least "
                                   f"{MIN_FINAL_SAMPLES}")
            return
        values, raw = self._final_values(np.asarray(self.sweep.values), cfg)
        points = np.asarray(self.sweep.points)
        idx, vals = resample_along_spine(points[:, SPINE_AXIS], np.column_stack([values, raw, points]),
                                         cfg.spacing_mm / 1000.0)
        if idx.size == 0:
            yield from self.report(stamp_ns, "error", "no_motion",
                                   "the probe never moved along the spine: no signal in space")
            return
        yield "final", SpatialSignal(
            header=header(stamp_ns, PATIENT_FRAME), signal=self.signal_name, phase="zero_phase",
            start_index=int(idx[0]), spacing_m=cfg.spacing_mm / 1000.0,
            values=np.ascontiguousarray(vals[:, 0]), raw=np.ascontiguousarray(vals[:, 1]),
            x_m=np.ascontiguousarray(vals[:, 2]), z_m=np.ascontiguousarray(vals[:, 4]),
        )


class ForceProcessor(_SignalProcessor):
    """Tangential force along the spine from the wrench (seed ch. 6.2.5), live and zero phase.

    ``axis: probe_y`` takes the sensor's Fy (the probe's y runs along the spine in the transverse
    sweep); ``spine`` rotates the force into the patient frame with the pose and takes patient y.
    Live values are normalised by the running min/max so far (``operators.levels.force``).
    """

    class Config(ProcessorConfig):
        drift_cutoff_hz: float = Field(DRIFT_CUTOFF_HZ, gt=0, description="the low-pass whose output is the drift")
        axis: Literal["probe_y", "spine"] = "probe_y"
        invert: bool = Field(False, description="flip the sign (a sensor that reports the force on the probe)")

        @model_validator(mode="after")
        def _drift_below_smooth(self) -> ForceProcessor.Config:
            if self.drift_cutoff_hz >= self.smooth_cutoff_hz:
                raise ValueError(f"drift_cutoff_hz {self.drift_cutoff_hz} must be below smooth_cutoff_hz "
                                 f"{self.smooth_cutoff_hz}")
            return self

    signal_name = "force"
    value_port = "wrench"
    inputs = {"probe_pose": PoseStamped, "wrench": WrenchStamped}
    outputs = {"signal": Sample, "spatial": SpatialSample, "final": SpatialSignal, "status": SignalStatus}

    def _chain(self, cfg: Any) -> ForceChain:
        self._sign = -1.0 if cfg.invert else 1.0
        self._axis = cfg.axis
        return ForceChain(cfg.sample_rate_hz, drift_cutoff_hz=cfg.drift_cutoff_hz,
                          smooth_cutoff_hz=cfg.smooth_cutoff_hz, order=cfg.order)

    def _reading(self, msg: Any) -> np.ndarray | None:
        f = msg.wrench.force
        force = np.array([f.x, f.y, f.z], dtype=np.float64)
        return force if np.all(np.isfinite(force)) else None

    def _scalar(self, reading: np.ndarray, stamp_ns: int) -> float:
        rotation = self.track.rotation_at(stamp_ns) if self._axis == "spine" else None
        return self._sign * tangential_force_n(reading, rotation)

    def _live_value(self, filtered: float) -> float:
        return self.running.step(filtered)

    def _live_value_of_raw(self, raw: float) -> float:
        span = self.running.max - self.running.min
        return min(max((raw - self.running.min) / span, 0.0), 1.0) if span > 0 else 0.0

    def _final_values(self, raw: np.ndarray, cfg: Any) -> tuple[np.ndarray, np.ndarray]:
        filtered = process_force(raw, cfg.sample_rate_hz, zero_phase=True, drift_cutoff_hz=cfg.drift_cutoff_hz,
                                 smooth_cutoff_hz=cfg.smooth_cutoff_hz, order=cfg.order)
        return normalise(filtered), filtered


class ProbabilityProcessor(_SignalProcessor):
    """The classifier's probability along the spine (seed ch. 6.2.6): low-passed, live and zero phase.

    Live values are the low-passed probability clipped to [0, 1] (a 2nd-order Butterworth
    overshoots a step by 4 %); ``normalise: true`` min-max normalises them like the force.
    """

    class Config(ProcessorConfig):
        sample_rate_hz: float = Field(30.0, gt=0, description="frame rate of the classifier's input")
        normalise: bool = False

    signal_name = "probability"
    value_port = "probability"
    inputs = {"probe_pose": PoseStamped, "probability": Sample}
    outputs = {"signal": Sample, "spatial": SpatialSample, "final": SpatialSignal, "status": SignalStatus}

    def _chain(self, cfg: Any) -> SmoothChain:
        self._normalise = cfg.normalise
        return SmoothChain(cfg.sample_rate_hz, smooth_cutoff_hz=cfg.smooth_cutoff_hz, order=cfg.order)

    def _reading(self, msg: Any) -> float | None:
        value = float(msg.value)
        return value if math.isfinite(value) else None

    def _scalar(self, reading: float, stamp_ns: int) -> float:
        return reading

    def _live_value(self, filtered: float) -> float:
        if self._normalise:
            return self.running.step(filtered)
        return min(max(filtered, 0.0), 1.0)

    def _live_value_of_raw(self, raw: float) -> float:
        if self._normalise:
            span = self.running.max - self.running.min
            return min(max((raw - self.running.min) / span, 0.0), 1.0) if span > 0 else 0.0
        return min(max(raw, 0.0), 1.0)

    def _final_values(self, raw: np.ndarray, cfg: Any) -> tuple[np.ndarray, np.ndarray]:
        filtered = process_probability(raw, cfg.sample_rate_hz, zero_phase=True,
                                       smooth_cutoff_hz=cfg.smooth_cutoff_hz, order=cfg.order)
        values = normalise(filtered) if cfg.normalise else np.clip(filtered, 0.0, 1.0)
        return values, filtered


# ------------------------------------------------------------------------------------------- fusion


@dataclass
class _Channel:
    start: int | None = None
    raw: list[float] = field(default_factory=list)
    value: list[float] = field(default_factory=list)
    points: list[tuple[float, float, float]] = field(default_factory=list)
    stamps_ns: list[int] = field(default_factory=list)
    final: Any = None

    @property
    def end(self) -> int:
        """One past the last grid index held (start when empty)."""
        return (self.start or 0) + len(self.raw)


@dataclass(frozen=True)
class _Estimate:
    start: int
    classes: np.ndarray
    segments: list[LevelSegment]
    points: np.ndarray  # (N, 3)


class LevelFusion(Operator):
    """Levels along the spine from the spatial signals, by the peak detector or the MS-TCN (seed ch. 6.2.7).

    Live: each time the signals it reads have grown by ``update_every`` grid points, it re-estimates
    over the sweep so far (the force re-normalised over all of it) and publishes the levels, each
    level's vertebra position smoothed by a constant-velocity Kalman filter. Final: from the
    zero-phase signals the processors publish at the end of the sweep (or, when they never come,
    from the live signals, with ``source: causal``).
    """

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        method: Literal["cpd", "tcn"] = "cpd"
        signals: Literal["image", "force", "fusion"] = "fusion"
        weights: str | None = Field(None, description="MS-TCN weights (with their JSON beside); method tcn "
                                                       "(None: the shipped operators/levels/weights/tcn-SIGNALS.pt)")
        torch_threads: int = Field(1, ge=1, description="method tcn: torch's threads in this operator's process (on "
                                                         "2 shared cores, 2 threads ran 20-40x slower than 1)")
        threshold: float = Field(THRESHOLD, gt=0, description="CPD amplitude threshold")
        min_distance: int = Field(MIN_DISTANCE_SAMPLES, ge=1, description="CPD minimum peak distance (samples)")
        edge_samples: int | None = Field(None, ge=0, description="CPD: peaks this close to an end are not counted "
                                                                   "(None: min_distance; see operators.levels.cpd)")
        first_level: str = Field(FIRST_LEVEL, description="the level of the first peak (the probe starts on S1)")
        normalise_sum: bool = Field(True, description="CPD: normalise the sum of the signals to [0, 1] again")
        renormalise: tuple[str, ...] = Field(("force",), description="live: signals min-max normalised over the "
                                                                      "sweep so far (from their raw values)")
        live: bool = True
        update_every: int = Field(1, ge=1, description="live estimate every so many new grid points")
        measurement_std_mm: float = Field(3.0, gt=0, description="Kalman: spread of a live position estimate")
        acceleration_std_mps2: float = Field(0.01, ge=0, description="Kalman: how fast a level may drift")

        @model_validator(mode="after")
        def _known_first_level(self) -> LevelFusion.Config:
            if self.first_level not in VERTEBRAE[1:]:
                raise ValueError(f"first_level must be one of {', '.join(VERTEBRAE[1:])}")
            return self

    inputs = {"force": SpatialSample, "probability": SpatialSample, "force_final": SpatialSignal,
              "probability_final": SpatialSignal, "force_clock": Sample, "probability_clock": Sample}
    """``*_clock`` (optional): a processor's per-sample ``signal``, read for its stamps alone. Wired as
    lagged inputs of the same producer as ``force`` / ``probability``, they advance those inputs'
    watermark when the probe passes no new grid point, so the last grid point's sample is not held
    until the other signal's stream ends (flows/spine_scan.yaml; docs/levels.md, Performance)."""
    outputs = {"levels": LevelEstimate, "status": SignalStatus}

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self.needed = SIGNAL_CHANNELS[cfg.signals]
        self.channels = {name: _Channel() for name in SIGNAL_CHANNELS["fusion"]}
        self.model = None
        if cfg.method == "tcn":
            import torch

            from operators.levels.tcn import load_tcn, shipped_weights

            torch.set_num_threads(cfg.torch_threads)
            weights = cfg.weights or str(shipped_weights(cfg.signals))
            self.model, meta = load_tcn(weights)
            if meta.get("signals") != cfg.signals:
                raise ValueError(f"{weights}: the network reads {meta.get('signals')!r} signals, the config "
                                 f"says {cfg.signals!r}")
        self.trackers: dict[str, ConstantVelocityTracker] = {}
        self.report = _Reporter(ctx, "fusion")
        self._ready_end: int | None = None
        self._estimated_end = -1
        self._final_sent = False
        self._last_ns = 0
        self._spacing_m: float | None = None

    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        if port.endswith("_clock"):
            return  # its stamp has done its work in the merge
        stamp_ns = stamp_ns_of(msg) or 0
        self._last_ns = max(self._last_ns, stamp_ns)
        name = port.removesuffix("_final")
        channel = self.channels[name]
        if port.endswith("_final"):
            problem = final_signal_problem(msg)
            if problem is not None:
                yield from self.report(stamp_ns, "error", "bad_final",
                                       f"{port} stamped {stamp_ns} ns: {problem}: ignored")
                return
            channel.final = msg
            if not self._final_sent and all(self.channels[c].final is not None for c in self.needed):
                yield from self._emit_final(ctx, stamp_ns, from_live=False)
            return
        if self._spacing_m is None:
            self._spacing_m = float(msg.spacing_m)
        elif abs(float(msg.spacing_m) - self._spacing_m) > 1e-12:
            yield from self.report(stamp_ns, "error", "spacing_mismatch",
                                   f"{name} sample on a {msg.spacing_m * 1e3:g} mm grid, the others on "
                                   f"{self._spacing_m * 1e3:g} mm: ignored")
            return
        if channel.start is None:
            channel.start = int(msg.index)
        if int(msg.index) != channel.end:
            yield from self.report(stamp_ns, "warning", "grid_gap",
                                   f"{name} sample at grid index {msg.index}, expected {channel.end}: the live "
                                   "estimate restarts from it")
            self.channels[name] = channel = _Channel(start=int(msg.index), final=channel.final)
        channel.raw.append(float(msg.raw))
        channel.value.append(float(msg.value))
        channel.points.append((float(msg.point.x), float(msg.point.y), float(msg.point.z)))
        channel.stamps_ns.append(stamp_ns)
        if name in self.needed and ctx.config.live:
            yield from self._maybe_live(ctx, stamp_ns)

    # --- estimates ------------------------------------------------------------------------------
    def _common_span(self) -> tuple[int, int] | None:
        chans = [self.channels[c] for c in self.needed]
        if any(c.start is None for c in chans):
            return None
        lo = max(c.start or 0 for c in chans)
        hi = min(c.end for c in chans)
        return (lo, hi) if hi > lo else None

    def _live_signals(self, ctx: Context) -> tuple[int, list[np.ndarray], np.ndarray] | None:
        span = self._common_span()
        if span is None:
            return None
        lo, hi = span
        cfg = ctx.config
        signals = []
        for name in self.needed:
            ch = self.channels[name]
            cut = slice(lo - (ch.start or 0), hi - (ch.start or 0))
            signals.append(normalise(ch.raw[cut]) if name in cfg.renormalise else np.asarray(ch.value[cut]))
        first = self.channels[self.needed[0]]
        points = np.asarray(first.points[lo - (first.start or 0):hi - (first.start or 0)], dtype=np.float64)
        return lo, signals, points

    def _estimate(self, ctx: Context, start: int, signals: list[np.ndarray], points: np.ndarray,
                  spacing_m: float) -> _Estimate:
        cfg = ctx.config
        positions = (start + np.arange(points.shape[0])) * spacing_m
        if cfg.method == "cpd":
            classes, segments = cpd_levels(fuse_sum(signals, normalise_sum=cfg.normalise_sum), positions,
                                           threshold=cfg.threshold, min_distance=cfg.min_distance,
                                           first_level=cfg.first_level, edge_samples=cfg.edge_samples)
        else:
            from operators.levels.tcn import tcn_classes

            assert self.model is not None  # loaded in setup for method tcn
            classes = tcn_classes(self.model, np.stack(signals).astype(np.float32))
            segments = segments_from_classes(classes, positions)
        return _Estimate(start, classes, segments, points)

    def _maybe_live(self, ctx: Context, stamp_ns: int) -> Yields:
        span = self._common_span()
        if span is None or (self._estimated_end >= 0 and span[1] - self._estimated_end < ctx.config.update_every):
            return
        live = self._live_signals(ctx)
        if live is None:
            return
        start, signals, points = live
        spacing = self._spacing()
        est = self._estimate(ctx, start, signals, points, spacing)
        self._estimated_end = span[1]
        positions, stds = [], []
        for seg in est.segments:
            tracker = self.trackers.get(seg.level)
            if tracker is None:
                tracker = ConstantVelocityTracker(
                    seg.position_m, stamp_ns=stamp_ns, measurement_std_m=ctx.config.measurement_std_mm / 1000.0,
                    acceleration_std_mps2=ctx.config.acceleration_std_mps2)
                self.trackers[seg.level] = tracker
            else:
                tracker.update(seg.position_m, stamp_ns)
            positions.append(tracker.position_m)
            stds.append(tracker.position_std_m)
        yield "levels", self._message(ctx, stamp_ns, est, spacing, final=False, source="causal",
                                      positions=positions, stds=stds)

    def _spacing(self) -> float:
        for ch in self.channels.values():
            if ch.final is not None:
                return float(ch.final.spacing_m)
        return self._spacing_m if self._spacing_m is not None else 0.001

    def _emit_final(self, ctx: Context, stamp_ns: int, *, from_live: bool) -> Yields:
        self._final_sent = True
        if from_live:
            live = self._live_signals(ctx)
            if live is None:
                yield from self.report(stamp_ns, "error", "no_signal",
                                       f"no {' and '.join(self.needed)} signal along the spine: no levels")
                return
            start, signals, points = live
            spacing, source = self._spacing(), "causal"
        else:
            finals = [self.channels[c].final for c in self.needed]
            spacing = float(finals[0].spacing_m)
            if any(abs(f.spacing_m - spacing) > 1e-12 for f in finals):
                yield from self.report(stamp_ns, "error", "spacing_mismatch",
                                       f"final signals on different grids: {[f.spacing_m for f in finals]}")
                return
            start = max(int(f.start_index) for f in finals)
            stop = min(int(f.start_index) + len(f.values) for f in finals)
            if stop <= start:
                yield from self.report(stamp_ns, "error", "no_overlap", "the final signals share no grid point")
                return
            signals = [np.asarray(f.values[start - f.start_index:stop - f.start_index], dtype=np.float64)
                       for f in finals]
            f0 = finals[0]
            cut = slice(start - f0.start_index, stop - f0.start_index)
            points = np.column_stack([np.asarray(f0.x_m[cut]), (start + np.arange(stop - start)) * spacing,
                                      np.asarray(f0.z_m[cut])])
            source = str(f0.phase)
        est = self._estimate(ctx, start, signals, points, spacing)
        if not est.segments:
            yield from self.report(stamp_ns, "warning", "no_levels",
                                   f"no level found over {points.shape[0]} grid points "
                                   f"({points.shape[0] * spacing * 1e3:.0f} mm): the sweep may not reach the spine, "
                                   "or no peak rose above the threshold")
        positions = [seg.position_m for seg in est.segments]
        yield "levels", self._message(ctx, stamp_ns, est, spacing, final=True, source=source, positions=positions,
                                      stds=[math.nan] * len(positions))

    def _message(self, ctx: Context, stamp_ns: int, est: _Estimate, spacing: float, *, final: bool, source: str,
                 positions: list[float], stds: list[float]) -> Any:
        cfg = ctx.config
        grid = (est.start + np.arange(est.points.shape[0])) * spacing
        pts = []
        for p in positions:
            x = float(np.interp(p, grid, est.points[:, 0])) if grid.size else 0.0
            z = float(np.interp(p, grid, est.points[:, 2])) if grid.size else 0.0
            pts.append(Point(x=x, y=float(p), z=z))
        return LevelEstimate(
            header=header(stamp_ns, PATIENT_FRAME), final=final, method=cfg.method, signals=cfg.signals,
            source=source, current_level=CLASSES[int(est.classes[-1])] if est.classes.size else "",
            probe_position_m=float(grid[-1]) if grid.size else math.nan, start_index=est.start, spacing_m=spacing,
            class_names=list(CLASSES), classes=np.asarray(est.classes, dtype=np.uint8),
            levels=[s.level for s in est.segments], position_m=np.asarray(positions, dtype=np.float64),
            position_std_m=np.asarray(stds, dtype=np.float64),
            start_m=np.asarray([s.start_m for s in est.segments], dtype=np.float64),
            end_m=np.asarray([s.end_m for s in est.segments], dtype=np.float64), points=pts,
        )

    def on_stop(self, ctx: Context) -> Yields:
        if not self._final_sent:
            missing = [c for c in self.needed if self.channels[c].final is None]
            yield from self.report(self._last_ns, "warning", "no_final",
                                   f"no zero-phase {', '.join(missing)} signal arrived: the final levels are from "
                                   "the live (causal) signals")
            yield from self._emit_final(ctx, self._last_ns, from_live=True)
        yield from self.report.summary(self._last_ns)
