"""Force and probability chains, spatial resampling and pose interpolation of operators.levels."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from operators.levels.force import (
    ForceChain,
    RunningMinMax,
    SmoothChain,
    normalise,
    process_force,
    process_probability,
    tangential_force_n,
)
from operators.levels.spatial import PoseTrack, SpatialResampler, resample_along_spine

FS = 100.0


def _noisy_force(n: int = 1500, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FS
    return 3.0 + 0.5 * t + np.sin(2 * np.pi * 0.5 * t) + rng.normal(0, 0.2, n)


def test_streaming_force_chain_equals_scipy_sosfilt_from_the_first_samples_steady_state() -> None:
    x = _noisy_force()
    lo = signal.butter(2, 0.05, fs=FS, output="sos")
    sm = signal.butter(2, 0.3, fs=FS, output="sos")
    drift, _ = signal.sosfilt(lo, x, zi=signal.sosfilt_zi(lo) * x[0])
    detrended = x - drift
    expected, _ = signal.sosfilt(sm, detrended, zi=signal.sosfilt_zi(sm) * detrended[0])
    chain = ForceChain(FS)
    streamed = np.array([chain.step(v) for v in x])
    np.testing.assert_allclose(streamed, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(process_force(x, FS, zero_phase=False), expected, rtol=0, atol=1e-12)
    # primed: a constant force reads 0 from the first sample (no 10 s ring of the drift filter)
    flat = ForceChain(FS)
    assert max(abs(flat.step(7.0)) for _ in range(500)) < 1e-9


def test_streaming_probability_chain_equals_sosfilt_and_the_batch() -> None:
    rng = np.random.default_rng(2)
    p = np.clip(rng.uniform(0, 1, 400), 0, 1)
    sos = signal.butter(2, 0.3, fs=30.0, output="sos")
    expected, _ = signal.sosfilt(sos, p, zi=signal.sosfilt_zi(sos) * p[0])
    chain = SmoothChain(30.0)
    np.testing.assert_allclose([chain.step(v) for v in p], expected, atol=1e-12)
    np.testing.assert_allclose(process_probability(p, 30.0, zero_phase=False), expected, atol=1e-12)


def test_zero_phase_has_no_lag_on_a_bump_train_where_the_causal_chain_lags() -> None:
    t = np.arange(0, 12, 1 / FS)
    centres = np.array([2.0, 4.0, 6.0, 8.0, 10.0])
    x = np.sum(np.exp(-0.5 * ((t[:, None] - centres) / 0.3) ** 2), axis=1)
    expected = signal.sosfiltfilt(signal.butter(2, 0.3, fs=FS, output="sos"), x, padlen=round(FS / 0.3))
    zero = process_probability(x, FS, zero_phase=True)
    np.testing.assert_allclose(zero, expected, atol=1e-12)
    causal = process_probability(x, FS, zero_phase=False)

    def peak_times(y: np.ndarray) -> np.ndarray:
        return t[signal.find_peaks(y)[0]]

    zero_peaks, causal_peaks = peak_times(zero), peak_times(causal)
    inner = (centres > 3) & (centres < 9)  # away from the ends
    assert np.max(np.abs(zero_peaks[1:4] - centres[inner])) < 0.05
    assert np.min(causal_peaks[1:4] - centres[inner]) > 0.3  # a 2nd-order 0.3 Hz low-pass delays by ~0.7 s


def test_zero_phase_force_removes_a_linear_drift_and_keeps_the_bumps() -> None:
    t = np.arange(0, 12, 1 / FS)
    bumps = np.sum(np.exp(-0.5 * ((t[:, None] - np.array([3.0, 6.0, 9.0])) / 0.4) ** 2), axis=1)
    ramp = 2.0 * t  # 24 N over the sweep, 20x the bumps
    out = normalise(process_force(bumps + ramp, FS, zero_phase=True))
    peaks = t[signal.find_peaks(out, height=0.5)[0]]
    np.testing.assert_allclose(peaks, [3.0, 6.0, 9.0], atol=0.15)
    assert out.min() == 0.0 and out.max() == 1.0
    # scipy's default 9-sample padding leaves the ramp in: the last bump would be the only peak
    lo, sm = (signal.butter(2, c, fs=FS, output="sos") for c in (0.05, 0.3))
    x = bumps + ramp
    short = normalise(signal.sosfiltfilt(sm, x - signal.sosfiltfilt(lo, x)))
    assert t[signal.find_peaks(short, height=0.5)[0]].size < 3


def test_bad_signals_are_refused_with_the_sample_named() -> None:
    x = _noisy_force(50)
    x[17] = np.nan
    with pytest.raises(ValueError, match="index 17"):
        process_force(x, FS, zero_phase=True)
    with pytest.raises(ValueError, match="cutoff"):
        ForceChain(0.5)  # the 0.3 Hz smoothing is above Nyquist (0.25 Hz)
    with pytest.raises(ValueError, match="at least 2"):
        process_probability([0.5], 30.0, zero_phase=True)


def test_normalisation_batch_and_running() -> None:
    np.testing.assert_allclose(normalise([2.0, 4.0, 3.0]), [0.0, 1.0, 0.5])
    assert np.all(normalise([5.0, 5.0]) == 0.0)
    running = RunningMinMax()
    assert [running.step(v) for v in (1.0, 3.0, 2.0, 5.0, 1.0)] == [0.0, 1.0, 0.5, 1.0, 0.0]


def test_tangential_force_is_probe_y_or_rotated_into_the_patient_frame() -> None:
    f = np.array([0.3, -1.2, 9.0])
    assert tangential_force_n(f) == -1.2
    half_turn_about_y = np.diag([-1.0, 1.0, -1.0])  # the transverse probe: probe y = patient y
    assert tangential_force_n(f, half_turn_about_y) == pytest.approx(-1.2)
    sagittal = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # probe x along the spine
    assert tangential_force_n(f, sagittal) == pytest.approx(0.3)


def test_stream_resampling_equals_the_batch_and_interp_on_a_monotone_path() -> None:
    rng = np.random.default_rng(3)
    p = np.cumsum(rng.uniform(0.0001, 0.0007, 600)) - 0.0123
    v = np.sin(p * 200) + rng.normal(0, 0.01, p.size)
    res = SpatialResampler(0.001)
    streamed = [(k, float(val[0])) for pos, x in zip(p, v, strict=True) for k, val in res.push(pos, [x])]
    k, batch = resample_along_spine(p, v, 0.001)
    assert [s[0] for s in streamed] == k.tolist()
    np.testing.assert_allclose([s[1] for s in streamed], batch, atol=1e-12)
    np.testing.assert_allclose(batch, np.interp(k * 0.001, p, v), atol=1e-12)
    assert k[0] == -12 and np.all(np.diff(k) == 1)


def test_resampling_follows_progress_so_a_probe_that_backs_up_samples_no_position_twice() -> None:
    p = np.array([0.0, 0.0015, 0.0025, 0.0018, 0.0022, 0.0041, 0.0041, 0.0052])
    v = np.arange(p.size, dtype=float)
    k, vals = resample_along_spine(p, v, 0.001)
    assert k.tolist() == [1, 2, 3, 4, 5]
    # grid 3 mm and 4 mm are passed between the sample at 2.5 mm (v=2, then 3 and 4 while backing up)
    # and the one at 4.1 mm (v=5): interpolated from the latest value at the frontier (v=4)
    assert vals[2] == pytest.approx(4 + (0.003 - 0.0025) / (0.0041 - 0.0025))
    res = SpatialResampler(0.001)
    streamed = [float(x[0]) for pos, val in zip(p, v, strict=True) for _, x in res.push(pos, [val])]
    np.testing.assert_allclose(streamed, vals, atol=1e-12)
    still = resample_along_spine(np.zeros(5), np.arange(5.0), 0.001)
    assert still[0].size == 0


def test_pose_track_interpolates_between_poses_and_holds_beyond_them() -> None:
    track = PoseTrack()
    assert not track.covers(0)
    track.add(0, [0.0, 0.0, 0.0])
    track.add(10_000_000, [0.0, 0.002, 0.0])
    track.add(20_000_000, [0.0, 0.003, -0.001])
    assert track.covers(15_000_000) and not track.covers(20_000_001)
    np.testing.assert_allclose(track.position_at(15_000_000), [0.0, 0.0025, -0.0005])
    np.testing.assert_allclose(track.position_at(-5), [0.0, 0.0, 0.0])
    np.testing.assert_allclose(track.position_at(25_000_000), [0.0, 0.003, -0.001])
    with pytest.raises(ValueError, match="older"):
        track.add(5, [0.0, 0.0, 0.0])
