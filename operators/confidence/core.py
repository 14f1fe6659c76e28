"""Ultrasound confidence maps by random walks (Karamalis et al., MedIA 16(6), 2012; seed ch. 8).

The image (min-max normalised, times the Beer-Lambert depth term ``1 - exp(-alpha * depth)``,
depth in [0, 1]) becomes an 8-neighbour graph; an edge weighs ``exp(-beta * s) + 1e-5`` where ``s``
is the min-max normalised intensity difference plus ``gamma`` on horizontal and diagonal edges,
normalised again. Confidence is the probability that a random walker from a pixel reaches the
first row (the transducer, value 1) before a sink (value 0): the Dirichlet problem of the graph
Laplacian, a symmetric positive definite system over the unmarked pixels. This is the official
MATLAB code's construction, reproduced to ~3e-8 on its reference image (tests/unit/test_confidence.py).

Speed comes from what stays fixed between frames of one stream: the graph, the sparsity pattern of
the reduced Laplacian and the fill-reducing ordering plus symbolic Cholesky analysis (CHOLMOD, via
cvxopt, whose wheel bundles SuiteSparse) are computed once per shape and sink; a frame costs the
edge weights, one numeric factorisation and two triangular solves. The ordering is a geometric
nested dissection of the pixel grid (``grid_nested_dissection``): cvxopt's CHOLMOD is built without
METIS, so its own choice is AMD, which on this 8-neighbour grid needs 4.2e8 flops (supernodal,
256x256) against 3.4e8 for the dissection; one row or column of pixels separates the grid, so the
separators are exact and need no graph partitioner. The result is exact (a direct
solve), so there is no tolerance to tune: the beta = 90 weights span 1e-5..1, where iterative
solvers need residuals of ~1e-7 for an error of 1e-4 (shared/notes/facts.md).

``method="pardiso"`` factors the same matrix in the same ordering with MKL PARDISO (optional:
pypardiso, see ``pardiso.py``), which can use ``threads`` cores per frame; CHOLMOD stays the
default, so a flow's maps never depend on what is installed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.sparse.linalg import splu

F64 = NDArray[np.float64]
Sink = Literal["all", "mid", "min"]
Method = Literal["cholmod", "pardiso", "splu"]
METHODS = ("cholmod", "pardiso", "splu")
Ordering = Literal["nd", "amd"]

EDGE_EPS = 1e-5
"""Added to every edge weight (the MATLAB code's epsilon): keeps the Laplacian positive definite
where beta * s is large. MONAI's 1e-6 moves the neck reference by 0.10."""
_EPS = float(np.finfo(np.float64).eps)


class ConfidenceInputError(ValueError):
    """An image that has no confidence map: empty, not 2-D, too small, non-finite or constant."""


@dataclass(frozen=True)
class ConfidenceParams:
    """Karamalis' parameters: alpha (depth attenuation), beta (edge contrast), gamma (penalty on
    horizontal and diagonal moves), and where the sinks are."""

    alpha: float = 2.0
    beta: float = 90.0
    gamma: float = 0.05
    sink: Sink = "all"


def check_image(image: NDArray[np.generic]) -> F64:
    """``image`` as float64, or a ConfidenceInputError that says why it has no confidence map."""
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise ConfidenceInputError(f"confidence map needs a 2-D grey image, got shape {arr.shape}")
    if arr.shape[0] < 3 or arr.shape[1] < 1:
        raise ConfidenceInputError(f"confidence map needs at least 3 rows and 1 column, got {arr.shape}")
    out = arr.astype(np.float64)
    if not np.isfinite(out).all():
        raise ConfidenceInputError("image has NaN or infinite pixels")
    if out.max() == out.min():
        raise ConfidenceInputError(
            f"image is constant ({out.flat[0]:g} everywhere, e.g. empty or blank): no edges, no confidence map")
    return out


def sink_columns(image: F64, sink: Sink) -> NDArray[np.intp]:
    """Columns of the last row that are sinks: every one, the middle one, or the darkest ones.

    ``min`` leaves out a tenth of the row at each edge, as MONAI's ``UltrasoundConfidenceMap`` (the
    reference for the sink modes the MATLAB code lacks) does: a row's edges are often outside the
    imaged sector and darkest for that reason alone."""
    cols = image.shape[1]
    if sink == "all":
        return np.arange(cols)
    if sink == "mid":
        return np.array([cols // 2])
    if sink == "min":
        edge = int(cols * 0.1)
        middle = image[-1, edge:cols - edge]
        return np.flatnonzero(middle == middle.min()) + edge
    raise ValueError(f"sink must be 'all', 'mid', 'min' or a mask, got {sink!r}")


class ConfidenceMap:
    """Confidence maps of a stream of images of one shape; reuses the graph and the symbolic
    factorisation while the image shape and the sink set stay the same."""

    def __init__(self, params: ConfidenceParams = ConfidenceParams(), method: Method = "cholmod",
                 ordering: Ordering = "nd", threads: int = 1) -> None:
        """``ordering`` "amd" is the solver's own (CHOLMOD: AMD, PARDISO: METIS); ``threads`` is
        PARDISO's per frame (CHOLMOD here is single-threaded). An uninstalled PARDISO fails here."""
        if ordering not in ("nd", "amd"):
            raise ValueError(f"ordering must be 'nd' (grid nested dissection) or 'amd' (CHOLMOD's own), "
                             f"got {ordering!r}")
        if method not in METHODS:
            raise ValueError(f"solver must be one of {', '.join(METHODS)}, got {method!r}")
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        if method == "pardiso":
            from operators.confidence.pardiso import load_mkl

            load_mkl()
        self.params = params
        self.method = method
        self.ordering = ordering
        self.threads = threads
        self._cg_digits = 0  # PARDISO's CG on the previous factor: benchmarks/bench_confidence.py --only warm
        self._key: tuple[tuple[int, int], bytes] | None = None

    def __call__(self, image: NDArray[np.generic], sink_mask: NDArray[np.bool_] | None = None) -> NDArray[np.float32]:
        """The confidence map of ``image`` (rows = depth), float32 in [0, 1], 1 on the first row.

        ``sink_mask`` (same shape, True = sink) replaces ``params.sink``; first-row pixels stay sources.
        """
        return self.map64(image, sink_mask).astype(np.float32)

    def map64(self, image: NDArray[np.generic], sink_mask: NDArray[np.bool_] | None = None) -> F64:
        """The map as the solver's float64 (what orderings are compared on, below float32's 6e-8)."""
        img = check_image(image)
        if sink_mask is not None:
            mask = np.asarray(sink_mask, dtype=bool)
            if mask.shape != img.shape:
                raise ValueError(f"sink mask has shape {mask.shape}, image {img.shape}")
            mask = mask.copy()
            mask[0] = False
            if not mask.any():
                raise ValueError("sink mask marks no pixel below the first row")
        else:
            mask = np.zeros(img.shape, bool)
            mask[-1, sink_columns(img, self.params.sink)] = True
        key = (img.shape, np.packbits(mask).tobytes())
        if key != self._key:
            self._prepare(img.shape, mask)
            self._key = key
        return self._solve(img)

    # -- once per shape and sink set -------------------------------------------------------------

    def _prepare(self, shape: tuple[int, int], sink: NDArray[np.bool_]) -> None:
        rows, cols = shape
        n = rows * cols
        idx = np.arange(n).reshape(shape)
        pairs = [(idx[:-1, :], idx[1:, :]), (idx[:, :-1], idx[:, 1:]),
                 (idx[:-1, :-1], idx[1:, 1:]), (idx[:-1, 1:], idx[1:, :-1])]
        self._a = np.concatenate([p[0].ravel() for p in pairs])
        self._b = np.concatenate([p[1].ravel() for p in pairs])
        self._n_vertical = pairs[0][0].size
        self._depth_weight = 1.0 - np.exp(-self.params.alpha * np.linspace(0.0, 1.0, rows))[:, None]
        source = np.zeros(n, bool)
        source[:cols] = True
        marked = source | sink.ravel()
        unknown = np.flatnonzero(~marked)
        self._unknown = unknown
        self._source_nodes = np.flatnonzero(source)
        number = np.full(n, -1)
        number[unknown] = np.arange(unknown.size)
        ua, ub = number[self._a], number[self._b]
        inner = (ua >= 0) & (ub >= 0)
        self._inner = np.flatnonzero(inner)
        # Weights of edges from an unknown pixel to a source: the right-hand side.
        to_src_a = (ua >= 0) & source[self._b]
        to_src_b = (ub >= 0) & source[self._a]
        self._rhs_edges = (np.flatnonzero(to_src_a), ua[to_src_a], np.flatnonzero(to_src_b), ub[to_src_b])
        m = unknown.size
        # Lower triangle of the reduced Laplacian in CSC: data position k holds entry order[k] of
        # [off-diagonal..., diagonal...]; duplicates cannot occur, each pair is one edge.
        lo = np.maximum(ua[inner], ub[inner])
        hi = np.minimum(ua[inner], ub[inner])
        r = np.concatenate([lo, np.arange(m)])
        c = np.concatenate([hi, np.arange(m)])
        ids = sparse.csc_matrix((np.arange(1, r.size + 1, dtype=np.float64), (r, c)), shape=(m, m))
        ids.sort_indices()
        self._order = ids.data.astype(np.intp) - 1
        self._pattern = ids
        self._m = m
        # One gather turns [-w (all edges), degree (all pixels)] into the CSC data of that triangle.
        entry = np.concatenate([self._inner, self._a.size + unknown])
        self._take = entry[self._order]
        if self.method == "pardiso":
            from operators.confidence.pardiso import PardisoCholesky

            order = None
            if self.ordering == "nd":
                pixel_order = number[grid_nested_dissection(rows, cols)]
                order = pixel_order[pixel_order >= 0]
            # The lower triangle's CSC arrays, read as CSR, are the upper triangle PARDISO takes.
            self._pardiso = PardisoCholesky(ids.indptr, ids.indices, order, self.threads)
        if self.method == "cholmod":
            import cvxopt
            import cvxopt.cholmod as cholmod

            self._sp = cvxopt.spmatrix(ids.data.tolist(), ids.indices.tolist(),
                                       np.repeat(np.arange(m), np.diff(ids.indptr)).tolist(), (m, m))
            perm = None
            if self.ordering == "nd":
                pixel_order = grid_nested_dissection(rows, cols)
                perm = cvxopt.matrix(number[pixel_order][number[pixel_order] >= 0].tolist())
            saved = dict(cholmod.options)
            # nmethods 1: take the given ordering as it is (0 would let CHOLMOD compare it with AMD).
            cholmod.options.update(supernodal=2, postorder=True, nmethods=1 if perm is not None else 0)
            try:
                self._symbolic = (cholmod.symbolic(self._sp, uplo="L") if perm is None
                                  else cholmod.symbolic(self._sp, p=perm, uplo="L"))
            finally:
                cholmod.options.clear()
                cholmod.options.update(saved)

    # -- per frame -------------------------------------------------------------------------------

    def edge_weights(self, img: F64) -> F64:
        """Random-walk weights of the graph's edges (vertical ones first)."""
        lo, hi = img.min(), img.max()
        f = (img - lo) / (hi - lo + _EPS) * self._depth_weight
        s = np.empty(self._a.size)
        at = 0
        for first, second in EDGE_SLICES:  # slices of the image: no gather over the edge list
            size = f[first].size
            np.subtract(f[first], f[second], out=s[at:at + size].reshape(f[first].shape))
            at += size
        np.abs(s, out=s)
        s /= s.max() + _EPS  # the minimum is 0: MATLAB's vector includes the Laplacian's zero diagonal
        s[self._n_vertical:] += self.params.gamma
        s /= s.max() + _EPS
        s *= -self.params.beta
        w: F64 = np.exp(s, out=s)
        w += EDGE_EPS
        return w

    def _degree(self, w: F64, shape: tuple[int, int]) -> F64:
        """Sum of the weights of each pixel's edges, by the same slices as the weights."""
        degree = np.zeros(shape)
        at = 0
        for first, second in EDGE_SLICES:
            part = degree[first]
            wp = w[at:at + part.size].reshape(part.shape)
            degree[first] += wp
            degree[second] += wp
            at += part.size
        return degree.ravel()

    def _solve(self, img: F64) -> F64:
        w = self.edge_weights(img)
        n = img.size
        data = np.concatenate([-w, self._degree(w, img.shape)])[self._take]
        ea, ia, eb, ib = self._rhs_edges
        rhs = np.asarray(np.bincount(ia, w[ea], self._m) + np.bincount(ib, w[eb], self._m), dtype=np.float64)
        if self.method == "cholmod":
            import cvxopt
            import cvxopt.cholmod as cholmod

            self._sp.V = cvxopt.matrix(data)
            cholmod.numeric(self._sp, self._symbolic)
            b = cvxopt.matrix(rhs)
            cholmod.solve(self._symbolic, b)
            x = np.frombuffer(b, dtype=np.float64)
        elif self.method == "pardiso":
            x = self._pardiso.solve(data, rhs, self._cg_digits)
        else:
            lower = sparse.csc_matrix((data, self._pattern.indices, self._pattern.indptr), shape=(self._m, self._m))
            full = (lower + sparse.tril(lower, -1).T).tocsc()
            x = splu(full, permc_spec="MMD_AT_PLUS_A").solve(rhs)
        out = np.zeros(n)
        out[self._source_nodes] = 1.0
        out[self._unknown] = x
        return np.clip(out, 0.0, 1.0).reshape(img.shape)


def confidence_map(image: NDArray[np.generic], alpha: float = 2.0, beta: float = 90.0, gamma: float = 0.05,
                   sink: Sink = "all", sink_mask: NDArray[np.bool_] | None = None,
                   method: Method = "cholmod", ordering: Ordering = "nd", threads: int = 1) -> NDArray[np.float32]:
    """One image's confidence map (see ConfidenceMap; use that class for a stream)."""
    return ConfidenceMap(ConfidenceParams(alpha, beta, gamma, sink), method, ordering, threads)(image, sink_mask)


Slices = tuple[tuple[slice, slice], tuple[slice, slice]]
EDGE_SLICES: list[Slices] = [
    ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),  # vertical
    ((slice(None), slice(None, -1)), (slice(None), slice(1, None))),  # horizontal
    ((slice(None, -1), slice(None, -1)), (slice(1, None), slice(1, None))),  # diagonal
    ((slice(None, -1), slice(1, None)), (slice(1, None), slice(None, -1))),  # anti-diagonal
]
"""The edge families as pairs of image slices, in the order of ``ConfidenceMap._a`` / ``_b``."""


def grid_nested_dissection(rows: int, cols: int, leaf: int = 2) -> NDArray[np.intp]:
    """A fill-reducing elimination order of the pixels (row-major numbers) of a rows x cols
    8-neighbour grid: cut the longer side with its middle row or column (which separates the
    8-neighbour graph exactly), order both halves recursively, then the cut. Blocks of at most
    ``leaf`` x ``leaf`` keep their natural order. Near-optimal fill for grids (George 1973)."""
    if rows < 1 or cols < 1 or leaf < 1:
        raise ValueError(f"grid needs rows, cols and leaf >= 1, got {rows}, {cols}, {leaf}")
    idx = np.arange(rows * cols).reshape(rows, cols)
    parts: list[NDArray[np.intp]] = []
    stack: list[tuple[int, int, int, int, bool]] = [(0, rows, 0, cols, False)]
    while stack:  # explicit stack: post-order (first half, second half, separator)
        r0, r1, c0, c1, emit = stack.pop()
        h, w = r1 - r0, c1 - c0
        if h <= 0 or w <= 0:
            continue
        if emit or (h <= leaf and w <= leaf):
            parts.append(idx[r0:r1, c0:c1].ravel())
            continue
        if h >= w:
            mid = (r0 + r1) // 2
            stack += [(mid, mid + 1, c0, c1, True), (mid + 1, r1, c0, c1, False), (r0, mid, c0, c1, False)]
        else:
            mid = (c0 + c1) // 2
            stack += [(r0, r1, mid, mid + 1, True), (r0, r1, mid + 1, c1, False), (r0, r1, c0, mid, False)]
    return np.concatenate(parts)
