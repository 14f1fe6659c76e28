"""MKL PARDISO (the ``mkl_rt`` that pypardiso's mkl dependency installs) as the confidence map's optional
Cholesky: the same reduced Laplacian as the CHOLMOD path, analysed once per shape (phase 11, with
the grid nested-dissection ordering given as PARDISO's user permutation), then per frame one
numeric factorisation (phase 22) and one solve (phase 33). pypardiso's own ``PyPardisoSolver`` is
used at most to find ``mkl_rt``: its ``solve`` treats the matrix as unsymmetric (mtype 11)
and re-analyses whenever the values change, which would throw away the per-shape analysis.

Determinism: MKL threads are set for each call from the config (``MKL_Set_Num_Threads_Local``, so
``MKL_NUM_THREADS`` and other MKL users in the process do not change the result), and PARDISO runs
in its conditional-numerical-reproducibility mode with a fixed partition of the work
(``iparm[33] = CNR_THREADS``): the factor's arithmetic, and so the map's bytes, are then the same
whether one or two threads do it (tests/unit/test_confidence_pardiso.py). Across CPUs with other
vector units MKL may choose other kernels; ``MKL_CBWR=COMPATIBLE`` in the environment pins them.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import importlib.util
import os
import sys
from typing import Any

import numpy as np
from numpy.typing import NDArray

INSTALL_HINT = "pip install -e '.[pardiso]' (or: pip install pypardiso)"
CNR_THREADS = 2
"""PARDISO's reproducible partition of the factorisation (iparm[33]): results are bitwise the same
for any thread count up to this; more threads than this are not used."""
MTYPE_SPD = 2  # real symmetric positive definite
_P_I32 = ctypes.POINTER(ctypes.c_int32)


class SolverUnavailable(RuntimeError):
    """The chosen solver's library is not installed."""


class PardisoError(RuntimeError):
    """PARDISO returned an error code."""


_MKL: Any = None


def load_mkl() -> Any:
    """The ``mkl_rt`` library pypardiso found (loaded once), or SolverUnavailable naming the install."""
    global _MKL
    if _MKL is None:
        try:
            spec = importlib.util.find_spec("pypardiso")
        except ValueError:  # a module set to None in sys.modules: treated as absent
            spec = None
        if spec is None or sys.modules.get("pypardiso", spec) is None:
            raise SolverUnavailable(f"solver 'pardiso' needs pypardiso (MKL PARDISO), which is not installed: "
                                    f"{INSTALL_HINT}")
        lib = _mkl_rt()
        lib.pardiso.restype = None
        lib.MKL_Set_Num_Threads_Local.restype = ctypes.c_int
        lib.MKL_Set_Num_Threads_Local.argtypes = [ctypes.c_int]
        _MKL = lib
    return _MKL


def _mkl_rt() -> Any:
    """``mkl_rt`` where pip puts it (``<prefix>/lib``), else where pypardiso looks. Importing
    pypardiso builds a solver, whose ``find_library`` runs ``ldconfig``: about 2 s of a first frame."""
    path = os.environ.get("PYPARDISO_MKL_RT")
    if path is None:
        found = sorted(glob.glob(os.path.join(sys.prefix, "lib", "libmkl_rt.so*")), key=len)
        path = found[0] if found else None
    if path is not None:
        return ctypes.CDLL(path)
    import pypardiso

    return pypardiso.PyPardisoSolver().libmkl


def mkl_version() -> str:
    """MKL's version string (for benchmark tables)."""
    lib = load_mkl()
    buf = ctypes.create_string_buffer(256)
    lib.MKL_Get_Version_String(buf, ctypes.c_int(len(buf)))
    return buf.value.decode().strip()


