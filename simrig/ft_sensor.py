"""The force-torque measurement as a real sensor gives it: noise floor, drifts, quantisation, rate.

Today's rig read PyBullet's joint reaction exactly, so the only "noise" was the controller's own
ripple, which grows with the contact force: pressing harder barely changed the signal-to-noise
ratio.  A real sensor adds errors that do *not* depend on the load:

* white noise with a fixed floor (electronics, ADC), per axis;
* a bias that wanders as a random walk (strain-gauge zero drift; power spectral density falling
  as ``1/f^2``), optionally bounded as a first-order Gauss-Markov process;
* a slow exponential warm-up offset after power-on (temperature of gauges and electronics);
* quantisation to the converter's resolution, and the sample rate of the interface;
* for the iiwa's *estimated* external force only: a configuration-dependent error (the dynamic
  model's gravity and friction errors seen through the Jacobian) and a joint-friction error that
  flips with the sign of each joint's velocity.

Two published sensors (and the ideal one) are presets of :class:`ForceSensorSpec`; the values and
their sources are in each preset's docstring.  Everything random is drawn from the generator the
caller hands in (an operator passes one derived from ``ctx.rng``), in fixed-size blocks, so a run
is a function of the seed and the number of samples taken, never of the wall clock.

Axes are ``(fx, fy, fz, tx, ty, tz)`` of the sensor frame (the flange; the probe tip frame has the
same orientation).  The sensor is tared at construction: what it reports is relative to the
offsets it had then, as an operator zeroes the sensor before a sweep.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Six = tuple[float, float, float, float, float, float]

SensorModel = Literal["ideal", "iiwa_torque", "ati_gamma", "ati_mini45"]
SENSOR_MODELS: tuple[str, ...] = ("ideal", "iiwa_torque", "ati_gamma", "ati_mini45")
_BLOCK = 1024  # samples of random numbers drawn at once (one generator call per ~1 s at 1 kHz)


def _six(values: Sequence[float], name: str) -> Six:
    if len(values) != 6:
        raise ValueError(f"{name} needs 6 values (fx, fy, fz, tx, ty, tz), got {len(values)}")
    out = tuple(float(v) for v in values)
    if any(not math.isfinite(v) or v < 0.0 for v in out):
        raise ValueError(f"{name} must be finite and non-negative")
    return out  # type: ignore[return-value]


@dataclass(frozen=True)
class ForceSensorSpec:
    """Error model of one force-torque measurement; per-axis values in N and Nm.

    ``noise_std`` is the white-noise standard deviation of one sample (at the interface rate,
    1 kHz in the rig: the iiwa's FRI runs at up to 1 kHz, the Net F/T streams up to 7 kHz);
    ``bias_walk_per_sqrt_s`` the random-walk density of the zero (std after ``t`` seconds is
    ``walk * sqrt(t)``); ``bias_time_constant_s`` bounds the walk (Gauss-Markov; ``inf``: a pure
    random walk); ``warmup_offset`` the amplitude of the warm-up offset, drawn per axis uniform
    in ``[-a, a]``, approached as ``1 - exp(-t / warmup_time_constant_s)`` from
    ``warmup_elapsed_s`` after power-on; ``resolution`` the quantisation step (0: none);
    ``pose_error`` and ``friction_error`` the RMS of the iiwa model's configuration- and
    velocity-sign-dependent errors (0 for a wrist sensor, which measures the wrench directly).
    """

    name: str
    noise_std: Six = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    bias_walk_per_sqrt_s: Six = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    bias_time_constant_s: float = math.inf
    warmup_offset: Six = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    warmup_time_constant_s: float = 900.0
    warmup_elapsed_s: float = 300.0
    resolution: Six = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    pose_error: Six = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    friction_error: Six = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    friction_velocity_rad_s: float = 0.005  # tanh width of the friction sign change

    def __post_init__(self) -> None:
        for name in ("noise_std", "bias_walk_per_sqrt_s", "warmup_offset", "resolution", "pose_error",
                     "friction_error"):
            object.__setattr__(self, name, _six(getattr(self, name), name))
        if not self.bias_time_constant_s > 0.0 or not self.warmup_time_constant_s > 0.0:
            raise ValueError("time constants must be positive")
        if self.warmup_elapsed_s < 0.0 or not self.friction_velocity_rad_s > 0.0:
            raise ValueError("warmup_elapsed_s must be >= 0 and friction_velocity_rad_s > 0")

    @property
    def is_ideal(self) -> bool:
        return not any(
            any(getattr(self, n))
            for n in ("noise_std", "bias_walk_per_sqrt_s", "warmup_offset", "resolution", "pose_error",
                      "friction_error")
        )

    # ------------------------------------------------------------------ presets

    @staticmethod
    def ideal() -> ForceSensorSpec:
        """PyBullet's reaction wrench as it is: for controller tests and as the reference."""
        return ForceSensorSpec("ideal")

    @staticmethod
    def ati_gamma() -> ForceSensorSpec:
        """ATI (SCHUNK FTD-) Gamma SI-65-5 at the flange: the seed's sensor (section 6.2.2).

        Datasheet (ATI Industrial Automation, Gamma; SCHUNK FTD-Gamma is the same transducer):
        ranges Fx, Fy +-65 N, Fz +-200 N, T +-5 Nm; resolution with the 16-bit Net F/T
        1/80 N (Fx, Fy), 1/40 N (Fz), 1/1333 Nm (T).
        Noise: ATI quotes resolution as the noise-free step; users of Gamma/Net F/T report a
        standard deviation of about 0.01-0.05 N per axis at 1 kHz: 0.015 / 0.03 N taken.
        Zero drift of strain-gauge F/T sensors: a few 0.01 N per minute at constant
        temperature (random walk 0.003 N/sqrt(s): 0.02 N after 60 s; range 0.001-0.01);
        warm-up: 0.1-0.5 N over the first tens of minutes after power-on, time constant
        ~15 min (0.3 N amplitude, sweep started 5 min after power-on; range 0-1 h).
        """
        return ForceSensorSpec(
            "ati_gamma",
            noise_std=(0.015, 0.015, 0.03, 0.0006, 0.0006, 0.0004),
            bias_walk_per_sqrt_s=(0.003, 0.003, 0.005, 0.0001, 0.0001, 0.0001),
            warmup_offset=(0.3, 0.3, 0.5, 0.01, 0.01, 0.01),
            resolution=(1 / 80, 1 / 80, 1 / 40, 1 / 1333, 1 / 1333, 1 / 1333),
        )

    @staticmethod
    def ati_mini45() -> ForceSensorSpec:
        """ATI Mini45 SI-145-5: the smaller wrist sensor many robotic-US rigs use.

        Datasheet: Fx, Fy +-145 N, Fz +-290 N, T +-5 Nm; resolution 1/16 N (Fx, Fy),
        1/8 N (Fz), 1/752 Nm (T).  Noise and drift scaled from the Gamma by the resolution
        ratio (about 4-5x): 0.06 / 0.12 N noise, random walk 0.01 N/sqrt(s), warm-up 0.5-1 N.
        """
        return ForceSensorSpec(
            "ati_mini45",
            noise_std=(0.06, 0.06, 0.12, 0.0012, 0.0012, 0.001),
            bias_walk_per_sqrt_s=(0.01, 0.01, 0.015, 0.0002, 0.0002, 0.0002),
            warmup_offset=(0.6, 0.6, 1.0, 0.02, 0.02, 0.02),
            resolution=(1 / 16, 1 / 16, 1 / 8, 1 / 752, 1 / 752, 1 / 752),
        )

    @staticmethod
    def iiwa_torque() -> ForceSensorSpec:
        """The LBR iiwa's external wrench estimated from its joint torque sensors (no wrist sensor).

        KUKA LBR iiwa 7 R800: a strain-gauge torque sensor in every joint (resolution about
        0.01-0.1 Nm, accuracy +-2 % of the joint's maximum torque per KUKA); the controller
        subtracts its dynamic model and maps the residual through the Jacobian.  Studies of the
        estimate (e.g. Stolt et al. 2012 and later iiwa evaluations for hand guiding and
        contact sensing) report Cartesian force errors of about 1-2 N, dominated by model
        errors that depend on the pose and on joint friction, and noise of a few 0.1 N at the
        FRI rate (up to 1 kHz).  Taken: noise 0.3 N (0.5 N along the tool axis), quantisation
        0.05 N, bias random walk 0.05 N/sqrt(s) (torque-sensor temperature drift; KUKA advises
        re-taring), warm-up 1 N, configuration error 1.0 N RMS, friction-sign error 0.5 N RMS.
        """
        return ForceSensorSpec(
            "iiwa_torque",
            noise_std=(0.3, 0.3, 0.5, 0.03, 0.03, 0.02),
            bias_walk_per_sqrt_s=(0.05, 0.05, 0.08, 0.004, 0.004, 0.003),
            warmup_offset=(1.0, 1.0, 1.5, 0.1, 0.1, 0.08),
            resolution=(0.05, 0.05, 0.05, 0.005, 0.005, 0.005),
            pose_error=(1.0, 1.0, 1.0, 0.08, 0.08, 0.05),
            friction_error=(0.5, 0.5, 0.5, 0.04, 0.04, 0.03),
        )

    @staticmethod
    def named(model: str) -> ForceSensorSpec:
        """One of :data:`SENSOR_MODELS` by name (what a flow's config says)."""
        presets = {
            "ideal": ForceSensorSpec.ideal,
            "iiwa_torque": ForceSensorSpec.iiwa_torque,
            "ati_gamma": ForceSensorSpec.ati_gamma,
            "ati_mini45": ForceSensorSpec.ati_mini45,
        }
        if model not in presets:
            raise ValueError(f"unknown force sensor {model!r}; one of {', '.join(SENSOR_MODELS)}")
        return presets[model]()


class ForceSensor:
    """A stateful sensor: call :meth:`measure` once per sample with the true wrench.

    The per-sample work is plain float arithmetic on six axes plus one row of a pre-drawn block
    of normals (12 per sample: 6 for the noise, 6 for the bias walk), so it adds about 10 us per
    sample at most.  ``joint_count`` sizes the iiwa's configuration-error terms.
    """

    def __init__(self, spec: ForceSensorSpec, rng: np.random.Generator, sample_hz: int = 1000,
                 joint_count: int = 7, tare_joint_positions_rad: Sequence[float] | None = None) -> None:
        if sample_hz <= 0:
            raise ValueError("sample_hz must be positive")
        self.spec = spec
        self._rng = rng
        self._dt_s = 1.0 / sample_hz
        self._samples = 0
        self._block: list[list[float]] = []
        self._row = _BLOCK
        # Order of draws is fixed: warm-up signs, pose terms, friction terms, then noise blocks.
        self._warmup = [float(a) * float(u) for a, u in zip(spec.warmup_offset, rng.uniform(-1.0, 1.0, 6),
                                                             strict=True)]
        tau = spec.bias_time_constant_s
        self._walk_decay = math.exp(-self._dt_s / tau) if math.isfinite(tau) else 1.0
        # Gauss-Markov (finite tau) with the same short-time walk density as the pure walk
        gm_scale = math.sqrt(tau / 2.0 * (1.0 - self._walk_decay**2)) if math.isfinite(tau) else 0.0
        scale = gm_scale if math.isfinite(tau) else math.sqrt(self._dt_s)
        self._walk_step = [w * scale for w in spec.bias_walk_per_sqrt_s]
        self._bias = [0.0] * 6
        self._noise = list(spec.noise_std)
        self._res = list(spec.resolution)
        # iiwa model errors: per axis a sum over joints of a_j sin(k_j q_j + phi_j), normalised
        # so that its RMS over random poses is ``pose_error``; friction: sum_j c_j tanh(qd_j/v0).
        n = joint_count
        amp = rng.normal(0.0, 1.0, (6, n))
        amp /= np.maximum(np.sqrt((amp**2).sum(axis=1, keepdims=True) / 2.0), 1e-12)
        self._pose_amp = (amp * np.asarray(spec.pose_error)[:, None]).tolist()
        self._pose_k = rng.uniform(0.5, 2.0, (6, n)).tolist()
        self._pose_phase = rng.uniform(0.0, 2 * math.pi, (6, n)).tolist()
        fric = rng.normal(0.0, 1.0, (6, n))
        fric /= np.maximum(np.sqrt((fric**2).sum(axis=1, keepdims=True)), 1e-12)
        self._fric_amp = (fric * np.asarray(spec.friction_error)[:, None]).tolist()
        self._has_model_error = any(spec.pose_error) or any(spec.friction_error)
        q0 = [0.0] * n if tare_joint_positions_rad is None else [float(v) for v in tare_joint_positions_rad]
        self._pose_tare = self._pose_terms(q0) if self._has_model_error else [0.0] * 6
        self._warmup_tare = self._warmup_at(0.0)

    # ------------------------------------------------------------------ parts of the error

    def _warmup_at(self, t_s: float) -> list[float]:
        spec = self.spec
        grown = -math.expm1(-(spec.warmup_elapsed_s + t_s) / spec.warmup_time_constant_s)
        return [a * grown for a in self._warmup]

    def _pose_terms(self, q: Sequence[float]) -> list[float]:
        out = []
        for amp, k, phase in zip(self._pose_amp, self._pose_k, self._pose_phase, strict=True):
            out.append(sum(a * math.sin(kk * qq + p) for a, kk, qq, p in zip(amp, k, q, phase, strict=True)))
        return out

    def _friction_terms(self, qd: Sequence[float]) -> list[float]:
        v0 = self.spec.friction_velocity_rad_s
        signs = [math.tanh(v / v0) for v in qd]
        return [sum(c * s for c, s in zip(amp, signs, strict=True)) for amp in self._fric_amp]

    def _next_normals(self) -> list[float]:
        if self._row >= _BLOCK:
            self._block = self._rng.standard_normal((_BLOCK, 12)).tolist()
            self._row = 0
        row = self._block[self._row]
        self._row += 1
        return row

    # ------------------------------------------------------------------ measuring

    @property
    def sample_count(self) -> int:
        return self._samples

    def error(self, t_s: float, q_rad: Sequence[float] | None = None,
              qd_rad_s: Sequence[float] | None = None) -> list[float]:
        """Advance one sample and return the additive error of the six axes (before quantising)."""
        self._samples += 1
        draw = self._next_normals()
        decay = self._walk_decay
        bias = self._bias
        for i in range(6):
            bias[i] = decay * bias[i] + self._walk_step[i] * draw[6 + i]
        warm = self._warmup_at(t_s)
        out = [bias[i] + self._noise[i] * draw[i] + warm[i] - self._warmup_tare[i] for i in range(6)]
        if self._has_model_error:
            if q_rad is not None:
                pose = self._pose_terms(q_rad)
                for i in range(6):
                    out[i] += pose[i] - self._pose_tare[i]
            if qd_rad_s is not None:
                fric = self._friction_terms(qd_rad_s)
                for i in range(6):
                    out[i] += fric[i]
        return out

    def measure(self, true_wrench: Sequence[float], t_s: float, q_rad: Sequence[float] | None = None,
                qd_rad_s: Sequence[float] | None = None) -> Six:
        """The reading for ``true_wrench`` (six floats, sensor frame) at ``t_s`` after the tare."""
        err = self.error(t_s, q_rad, qd_rad_s)
        out = []
        for i in range(6):
            value = float(true_wrench[i]) + err[i]
            step = self._res[i]
            out.append(round(value / step) * step if step > 0.0 else value)
        return tuple(out)  # type: ignore[return-value]


def bias_std_over_time(spec: ForceSensorSpec, t_s: float) -> Six:
    """Expected standard deviation of the walk part of the bias ``t_s`` after the tare."""
    tau = spec.bias_time_constant_s
    factor = math.sqrt(tau / 2.0 * -math.expm1(-2.0 * t_s / tau)) if math.isfinite(tau) else math.sqrt(t_s)
    return tuple(w * factor for w in spec.bias_walk_per_sqrt_s)  # type: ignore[return-value]


def psd_slope(signal: FloatArray, fs_hz: float, band_hz: tuple[float, float], nperseg: int = 4096) -> float:
    """Log-log slope of the Welch power spectral density of ``signal`` over ``band_hz``."""
    from scipy.signal import welch

    f, p = welch(signal, fs=fs_hz, nperseg=min(len(signal), nperseg))
    keep = (f >= band_hz[0]) & (f <= band_hz[1]) & (p > 0)
    slope, _ = np.polyfit(np.log10(f[keep]), np.log10(p[keep]), 1)
    return float(slope)
