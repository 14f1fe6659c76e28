"""Compiled (numba) kernels for the emulator's per-sample stages: one pass per line instead of
dozens of numpy passes over the frame.

Why: a frame is 131k samples, and the numpy path of :func:`simrig.us.properties._display_block`
and :func:`simrig.us.echo._echo_block` makes 60-80 passes over them (each a temporary the size
of the frame); fused into one loop per line they cost a few milliseconds.  The kernels repeat
the numpy path's arithmetic operation for operation in the same types (float32 products and
sums, float64 time of flight, exact integer prefix sums, the same hash), compiled without
fastmath (no reassociation, no fused multiply-add), so they give the same bytes in every
process; ``exp`` and ``sin`` are left to numpy (its float32 SIMD routines and the C library's differ in
the last bit now and then), so the bytes are the numpy path's.

The numpy path stays: it runs where numba is not installed, and with ``SIMRIG_US_KERNELS=numpy``
in the environment (for benchmarks and for checking one against the other).  The same switch
governs the anatomy's lookups that every frame makes (:mod:`simrig.anatomy._lookup_numba`).  Compiled code is
cached on disk next to this file (``__pycache__``), so only the first process after an install
or an edit pays the compile.
"""

from __future__ import annotations

from functools import cache
from types import ModuleType

from simrig.kernels import switched_on


def enabled() -> bool:
    """Whether the compiled kernels run (numba installed and not switched off by the environment)."""
    return switched_on("SIMRIG_US_KERNELS")


@cache
def impl() -> ModuleType:
    """The kernels (:mod:`simrig.us._kernels_numba`), imported on first use so that importing the
    emulator does not load numba (about a second) in processes that never render."""
    from simrig.us import _kernels_numba

    return _kernels_numba
