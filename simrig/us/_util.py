"""Array aliases and small helpers shared by the emulator's stages (lookups, line blocks, checks)."""

from __future__ import annotations

from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from simrig.patient import Tissue

FloatArray = NDArray[np.float64]



Float32Array = NDArray[np.float32]



ComplexArray = NDArray[np.complex64]



LabelArray = NDArray[np.int8]



BoolArray = NDArray[np.bool_]



_G = TypeVar("_G", bound=np.generic)



_L = TypeVar("_L", bound=NDArray[np.integer])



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



def _as_matrix(world_from_probe: object) -> FloatArray:
    matrix = getattr(world_from_probe, "matrix", world_from_probe)
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"world_from_probe must be a 4x4 transform, got shape {m.shape}")
    return m
