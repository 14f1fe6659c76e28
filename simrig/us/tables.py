"""Per-label (and per label pair) constants of a tissue table seen by a probe, cached per table and probe."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from simrig.patient import Tissue
from simrig.us._util import ComplexArray, Float32Array, FloatArray
from simrig.us.geometry import ProbeGeometry, _physical_samples

#: Elevation thickness of the imaged slice, for the number of scatterers in a voxel.
SLICE_THICKNESS_M = 1e-3



#: Fixed-point resolution of the summed echo losses: 2**-32 nepers (a few 1e-8 over a line),
#: with room for 2**31 nepers (a line of bone loses a few hundred).
_LOSS_BITS = 32



@dataclass(frozen=True)
class _Tables:
    """Per-label (and per label pair) constants of a tissue table seen by a probe."""

    speed_ratio: FloatArray  # c / c0 per label
    slowness_fixed: NDArray[np.int64]  # c0 / c per label in units of 2**-tof_bits display samples
    tof_bits: int
    strength: Float32Array
    occupancy_u16: NDArray[np.uint32]  # occupancy * 2**16, compared with 16 hash bits
    inv_cell: Float32Array  # (3, labels)
    uniform_cell: tuple[bool, bool, bool]  # every tissue has the same lattice along x, y, z
    inv_fascicle: Float32Array
    fascicle_sigma: Float32Array
    striated_inv_cell: np.float32 | None  # inv_fascicle shared by every tissue with a contrast, if it is
    # Per (above, below) pair: amplitude reflection rho = (Z2 - Z1) / (Z2 + Z1) as the real part
    # and transmission 1 - R (once down and once back) as the imaginary part: one lookup for both.
    pair_rho_t: ComplexArray
    atten_np: Float32Array  # two-way attenuation per display sample of each label, nepers
    pair_step_fixed: NDArray[np.int64]  # log transmission less the lower tissue's attenuation, 2**-_LOSS_BITS Np



@lru_cache(maxsize=32)
def _tables(tissues: tuple[Tissue, ...], probe: ProbeGeometry) -> _Tables:
    c0 = probe.assumed_sound_speed_m_s
    du = probe.sample_spacing_m
    f_mhz = probe.center_frequency_hz / 1e6
    voxel_mm3 = du * 1e3 * probe.line_pitch_m * 1e3 * SLICE_THICKNESS_M * 1e3
    speed = np.array([t.sound_speed_m_s for t in tissues])
    path_cm = du * speed / c0 * 100.0
    atten_db = 2.0 * np.array([t.attenuation_db_cm_mhz for t in tissues]) * f_mhz * path_cm
    atten_np = (atten_db * math.log(10.0) / 20.0).astype(np.float32)  # two-way, per display sample
    density = np.array([t.scatterer_density_mm3 for t in tissues])
    z = np.array([t.impedance_mrayl for t in tissues], dtype=np.float32)
    rho = (z[None, :] - z[:, None]) / (z[None, :] + z[:, None])  # [above, below]
    cells = np.array([t.scatter_cell_m for t in tissues])
    refl = np.minimum(rho * rho, np.float32(0.999999))
    # The echo's loss per sample, rounded to float32 as it used to be summed, then held in
    # fixed point so that the sums along a line are exact integer sums.
    step = (np.log1p(-refl).astype(np.float32) - atten_np[None, :]).ravel()
    # Time of flight in fixed point too: the resolution (2**-40 samples for soft tissue) is far
    # below the 1e-9 samples the arrival rounding allows for, and every sum stays exact in float64.
    tof_bits = min(40, 52 - math.ceil(math.log2(float(np.max(c0 / speed)) * (_physical_samples(probe) + 1))))
    striated = {np.float32(1.0 / t.fascicle_cell_m) for t in tissues if t.fascicle_contrast != 0.0}
    return _Tables(
        speed_ratio=speed / c0,
        slowness_fixed=np.rint(c0 / speed * 2.0**tof_bits).astype(np.int64),
        tof_bits=tof_bits,
        strength=np.array([t.scatterer_strength for t in tissues], dtype=np.float32),
        occupancy_u16=np.rint((1.0 - np.exp(-density * voxel_mm3)) * 65536.0).astype(np.uint32),
        inv_cell=np.ascontiguousarray(1.0 / cells.T).astype(np.float32),
        uniform_cell=(len(set(cells[:, 0])) == 1, len(set(cells[:, 1])) == 1, len(set(cells[:, 2])) == 1),
        inv_fascicle=np.array([1.0 / t.fascicle_cell_m for t in tissues], dtype=np.float32),
        fascicle_sigma=np.array([t.fascicle_contrast for t in tissues], dtype=np.float32),
        striated_inv_cell=np.float32(striated.pop()) if len(striated) == 1 else None,
        pair_rho_t=(rho.ravel() + 1j * (1.0 - refl).ravel()).astype(np.complex64),
        atten_np=atten_np,
        pair_step_fixed=np.rint(step.astype(np.float64) * 2.0**_LOSS_BITS).astype(np.int64),
    )
