"""Ultrasound emulator core: B-mode frames of a medium from a probe pose (seed ch. 5).

The model, stage by stage (each stage is a public function so tests can check it alone):

1. :func:`scanline_properties` -- where each scanline goes and what tissue it meets.  The
   probe face is pressed into the skin (eq. 7.1): tissue between the skin and the first bone
   is compressed linearly (displacement 0 at the bone, the full indentation at the skin) and
   the bone and everything below move rigidly.  The indentation is the pose's penetration,
   plus whatever extra push makes the soft-tissue columns (a Winkler foundation with the
   contact model's exponential stress law, at the medium's modulus) carry the measured force;
   a face lifted off the skin is not pushed, whatever the force reads.  Echo time is the
   integral of the slowness
   along the beam, shown at depth ``c0 t / 2`` (``c0`` = 1540 m/s), so tissue faster than
   ``c0`` pulls deeper structures up (Fig. 5.16).  Scatterers are fixed in the tissue: a hash
   of the undeformed tissue coordinate and the subject's seed.
2. :func:`echo_amplitudes` -- the complex (baseband) echo before the point-spread function:
   specular reflection at each impedance step, amplitude ``(Z2 - Z1) / (Z2 + Z1)`` (intensity
   ``R`` = its square), weighted by the incidence angle on bone; every interface passed costs
   ``1 - R`` (down and back), attenuation costs ``2 alpha f`` dB per unit depth; diffuse
   scatter from the tissue field; reverberation between the face and the strongest reflector
   at multiples of its depth.
3. :func:`apply_psf` -- axial Gaussian pulse (a Gaussian-modulated cosine at the centre
   frequency, here as its complex envelope: the 10 MHz carrier needs 0.04 mm samples and a
   display sample is 0.14 mm) and a lateral beam profile set by the transmit focus, the
   aperture and dynamic receive focusing.
4. :func:`envelope` -- magnitude of the analytic signal (what a Hilbert transform of the RF
   line gives, see :func:`envelope_from_rf`), then :func:`time_gain` and :func:`log_compress`.

Uncoupled lines (face off the skin by more than the gel bridges) and a probe pressing with less
than ``contact_force_n`` give no signal: black.

:func:`render_frame` runs the stages vectorised over all scanlines;
:func:`render_frame_reference` is a plain per-scanline loop of the same model, written
independently, for benchmarks and for checking the fast path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Protocol, TypeVar

import numpy as np
import scipy.fft
import scipy.signal
from numpy.typing import ArrayLike, NDArray

from simrig.patient import SUPPORT_DEPTH_M, TISSUES, Tissue, TissueId

FloatArray = NDArray[np.float64]
Float32Array = NDArray[np.float32]
ComplexArray = NDArray[np.complex64]
LabelArray = NDArray[np.int8]
BoolArray = NDArray[np.bool_]
_G = TypeVar("_G", bound=np.generic)
_L = TypeVar("_L", bound=NDArray[np.integer])

#: Echo amplitude of a unit-strength tissue voxel field relative to a perfect reflector.
SCATTER_AMPLITUDE = 0.02
#: Elevation thickness of the imaged slice, for the number of scatterers in a voxel.
SLICE_THICKNESS_M = 1e-3
#: Reflectors shallower than this do not reverberate (the face itself rings down instead).
_REVERB_MIN_DEPTH_M = 1e-3
#: Half width of the reflector patch that reverberates.
_REVERB_WINDOW_M = 2e-3
_TABLE_BITS = 16
#: Fixed-point resolution of the summed echo losses: 2**-32 nepers (a few 1e-8 over a line),
#: with room for 2**31 nepers (a line of bone loses a few hundred).
_LOSS_BITS = 32
_HASH_PRIMES = (np.uint32(0x9E3779B1), np.uint32(0x85EBCA77), np.uint32(0xC2B2AE3D))


class Medium(Protocol):
    """What the emulator needs of a subject or phantom (``simrig.patient.Patient`` is one)."""

    @property
    def tissues(self) -> tuple[Tissue, ...]: ...

    @property
    def speckle_seed(self) -> int: ...

    @property
    def soft_tissue_modulus_pa(self) -> float: ...

    @property
    def soft_tissue_stiffening(self) -> float: ...

    def skin_z_m(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray: ...

    def tissue_labels_xyz(self, x_m: ArrayLike, y_m: ArrayLike, z_m: ArrayLike) -> LabelArray: ...

    def vertebra_at(self, x_m: float, y_m: float) -> tuple[bool, str | None]: ...


# --------------------------------------------------------------------------- phantoms


@dataclass(frozen=True)
class PhantomBox:
    """An axis-aligned block of one tissue inside a :class:`Phantom` (patient-frame metres)."""

    label: int
    lo_m: tuple[float, float, float]
    hi_m: tuple[float, float, float]


@dataclass(frozen=True)
class Phantom:
    """A flat-topped calibration phantom: background tissue with blocks, surface at ``z = 0``.

    The default modulus is effectively rigid (no compression) so that depths are exact; give
    ``soft_tissue_modulus_pa`` a tissue value to test compression.
    """

    background: int = int(TissueId.MUSCLE)
    boxes: tuple[PhantomBox, ...] = ()
    tissues: tuple[Tissue, ...] = TISSUES
    speckle_seed: int = 0
    soft_tissue_modulus_pa: float = 1e12
    soft_tissue_stiffening: float = 3.0
    surface_z_m: float = 0.0
    above_label: int = int(TissueId.AIR)

    def skin_z_m(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        shape = np.broadcast(np.asarray(x_m), np.asarray(y_m)).shape
        return np.full(shape, self.surface_z_m, dtype=np.float64)

    def tissue_labels(self, points_m: ArrayLike) -> LabelArray:
        pts = np.asarray(points_m, dtype=np.float64)
        return self.tissue_labels_xyz(pts[..., 0], pts[..., 1], pts[..., 2])

    def tissue_labels_xyz(self, x_m: ArrayLike, y_m: ArrayLike, z_m: ArrayLike) -> LabelArray:
        x, y, z = np.broadcast_arrays(np.asarray(x_m), np.asarray(y_m), np.asarray(z_m))
        labels = np.full(x.shape, self.background, dtype=np.int8)
        for box in self.boxes:
            (x0, y0, z0), (x1, y1, z1) = box.lo_m, box.hi_m
            inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1) & (z >= z0) & (z < z1)
            labels[inside] = box.label
        labels[z > self.surface_z_m] = self.above_label
        return labels

    def vertebra_at(self, x_m: float, y_m: float) -> tuple[bool, str | None]:
        return False, None


def homogeneous_tissue(
    attenuation_db_cm_mhz: float = 0.5,
    sound_speed_m_s: float = 1540.0,
    density_mm3: float = 5000.0,
) -> tuple[Tissue, ...]:
    """The tissue table with MUSCLE replaced by a speckle-phantom material (isotropic cells)."""
    table = list(TISSUES)
    table[TissueId.MUSCLE] = Tissue(
        "phantom", 1.60, sound_speed_m_s, attenuation_db_cm_mhz, density_mm3, 1.0, (1e-4, 1e-4, 1e-4)
    )
    return tuple(table)


# --------------------------------------------------------------------------- probe


@dataclass(frozen=True)
class ProbeGeometry:
    """Transducer, beamforming and display settings.  Defaults: the seed's L8-3 at 10 MHz.

    Scanlines start on the face (``x`` along the array) and point at ``steer_deg`` plus the
    angle from a virtual apex ``apex_distance_m`` behind the face (infinite: parallel lines,
    the linear mode; finite: the trapezoidal mode).  The probe frame has ``x`` along the array,
    ``y`` across it (elevation) and ``z`` along the beam into the patient.
    """

    kind: str = "linear"
    n_lines: int = 256
    n_samples: int = 512
    aperture_m: float = 0.038  # array length (L8-3)
    elevation_m: float = 0.010  # face width across the array: footprint for the force
    depth_m: float = 0.070  # display depth at c0
    center_frequency_hz: float = 10e6
    fractional_bandwidth: float = 0.6  # -6 dB, of the two-way pulse
    focal_depth_m: float = 0.025  # transmit focus
    tx_aperture_m: float = 0.012  # active transmit sub-aperture
    rx_f_number: float = 1.5  # dynamic receive focusing ...
    rx_aperture_max_m: float = 0.0128  # ... until 64 elements of 0.2 mm are open
    steer_deg: float = 0.0
    apex_distance_m: float = math.inf  # virtual apex behind the face; inf: parallel lines
    assumed_sound_speed_m_s: float = 1540.0  # c0 of the beamformer and the display
    tgc_db_cm_mhz: float = 0.7  # time-gain compensation, two-way
    tgc_max_db: float = 60.0
    gain_db: float = 0.0
    dynamic_range_db: float = 60.0  # of the log compression below full scale (1.0)
    transducer_reflection: float = 0.35  # amplitude reflection of the face: reverberation
    reverberation_orders: int = 2
    bone_diffuse_fraction: float = 0.03  # echo of a bone surface seen edge-on ...
    bone_specular_exponent: float = 4.0  # ... rising as cos(incidence)^p towards normal
    coupling_gap_m: float = 0.5e-3  # gel bridges this much between face and skin ...
    coupling_gap_per_n_m: float = 0.25e-3  # ... plus this per newton of force
    contact_force_n: float = 0.05  # below this the probe is not on the patient: black
    max_strain: float = 0.85  # cap on the compression of a tissue column
    bone_label_thickness_m: float = 0.0006  # of the visible-bone mask below the surface

    def __post_init__(self) -> None:
        if self.n_lines < 2 or self.n_samples < 16:
            raise ValueError("need at least 2 scanlines and 16 samples")
        if not (self.aperture_m > 0 and self.depth_m > 0 and self.center_frequency_hz > 0):
            raise ValueError("aperture, depth and frequency must be positive")
        if not 0.05 <= self.fractional_bandwidth <= 2.0:
            raise ValueError("fractional_bandwidth outside 0.05..2")
        if not self.apex_distance_m > 0:
            raise ValueError("apex_distance_m must be positive (inf for parallel lines)")

    @classmethod
    def linear(cls, **overrides: float | int | str) -> ProbeGeometry:
        """The L8-3 in its purely linear mode (seed Datasets I-II, transverse)."""
        return replace(cls(), **overrides)  # type: ignore[arg-type]

    @classmethod
    def trapezoidal(
        cls, half_angle_deg: float = 20.0, steer_deg: float = 0.0, **overrides: float | int | str
    ) -> ProbeGeometry:
        """The L8-3's steered trapezoidal mode (seed Dataset III, paramedian sagittal): the
        outer lines fan out by ``half_angle_deg``."""
        base = replace(cls(kind="trapezoidal", steer_deg=steer_deg), **overrides)  # type: ignore[arg-type]
        apex = (base.aperture_m / 2.0) / math.tan(math.radians(half_angle_deg))
        return replace(base, apex_distance_m=apex)

    @property
    def sample_spacing_m(self) -> float:
        """Display depth per sample along a line (time sampling at ``c0``)."""
        return self.depth_m / self.n_samples

    @property
    def line_pitch_m(self) -> float:
        """Spacing of the scanline origins on the face."""
        return self.aperture_m / self.n_lines

    @property
    def wavelength_m(self) -> float:
        return self.assumed_sound_speed_m_s / self.center_frequency_hz


def scanline_geometry(probe: ProbeGeometry) -> tuple[FloatArray, FloatArray]:
    """Origins and unit directions of the scanlines in the probe frame, each ``(n_lines, 3)``."""
    x = (np.arange(probe.n_lines) - (probe.n_lines - 1) / 2.0) * probe.line_pitch_m
    theta = math.radians(probe.steer_deg) + np.arctan(x / probe.apex_distance_m)
    origins = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    directions = np.stack([np.sin(theta), np.zeros_like(x), np.cos(theta)], axis=1)
    return origins, directions


def _physical_samples(probe: ProbeGeometry) -> int:
    """Physical path samples per line: enough for tissue up to 6 % faster than ``c0``."""
    return math.ceil(probe.n_samples * 1.06 / 8.0) * 8


def _undeformed_samples(probe: ProbeGeometry) -> int:
    """Undeformed samples looked up at first: the physical path plus 32 for the indentation."""
    return math.ceil((_physical_samples(probe) + 32) / 64.0) * 64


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
        pair_step_fixed=np.rint(step.astype(np.float64) * 2.0**_LOSS_BITS).astype(np.int64),
    )


# --------------------------------------------------------------------------- speckle


@lru_cache(maxsize=16)
def _speckle_table(seed: int) -> ComplexArray:
    """Unit-variance circular complex Gaussian values, one per hash bucket."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) % 2**63, 0x5EC0]))
    n = 1 << _TABLE_BITS
    values = (rng.standard_normal(n) + 1j * rng.standard_normal(n)) / math.sqrt(2.0)
    return values.astype(np.complex64)