def aligned_zeros(n: int, align_bytes: int = 64) -> NDArray[np.float64]:
    """Zeros at a 64-byte aligned address: MKL's reproducibility conditions ask for aligned arrays
    (an unaligned start can change how vector kernels split a sum)."""
    raw = np.zeros(n + align_bytes // 8)
    skip = (-raw.ctypes.data % align_bytes) // 8
    return raw[skip:skip + n]


class PardisoCholesky:
    """One symmetric positive definite sparsity pattern (upper triangle, CSR, 0-based), analysed
    once in the elimination ``order`` (None: PARDISO's METIS); ``solve(values, rhs)`` factors those
    values and solves. Frees PARDISO's memory on close."""

    def __init__(self, indptr: NDArray[np.integer[Any]], indices: NDArray[np.integer[Any]],
                 order: NDArray[np.integer[Any]] | None, threads: int = 1, cnr_threads: int = CNR_THREADS) -> None:
        if threads < 1:
            raise ValueError(f"pardiso threads must be >= 1, got {threads}")
        self._lib = load_mkl()
        self.threads = threads
        self.n = int(indptr.size - 1)
        self._indptr = np.ascontiguousarray(indptr, dtype=np.int32)
        self._indices = np.ascontiguousarray(indices, dtype=np.int32)
        self._pt = np.zeros(64, np.int64)
        self._iparm = iparm = np.zeros(64, np.int32)
        iparm[0] = 1  # every iparm given here, the rest 0
        iparm[1] = 2  # METIS, used only when no permutation is given
        iparm[7] = 0  # no iterative refinement: the factor is exact to rounding
        iparm[33] = cnr_threads  # 0: PARDISO's own partition, which follows the thread count
        iparm[34] = 1  # 0-based indices
        iparm[17] = -1  # report nnz(L)
        iparm[18] = -1  # report the factorisation's Mflops
        self._perm = None
        if order is not None:
            # PARDISO's perm is the elimination order itself (perm[k]: the k-th row eliminated),
            # checked by fill: its inverse more than quadruples nnz(L) at 64 x 64.
            self._perm = np.ascontiguousarray(order, dtype=np.int32)
            if not np.array_equal(np.sort(self._perm), np.arange(self.n)):
                raise ValueError(f"pardiso: order is not a permutation of 0..{self.n - 1}")
            iparm[4] = 1
        self._values = aligned_zeros(self._indices.size)
        self._b = aligned_zeros(self.n)
        self._x = aligned_zeros(self.n)
        self._alive = False
        self._factored = False
        self.last_cg = 0
        self._call(11)
        self._alive = True
        self.nnz_factor = int(iparm[17])
        self.mflops = float(iparm[18])

    def solve(self, values: NDArray[np.float64], rhs: NDArray[np.float64], cg_digits: int = 0) -> NDArray[np.float64]:
        """x with A x = rhs, A the pattern with ``values`` (CSR order); a new array each call.

        ``cg_digits`` > 0: PARDISO's CG preconditioned by the factor it holds (the previous
        frame's), to a relative residual of 10^-cg_digits; where CG fails PARDISO factors afresh.
        ``last_cg`` is then PARDISO's iparm[19] (> 0: CG iterations; < 0: failed, refactored)."""
        if values.size != self._indices.size or rhs.size != self.n:
            raise ValueError(f"pardiso: {values.size} values / {rhs.size} rhs for a pattern of "
                             f"{self._indices.size} / {self.n}")
        self._values[:] = values
        self._b[:] = rhs
        if cg_digits > 0 and self._factored:
            self._iparm[3] = 10 * cg_digits + 2  # K = 2: CG for SPD
            try:
                self._call(23)
            finally:
                self._iparm[3] = 0
            self.last_cg = int(self._iparm[19])
        else:
            self._call(22)
            self._call(33)
            self._factored = True
            self.last_cg = 0
        return self._x.copy()

    def close(self) -> None:
        """Release PARDISO's factor (phase -1)."""
        if self._alive:
            self._alive = False
            self._call(-1)

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # at interpreter shutdown MKL may be gone already
            self.close()

    def _call(self, phase: int) -> None:
        lib = self._lib
        c = ctypes.c_int32
        err = c(0)
        before = lib.MKL_Set_Num_Threads_Local(self.threads)
        try:
            lib.pardiso(self._pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)), ctypes.byref(c(1)),
                        ctypes.byref(c(1)), ctypes.byref(c(MTYPE_SPD)), ctypes.byref(c(phase)),
                        ctypes.byref(c(self.n)), self._values.ctypes.data_as(ctypes.c_void_p),
                        self._indptr.ctypes.data_as(_P_I32), self._indices.ctypes.data_as(_P_I32),
                        None if self._perm is None else self._perm.ctypes.data_as(_P_I32),
                        ctypes.byref(c(1)), self._iparm.ctypes.data_as(_P_I32), ctypes.byref(c(0)),
                        self._b.ctypes.data_as(ctypes.c_void_p), self._x.ctypes.data_as(ctypes.c_void_p),
                        ctypes.byref(err))
        finally:
            lib.MKL_Set_Num_Threads_Local(before)
        if err.value != 0:
            raise PardisoError(f"PARDISO phase {phase} failed with error {err.value} "
                               f"(-4: zero pivot, the matrix is not positive definite; -2: out of memory)")
