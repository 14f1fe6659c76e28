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

#: Echo amplitude of a unit-strength tissue voxel field relative to a perfect reflector.
SCATTER_AMPLITUDE = 0.02
#: Elevation thickness of the imaged slice, for the number of scatterers in a voxel.
SLICE_THICKNESS_M = 1e-3
#: Reflectors shallower than this do not reverberate (the face itself rings down instead).
_REVERB_MIN_DEPTH_M = 1e-3
#: Half width of the reflector patch that reverberates.
_REVERB_WINDOW_M = 2e-3
_TABLE_BITS = 16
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
    impedance: Float32Array
    slowness: FloatArray  # c0 / c per label
    speed_ratio: FloatArray  # c / c0 per label
    atten_np: Float32Array  # two-way amplitude loss per display sample, nepers
    strength: Float32Array
    occupancy: Float32Array
    occupancy_u16: NDArray[np.uint32]  # occupancy * 2**16, compared with 16 hash bits
    inv_cell: Float32Array  # (3, labels)
    inv_fascicle: Float32Array
    fascicle_sigma: Float32Array
    pair_rho: Float32Array  # amplitude reflection (Z2 - Z1) / (Z2 + Z1) per (above, below) pair
    pair_t: Float32Array  # transmission 1 - R of the pair, once down and once back
    pair_log_t: Float32Array
    is_bone: BoolArray
    uniform_cell: tuple[bool, bool, bool]  # every tissue has the same lattice along x, y, z
    uniform_fascicle: bool


