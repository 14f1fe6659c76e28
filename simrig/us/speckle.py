"""Tissue-fixed scatterers: a hash of the undeformed tissue coordinate and the subject's seed, so speckle
moves with the tissue and decorrelates out of plane."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from simrig.patient import Tissue
from simrig.us._util import BoolArray, ComplexArray, Float32Array, LabelArray, _checked_labels, _lookup, _read_only
from simrig.us.geometry import ProbeGeometry
from simrig.us.tables import _Tables, _tables

_TABLE_BITS = 16



_HASH_PRIMES = (np.uint32(0x9E3779B1), np.uint32(0x85EBCA77), np.uint32(0xC2B2AE3D))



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
    stagger = golden - np.floor(golden)  # the fractional part, in [0, 1): a golden-ratio brick offset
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