def _hash32(
    ix: NDArray[np.uint32], iy: NDArray[np.uint32] | np.uint32 | None, iz: NDArray[np.uint32], seed: int
) -> NDArray[np.uint32]:
    """A murmur-style mix of three lattice indices and the seed (no structure, no collisions).

    ``iy`` None is index 0 (its term is 0, so the pass over it is skipped).
    """
    h = ix * _HASH_PRIMES[0]
    if iy is not None:
        h ^= iy * _HASH_PRIMES[1]
    h ^= iz * _HASH_PRIMES[2]
    h ^= np.uint32((seed ^ (seed >> 32)) & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return h


def speckle_field(
    x_m: Float32Array,
    y_m: Float32Array,
    z_m: Float32Array,
    labels: LabelArray | NDArray[np.intp],
    tissues: tuple[Tissue, ...],
    seed: int,
    probe: ProbeGeometry,
) -> ComplexArray:
    """Complex scatter amplitude of the voxel at each tissue coordinate (fixed in the tissue).

    The coordinate is floored onto the tissue's scatterer lattice and hashed with the subject
    seed: the same point always gives the same value, another point an independent one.  A
    voxel holds a scatterer with probability ``1 - exp(-density * volume)``.
    """
    return _speckle(x_m, y_m, z_m, _checked_labels(labels, tissues, "speckle_field labels"), tissues, probe, seed)


def _speckle(
    x_m: Float32Array,
    y_m: Float32Array,
    z_m: Float32Array,
    labels: LabelArray | NDArray[np.intp],
    tissues: tuple[Tissue, ...],
    probe: ProbeGeometry,
    seed: int,
    keep: BoolArray | None = None,
    out: ComplexArray | None = None,
) -> ComplexArray:
    """:func:`speckle_field` of checked labels, with its per-label lookups folded: strength and
    fibre-bundle brightness come from one table by (label, bundle value), see
    :func:`_amplitude_table`.  Samples outside ``keep`` (when given) get no scatter; ``out``
    (when given) receives the result."""
    tab = _tables(tissues, probe)
    # Small-table lookups are several times faster with intp (np.take faster than indexing).
    li = np.asarray(labels, dtype=np.intp)
    occupancy = _lookup(tab.occupancy_u16, li)
    # Lattice per axis: a constant when every tissue shares it (the common case), else per sample.
    inv_cell: list[Float32Array | np.float32] = [
        tab.inv_cell[c][0] if tab.uniform_cell[c] else _lookup(tab.inv_cell[c], li) for c in range(3)
    ]
    h = _lattice_hash(x_m, y_m, z_m, inv_cell, seed)
    values = _lookup(_speckle_table(seed), h >> np.uint32(32 - _TABLE_BITS), out=out)
    h &= np.uint32(0xFFFF)
    occupied = np.less(h, occupancy, out=np.empty(h.shape, dtype=bool))
    if keep is not None:
        occupied &= keep
    if tab.fascicle_sigma.any():
        # Strength times fibre-bundle brightness, one lookup by (label, bundle value).
        k = _fascicle_bucket(x_m, y_m, z_m, li, tab, seed)
        k += li * 256
        amp = _lookup(_amplitude_table(tissues, probe, seed).reshape(-1), k)
    else:
        amp = _lookup(tab.strength, li)
    amp *= occupied
    values *= amp
    return values


@lru_cache(maxsize=16)
def _amplitude_table(tissues: tuple[Tissue, ...], probe: ProbeGeometry, seed: int) -> Float32Array:
    """``(labels, 256)``: scatterer strength times fibre-bundle brightness ``1 + sigma n`` for each
    of the 256 bundle values ``n`` (:func:`_fascicle_table`), rounded as when done per sample."""
    tab = _tables(tissues, probe)
    brightness = _fascicle_table(seed)[None, :] * tab.fascicle_sigma[:, None]
    brightness += np.float32(1.0)
    return _read_only(np.asarray(tab.strength[:, None] * brightness, dtype=np.float32))


def _lattice_hash(
    x_m: Float32Array,
    y_m: Float32Array,
    z_m: Float32Array,
    inv_cell: list[Float32Array | np.float32],
    seed: int,
) -> NDArray[np.uint32]:
    """:func:`_hash32` of the scatterer cell holding each point (cells ``1 / inv_cell`` per axis)."""
    # Truncation of a positive number is floor: shift by 2**16 cells (6.5 m) first.
    offset = np.float32(65536.0)
    cells = []
    for coord, inv in zip((x_m, y_m, z_m), inv_cell, strict=True):
        scaled = coord * inv
        scaled += offset
        cells.append(scaled.astype(np.int32).view(np.uint32))
    return _hash32(cells[0], cells[1], cells[2], seed)


def _fascicle_bucket(
    x_m: Float32Array, y_m: Float32Array, z_m: Float32Array, li: NDArray[np.intp], tab: _Tables, seed: int
) -> NDArray[np.intp]:
    """Fibre bundles: which of the 256 bundle values (:func:`_fascicle_table`) each point gets.

    A value per cell across the fibres, the same along them.  The fibres run cranio-caudally
    with a slight slope and waviness; the cells are laid like bricks (staggered in depth from
    column to column) so no lattice shows.  Only tissues with a fascicle contrast use the
    value, so their cell size is all that matters: a constant when they share it.
    """
    offset = np.float32(65536.0)
    inv_f = tab.striated_inv_cell if tab.striated_inv_cell is not None else _lookup(tab.inv_fascicle, li)
    wave = y_m * np.float32(2.0 * math.pi / 0.023)
    wave += x_m * np.float32(140.0)
    np.sin(wave, out=wave)
    wave *= np.float32(4e-4)
    wave += z_m
    wave += np.float32(0.07) * y_m
    column = x_m * inv_f
    column += offset
    np.floor(column, out=column)
    golden = column * np.float32(0.618034)
    stagger = golden - np.floor(golden, out=golden)
    wave *= inv_f
    wave += offset
    wave += stagger
    fz = wave.astype(np.int32).view(np.uint32)
    fx = column.astype(np.int32).view(np.uint32)
    hf = _hash32(fx, None, fz, seed ^ 0x5A5A5A5A)  # the same along the fibres (y)
    hf >>= np.uint32(24)
    return hf.astype(np.intp)


@lru_cache(maxsize=16)
def _fascicle_table(seed: int) -> Float32Array:
    """256 standard normal draws, clipped to [-1.2, 2.5]; a bundle's amplitude is ``1 + sigma n``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) % 2**63, 0xFA5C]))
    return np.clip(rng.standard_normal(256), -1.2, 2.5).astype(np.float32)


# --------------------------------------------------------------------------- contact


def _layer_force_n(
    push_m: FloatArray, gap_m: FloatArray, support_m: FloatArray, probe: ProbeGeometry, medium: Medium
) -> FloatArray:
    """Force of the tissue columns under the face for each candidate push past the pose."""
    strain = push_m[:, None] - gap_m[None, :]
    strain += np.abs(strain)  # 2 max(strain, 0), exactly (a scalar maximum is numpy's slow path)
    strain *= 0.5
    strain /= support_m[None, :]
    g = medium.soft_tissue_stiffening
    pressure = medium.soft_tissue_modulus_pa * np.expm1(g * strain) / g
    return np.asarray(pressure.sum(axis=1) * (probe.line_pitch_m * probe.elevation_m), dtype=np.float64)


def extra_push_m(
    force_n: float, gap_m: FloatArray, support_m: FloatArray, probe: ProbeGeometry, medium: Medium
) -> float:
    """Push beyond the pose that makes the tissue layer carry ``force_n`` (0 if it already does).

    ``gap_m`` is the signed distance from the face to the undeformed skin along each line
    (negative where the pose already presses in), ``support_m`` the tissue over bone.  The
    force grows monotonically with the push: a grid search, then two refinements (to 0.3 um).
    """
    if _layer_force_n(np.zeros(1), gap_m, support_m, probe, medium)[0] >= force_n:
        return 0.0
    lo, hi = 0.0, float(np.max(support_m) + np.max(gap_m))
    for _ in range(3):
        grid = np.linspace(lo, hi, 65)
        force = _layer_force_n(grid, gap_m, support_m, probe, medium)
        k = int(np.searchsorted(force, force_n))
        if k >= grid.size:
            return hi
        lo, hi = float(grid[max(k - 1, 0)]), float(grid[k])
    return hi


def _compress(t_m: Float32Array, support_m: Float32Array, indent_m: Float32Array) -> Float32Array:
    """Undeformed depth below the skin of the point now ``t_m`` below the face (eq. 7.1).

    Tissue between skin and support is squeezed uniformly (displacement zero at the bone,
    the full indentation at the skin); the bone and what lies below move rigidly.  (A masked
    multiply over the rigid part: a few times faster than ``np.where`` of two full arrays.)
    """
    knee = support_m - indent_m
    out = t_m + indent_m
    np.multiply(t_m, support_m / knee, out=out, where=t_m < knee)
    return out


def _as_matrix(world_from_probe: object) -> FloatArray:
    matrix = getattr(world_from_probe, "matrix", world_from_probe)
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"world_from_probe must be a 4x4 transform, got shape {m.shape}")
    return m


# --------------------------------------------------------------------------- stage 1


@dataclass(frozen=True, eq=False)
class ScanlineProperties:
    """Tissue along every scanline on the display grid, shape ``(n_lines, n_samples)``.

    ``gap_m``: signed face-to-skin distance per line before pressing (negative: pressed in);
    ``support_m``: undeformed soft tissue from the skin to the first bone (capped);
    ``indentation_m``: how far the skin is pushed in on each line; ``gel_m``: gel left between
    face and skin; ``first_bone``: display sample where each line enters bone (-1: never).
    """

    labels: LabelArray
    speckle: ComplexArray
    coupled: BoolArray
    gap_m: FloatArray
    support_m: FloatArray
    indentation_m: FloatArray
    gel_m: FloatArray
    first_bone: NDArray[np.intp]
    in_contact: bool


def _no_contact(probe: ProbeGeometry, gap_m: FloatArray) -> ScanlineProperties:
    shape = (probe.n_lines, probe.n_samples)
    zeros = np.zeros(probe.n_lines)
    return ScanlineProperties(
        labels=np.full(shape, TissueId.AIR, dtype=np.int8),
        speckle=np.zeros(shape, dtype=np.complex64),
        coupled=np.zeros(probe.n_lines, dtype=bool),
        gap_m=gap_m,
        support_m=np.full(probe.n_lines, SUPPORT_DEPTH_M),
        indentation_m=zeros,
        gel_m=zeros.copy(),
        first_bone=np.full(probe.n_lines, -1, dtype=np.intp),
        in_contact=False,
    )


def _world_lines(world_from_probe: object, probe: ProbeGeometry) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Scanline origins and directions in the patient frame, and ``cos`` of the beam to -z."""
    m = _as_matrix(world_from_probe)
    o_p, d_p = scanline_geometry(probe)
    origins = o_p @ m[:3, :3].T + m[:3, 3]
    dirs = d_p @ m[:3, :3].T
    return origins, dirs, np.maximum(-dirs[:, 2], 0.2)


def _points(
    origins: FloatArray, dirs: FloatArray, dist_m: FloatArray
) -> tuple[Float32Array, Float32Array, Float32Array]:
    """``origin + dist * direction`` per coordinate in float32; ``origins`` ``(..., 3)``
    broadcast against ``dist_m`` with the sample axis last."""
    d32 = np.asarray(dist_m, dtype=np.float32)
    o32 = origins.astype(np.float32)
    u32 = dirs.astype(np.float32)
    out = []
    for c in range(3):
        o = o32[..., c, None] if o32.ndim > 1 else o32[c]
        u = u32[..., c, None] if u32.ndim > 1 else u32[c]
        out.append(o + d32 * u)
    return out[0], out[1], out[2]


def _read_only(array: NDArray[_G]) -> NDArray[_G]:
    """``array``, marked read-only: for tables cached across frames."""
    array.flags.writeable = False
    return array


def _checked_labels(labels: _L, tissues: tuple[Tissue, ...], source: str) -> _L:
    """``labels``, after checking that each is a row of ``tissues`` (later lookups skip the check)."""
    if labels.size and (int(labels.min()) < 0 or int(labels.max()) >= len(tissues)):
        raise ValueError(
            f"{source}: tissue labels must be 0..{len(tissues) - 1} (rows of the tissue table), "
            f"got {int(labels.min())}..{int(labels.max())}"
        )
    return labels


def _lookup(table: NDArray[_G], index: NDArray[np.integer], out: NDArray[_G] | None = None) -> NDArray[_G]:
    """``table[index]`` for indices in range by construction (hashed bits, checked labels, flat
    sample numbers): ``np.take`` without its bounds check ('wrap' never wraps here), about a
    third faster than the checked lookup."""
    found: NDArray[_G] = np.take(table, index, mode="wrap", out=out)
    return found


#: Scanlines processed together: small enough for the temporaries to stay in cache, large
#: enough for numpy's per-call overhead not to matter (2-3x faster than whole frames).
_BLOCK_LINES = 64


def _line_blocks(n_lines: int) -> list[slice]:
    return [slice(a, min(a + _BLOCK_LINES, n_lines)) for a in range(0, n_lines, _BLOCK_LINES)]


def scanline_properties(
    medium: Medium, world_from_probe: object, probe: ProbeGeometry, *, force_n: float
) -> ScanlineProperties:
    """Stage 1, vectorised over scanlines: compression, sound-speed map, tissue-fixed scatter."""
    origins, dirs, cosz = _world_lines(world_from_probe, probe)
    gap = (origins[:, 2] - medium.skin_z_m(origins[:, 0], origins[:, 1])) / cosz
    if force_n < probe.contact_force_n:
        return _no_contact(probe, gap)
    du = probe.sample_spacing_m
    n_lines, n_samples = probe.n_lines, probe.n_samples

    # Undeformed tissue along each line from the skin down (sample k covers [k, k+1) du):
    # gives the support, the first bone within SUPPORT_DEPTH_M.
    centres = (np.arange(_undeformed_samples(probe)) + 0.5) * du
    n_support = round(SUPPORT_DEPTH_M / du)
    blocks = _line_blocks(n_lines)
    undeformed = []
    support = np.empty(n_lines)
    for sl in blocks:
        lab_s = medium.tissue_labels_xyz(*_points(origins[sl], dirs[sl], gap[sl, None] + centres[None, :]))
        lab_s = _checked_labels(lab_s, medium.tissues, "medium.tissue_labels_xyz")
        bone = _is_bone(lab_s[:, :n_support], medium.tissues)
        support[sl] = np.where(bone.any(axis=1), np.argmax(bone, axis=1) * du, SUPPORT_DEPTH_M)
        undeformed.append(lab_s)
    support = np.maximum(support, du)

    tol = probe.coupling_gap_m + probe.coupling_gap_per_n_m * force_n
    # Only a face on (or bridged by gel to) the skin can carry the force: a lifted probe with a
    # force reading (sensor drift) stays lifted.
    push = extra_push_m(force_n, gap, support, probe, medium) if gap.min() <= tol else 0.0
    indent = np.minimum(np.maximum(push - gap, 0.0), probe.max_strain * support)
    gel = np.maximum(gap - push, 0.0)
    coupled = gel <= tol
    if not coupled.any():
        return _no_contact(probe, gap)

    # A push deeper than the grid allows for reads tissue below it: label that depth for all
    # lines in one call (the blocks would each make one; they still check, see _display_block).
    deepest = _compress(
        _sample_grid(probe)[0][-1:][None, :] - gel.astype(np.float32)[:, None],
        support.astype(np.float32)[:, None],
        indent.astype(np.float32)[:, None],
    )
    need = int(np.floor(deepest.max() * np.float32(1.0 / du))) + 2  # one to spare for rounding
    if need > centres.size:
        extra = (np.arange(centres.size, need) + 0.5) * du
        deeper = medium.tissue_labels_xyz(*_points(origins, dirs, gap[:, None] + extra[None, :]))
        deeper = _checked_labels(deeper, medium.tissues, "medium.tissue_labels_xyz")
        undeformed = [np.concatenate([lab_s, deeper[sl]], axis=1) for sl, lab_s in zip(blocks, undeformed, strict=True)]

    labels = np.empty((n_lines, n_samples), dtype=np.int8)
    speckle = np.empty((n_lines, n_samples), dtype=np.complex64)
    for sl, lab_s in zip(blocks, undeformed, strict=True):
        _display_block(
            medium,
            probe,
            origins[sl],
            dirs[sl],
            gap[sl],
            support[sl],
            indent[sl],
            gel[sl],
            lab_s,
            labels[sl],
            speckle[sl],
        )
    labels[~coupled] = TissueId.AIR
    speckle[~coupled] = 0.0
    first = first_bone_index(labels, medium.tissues)
    return ScanlineProperties(labels, speckle, coupled, gap, support, indent, gel, first, True)


@lru_cache(maxsize=16)
def _sample_grid(probe: ProbeGeometry) -> tuple[Float32Array, FloatArray]:
    """Physical path below the face per physical sample (float32), display sample numbers (float64)."""
    steps = (np.arange(_physical_samples(probe)) * probe.sample_spacing_m).astype(np.float32)
    return _read_only(steps), _read_only(np.arange(probe.n_samples, dtype=np.float64))


def _display_block(
    medium: Medium,
    probe: ProbeGeometry,
    origins: FloatArray,
    dirs: FloatArray,
    gap: FloatArray,
    support: FloatArray,
    indent: FloatArray,
    gel: FloatArray,
    lab_s: LabelArray,
    labels: LabelArray,
    speckle: ComplexArray,
) -> None:
    """Tissue (``labels``) and scatter (``speckle``) on the display grid for a block of lines,
    written into those rows of the frame (see :func:`scanline_properties`).

    Gathers go through flat indices into the block (one ``take`` each, no per-call offsets),
    and the time of flight is an integer prefix sum (see :class:`_Tables`).
    """
    du = probe.sample_spacing_m
    n_lines, n_samples = origins.shape[0], probe.n_samples
    tab = _tables(medium.tissues, probe)
    steps, display_index = _sample_grid(probe)
    n_phys = steps.size
    sup32 = support.astype(np.float32)[:, None]
    ind32 = indent.astype(np.float32)[:, None]
    gel32 = gel.astype(np.float32)[:, None]

    # Physical path below the face -> undeformed depth -> the undeformed sample holding it.
    s_phys = _compress(steps[None, :] - gel32, sup32, ind32)
    k_near = np.multiply(s_phys, np.float32(1.0 / du))
    np.floor(k_near, out=k_near)
    need = int(k_near.max()) + 1
    if need > lab_s.shape[1]:
        extra = (np.arange(lab_s.shape[1], need) + 0.5) * du
        deeper = medium.tissue_labels_xyz(*_points(origins, dirs, gap[:, None] + extra[None, :]))
        lab_s = np.concatenate([lab_s, _checked_labels(deeper, medium.tissues, "medium.tissue_labels_xyz")], axis=1)
    # Flat sample numbers stay below 2**24, so they are exact in float32.  Gel above the skin
    # (s < 0) reads some other sample (a wrapped lookup) and is relabelled right after.
    k_near += (np.arange(n_lines, dtype=np.float32) * np.float32(lab_s.shape[1]))[:, None]
    lab_r = _lookup(lab_s.reshape(-1), k_near.astype(np.int32))
    lab_r[s_phys < 0.0] = TissueId.GEL

    # Time of flight: display position (in samples) of each physical sample; display sample
    # i shows the last physical sample that arrives no later than i (arrival rounded up,
    # less 1e-9 samples).  ``flat`` counts, for each display sample, the physical samples of
    # the block that arrive by then (all of the earlier lines': they spill into one extra bin
    # per line), which is the flat index of the one it shows.
    one = 1 << tab.tof_bits
    slow = _lookup(tab.slowness_fixed, lab_r)
    arrival = np.cumsum(slow, axis=1)
    arrival -= slow
    bins = arrival + np.int64(one - 1 - round(1e-9 * one))
    bins >>= tab.tof_bits
    np.minimum(bins, n_samples, out=bins)
    bins += (np.arange(n_lines, dtype=np.int64) * (n_samples + 1))[:, None]
    counts = np.bincount(bins.reshape(-1), minlength=n_lines * (n_samples + 1))
    counts[0] -= 1  # so that the running count is the index (sample 0 always arrives in bin 0)
    flat = np.cumsum(counts).reshape(n_lines, n_samples + 1)[:, :n_samples]
    _lookup(lab_r.reshape(-1), flat, out=labels)

    # Exact physical depth of each display sample, back to undeformed tissue coordinates.
    labels_i = labels.astype(np.intp)
    frac = _lookup(arrival.reshape(-1), flat).astype(np.float64)
    frac *= 2.0**-tab.tof_bits
    np.subtract(display_index, frac, out=frac)
    frac *= _lookup(tab.speed_ratio, labels_i)
    flat -= (np.arange(n_lines, dtype=np.int64) * n_phys)[:, None]  # now the sample within its line
    frac += flat
    frac *= du
    t_phys = frac.astype(np.float32)
    t_phys -= gel32
    s = _compress(t_phys, sup32, ind32)
    x, y, z = _points(origins, dirs, gap[:, None] + s)
    # Nothing scatters in front of the skin (gel has no scatterers; this makes it exact).
    _speckle(x, y, z, labels_i, medium.tissues, probe, medium.speckle_seed, keep=t_phys >= 0.0, out=speckle)


# --------------------------------------------------------------------------- stage 2


def incidence_weights(first_bone: NDArray[np.intp], probe: ProbeGeometry) -> Float32Array:
    """Specular weight of each line's first bone surface from its slope across the lines.

    A surface square to the beam returns everything, a steep one mostly scatters away:
    ``d + (1 - d) cos(theta)^p``.  The slope is taken over +-3 lines (sub-sample steps of the
    surface would otherwise stripe it), falling back to +-1 and one-sided at the bone's ends.
    """
    du = probe.sample_spacing_m
    pitch = probe.line_pitch_m
    depth = np.where(first_bone >= 0, first_bone * du, np.nan)
    n = depth.size
    (lo3, hi3, span3), (lo1, hi1, span1), left, right = _neighbour_lines(n, pitch)
    slope = (depth[hi3] - depth[lo3]) / span3
    slope = np.where(np.isnan(slope), (depth[hi1] - depth[lo1]) / span1, slope)
    one_sided = np.where(np.isnan(depth[right]), (depth - depth[left]) / pitch, (depth[right] - depth) / pitch)
    slope = np.where(np.isnan(slope), one_sided, slope)
    cos = 1.0 / np.sqrt(1.0 + np.nan_to_num(slope, nan=1e6) ** 2)
    d = probe.bone_diffuse_fraction
    return np.asarray(d + (1.0 - d) * cos**probe.bone_specular_exponent, dtype=np.float32)


#: Lines ``k`` to either side (clipped to the array) and the distance between them, in metres.
_Span = tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]


