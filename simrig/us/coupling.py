"""Probe-skin coupling: how much of each line's signal crosses the gel, independent of anatomy.

Why: with coupling lost only where the face leaves the skin, the dark lines appeared only over
the spinous bumps of thin subjects, a perfect cue to "vertebra here".  In practice contact is
lost for reasons that have nothing to do with the bone below: gel thinning and drying in
patches, air trapped in a thin film at the edge of contact, a tilted face.  Three factors:

* Dry patches: a smooth random field over the skin (patient x, y; wavelengths 8-40 mm, one
  pattern per ``gel_seed``), deepened by ``gel_dryness`` (0 fresh .. 1 dry) to at most
  ``_DRY_LOSS_DB`` (20 dB two-way): partial drop-outs like those of poor contact in clinical
  images.  No published dB figure exists for gel drying; the depth is a stated assumption.
* A thin gel film: amplitude falls smoothly to half as the gel gap approaches the most the gel
  bridges (``coupling_gap_m`` + per newton), instead of a step from full signal to black; the
  gap comes from skin curvature and tilt (the geometry of each line), so both act through it.
* Oblique incidence: the gel-to-skin transmission at the beam's angle to the skin normal
  (intensity transmission of a plane wave, both ways); a few percent below 20 degrees.

Refraction at the skin, fat and muscle interfaces is not traced: for the speeds used
(1500-1600 m/s) Snell's law bends a beam by at most 1.4 degrees at 15 degrees incidence on a
fat/muscle boundary (1450/1580 m/s), shifting a point 30 mm deeper by about 0.7 mm laterally,
less than the lateral beam width past the focus; the echo-time effect of the speeds (the
larger effect, Fig. 5.16) is modelled in :mod:`simrig.us.properties`.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from simrig.us._util import Float32Array, FloatArray
from simrig.us.geometry import ProbeGeometry

#: Deepest loss of a fully dry patch, two-way amplitude in dB.
_DRY_LOSS_DB = 20.0
_MODES = 12


@lru_cache(maxsize=32)
def _gel_modes(seed: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Wave vectors (rad/m), phases and amplitudes of the dry-patch field for one session."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) % 2**63, 0x6E1]))
    wavelength = rng.uniform(0.008, 0.040, _MODES)
    angle = rng.uniform(0.0, math.pi, _MODES)
    k = np.stack([np.cos(angle), np.sin(angle)], axis=1) * (2.0 * math.pi / wavelength)[:, None]
    return k, rng.uniform(0.0, 2.0 * math.pi, _MODES), np.full(_MODES, math.sqrt(2.0 / _MODES))


def dry_patch_field(x_m: FloatArray, y_m: FloatArray, seed: int) -> FloatArray:
    """A smooth field over the skin with zero mean and unit variance (sum of random cosines)."""
    k, phase, amp = _gel_modes(seed)
    arg = np.multiply.outer(np.asarray(x_m), k[:, 0]) + np.multiply.outer(np.asarray(y_m), k[:, 1]) + phase
    return np.asarray(np.cos(arg) @ amp, dtype=np.float64)


def coupling_amplitude(
    origins_m: FloatArray, dirs: FloatArray, skin_normal: FloatArray, gel_m: FloatArray, force_n: float,
    probe: ProbeGeometry,
) -> Float32Array:
    """Two-way amplitude factor per line (1: perfect coupling) from the three factors above."""
    out = np.ones(origins_m.shape[0])
    if probe.gel_dryness > 0.0:
        field = dry_patch_field(origins_m[:, 0], origins_m[:, 1], probe.gel_seed)
        dry = np.clip((field + 0.5) / 2.0, 0.0, 1.0) ** 2  # patches where the field is high
        out *= 10.0 ** (-probe.gel_dryness * _DRY_LOSS_DB * dry / 20.0)
    tol = probe.coupling_gap_m + probe.coupling_gap_per_n_m * force_n
    film = np.clip(gel_m / max(tol, 1e-9), 0.0, 1.0)
    out *= 1.0 - 0.5 * film**2
    cos_i = np.clip(np.abs(np.sum(dirs * skin_normal, axis=1)), 0.05, 1.0)
    out *= _oblique_transmission(cos_i)
    return np.asarray(out, dtype=np.float32)


def _oblique_transmission(cos_i: FloatArray, z1: float = 1.52, z2: float = 1.65, c1: float = 1500.0,
                          c2: float = 1600.0) -> FloatArray:
    """Two-way amplitude factor of a plane wave crossing gel -> skin at incidence ``acos(cos_i)``,
    relative to normal incidence (Snell's law and the pressure transmission of a fluid interface)."""
    sin_t = np.clip(np.sqrt(1.0 - cos_i**2) * c2 / c1, 0.0, 0.999)
    cos_t = np.sqrt(1.0 - sin_t**2)
    t = 4.0 * z1 * z2 * cos_i * cos_t / (z2 * cos_i + z1 * cos_t) ** 2  # intensity transmission
    t0 = 4.0 * z1 * z2 / (z1 + z2) ** 2
    return np.asarray(t / t0, dtype=np.float64)
