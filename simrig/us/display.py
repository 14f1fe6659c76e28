"""Stage 4 and the screen: envelope, time-gain compensation, log compression, receiver noise, scan
conversion."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import lru_cache

import numpy as np
import scipy.fft
import scipy.signal
from numpy.typing import NDArray

from simrig.us import kernels
from simrig.us._util import BoolArray, ComplexArray, Float32Array, FloatArray, _read_only
from simrig.us.geometry import ProbeGeometry, scanline_geometry


def envelope(iq: ComplexArray) -> Float32Array:
    """Magnitude of the analytic signal (the baseband signal is already analytic)."""
    return np.asarray(np.abs(iq), dtype=np.float32)



def envelope_from_rf(rf: FloatArray, axis: int = -1) -> FloatArray:
    """Envelope of real RF lines by the Hilbert transform, for RF sampled above Nyquist."""
    return np.asarray(np.abs(scipy.signal.hilbert(rf, axis=axis)), dtype=np.float64)



def time_gain(probe: ProbeGeometry) -> Float32Array:
    """Time-gain compensation per display sample: ``2 tgc f depth`` dB, capped, plus the
    sonographer's slider offsets (linear between sliders spread evenly over the depth)."""
    depth_cm = np.arange(probe.n_samples) * probe.sample_spacing_m * 100.0
    db = np.minimum(2.0 * probe.tgc_db_cm_mhz * probe.center_frequency_hz / 1e6 * depth_cm, probe.tgc_max_db)
    if probe.tgc_sliders_db:
        at = np.linspace(0.0, depth_cm[-1], len(probe.tgc_sliders_db))
        db = db + np.interp(depth_cm, at, np.asarray(probe.tgc_sliders_db, dtype=np.float64))
    return np.asarray(10.0 ** ((db + probe.gain_db) / 20.0), dtype=np.float32)



@lru_cache(maxsize=16)
def _time_gain_cached(probe: ProbeGeometry) -> Float32Array:
    """:func:`time_gain`, computed once per probe (read-only: shared between frames)."""
    return _read_only(time_gain(probe))



def log_compress(env: Float32Array, probe: ProbeGeometry) -> NDArray[np.uint8]:
    """Grey level of ``20 log10(env)`` over ``dynamic_range_db`` below full scale (1.0)."""
    return _log_compress_in_place(np.array(env, dtype=np.float32), probe)



def _log_compress_in_place(env: Float32Array, probe: ProbeGeometry) -> NDArray[np.uint8]:
    """:func:`log_compress`, overwriting ``env`` (float32) on the way: no temporaries."""
    np.clip(env, np.float32(1e-12), np.float32(np.inf), out=env)  # max(env, 1e-12), on numpy's faster path
    np.log10(env, out=env)
    env *= np.float32(20.0)
    env += np.float32(probe.dynamic_range_db)
    env *= np.float32(255.0 / probe.dynamic_range_db)
    np.clip(env, 0.0, 255.0, out=env)
    np.rint(env, out=env)
    return env.astype(np.uint8)



def _electronic_noise(
    rng: np.random.Generator | None, shape: tuple[int, int], level: float | Float32Array
) -> ComplexArray | None:
    """Circular complex Gaussian noise of standard deviation ``level`` (a number, or one per
    sample along the last axis)."""
    if rng is None or np.all(np.asarray(level) <= 0.0):
        return None
    # Circular complex Gaussian by Box-Muller (exact, and about twice as fast as two ziggurat
    # draws here): radius sqrt(-2 ln u) at a uniform phase; per component variance level^2 / 2.
    u = rng.random((2, *shape), dtype=np.float32)
    radius = np.log1p(np.negative(u[0], out=u[0]), out=u[0])
    radius *= np.negative(np.square(np.asarray(level, dtype=np.float32)))  # (level / sqrt 2)^2 * -2 ln(1 - u)
    np.sqrt(radius, out=radius)
    phase = u[1]
    phase *= np.float32(2.0 * math.pi)
    out = np.empty(shape, dtype=np.complex64)
    parts = out.view(np.float32).reshape(*shape, 2)
    part = np.cos(phase)
    part *= radius
    parts[..., 0] = part
    np.sin(phase, out=part)
    part *= radius
    parts[..., 1] = part
    return out