@lru_cache(maxsize=16)
def _neighbour_lines(n: int, pitch_m: float) -> tuple[_Span, _Span, NDArray[np.intp], NDArray[np.intp]]:
    """Line indices for :func:`incidence_weights` (the same every frame): +-3 and +-1 lines,
    then the left and right neighbours."""
    line = np.arange(n)
    spans = []
    for k in (3, 1):
        lo, hi = np.clip(line - k, 0, n - 1), np.clip(line + k, 0, n - 1)
        spans.append((_read_only(lo), _read_only(hi), _read_only(np.asarray((hi - lo) * pitch_m, dtype=np.float64))))
    return spans[0], spans[1], _read_only(np.clip(line - 1, 0, n - 1)), _read_only(np.clip(line + 1, 0, n - 1))


def first_bone_index(labels: LabelArray, tissues: tuple[Tissue, ...]) -> NDArray[np.intp]:
    """Display sample where each line first enters bone, -1 where it never does."""
    bone = _is_bone(labels, tissues)
    return np.asarray(np.where(bone.any(axis=-1), np.argmax(bone, axis=-1), -1), dtype=np.intp)


def _is_bone(labels: LabelArray, tissues: tuple[Tissue, ...]) -> BoolArray:
    """Whether each label is a bone tissue: one comparison when a single tissue is bone."""
    bones = [k for k, t in enumerate(tissues) if t.is_bone]
    if len(bones) == 1:
        return np.equal(labels, bones[0])
    return np.take(np.array([t.is_bone for t in tissues]), labels)


