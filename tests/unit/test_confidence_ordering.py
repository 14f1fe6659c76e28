"""The grid nested-dissection ordering of the confidence-map solver: a valid permutation whose cuts
separate the 8-neighbour grid, less fill than CHOLMOD's AMD, and the same map as AMD to 1e-9."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import sparse

from operators.confidence.core import ConfidenceMap, ConfidenceParams, grid_nested_dissection

REF = Path(__file__).resolve().parents[3] / "shared" / "data" / "confidence_maps"


def _grid_adjacency(rows: int, cols: int) -> sparse.csr_matrix:
    idx = np.arange(rows * cols).reshape(rows, cols)
    pairs = [(idx[:-1, :], idx[1:, :]), (idx[:, :-1], idx[:, 1:]),
             (idx[:-1, :-1], idx[1:, 1:]), (idx[:-1, 1:], idx[1:, :-1])]
    a = np.concatenate([p[0].ravel() for p in pairs])
    b = np.concatenate([p[1].ravel() for p in pairs])
    n = rows * cols
    adj = sparse.coo_matrix((np.ones(2 * a.size), (np.r_[a, b], np.r_[b, a])), shape=(n, n)).tocsr()
    return adj + sparse.identity(n, format="csr") * 9.0


def _fill(adj: sparse.csr_matrix, order: np.ndarray) -> int:
    """nnz of CHOLMOD's simplicial factor of ``adj`` in exactly ``order``."""
    import cvxopt
    import cvxopt.cholmod as cholmod

    low = sparse.tril(adj).tocoo()
    mat = cvxopt.spmatrix(low.data.tolist(), low.row.tolist(), low.col.tolist(), adj.shape)
    saved = dict(cholmod.options)
    cholmod.options.update(supernodal=0, postorder=True, nmethods=1)
    try:
        factor = cholmod.symbolic(mat, p=cvxopt.matrix(order.tolist()), uplo="L")
        cholmod.numeric(mat, factor)
        return len(cholmod.getfactor(factor).V)
    finally:
        cholmod.options.clear()
        cholmod.options.update(saved)


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (7, 1), (5, 8), (31, 17), (64, 64)])
def test_is_a_permutation_of_every_pixel(shape: tuple[int, int]) -> None:
    order = grid_nested_dissection(*shape)
    assert np.array_equal(np.sort(order), np.arange(shape[0] * shape[1]))


def test_bad_grid_is_refused() -> None:
    with pytest.raises(ValueError, match="rows, cols and leaf"):
        grid_nested_dissection(0, 5)


def test_the_last_block_is_a_separator_of_the_grid() -> None:
    rows, cols = 20, 30
    order = grid_nested_dissection(rows, cols)
    cut = order[-rows:]  # the first cut of a 20 x 30 grid is its middle column
    assert len(set(cut % cols)) == 1
    adj = _grid_adjacency(rows, cols)
    keep = np.setdiff1d(np.arange(rows * cols), cut)
    count, _ = sparse.csgraph.connected_components(adj[keep][:, keep], directed=False)
    assert count == 2


def test_less_fill_than_natural_order() -> None:
    adj = _grid_adjacency(64, 64)
    assert _fill(adj, grid_nested_dissection(64, 64)) < 0.5 * _fill(adj, np.arange(64 * 64))


@pytest.mark.skipif(not REF.exists(), reason="shared data not present")
@pytest.mark.parametrize("sink", ["all", "mid", "mask"])
def test_nested_dissection_gives_the_amd_map(sink: str) -> None:
    image = cv2.resize(cv2.imread(str(REF / "neck_input.png"), cv2.IMREAD_GRAYSCALE), (90, 120),
                       interpolation=cv2.INTER_AREA)
    mask = None
    params = ConfidenceParams(2.0, 90.0, 0.03, "mid" if sink == "mid" else "all")
    if sink == "mask":
        mask = np.zeros(image.shape, bool)
        mask[70:, 30:55] = True
    nd = ConfidenceMap(params, ordering="nd").map64(image, mask)
    amd = ConfidenceMap(params, ordering="amd").map64(image, mask)
    assert float(np.abs(nd - amd).max()) < 1e-9
    assert nd.std() > 0.05  # a real map, not a constant


def test_unknown_ordering_is_refused() -> None:
    with pytest.raises(ValueError, match="ordering must be"):
        ConfidenceMap(ordering="metis")  # type: ignore[arg-type]