@lru_cache(maxsize=32)
def _tables(tissues: tuple[Tissue, ...], probe: ProbeGeometry) -> _Tables:
    c0 = probe.assumed_sound_speed_m_s
    du = probe.sample_spacing_m
    f_mhz = probe.center_frequency_hz / 1e6
    voxel_mm3 = du * 1e3 * probe.line_pitch_m * 1e3 * SLICE_THICKNESS_M * 1e3
    speed = np.array([t.sound_speed_m_s for t in tissues])
    path_cm = du * speed / c0 * 100.0
    atten_db = 2.0 * np.array([t.attenuation_db_cm_mhz for t in tissues]) * f_mhz * path_cm
    density = np.array([t.scatterer_density_mm3 for t in tissues])
    z = np.array([t.impedance_mrayl for t in tissues], dtype=np.float32)
    rho = (z[None, :] - z[:, None]) / (z[None, :] + z[:, None])  # [above, below]
    cells = np.array([t.scatter_cell_m for t in tissues])
    refl = np.minimum(rho * rho, np.float32(0.999999))
    return _Tables(
        impedance=np.array([t.impedance_mrayl for t in tissues], dtype=np.float32),
        slowness=c0 / speed,
        speed_ratio=speed / c0,
        atten_np=(atten_db * math.log(10.0) / 20.0).astype(np.float32),
        strength=np.array([t.scatterer_strength for t in tissues], dtype=np.float32),
        occupancy=(1.0 - np.exp(-density * voxel_mm3)).astype(np.float32),
        occupancy_u16=np.rint((1.0 - np.exp(-density * voxel_mm3)) * 65536.0).astype(np.uint32),
        inv_cell=np.ascontiguousarray(1.0 / cells.T).astype(np.float32),
        is_bone=np.array([t.is_bone for t in tissues]),
        inv_fascicle=np.array([1.0 / t.fascicle_cell_m for t in tissues], dtype=np.float32),
        fascicle_sigma=np.array([t.fascicle_contrast for t in tissues], dtype=np.float32),
        pair_rho=rho.ravel().astype(np.float32),
        pair_t=(1.0 - refl).ravel().astype(np.float32),
        pair_log_t=np.log1p(-refl).ravel().astype(np.float32),
        uniform_cell=(len(set(cells[:, 0])) == 1, len(set(cells[:, 1])) == 1, len(set(cells[:, 2])) == 1),
        uniform_fascicle=len({t.fascicle_cell_m for t in tissues}) == 1,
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
    ix: NDArray[np.uint32], iy: NDArray[np.uint32] | np.uint32, iz: NDArray[np.uint32], seed: int
) -> NDArray[np.uint32]:
    """A murmur-style mix of three lattice indices and the seed (no structure, no collisions)."""
    h = ix * _HASH_PRIMES[0]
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
    tab = _tables(tissues, probe)
    # Truncation of a positive number is floor: shift by 2**16 cells (6.5 m) first.
    offset = np.float32(65536.0)
    # Small-table lookups are several times faster with intp (np.take faster than indexing).
    li = labels if labels.dtype == np.intp else labels.astype(np.intp)

    def per_label(values: Float32Array, uniform: bool) -> Float32Array | np.float32:
        # A constant when every tissue shares the value (the common case): no lookup.
        return values[0] if uniform else np.take(values, li)

    ix = (x_m * per_label(tab.inv_cell[0], tab.uniform_cell[0]) + offset).astype(np.int32).view(np.uint32)
    iy = (y_m * per_label(tab.inv_cell[1], tab.uniform_cell[1]) + offset).astype(np.int32).view(np.uint32)
    iz = (z_m * per_label(tab.inv_cell[2], tab.uniform_cell[2]) + offset).astype(np.int32).view(np.uint32)
    h = _hash32(ix, iy, iz, seed)
    values = np.take(_speckle_table(seed), h >> np.uint32(32 - _TABLE_BITS))
    occupied = (h & np.uint32(0xFFFF)) < np.take(tab.occupancy_u16, li)
    amp = np.take(tab.strength, li)
    amp *= occupied
    if tab.fascicle_sigma.any():
        # Fibre bundles: a brightness per cell across the fibres, the same along them.  The
        # fibres run cranio-caudally with a slight slope and waviness; the cells are laid like
        # bricks (staggered in depth from column to column) so no lattice shows.
        inv_f = per_label(tab.inv_fascicle, tab.uniform_fascicle)
        wave = np.sin(y_m * np.float32(2.0 * math.pi / 0.023) + x_m * np.float32(140.0))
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
        hf = _hash32(fx, np.uint32(0), fz, seed ^ 0x5A5A5A5A)
        brightness = np.take(_fascicle_table(seed), hf >> np.uint32(24))
        brightness *= np.take(tab.fascicle_sigma, li)
        brightness += np.float32(1.0)
        amp *= brightness
    values *= amp
    return values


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
    strain = np.maximum(push_m[:, None] - gap_m[None, :], 0.0) / support_m[None, :]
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
    the full indentation at the skin); the bone and what lies below move rigidly.
    """
    knee = support_m - indent_m
    return np.where(t_m < knee, t_m * (support_m / knee), t_m + indent_m)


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


def _take(arr: NDArray[_G], idx: NDArray[np.intp]) -> NDArray[_G]:
    """``take_along_axis(arr, idx, axis=1)`` for 2-D arrays, by flat indexing."""
    offsets = (np.arange(arr.shape[0], dtype=np.intp) * arr.shape[1])[:, None]
    out: NDArray[_G] = arr.reshape(-1)[idx + offsets]
    return out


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
    tab = _tables(medium.tissues, probe)

    # Undeformed tissue along each line from the skin down (sample k covers [k, k+1) du):
    # gives the support, the first bone within SUPPORT_DEPTH_M.
    centres = (np.arange(_undeformed_samples(probe)) + 0.5) * du
    n_support = round(SUPPORT_DEPTH_M / du)
    blocks = _line_blocks(n_lines)
    undeformed = []
    support = np.empty(n_lines)
    for sl in blocks:
        lab_s = medium.tissue_labels_xyz(*_points(origins[sl], dirs[sl], gap[sl, None] + centres[None, :]))
        bone = tab.is_bone[lab_s[:, :n_support].astype(np.intp)]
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

    labels = np.empty((n_lines, n_samples), dtype=np.int8)
    speckle = np.empty((n_lines, n_samples), dtype=np.complex64)
    for sl, lab_s in zip(blocks, undeformed, strict=True):
        labels[sl], speckle[sl] = _display_block(
            medium, probe, origins[sl], dirs[sl], gap[sl], support[sl], indent[sl], gel[sl], lab_s
        )
    labels[~coupled] = TissueId.AIR
    speckle[~coupled] = 0.0
    first = first_bone_index(labels, medium.tissues)
    return ScanlineProperties(labels, speckle, coupled, gap, support, indent, gel, first, True)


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
) -> tuple[LabelArray, ComplexArray]:
    """Tissue and scatter on the display grid for a block of lines (see :func:`scanline_properties`)."""
    du = probe.sample_spacing_m
    n_lines, n_samples = origins.shape[0], probe.n_samples
    n_phys = _physical_samples(probe)
    tab = _tables(medium.tissues, probe)
    sup32 = support.astype(np.float32)[:, None]
    ind32 = indent.astype(np.float32)[:, None]
    gel32 = gel.astype(np.float32)[:, None]

    # Physical path below the face -> undeformed depth -> the undeformed sample holding it.
    steps = (np.arange(n_phys) * du).astype(np.float32)
    s_phys = _compress(steps[None, :] - gel32, sup32, ind32)
    k_near = np.floor(s_phys * np.float32(1.0 / du)).astype(np.intp)
    need = int(k_near.max()) + 1
    if need > lab_s.shape[1]:
        extra = (np.arange(lab_s.shape[1], need) + 0.5) * du
        lab_s = np.concatenate(
            [lab_s, medium.tissue_labels_xyz(*_points(origins, dirs, gap[:, None] + extra[None, :]))], axis=1
        )
    lab_r = _take(lab_s, np.maximum(k_near, 0))
    lab_r[s_phys < 0.0] = TissueId.GEL

    # Time of flight: display position (in samples) of each physical sample; display sample
    # i shows the last physical sample that arrives no later than i.
    lab_ri = lab_r.astype(np.intp)
    slow = np.take(tab.slowness, lab_ri)
    v = np.cumsum(slow, axis=1) - slow
    b = np.ceil(v - 1e-9).astype(np.int64)
    bins = np.minimum(b, n_samples) + (np.arange(n_lines, dtype=np.int64) * (n_samples + 1))[:, None]
    counts = np.bincount(bins.ravel(), minlength=n_lines * (n_samples + 1)).reshape(n_lines, n_samples + 1)
    idx = np.cumsum(counts[:, :n_samples], axis=1) - 1
    labels_i = _take(lab_ri, idx)
    labels = labels_i.astype(np.int8)

    # Exact physical depth of each display sample, back to undeformed tissue coordinates.
    frac = np.subtract(np.arange(n_samples)[None, :], _take(v, idx))
    frac *= np.take(tab.speed_ratio, labels_i)
    t_phys = ((idx + frac) * du).astype(np.float32) - gel32
    s = _compress(t_phys, sup32, ind32)
    x, y, z = _points(origins, dirs, gap[:, None] + s)
    speckle = speckle_field(x, y, z, labels_i, medium.tissues, medium.speckle_seed, probe)
    speckle[t_phys < 0.0] = 0.0
    return labels, speckle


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
    slope = np.full(n, np.nan)
    for k in (3, 1):
        lo = np.clip(np.arange(n) - k, 0, n - 1)
        hi = np.clip(np.arange(n) + k, 0, n - 1)
        central = (depth[hi] - depth[lo]) / ((hi - lo) * pitch)
        slope = np.where(np.isnan(slope), central, slope)
    right = np.clip(np.arange(n) + 1, 0, n - 1)
    left = np.clip(np.arange(n) - 1, 0, n - 1)
    one_sided = np.where(np.isnan(depth[right]), (depth - depth[left]) / pitch, (depth[right] - depth) / pitch)
    slope = np.where(np.isnan(slope), one_sided, slope)
    cos = 1.0 / np.sqrt(1.0 + np.nan_to_num(slope, nan=1e6) ** 2)
    d = probe.bone_diffuse_fraction
    return np.asarray(d + (1.0 - d) * cos**probe.bone_specular_exponent, dtype=np.float32)


def first_bone_index(labels: LabelArray, tissues: tuple[Tissue, ...]) -> NDArray[np.intp]:
    """Display sample where each line first enters bone, -1 where it never does."""
    bone = np.array([t.is_bone for t in tissues])[labels.astype(np.intp)]
    return np.asarray(np.where(bone.any(axis=-1), np.argmax(bone, axis=-1), -1), dtype=np.intp)


def echo_amplitudes(props: ScanlineProperties, tissues: tuple[Tissue, ...], probe: ProbeGeometry) -> ComplexArray:
    """Stage 2: complex echo per display sample before the point-spread function."""
    weights = incidence_weights(props.first_bone, probe)
    echo = np.empty(props.labels.shape, dtype=np.complex64)
    for sl in _line_blocks(props.labels.shape[0]):
        echo[sl] = _echo_block(props.labels[sl], props.speckle[sl], props.first_bone[sl], weights[sl], tissues, probe)
    echo[~props.coupled] = 0.0
    return echo


def _echo_block(
    labels_i8: LabelArray,
    speckle: ComplexArray,
    first: NDArray[np.intp],
    weights: Float32Array,
    tissues: tuple[Tissue, ...],
    probe: ProbeGeometry,
) -> ComplexArray:
    """:func:`echo_amplitudes` for a block of lines."""
    tab = _tables(tissues, probe)
    labels = labels_i8.astype(np.intp)
    # Interfaces from (label above, label) pairs; the face is coupled through gel.
    pair = np.empty_like(labels)
    pair[:, 0] = TissueId.GEL
    pair[:, 1:] = labels[:, :-1]
    pair *= len(tissues)
    pair += labels
    rho = np.take(tab.pair_rho, pair)
    tau = np.take(tab.pair_log_t, pair)
    att = np.take(tab.atten_np, labels)
    # Loss to reach sample i: attenuation of the samples above, transmission of the
    # interfaces above (the interface at i itself only for what lies behind it).
    step = tau - att
    spec_loss = np.cumsum(step, axis=1)
    spec_loss -= step
    np.exp(spec_loss, out=spec_loss)

    spec = rho
    spec *= spec_loss
    hit = np.flatnonzero(first >= 0)
    spec[hit, first[hit]] *= weights[hit]
    _, _, _, diffuse_norm = _psf(probe)
    scale = np.take(tab.pair_t, pair)
    scale *= spec_loss
    scale *= np.float32(SCATTER_AMPLITUDE) * diffuse_norm[None, :]
    echo = np.multiply(speckle, scale, out=np.empty_like(speckle))
    np.add(echo, spec, out=echo)

    # Reverberation: extra round trips between the face and the strongest reflector.
    # What reverberates is the echo of the strong reflector itself (seed 7.2.2: the bone patch
    # shows again at twice its depth), so only specular echoes within a window of it are
    # replicated, at (order + 1) times its depth.
    n_lines, n_samples = spec.shape
    k_min = math.ceil(_REVERB_MIN_DEPTH_M / probe.sample_spacing_m)
    strongest = np.argmax(np.abs(spec[:, k_min:]), axis=1) + k_min
    rows = np.arange(n_lines)
    a_b = spec[rows, strongest]
    k_win = math.ceil(_REVERB_WINDOW_M / probe.sample_spacing_m)
    offsets = np.arange(-k_win, k_win + 1)[None, :]
    src = strongest[:, None] + offsets
    inside = (src >= 0) & (src < n_samples)
    patch = np.where(inside, spec[rows[:, None], np.clip(src, 0, n_samples - 1)], np.float32(0.0))
    reverb = np.zeros((n_lines, n_samples + 1), dtype=np.float32)  # last column collects overflow
    for order in range(1, probe.reverberation_orders + 1):
        gain = (np.float32(probe.transducer_reflection) * a_b) ** order
        dst = src + order * strongest[:, None]
        dst = np.where(inside & (dst < n_samples), dst, n_samples)
        # Distinct targets within a line (only the discarded overflow column repeats).
        reverb[rows[:, None], dst] += patch * gain[:, None]
    np.add(echo, reverb[:, :n_samples], out=echo)
    return echo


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
    n_fft = scipy.fft.next_fast_len(probe.n_lines + 2 * kl)
    circ = np.zeros((n_fft, probe.n_samples))
    circ[k % n_fft, :] = lateral.T
    transfer = scipy.fft.fft(circ, axis=0).astype(np.complex64)
    diffuse = 1.0 / np.sqrt(np.sum(axial**2) * np.sum(lateral**2, axis=1))
    return axial.astype(np.float32), lateral.astype(np.float32), transfer, diffuse.astype(np.float32)


def apply_psf(echo: ComplexArray, probe: ProbeGeometry) -> ComplexArray:
    """Stage 3: axial pulse along each line, depth-dependent lateral beam across lines."""
    axial, _, transfer, _ = _psf(probe)
    ka = axial.size // 2
    n_lines, n_samples = echo.shape
    padded = np.zeros((n_lines, n_samples + 2 * ka), dtype=np.complex64)
    padded[:, ka : ka + n_samples] = echo
    out = echo * axial[ka]
    for m in range(1, ka + 1):
        out += axial[ka + m] * (padded[:, ka + m : ka + m + n_samples] + padded[:, ka - m : ka - m + n_samples])
    spectrum = scipy.fft.fft(out, n=transfer.shape[0], axis=0)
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


def log_compress(env: Float32Array, probe: ProbeGeometry) -> NDArray[np.uint8]:
    """Grey level of ``20 log10(env)`` over ``dynamic_range_db`` below full scale (1.0)."""
    db = 20.0 * np.log10(np.maximum(env, np.float32(1e-12)))
    grey = (db + np.float32(probe.dynamic_range_db)) * np.float32(255.0 / probe.dynamic_range_db)
    return np.asarray(np.rint(np.clip(grey, 0.0, 255.0)), dtype=np.uint8)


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
    rows = np.arange(probe.n_samples)[None, :]
    is_bone = np.array([t.is_bone for t in medium.tissues])[props.labels]
    mask = is_bone & (rows >= first[:, None]) & (rows < first[:, None] + band) & (first[:, None] >= 0)
    mask &= props.coupled[:, None]
    centre = _as_matrix(world_from_probe)[:3, 3]
    present, level = medium.vertebra_at(float(centre[0]), float(centre[1]))
    return Frame(
        bmode=np.ascontiguousarray(bmode_lines.T),
        pixel_spacing_m=(probe.sample_spacing_m, probe.line_pitch_m),
        bone_mask=np.ascontiguousarray(mask.T),
        labels=np.ascontiguousarray(props.labels.T),
        vertebra_present=present,
        level=level,
        coupled=props.coupled,
        indentation_m=props.indentation_m,
        in_contact=props.in_contact and bool(props.coupled.any()),
    )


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
    noise = _electronic_noise(noise_rng, iq.shape, NOISE_LEVEL)
    if noise is not None:
        if props.coupled.all():
            iq += noise
        else:
            iq[props.coupled] += noise[props.coupled]
    env = envelope(iq) * time_gain(probe)[None, :]
    return _assemble(medium, world_from_probe, probe, props, log_compress(env, probe))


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