def echo_amplitudes(props: ScanlineProperties, tissues: tuple[Tissue, ...], probe: ProbeGeometry) -> ComplexArray:
    """Stage 2: complex echo per display sample before the point-spread function."""
    _checked_labels(props.labels, tissues, "props.labels")
    weights = incidence_weights(props.first_bone, probe)
    echo = np.empty(props.labels.shape, dtype=np.complex64)
    spec = np.empty(props.labels.shape, dtype=np.float32)
    for sl in _line_blocks(props.labels.shape[0]):
        _echo_block(
            props.labels[sl], props.speckle[sl], props.first_bone[sl], weights[sl], tissues, probe, echo[sl], spec[sl]
        )
    _add_reverberation(echo, spec, probe)
    echo[~props.coupled] = 0.0
    return echo


def _echo_block(
    labels_i8: LabelArray,
    speckle: ComplexArray,
    first: NDArray[np.intp],
    weights: Float32Array,
    tissues: tuple[Tissue, ...],
    probe: ProbeGeometry,
    echo: ComplexArray,
    spec: Float32Array,
) -> None:
    """:func:`echo_amplitudes` for a block of lines, before reverberation: the echo and its
    specular part, written into ``echo`` and ``spec``."""
    tab = _tables(tissues, probe)
    labels = labels_i8.astype(np.intp)
    # Interfaces from (label above, label) pairs; the face is coupled through gel.
    pair = np.empty_like(labels)
    pair[:, 0] = TissueId.GEL
    pair[:, 1:] = labels[:, :-1]
    pair *= len(tissues)
    pair += labels
    # What a sample needs of its pair in one lookup: reflection and transmission.
    rho_t = _lookup(tab.pair_rho_t, pair)  # labels checked by the caller
    rho, transmission = rho_t.real, rho_t.imag
    # Loss to reach sample i: attenuation of the samples above, transmission of the
    # interfaces above (the interface at i itself only for what lies behind it).  Summed
    # exactly in fixed point: an integer prefix sum is several times faster than a float
    # one, and more accurate than float32 running sums.
    step_fixed = _lookup(tab.pair_step_fixed, pair)
    above = np.cumsum(step_fixed, axis=1)
    above -= step_fixed
    spec_loss = above.astype(np.float32)
    spec_loss *= np.float32(2.0**-_LOSS_BITS)
    np.exp(spec_loss, out=spec_loss)

    np.multiply(rho, spec_loss, out=spec)
    hit = np.flatnonzero(first >= 0)
    spec[hit, first[hit]] *= weights[hit]
    scale = np.multiply(transmission, spec_loss, out=spec_loss)
    scale *= _scatter_scale(probe)[None, :]
    # Real factors and terms act on the (re, im) parts directly: no complex temporaries.
    echo_parts, speckle_parts = echo.view(np.float32), speckle.view(np.float32)
    echo_real = echo_parts[:, 0::2]
    np.multiply(speckle_parts[:, 0::2], scale, out=echo_real)
    np.multiply(speckle_parts[:, 1::2], scale, out=echo_parts[:, 1::2])
    echo_real += spec


