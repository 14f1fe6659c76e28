"""Confidence map of a 256x256 real image: ours (fixed pattern + CHOLMOD with the symbolic analysis
reused) beside the plain scipy baseline (the same system, ``spsolve`` with its default ordering) and
SuperLU with a symmetric ordering, in one run. Goal: at most 100 ms on 2 cores.

Run from the repository root: ``python benchmarks/bench_confidence.py [--repeats 5] [--size 256]``.
The image is the confidence-map reference (shared/data/confidence_maps/neck_input.png) resized; the
error column is the max abs difference from the baseline's map.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2
import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve

from benchmarks.procfs import cpu_model
from operators.confidence.core import ConfidenceMap, ConfidenceParams

IMAGE = Path(__file__).resolve().parents[2] / "shared" / "data" / "confidence_maps" / "neck_input.png"


def baseline(cm: ConfidenceMap, image: np.ndarray) -> np.ndarray:
    """The textbook solve: assemble the reduced Laplacian from COO and ``spsolve`` it (default COLAMD)."""
    img = image.astype(np.float64)
    w = cm.edge_weights(img)
    n = img.size
    a, b = cm._a, cm._b
    lap = sparse.coo_matrix((np.r_[-w, -w, np.bincount(a, w, n) + np.bincount(b, w, n)],
                             (np.r_[a, b, np.arange(n)], np.r_[b, a, np.arange(n)])), shape=(n, n)).tocsr()
    u, src = cm._unknown, cm._source_nodes
    rhs = -(lap[u][:, src] @ np.ones(src.size))
    x = spsolve(lap[u][:, u].tocsc(), rhs)
    out = np.zeros(n)
    out[src] = 1
    out[u] = x
    return out.reshape(img.shape)


def timed(fn, repeats: int) -> tuple[float, object]:  # type: ignore[no-untyped-def]
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--size", type=int, default=256)
    args = ap.parse_args()
    image = cv2.resize(cv2.imread(str(IMAGE), cv2.IMREAD_GRAYSCALE), (args.size, args.size),
                       interpolation=cv2.INTER_AREA)
    params = ConfidenceParams(2.0, 90.0, 0.03)
    ours = ConfidenceMap(params)
    ours(image)  # the first frame of a stream pays the symbolic analysis
    t_first, _ = timed(lambda: ConfidenceMap(params)(image), 1)
    t_base, ref = timed(lambda: baseline(ours, image), args.repeats)
    t_ours, got = timed(lambda: ours(image), args.repeats)
    t_lu, lu = timed(lambda: ConfidenceMap(params, "splu")(image), args.repeats)
    print(f"CPU: {cpu_model()}")
    print(f"confidence map {args.size}x{args.size}, median of {args.repeats} (ms per frame)")
    print(f"{'method':58s} {'ms':>8s} {'max err':>9s}")
    print(f"{'baseline: scipy spsolve, default ordering':58s} {t_base:8.1f} {0:9.1e}")
    print(f"{'SuperLU, MMD_AT_PLUS_A ordering':58s} {t_lu:8.1f} {np.abs(lu - ref).max():9.1e}")
    print(f"{'ours: fixed pattern + CHOLMOD, symbolic reused (stream)':58s} {t_ours:8.1f} "
          f"{np.abs(got - ref).max():9.1e}")
    print(f"{'ours: first frame (with the symbolic analysis)':58s} {t_first:8.1f}")
    print(f"speed-up over the baseline: {t_base / t_ours:.1f}x; goal 100 ms: {'met' if t_ours <= 100 else 'NOT met'}")


if __name__ == "__main__":
    main()