def _add_electronic_noise(
    iq: ComplexArray, rng: np.random.Generator | None, level: float | Float32Array, coupled: BoolArray
) -> None:
    """``iq += _electronic_noise(rng, iq.shape, level)`` on the coupled lines, without the
    complex noise array: the same draws and arithmetic, added component by component."""
    if rng is None or np.all(np.asarray(level) <= 0.0):
        return
    shape = iq.shape
    u = rng.random((2, *shape), dtype=np.float32)
    if kernels.enabled() and iq.ndim == 2 and iq.flags.c_contiguous:
        log_term = np.log1p(np.negative(u[0], out=u[0]), out=u[0])
        neg_var = np.negative(np.square(np.asarray(level, dtype=np.float32)))
        phase = u[1]
        phase *= np.float32(2.0 * math.pi)
        kernels.impl().add_noise(
            iq, log_term, np.ascontiguousarray(np.broadcast_to(neg_var, shape[-1:]), dtype=np.float32),
            np.cos(phase), np.sin(phase, out=phase), np.ascontiguousarray(coupled, dtype=bool),
        )
        return
    radius = np.log1p(np.negative(u[0], out=u[0]), out=u[0])
    radius *= np.negative(np.square(np.asarray(level, dtype=np.float32)))
    np.sqrt(radius, out=radius)
    phase = u[1]
    phase *= np.float32(2.0 * math.pi)
    parts = iq.view(np.float32).reshape(*shape, 2)
    rows = slice(None) if coupled.all() else coupled
    part = np.cos(phase)
    part *= radius
    parts[rows, :, 0] += part[rows]
    np.sin(phase, out=part)
    part *= radius
    parts[rows, :, 1] += part[rows]



#: Receiver noise, relative to a perfect reflector at the face, added before envelope detection:
#: at full TGC it shows at the bottom of the display range, in shallow shadows it is black.
NOISE_LEVEL = 10.0 ** (-105.0 / 20.0)



def scan_convert(
    image: NDArray[np.uint8], probe: ProbeGeometry, *, pixel_m: float | None = None, nearest: bool = False
) -> NDArray[np.uint8]:
    """Resample a ``(samples, lines)`` 8-bit image onto square pixels in the probe plane (x, depth).

    Needed for the trapezoidal mode, whose lines fan out; for the linear mode it only makes
    the pixels square.  Outside the imaged sector is 0.
    """
    import cv2

    o_p, d_p = scanline_geometry(probe)
    du = probe.sample_spacing_m
    px = du if pixel_m is None else pixel_m
    x0, theta = o_p[:, 0], np.arctan2(d_p[:, 0], d_p[:, 2])
    u_max = (probe.n_samples - 1) * du
    x_lo = float(min(x0.min(), (x0 + u_max * np.sin(theta)).min()))
    x_hi = float(max(x0.max(), (x0 + u_max * np.sin(theta)).max()))
    z_hi = float((u_max * np.cos(theta)).max())
    xs = np.arange(x_lo, x_hi + px / 2, px)
    zs = np.arange(0.0, z_hi + px / 2, px)
    lines = np.arange(probe.n_lines, dtype=np.float64)
    map_x = np.full((zs.size, xs.size), -1.0, dtype=np.float32)
    map_y = np.full((zs.size, xs.size), -1.0, dtype=np.float32)
    tan = np.tan(theta)
    for r, z in enumerate(zs):
        x_at = x0 + z * tan
        j = np.interp(xs, x_at, lines, left=np.nan, right=np.nan)
        th = np.interp(j, lines, theta)
        u = z / np.cos(th)
        ok = np.isfinite(j) & (u <= u_max)
        map_x[r, ok] = j[ok]
        map_y[r, ok] = (u / du)[ok]
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    out = cv2.remap(np.ascontiguousarray(image), map_x, map_y, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return np.asarray(out, dtype=np.uint8)


#: Ranges of the per-session draw (:func:`draw_session_settings`), each ``(low, high)``.
SESSION_RANGES: dict[str, tuple[float, float]] = {
    "gain_db": (-6.0, 6.0),
    "dynamic_range_db": (50.0, 72.0),
    "tgc_db_cm_mhz": (0.45, 0.9),
    "tgc_slider_db": (-4.0, 4.0),
    "gel_dryness": (0.0, 0.6),
}


def draw_session_settings(probe: ProbeGeometry, rng: np.random.Generator) -> ProbeGeometry:
    """``probe`` with the settings a sonographer (or a preset) changes from session to session.

    Why: a fixed gain, TGC and dynamic range make every subject's grey levels identical, which
    a classifier learns.  Ranges (:data:`SESSION_RANGES`): overall gain +-6 dB and dynamic range
    50-72 dB span the presets of musculoskeletal/spine exams on clinical scanners (typical
    defaults 60-66 dB); the TGC slope 0.45-0.9 dB/cm/MHz brackets soft tissue's 0.5-0.8
    (Szabo 2014, Table 4.6); eight sliders set within +-4 dB, as a user levels the image;
    gel dryness 0-0.6 of the coupling model's deepest dry patch (:mod:`simrig.us.coupling`).
    Everything comes from ``rng`` (seeded by the caller), so a session is reproducible."""
    lo, hi = SESSION_RANGES["tgc_slider_db"]
    sliders = tuple(float(v) for v in rng.uniform(lo, hi, 8))
    return replace(
        probe,
        gain_db=float(rng.uniform(*SESSION_RANGES["gain_db"])),
        dynamic_range_db=float(rng.uniform(*SESSION_RANGES["dynamic_range_db"])),
        tgc_db_cm_mhz=float(rng.uniform(*SESSION_RANGES["tgc_db_cm_mhz"])),
        tgc_sliders_db=sliders,
        gel_dryness=float(rng.uniform(*SESSION_RANGES["gel_dryness"])),
        gel_seed=int(rng.integers(0, 2**31 - 1)),
    )
