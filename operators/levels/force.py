"""The signal chains of seed ch. 6.2.5-6.2.6 in time: force drift removal and smoothing, live and batch.

Force: the tangential force Fy (along the spine), minus its drift (a 2nd-order Butterworth
low-pass at 0.05 Hz), low-passed by a 2nd-order Butterworth at 0.3 Hz, normalised to [0, 1].
Probability: the classifier's per-frame probability low-passed at 0.3 Hz (no drift to remove).

Live the filters run causally, one sample at a time, their state carried between messages; each
filter starts in the steady state of its first input (``scipy.signal.sosfilt_zi`` scaled by it),
so a sensor that reads 3 N at the first tick does not ring for the drift filter's ~10 s. The batch
functions give the same numbers as the stream (tests check it against ``sosfilt``), and the
zero-phase version (``sosfiltfilt``, forward and backward) that the end of a sweep publishes.

Normalisation: the batch signal is min-max normalised over the whole sweep. Live there is no
whole sweep yet: :class:`RunningMinMax` normalises each sample by the minimum and maximum seen so
far, so early samples are scaled by a span that later grows (a sample once called 1.0 may end
lower). The live spatial messages also carry the unnormalised value, which a consumer that
re-reads the sweep so far (the fusion) normalises over all of it, as the batch does.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal

from operators.butterworth import StreamingSos, design_butterworth

FloatArray = NDArray[np.float64]

DRIFT_CUTOFF_HZ = 0.05
SMOOTH_CUTOFF_HZ = 0.3
FILTER_ORDER = 2


class PrimedSos(StreamingSos):
    """``StreamingSos`` whose state is set, at the first sample, to the steady state for it."""

    def __init__(self, sos: np.ndarray) -> None:
        super().__init__(sos)
        self._zi_unit = signal.sosfilt_zi(sos)
        self._primed = False

    def step(self, value: float) -> float:
        if not self._primed:
            self._primed = True
            x0 = float(value)
            self._state = [[float(a) * x0, float(b) * x0] for a, b in self._zi_unit]
        return super().step(value)


def _sos(cutoff_hz: float, sample_rate_hz: float, order: int = FILTER_ORDER) -> np.ndarray:
    if not 0.0 < cutoff_hz < sample_rate_hz / 2.0:
        raise ValueError(f"cutoff {cutoff_hz} Hz must lie in (0, {sample_rate_hz / 2} Hz) at {sample_rate_hz} Hz")
    return design_butterworth(cutoff_hz=cutoff_hz, sample_rate_hz=sample_rate_hz, order=order)


class ForceChain:
    """Causal drift removal + smoothing of one force sample at a time (seed ch. 6.2.5)."""

    def __init__(self, sample_rate_hz: float, *, drift_cutoff_hz: float = DRIFT_CUTOFF_HZ,
                 smooth_cutoff_hz: float = SMOOTH_CUTOFF_HZ, order: int = FILTER_ORDER) -> None:
        self._drift = PrimedSos(_sos(drift_cutoff_hz, sample_rate_hz, order))
        self._smooth = PrimedSos(_sos(smooth_cutoff_hz, sample_rate_hz, order))

    def step(self, force_n: float) -> float:
        detrended = force_n - self._drift.step(force_n)
        return self._smooth.step(detrended)


class SmoothChain:
    """Causal low-pass of one sample at a time (the probability signal, seed ch. 6.2.6)."""

    def __init__(self, sample_rate_hz: float, *, smooth_cutoff_hz: float = SMOOTH_CUTOFF_HZ,
                 order: int = FILTER_ORDER) -> None:
        self._smooth = PrimedSos(_sos(smooth_cutoff_hz, sample_rate_hz, order))

    def step(self, value: float) -> float:
        return self._smooth.step(value)


def zero_phase_padlen(n: int, sample_rate_hz: float, cutoff_hz: float) -> int:
    """Odd padding of one cutoff period (within the sweep) for ``sosfiltfilt``.

    scipy's default pads 9 samples (0.09 s at 100 Hz): the 0.05 Hz drift filter then starts and
    ends in a transient that lasts the whole 10 s sweep and leaves a ramp in the "drift-free"
    signal. Odd padding continues a ramp as a ramp, so a period of it lets the filter settle.
    """
    return int(min(n - 1, round(sample_rate_hz / cutoff_hz)))


def _filter(sos: np.ndarray, x: FloatArray, zero_phase: bool, padlen: int) -> FloatArray:
    if zero_phase:
        return np.asarray(signal.sosfiltfilt(sos, x, padlen=padlen), dtype=np.float64)
    y, _ = signal.sosfilt(sos, x, zi=signal.sosfilt_zi(sos) * x[0])
    return np.asarray(y, dtype=np.float64)


def _as_signal(values: ArrayLike, name: str) -> FloatArray:
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or x.size < 2:
        raise ValueError(f"{name} must be a 1-D signal of at least 2 samples, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = int(np.flatnonzero(~np.isfinite(x))[0])
        raise ValueError(f"{name} has a non-finite sample at index {bad}")
    return x


def process_force(force_n: ArrayLike, sample_rate_hz: float, *, zero_phase: bool,
                  drift_cutoff_hz: float = DRIFT_CUTOFF_HZ, smooth_cutoff_hz: float = SMOOTH_CUTOFF_HZ,
                  order: int = FILTER_ORDER) -> FloatArray:
    """Drift removed and smoothed force over a whole sweep (not normalised).

    ``zero_phase=False`` equals :class:`ForceChain` sample by sample; ``True`` runs each filter
    forward and backward (no lag, squared magnitude response), padded by :func:`zero_phase_padlen`.
    """
    x = _as_signal(force_n, "force")
    drift = _filter(_sos(drift_cutoff_hz, sample_rate_hz, order), x, zero_phase,
                    zero_phase_padlen(x.size, sample_rate_hz, drift_cutoff_hz))
    return _filter(_sos(smooth_cutoff_hz, sample_rate_hz, order), x - drift, zero_phase,
                   zero_phase_padlen(x.size, sample_rate_hz, smooth_cutoff_hz))


def process_probability(probability: ArrayLike, sample_rate_hz: float, *, zero_phase: bool,
                        smooth_cutoff_hz: float = SMOOTH_CUTOFF_HZ, order: int = FILTER_ORDER) -> FloatArray:
    """Low-passed probability over a whole sweep (``zero_phase=False`` equals :class:`SmoothChain`)."""
    x = _as_signal(probability, "probability")
    return _filter(_sos(smooth_cutoff_hz, sample_rate_hz, order), x, zero_phase,
                   zero_phase_padlen(x.size, sample_rate_hz, smooth_cutoff_hz))


def normalise(values: ArrayLike) -> FloatArray:
    """Min-max to [0, 1]; a flat signal becomes all zeros (nothing stands out)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return x.copy()
    lo, hi = float(np.min(x)), float(np.max(x))
    if not hi - lo > 0.0:
        return np.zeros_like(x)
    return (x - lo) / (hi - lo)


class RunningMinMax:
    """Live min-max normalisation by the extremes seen so far (0 until the span is positive)."""

    def __init__(self) -> None:
        self.min = math.inf
        self.max = -math.inf

    def step(self, value: float) -> float:
        self.min = min(self.min, value)
        self.max = max(self.max, value)
        span = self.max - self.min
        return (value - self.min) / span if span > 0.0 else 0.0


def tangential_force_n(force_probe_n: ArrayLike, patient_from_probe: ArrayLike | None = None) -> float:
    """The force along the spine: probe y (the seed's Fy), or patient y when a rotation is given.

    The rig's wrench is in the probe frame; in the transverse sweep probe y runs cranially along
    the spine (``simrig.tissue_contact.TRANSVERSE_QUAT_XYZW``), so both agree there. Rotating by
    ``patient_from_probe`` (3x3) keeps the meaning for a tilted or sagittal probe.
    """
    f = np.asarray(force_probe_n, dtype=np.float64)
    if patient_from_probe is None:
        return float(f[1])
    rotation = np.asarray(patient_from_probe, dtype=np.float64)
    return float(rotation[1] @ f)