def _add_reverberation(echo: ComplexArray, spec: Float32Array, probe: ProbeGeometry) -> None:
    """Extra round trips between the face and the strongest reflector, added to ``echo``.

    What reverberates is the echo of the strong reflector itself (seed 7.2.2: the bone patch
    shows again at twice its depth), so only specular echoes within a window of it are
    replicated, at (order + 1) times its depth.  Everything goes through flat indices of the
    few samples involved (about 60 a line): the rest of the frame is not touched.
    """
    n_lines, n_samples = spec.shape
    k_min = math.ceil(_REVERB_MIN_DEPTH_M / probe.sample_spacing_m)
    strongest = np.argmax(np.abs(spec[:, k_min:]), axis=1) + k_min
    spec_flat = spec.reshape(-1)
    line_start = (np.arange(n_lines) * n_samples)[:, None]
    a_b = spec_flat[line_start[:, 0] + strongest]
    k_win = math.ceil(_REVERB_WINDOW_M / probe.sample_spacing_m)
    src = strongest[:, None] + np.arange(-k_win, k_win + 1)[None, :]
    inside = (src >= 0) & (src < n_samples)
    patch = np.take(spec_flat, line_start + np.clip(src, 0, n_samples - 1))
    patch[~inside] = 0.0
    # Orders can land on the same samples (shallow reflectors): sum them first, as one term.
    reverb = np.zeros((n_lines, n_samples + 1), dtype=np.float32)  # last column collects overflow
    reverb_flat = reverb.reshape(-1)
    rows = (np.arange(n_lines) * (n_samples + 1))[:, None]
    landed = []
    for order in range(1, probe.reverberation_orders + 1):
        gain = (np.float32(probe.transducer_reflection) * a_b) ** order
        dst = src + order * strongest[:, None]
        valid = inside & (dst < n_samples)
        dst = np.where(valid, dst, n_samples)
        # Distinct targets within a line (only the discarded overflow column repeats).
        target = rows + dst
        total = np.take(reverb_flat, target)
        total += patch * gain[:, None]
        np.put(reverb_flat, target, total)
        landed.append((line_start + dst)[valid])
    if not landed:
        return
    # echo += reverb on the samples it reaches (elsewhere it adds 0); repeats write the same sum.
    at = np.concatenate(landed)
    real = echo.reshape(-1).view(np.float32)
    summed = np.take(real, 2 * at)
    summed += np.take(reverb_flat, at + at // n_samples)  # the overflow column shifts each row by one
    np.put(real, 2 * at, summed)


@lru_cache(maxsize=16)
def _scatter_scale(probe: ProbeGeometry) -> Float32Array:
    """Diffuse-scatter amplitude per display sample: ``SCATTER_AMPLITUDE`` over the PSF's diffuse norm."""
    return _read_only(np.float32(SCATTER_AMPLITUDE) * _psf(probe)[3])


# --------------------------------------------------------------------------- stage 3


def lateral_beam_sigma_m(depth_m: FloatArray, probe: ProbeGeometry) -> FloatArray:
    """Two-way lateral beam width (Gaussian sigma) with depth.

    Transmit: a Gaussian beam focused at ``focal_depth_m`` by ``tx_aperture_m`` (waist
    ``lambda z_f / A``, widening past the Rayleigh range).  Receive: dynamic focusing at
    ``rx_f_number`` until the aperture reaches ``rx_aperture_max_m``.  Two-way is the product
    of the two profiles.
    """
    lam = probe.wavelength_m
    z = np.maximum(depth_m, 1e-4)
    fwhm_to_sigma = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    waist = lam * probe.focal_depth_m / probe.tx_aperture_m * fwhm_to_sigma
    rayleigh = 4.0 * math.pi * waist * waist / lam
    sigma_tx = waist * np.sqrt(1.0 + ((z - probe.focal_depth_m) / rayleigh) ** 2)
    f_number = np.maximum(probe.rx_f_number, z / probe.rx_aperture_max_m)
    sigma_rx = lam * f_number * fwhm_to_sigma
    return np.asarray(1.0 / np.sqrt(1.0 / sigma_tx**2 + 1.0 / sigma_rx**2), dtype=np.float64)


def axial_sigma_m(probe: ProbeGeometry) -> float:
    """Sigma of the pulse envelope in display depth, widened by the sample bin it lands in."""
    sigma_f = probe.fractional_bandwidth * probe.center_frequency_hz / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    sigma_t = 1.0 / (2.0 * math.pi * sigma_f)
    sigma_u = probe.assumed_sound_speed_m_s * sigma_t / 2.0
    return math.sqrt(sigma_u**2 + probe.sample_spacing_m**2 / 12.0)


@lru_cache(maxsize=16)
def _psf(probe: ProbeGeometry) -> tuple[Float32Array, Float32Array, ComplexArray, Float32Array]:
    """Axial kernel (peak 1), lateral weights per depth (sum 1), their FFT, diffuse scaling."""
    du = probe.sample_spacing_m
    sig_a = axial_sigma_m(probe) / du
    ka = max(1, math.ceil(3.0 * sig_a))
    m = np.arange(-ka, ka + 1)
    axial = np.exp(-0.5 * (m / sig_a) ** 2)
    depth = np.arange(probe.n_samples, dtype=np.float64) * du
    line_spacing = probe.line_pitch_m * math.cos(math.radians(probe.steer_deg)) * (1.0 + depth / probe.apex_distance_m)
    sig_l = lateral_beam_sigma_m(depth, probe) / line_spacing
    kl = max(1, math.ceil(3.5 * float(sig_l.max())))
    k = np.arange(-kl, kl + 1)
    lateral = np.exp(-0.5 * (k[None, :] / sig_l[:, None]) ** 2)
    lateral /= lateral.sum(axis=1, keepdims=True)
    # Zero padding by the kernel's half width keeps the circular convolution off the lines.
    n_fft = scipy.fft.next_fast_len(probe.n_lines + kl)
    circ = np.zeros((n_fft, probe.n_samples))
    circ[k % n_fft, :] = lateral.T
    transfer = scipy.fft.fft(circ, axis=0).astype(np.complex64)
    diffuse = 1.0 / np.sqrt(np.sum(axial**2) * np.sum(lateral**2, axis=1))
    return axial.astype(np.float32), lateral.astype(np.float32), transfer, diffuse.astype(np.float32)


def apply_psf(echo: ComplexArray, probe: ProbeGeometry) -> ComplexArray:
    """Stage 3: axial pulse along each line, depth-dependent lateral beam across lines.

    The axial kernel is real, so it runs on the interleaved (re, im) float32 view: one real
    multiply-add per tap and component (a complex product would first widen the weight to
    complex), with zeros beyond the ends of each line.
    """
    axial, _, transfer, _ = _psf(probe)
    ka = axial.size // 2
    n_lines, n_samples = echo.shape
    parts_all = np.ascontiguousarray(echo).view(np.float32)  # (n_lines, 2 n_samples)
    out_all = np.empty_like(parts_all)
    for sl in _line_blocks(n_lines):  # blocks of lines stay in cache across the taps
        parts, out = parts_all[sl], out_all[sl]
        np.multiply(parts, axial[ka], out=out)
        pair = np.empty_like(parts)
        for m in range(1, min(ka, n_samples // 2) + 1):
            w = 2 * m  # m samples in the float view
            np.add(parts[:, 2 * w :], parts[:, : -2 * w], out=pair[:, w:-w])  # x[i + m] + x[i - m]
            pair[:, :w] = parts[:, w : 2 * w]  # x[i + m] + 0 before the line's start ...
            pair[:, -w:] = parts[:, -2 * w : -w]  # ... x[i - m] + 0 past its end
            pair *= axial[ka + m]
            out += pair
        for m in range(n_samples // 2 + 1, ka + 1):  # kernel longer than half a line: rare, plain
            shifted = np.zeros_like(parts)
            shifted[:, : -2 * m] += parts[:, 2 * m :]
            shifted[:, 2 * m :] += parts[:, : -2 * m]
            shifted *= axial[ka + m]
            out += shifted
    spectrum = scipy.fft.fft(out_all.view(np.complex64), n=transfer.shape[0], axis=0)
    spectrum *= transfer
    return np.asarray(scipy.fft.ifft(spectrum, axis=0, overwrite_x=True)[:n_lines], dtype=np.complex64)


# --------------------------------------------------------------------------- stage 4


def envelope(iq: ComplexArray) -> Float32Array:
    """Magnitude of the analytic signal (the baseband signal is already analytic)."""
    return np.asarray(np.abs(iq), dtype=np.float32)


def envelope_from_rf(rf: FloatArray, axis: int = -1) -> FloatArray:
    """Envelope of real RF lines by the Hilbert transform, for RF sampled above Nyquist."""
    return np.asarray(np.abs(scipy.signal.hilbert(rf, axis=axis)), dtype=np.float64)


def time_gain(probe: ProbeGeometry) -> Float32Array:
    """Time-gain compensation per display sample: ``2 tgc f depth`` dB, capped."""
    depth_cm = np.arange(probe.n_samples) * probe.sample_spacing_m * 100.0
    db = np.minimum(2.0 * probe.tgc_db_cm_mhz * probe.center_frequency_hz / 1e6 * depth_cm, probe.tgc_max_db)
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


def _electronic_noise(rng: np.random.Generator | None, shape: tuple[int, int], level: float) -> ComplexArray | None:
    if rng is None or level <= 0.0:
        return None
    # Circular complex Gaussian by Box-Muller (exact, and about twice as fast as two ziggurat
    # draws here): radius sqrt(-2 ln u) at a uniform phase; per component variance level^2 / 2.
    u = rng.random((2, *shape), dtype=np.float32)
    radius = np.log1p(np.negative(u[0], out=u[0]), out=u[0])
    radius *= np.float32(-level * level)  # (level / sqrt 2)^2 * -2 ln(1 - u)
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


def _add_electronic_noise(iq: ComplexArray, rng: np.random.Generator | None, level: float, coupled: BoolArray) -> None:
    """``iq += _electronic_noise(rng, iq.shape, level)`` on the coupled lines, without the
    complex noise array: the same draws and arithmetic, added component by component."""
    if rng is None or level <= 0.0:
        return
    shape = iq.shape
    u = rng.random((2, *shape), dtype=np.float32)
    radius = np.log1p(np.negative(u[0], out=u[0]), out=u[0])
    radius *= np.float32(-level * level)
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


# --------------------------------------------------------------------------- frames


@dataclass(frozen=True, eq=False)
class Frame:
    """One B-mode frame before scan conversion: rows are samples (depth), columns scanlines.

    ``bone_mask`` marks the visible bone: the first ``bone_label_thickness_m`` of bone along
    each coupled line (what the seed's annotators outline).  ``labels`` is the tissue at every
    sample.  ``vertebra_present`` and ``level`` are the ground truth under the probe centre.
    """

    bmode: NDArray[np.uint8]
    pixel_spacing_m: tuple[float, float]
    bone_mask: BoolArray
    labels: LabelArray
    vertebra_present: bool
    level: str | None
    coupled: BoolArray
    indentation_m: FloatArray
    in_contact: bool


#: Receiver noise, relative to a perfect reflector at the face, added before envelope detection:
#: at full TGC it shows at the bottom of the display range, in shallow shadows it is black.
NOISE_LEVEL = 10.0 ** (-105.0 / 20.0)


def _assemble(
    medium: Medium,
    world_from_probe: object,
    probe: ProbeGeometry,
    props: ScanlineProperties,
    bmode_lines: NDArray[np.uint8],
) -> Frame:
    first = props.first_bone
    band = round(probe.bone_label_thickness_m / probe.sample_spacing_m)
    # The mask is at most ``band`` samples per line: set those, in display layout, directly.
    mask = np.zeros((probe.n_samples, probe.n_lines), dtype=bool)
    lines = np.flatnonzero((first >= 0) & props.coupled)
    if lines.size and band > 0:
        rows = first[lines, None] + np.arange(band)[None, :]
        cols = np.broadcast_to(lines[:, None], rows.shape)
        keep = rows < probe.n_samples
        rows, cols = rows[keep], cols[keep]
        is_bone = np.array([t.is_bone for t in medium.tissues])
        mask[rows, cols] = is_bone[props.labels[cols, rows]]
    centre = _as_matrix(world_from_probe)[:3, 3]
    present, level = medium.vertebra_at(float(centre[0]), float(centre[1]))
    return Frame(
        bmode=_transposed(bmode_lines),
        pixel_spacing_m=(probe.sample_spacing_m, probe.line_pitch_m),
        bone_mask=mask,
        labels=_transposed(props.labels),
        vertebra_present=present,
        level=level,
        coupled=props.coupled,
        indentation_m=props.indentation_m,
        in_contact=props.in_contact and bool(props.coupled.any()),
    )


def _transposed(lines: NDArray[_G]) -> NDArray[_G]:
    """``lines.T`` as a C-ordered array, copied a block of lines at a time: the block stays in
    cache, which makes byte-sized images about twice as fast to transpose."""
    out: NDArray[_G] = np.empty(lines.shape[::-1], dtype=lines.dtype)
    for sl in _line_blocks(lines.shape[0]):
        out[:, sl] = lines[sl].T
    return out


def render_frame(
    medium: Medium,
    world_from_probe: object,
    probe: ProbeGeometry,
    *,
    force_n: float,
    noise_rng: np.random.Generator | None = None,
) -> Frame:
    """A B-mode frame of ``medium`` seen from ``world_from_probe`` (4x4, patient frame).

    Deterministic: the speckle comes from the medium's seed, so the same pose and force give
    the same bytes.  ``noise_rng`` adds receiver noise (one draw per frame) when given.
    """
    props = scanline_properties(medium, world_from_probe, probe, force_n=force_n)
    iq = apply_psf(echo_amplitudes(props, medium.tissues, probe), probe)
    _add_electronic_noise(iq, noise_rng, NOISE_LEVEL, props.coupled)
    env = envelope(iq)
    env *= _time_gain_cached(probe)[None, :]
    return _assemble(medium, world_from_probe, probe, props, _log_compress_in_place(env, probe))


# --------------------------------------------------------------------------- reference


def render_frame_reference(
    medium: Medium,
    world_from_probe: object,
    probe: ProbeGeometry,
    *,
    force_n: float,
    noise_rng: np.random.Generator | None = None,
) -> Frame:
    """The same model as :func:`render_frame`, one scanline at a time in plain numpy.

    Written separately on purpose (products instead of log-sums, searchsorted instead of
    counting, direct convolution instead of FFT, loops for the neighbours) so that agreement
    checks both.  Shares only the geometry, the tissue lookup and the scatterer hash.
    """
    origins, dirs, cosz = _world_lines(world_from_probe, probe)
    n_lines, n_samples = probe.n_lines, probe.n_samples
    du = probe.sample_spacing_m
    c0 = probe.assumed_sound_speed_m_s
    f_mhz = probe.center_frequency_hz / 1e6
    tissues = medium.tissues
    z_tab = [t.impedance_mrayl for t in tissues]
    c_tab = [t.sound_speed_m_s for t in tissues]
    bone_tab = [t.is_bone for t in tissues]
    n_phys = _physical_samples(probe)
    n_support = round(SUPPORT_DEPTH_M / du)

    gaps = np.zeros(n_lines)
    for j in range(n_lines):
        gaps[j] = (origins[j, 2] - float(medium.skin_z_m(origins[j, 0], origins[j, 1]))) / cosz[j]
    if force_n < probe.contact_force_n:
        props = _no_contact(probe, gaps)
        return _assemble(medium, world_from_probe, probe, props, np.zeros((n_lines, n_samples), np.uint8))

    def labels_along(j: int, dist: FloatArray) -> LabelArray:
        return medium.tissue_labels_xyz(*_points(origins[j], dirs[j], dist))

    # Pass 1: undeformed tissue and the support under each line.
    undeformed, support = [], np.zeros(n_lines)
    for j in range(n_lines):
        lab = labels_along(j, gaps[j] + (np.arange(_undeformed_samples(probe)) + 0.5) * du)
        undeformed.append(lab)
        support[j] = SUPPORT_DEPTH_M
        for k in range(n_support):
            if bone_tab[lab[k]]:
                support[j] = k * du
                break
        support[j] = max(support[j], du)
    tol = probe.coupling_gap_m + probe.coupling_gap_per_n_m * force_n
    push = extra_push_m(force_n, gaps, support, probe, medium) if gaps.min() <= tol else 0.0

    # Pass 2: per line, compression, time of flight, scatter and echoes.
    labels = np.zeros((n_lines, n_samples), dtype=np.int8)
    echoes = np.zeros((n_lines, n_samples), dtype=np.complex64)
    specular = np.zeros((n_lines, n_samples), dtype=np.float32)
    coupled = np.zeros(n_lines, dtype=bool)
    indent = np.zeros(n_lines)
    gel = np.zeros(n_lines)
    _, _, _, diffuse_norm = _psf(probe)
    for j in range(n_lines):
        indent[j] = min(max(push - gaps[j], 0.0), probe.max_strain * support[j])
        gel[j] = max(gaps[j] - push, 0.0)
        coupled[j] = gel[j] <= tol
        if not coupled[j]:
            labels[j] = TissueId.AIR
            continue
        sup, ind, gel_j = np.float32(support[j]), np.float32(indent[j]), np.float32(gel[j])

        def undeformed_depth(t: Float32Array, sup: np.float32 = sup, ind: np.float32 = ind) -> Float32Array:
            return np.where(t < sup - ind, t * (sup / (sup - ind)), t + ind)

        s = undeformed_depth((np.arange(n_phys) * du).astype(np.float32) - gel_j)
        k_near = np.floor(s * np.float32(1.0 / du)).astype(np.intp)
        lab_s = undeformed[j]
        if k_near.max() >= lab_s.size:
            extra = labels_along(j, gaps[j] + (np.arange(lab_s.size, k_near.max() + 1) + 0.5) * du)
            lab_s = np.concatenate([lab_s, extra])
        lab_r = lab_s[np.maximum(k_near, 0)]
        lab_r[s < 0.0] = TissueId.GEL

        slowness = np.array([c0 / c_tab[q] for q in lab_r])
        v = np.concatenate([[0.0], np.cumsum(slowness)[:-1]])
        b = np.ceil(v - 1e-9).astype(np.int64)
        idx = np.searchsorted(b, np.arange(n_samples), side="right") - 1
        lab = lab_r[idx]
        labels[j] = lab
        ratio = np.array([c_tab[q] / c0 for q in lab])
        t_phys = ((idx + (np.arange(n_samples) - v[idx]) * ratio) * du).astype(np.float32) - gel_j
        scat = speckle_field(
            *_points(origins[j], dirs[j], gaps[j] + undeformed_depth(t_phys)),
            lab,
            tissues,
            medium.speckle_seed,
            probe,
        )
        scat[t_phys < 0.0] = 0.0

        z = np.array([z_tab[q] for q in lab])
        z_prev = np.concatenate([[z_tab[TissueId.GEL]], z[:-1]])
        rho = (z - z_prev) / (z + z_prev)
        refl = np.minimum(rho * rho, 0.999999)
        path_cm = np.array([du * c_tab[q] / c0 * 100.0 for q in lab])
        atten_db = 2.0 * np.array([tissues[q].attenuation_db_cm_mhz for q in lab]) * f_mhz * path_cm
        above_db = np.concatenate([[0.0], np.cumsum(atten_db)[:-1]])
        above_t = np.concatenate([[1.0], np.cumprod(1.0 - refl)[:-1]])
        loss = above_t * 10.0 ** (-above_db / 20.0)
        specular[j] = rho * loss
        echoes[j] = scat * (loss * (1.0 - refl) * SCATTER_AMPLITUDE * diffuse_norm)

    # Incidence weighting of each line's first bone surface, then reverberation.
    first = np.full(n_lines, -1, dtype=np.intp)
    for j in range(n_lines):
        for i in range(n_samples):
            if bone_tab[labels[j, i]]:
                first[j] = i
                break
    weights = _incidence_weights_reference(first, probe)
    k_min = math.ceil(_REVERB_MIN_DEPTH_M / du)
    for j in range(n_lines):
        if first[j] >= 0:
            specular[j, first[j]] *= weights[j]
        echoes[j] += specular[j]
        strongest = k_min + int(np.argmax(np.abs(specular[j, k_min:])))
        a_b = specular[j, strongest]
        k_win = math.ceil(_REVERB_WINDOW_M / du)
        patch = np.zeros(n_samples, dtype=np.float32)
        lo, hi = max(strongest - k_win, 0), min(strongest + k_win + 1, n_samples)
        patch[lo:hi] = specular[j, lo:hi]
        for order in range(1, probe.reverberation_orders + 1):
            shift = order * strongest
            if shift < n_samples:
                echoes[j, shift:] += (probe.transducer_reflection * a_b) ** order * patch[: n_samples - shift]
        if not coupled[j]:
            echoes[j] = 0.0

    # Point-spread function: axial per line, lateral as a direct sum over neighbours.
    axial, lateral, _, _ = _psf(probe)
    kl = lateral.shape[1] // 2
    axial_out = np.array([np.convolve(echoes[j], axial, mode="same") for j in range(n_lines)])
    iq = np.zeros_like(axial_out)
    for j in range(n_lines):
        for k in range(-kl, kl + 1):
            if 0 <= j + k < n_lines:
                iq[j] += lateral[:, k + kl] * axial_out[j + k]
    noise = _electronic_noise(noise_rng, (n_lines, n_samples), NOISE_LEVEL)
    gain = time_gain(probe)
    bmode = np.zeros((n_lines, n_samples), dtype=np.uint8)
    for j in range(n_lines):
        line = iq[j] if noise is None or not coupled[j] else iq[j] + noise[j]
        bmode[j] = log_compress(np.abs(line).astype(np.float32) * gain, probe)
    props = ScanlineProperties(
        labels, np.zeros((n_lines, n_samples), np.complex64), coupled, gaps, support, indent, gel, first, True
    )
    return _assemble(medium, world_from_probe, probe, props, bmode)


def _incidence_weights_reference(first: NDArray[np.intp], probe: ProbeGeometry) -> FloatArray:
    """:func:`incidence_weights`, line by line."""
    n = first.size
    du, pitch = probe.sample_spacing_m, probe.line_pitch_m
    d = probe.bone_diffuse_fraction
    out = np.zeros(n)

    def depth(j: int) -> float | None:
        j = min(max(j, 0), n - 1)
        return None if first[j] < 0 else float(first[j]) * du

    for j in range(n):
        if first[j] < 0:
            out[j] = d
            continue
        slope: float | None = None
        for k in (3, 1):
            lo, hi = max(j - k, 0), min(j + k, n - 1)
            a, b = depth(lo), depth(hi)
            if a is not None and b is not None and hi > lo:
                slope = (b - a) / ((hi - lo) * pitch)
                break
        if slope is None:
            here = float(first[j]) * du
            right, left = depth(j + 1), depth(j - 1)
            if right is not None and j + 1 < n:
                slope = (right - here) / pitch
            elif left is not None and j - 1 >= 0:
                slope = (here - left) / pitch
            else:
                slope = 1e6
        cos = 1.0 / math.sqrt(1.0 + slope * slope)
        out[j] = d + (1.0 - d) * cos**probe.bone_specular_exponent
    return out


# --------------------------------------------------------------------------- poses and display


def probe_pose(
    medium: Medium,
    position_m: float,
    orientation: str = "transverse",
    *,
    lateral_offset_m: float | None = None,
    tilt_deg: float = 0.0,
    follow_skin: bool = True,
) -> FloatArray:
    """``world_from_probe`` with the face centre on the skin at ``position_m`` along the spine.

    ``transverse``: array across the spine (probe x = -patient x, probe y cranial, as the rig's
    transverse quaternion).  ``paramedian_sagittal``: array along the spine (probe x cranial),
    ``lateral_offset_m`` (default 15 mm) off the midline over the facets, tilted
    ``tilt_deg`` towards the midline.  The beam follows the skin normal when ``follow_skin``.
    """
    key = orientation.replace("-", "_").lower()
    if key not in ("transverse", "paramedian_sagittal", "sagittal"):
        raise ValueError(f"orientation {orientation!r}: use 'transverse' or 'paramedian_sagittal'")
    sagittal = key != "transverse"
    x0 = (0.015 if sagittal else 0.0) if lateral_offset_m is None else float(lateral_offset_m)
    y0 = float(position_m)
    z0 = float(medium.skin_z_m(x0, y0))
    if follow_skin:
        h = 1e-3
        dzdx = (float(medium.skin_z_m(x0 + h, y0)) - float(medium.skin_z_m(x0 - h, y0))) / (2 * h)
        dzdy = (float(medium.skin_z_m(x0, y0 + h)) - float(medium.skin_z_m(x0, y0 - h))) / (2 * h)
        normal = np.array([-dzdx, -dzdy, 1.0])
        normal /= np.linalg.norm(normal)
    else:
        normal = np.array([0.0, 0.0, 1.0])
    beam = -normal
    if tilt_deg:
        medial = np.array([-1.0 if x0 > 0 else 1.0, 0.0, 0.0])
        medial -= medial.dot(beam) * beam
        medial /= np.linalg.norm(medial)
        a = math.radians(tilt_deg)
        beam = math.cos(a) * beam + math.sin(a) * medial
    along = np.array([0.0, 1.0, 0.0]) if sagittal else np.array([-1.0, 0.0, 0.0])
    x_axis = along - along.dot(beam) * beam
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(beam, x_axis)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2] = x_axis, y_axis, beam
    out[:3, 3] = (x0, y0, z0)
    return out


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
