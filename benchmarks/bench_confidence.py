"""Confidence map of a 256x256 real image: ours (fixed pattern + CHOLMOD with the symbolic analysis
reused) with the grid nested-dissection ordering (new) and with CHOLMOD's own AMD (old), beside the
plain scipy baseline (the same system, ``spsolve`` with its default ordering) and SuperLU with a
symmetric ordering, in one run. Goal: at most 100 ms on 2 cores.

Run from the repository root: ``python benchmarks/bench_confidence.py [--repeats 5] [--size 256]``.
``--only solvers`` prints just the solver table: CHOLMOD (the default) beside MKL PARDISO (optional,
pypardiso) at 1 and 2 threads, whole frames (assembly included), alternating, median wall and CPU
ms and the max error against the exact map (scipy ``spsolve``), with the load average before and
after; a PARDISO row without its reproducible (CNR) partition shows what reproducibility costs.
The image is the confidence-map reference (shared/data/confidence_maps/neck_input.png) resized; the
error column is the max abs difference from the baseline's map. Old and new are timed alternately
(the machine is shared: a drift in load hits both alike); the table gives the median and the minimum.
The ordering table gives nnz(L) and the factorisation's flops (sum over columns of L of the squared
column count) for the supernodal factor CHOLMOD uses and for the simplicial one, and the numeric
factorisation and triangular solves alone. cvxopt's CHOLMOD calls the OpenBLAS bundled with it,
printed below: a single-threaded build, so OPENBLAS_NUM_THREADS changes nothing and one frame uses
one core (cvxopt also holds the GIL, so two threads do not overlap either).
"""

from __future__ import annotations

import argparse
import ctypes
import glob
import importlib.util
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2
import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve

from benchmarks.procfs import cpu_model
from operators.confidence.core import ConfidenceMap, ConfidenceParams, Ordering

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
IMAGE = DATA / "confidence_maps" / "neck_input.png"
REAL = DATA / "real_us"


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


def monai_map(image: np.ndarray, params: ConfidenceParams, repeats: int) -> tuple[float, np.ndarray | None]:
    """MONAI's independent port (the issue's outside figure: 0.54-0.72 s), when the dev extra is in."""
    try:
        from monai.transforms import UltrasoundConfidenceMapTransform
    except ImportError:
        return float("nan"), None
    transform = UltrasoundConfidenceMapTransform(alpha=params.alpha, beta=params.beta, gamma=params.gamma)
    t, out = timed(lambda: transform(image[None].astype(np.float32)), repeats)
    return t, np.asarray(out, np.float64).reshape(image.shape)


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e3, out


def alternating(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, tuple[float, float, float]]:
    """(median wall, min wall, median CPU) ms of each function, called in turn ``repeats`` times.
    CPU time (this process) is the steadier figure on a loaded machine: waiting for a core is not in it."""
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t, c = time.perf_counter(), time.process_time()
            fn()
            times[k].append((time.perf_counter() - t, time.process_time() - c))
    out = {}
    for k, v in times.items():
        a = np.asarray(v) * 1e3
        out[k] = (float(np.median(a[:, 0])), float(a[:, 0].min()), float(np.median(a[:, 1])))
    return out


def old_assembly(cm: ConfidenceMap, img: np.ndarray) -> np.ndarray:
    """The previous per-frame assembly: weights by gathering both ends of every edge, degrees by
    bincount, the CSC data by a second gather (what the new slices replace)."""
    lo, hi = img.min(), img.max()
    f = ((img - lo) / (hi - lo + 2.2e-16) * cm._depth_weight).ravel()
    s = np.abs(f[cm._a] - f[cm._b])
    s /= s.max() + 2.2e-16
    s[cm._n_vertical:] += cm.params.gamma
    s /= s.max() + 2.2e-16
    w = np.exp(-cm.params.beta * s) + 1e-5
    n = img.size
    degree = np.bincount(cm._a, w, n) + np.bincount(cm._b, w, n)
    return np.asarray(np.concatenate([-w[cm._inner], degree[cm._unknown]])[cm._order])


def new_assembly(cm: ConfidenceMap, img: np.ndarray) -> np.ndarray:
    w = cm.edge_weights(img)
    return np.asarray(np.concatenate([-w, cm._degree(w, img.shape)])[cm._take])


def factor_stats(cm: ConfidenceMap, supernodal: int) -> tuple[int, float]:
    """nnz(L) and flops (sum of squared column counts) of ``cm``'s system under its ordering."""
    import cvxopt
    import cvxopt.cholmod as cholmod

    from operators.confidence.core import grid_nested_dissection

    saved = dict(cholmod.options)
    try:
        if cm.ordering == "nd":
            rows, cols = cm._key[0] if cm._key else (0, 0)
            number = np.full(rows * cols, -1)
            number[cm._unknown] = np.arange(cm._unknown.size)
            order = number[grid_nested_dissection(rows, cols)]
            cholmod.options.update(supernodal=supernodal, postorder=True, nmethods=1)
            f = cholmod.symbolic(cm._sp, p=cvxopt.matrix(order[order >= 0].tolist()), uplo="L")
        else:
            cholmod.options.update(supernodal=supernodal, postorder=True, nmethods=0)
            f = cholmod.symbolic(cm._sp, uplo="L")
        cholmod.numeric(cm._sp, f)
        lower = cholmod.getfactor(f)
    finally:
        cholmod.options.clear()
        cholmod.options.update(saved)
    counts = np.bincount(np.asarray(lower.J, dtype=np.int64).ravel(), minlength=cm._m).astype(np.float64)
    return int(counts.sum()), float((counts * counts).sum())


def blas_config() -> str:
    """The OpenBLAS build cvxopt's CHOLMOD is linked with."""
    import cvxopt

    libs = glob.glob(str(Path(cvxopt.__file__).parents[1] / "cvxopt.libs" / "libopenblas*"))
    if not libs:
        return "cvxopt's OpenBLAS not found"
    lib = ctypes.CDLL(libs[0])
    lib.openblas_get_config.restype = ctypes.c_char_p
    return lib.openblas_get_config().decode()


def load() -> str:
    return "load average " + " ".join(f"{x:.1f}" for x in os.getloadavg())


def solver_table(image: np.ndarray, params: ConfidenceParams, repeats: int, exact: np.ndarray | None) -> None:
    """CHOLMOD beside PARDISO at 1 and 2 threads: whole frames, called in turn, same run."""
    maps: dict[str, ConfidenceMap] = {"cholmod (default; one core)": ConfidenceMap(params)}
    have_pardiso = importlib.util.find_spec("pypardiso") is not None
    if have_pardiso:
        from operators.confidence.pardiso import mkl_version

        for threads in (1, 2):
            maps[f"pardiso, {threads} thread{'s' if threads > 1 else ''}"] = ConfidenceMap(
                params, "pardiso", threads=threads)
        no_cnr = ConfidenceMap(params, "pardiso", threads=2)
        no_cnr(image)
        from operators.confidence.pardiso import PardisoCholesky

        p = no_cnr._pardiso
        no_cnr._pardiso = PardisoCholesky(no_cnr._pattern.indptr, no_cnr._pattern.indices, p._perm, 2,
                                          cnr_threads=0)
        maps["pardiso, 2 threads, no CNR (bytes follow the thread count)"] = no_cnr
    for m in maps.values():
        m(image)  # the first frame of a stream pays the analysis
    if exact is None:
        exact = baseline(maps["cholmod (default; one core)"], image)
    before = load()
    frames = alternating({k: (lambda m=m: m(image)) for k, m in maps.items()}, repeats)  # type: ignore[misc]
    after = load()
    print(f"\nsolvers, {image.shape[0]}x{image.shape[1]} frame (assembly + factorisation + solve), ms, "
          f"{repeats} frames each, alternating; {before} before, {after} after")
    if have_pardiso:
        print(f"MKL: {mkl_version()}")
    else:
        print("pypardiso not installed (pip install -e '.[pardiso]'): PARDISO rows left out")
    print(f"{'solver':62s} {'median':>8s} {'min':>8s} {'CPU med':>8s} {'max err':>9s}")
    for k, m in maps.items():
        med, low, cpu = frames[k]
        print(f"{k:62s} {med:8.1f} {low:8.1f} {cpu:8.1f} {np.abs(m.map64(image) - exact).max():9.1e}")
    if have_pardiso:
        med = frames["pardiso, 2 threads"][0]
        print(f"2-thread pardiso, median {med:.1f} ms: goal 100 ms {'met' if med <= 100 else 'NOT met'} "
              f"(cholmod {frames['cholmod (default; one core)'][0]:.1f} ms)")


def sweep_frames(size: int) -> dict[str, list[np.ndarray]]:
    """The real PLUS sweeps' frames, cropped to the imaged area and resized to size x size."""
    from scipy import ndimage

    from operators.plus import read_sequence

    out = {}
    for name in ("SpinePhantomFreehand.igs.mha", "BoneUltrasound_L14.igs.mha"):
        frames = read_sequence(REAL / name).frames
        lit = ndimage.binary_opening(frames.max(axis=0) > 8, structure=np.ones((9, 9), bool))
        rows, cols = np.flatnonzero(lit.any(axis=1)), np.flatnonzero(lit.any(axis=0))
        out[name.split(".")[0]] = [cv2.resize(f[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1], (size, size),
                                              interpolation=cv2.INTER_AREA) for f in frames]
    return out


def warm_table(size: int, digits: tuple[int, ...]) -> None:
    """PARDISO's CG preconditioned by the previous frame's factor (iparm[3]) on real sweeps, beside
    the exact factorisation per frame (the reference): error, time and how often CG gave up."""
    params = ConfidenceParams()
    sweeps = sweep_frames(size)
    print(f"\nwarm start on real sweeps ({size}x{size}, params {params}), pardiso 1 thread; {load()}")
    print(f"{'sweep':22s} {'solver':28s} {'median ms':>9s} {'CPU med':>8s} {'max err':>9s} {'CG its':>10s} "
          f"{'refactored':>10s}")
    for name, frames in sweeps.items():
        exact = ConfidenceMap(params, "pardiso")
        exact(frames[0])
        ref, t_ex = [], []
        for f in frames:
            t, c = time.perf_counter(), time.process_time()
            ref.append(exact.map64(f))
            t_ex.append((time.perf_counter() - t, time.process_time() - c))
        a = np.asarray(t_ex) * 1e3
        print(f"{name:22s} {'exact (factor every frame)':28s} {np.median(a[:, 0]):9.1f} {np.median(a[:, 1]):8.1f} "
              f"{0.0:9.1e}")
        for d in digits:
            warm = ConfidenceMap(params, "pardiso")
            warm._cg_digits = d
            warm(frames[0])
            errs, ts, its = [], [], []
            for f, r in zip(frames, ref, strict=True):
                t, c = time.perf_counter(), time.process_time()
                got = warm.map64(f)
                ts.append((time.perf_counter() - t, time.process_time() - c))
                errs.append(float(np.abs(got - r).max()))
                its.append(warm._pardiso.last_cg)
            a = np.asarray(ts) * 1e3
            ok = [i for i in its if i > 0]
            print(f"{name:22s} {f'CG on previous factor, 1e-{d}':28s} {np.median(a[:, 0]):9.1f} "
                  f"{np.median(a[:, 1]):8.1f} {max(errs):9.1e} {np.median(ok) if ok else 0:10.0f} "
                  f"{sum(i < 0 for i in its):6d}/{len(its)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--only", choices=["solvers", "warm"], help="just the solver table, or the warm start")
    ap.add_argument("--digits", type=int, nargs="+", default=[4, 6, 8], help="warm start: CG residual 1e-D")
    args = ap.parse_args()
    import cvxopt
    import cvxopt.cholmod as cholmod

    raw = cv2.imread(str(IMAGE), cv2.IMREAD_GRAYSCALE)
    if raw is None:
        raise SystemExit(f"cannot read the reference image {IMAGE}")
    image = cv2.resize(raw, (args.size, args.size), interpolation=cv2.INTER_AREA)
    params = ConfidenceParams(2.0, 90.0, 0.03)
    if args.only == "solvers":
        print(f"CPU: {cpu_model()} ({os.cpu_count()} logical CPUs)")
        solver_table(image, params, args.repeats * 2, None)
        return
    if args.only == "warm":
        print(f"CPU: {cpu_model()} ({os.cpu_count()} logical CPUs)")
        warm_table(args.size, tuple(args.digits))
        return
    maps = {o: ConfidenceMap(params, ordering=o) for o in ("amd", "nd")}
    for m in maps.values():
        m(image)  # the first frame of a stream pays the symbolic analysis
    t_first = {o: timed(lambda o=o: ConfidenceMap(params, ordering=o)(image), 1)[0] for o in maps}  # type: ignore[misc]
    t_base, ref_out = timed(lambda: baseline(maps["nd"], image), args.repeats)
    t_lu, lu_out = timed(lambda: ConfidenceMap(params, "splu")(image), args.repeats)
    ref, lu = np.asarray(ref_out), np.asarray(lu_out)
    t_monai, monai_out = monai_map(image, params, args.repeats)
    frames = alternating({o: (lambda m=m: m(image)) for o, m in maps.items()}, args.repeats * 2)  # type: ignore[misc]
    numeric = alternating({o: (lambda m=m: cholmod.numeric(m._sp, m._symbolic)) for o, m in maps.items()},  # type: ignore[misc]
                          args.repeats * 2)
    solves = alternating({o: (lambda m=m: cholmod.solve(m._symbolic, cvxopt.matrix(np.ones(m._m))))  # type: ignore[misc]
                          for o, m in maps.items()}, args.repeats * 2)
    img64 = image.astype(np.float64)
    assembly = alternating({"old": lambda: old_assembly(maps["nd"], img64),
                            "new": lambda: new_assembly(maps["nd"], img64)}, args.repeats * 2)
    same = float(np.abs(old_assembly(maps["nd"], img64) - new_assembly(maps["nd"], img64)).max())
    errs = {o: float(np.abs(m.map64(image) - ref).max()) for o, m in maps.items()}
    print(f"CPU: {cpu_model()}")
    print(f"BLAS under CHOLMOD: {blas_config()}")
    print(f"confidence map {args.size}x{args.size} ({maps['nd']._m} unknowns); ms per frame, median of "
          f"{args.repeats} (baseline, SuperLU) or {2 * args.repeats} alternating (ours)")
    print(f"{'method':62s} {'median':>8s} {'min':>8s} {'max err':>9s} {'CPU med':>8s}")
    print(f"{'baseline: scipy spsolve, default ordering':62s} {t_base:8.1f} {'':8s} {0:9.1e}")
    print(f"{'SuperLU, MMD_AT_PLUS_A ordering':62s} {t_lu:8.1f} {'':8s} {np.abs(lu - ref).max():9.1e}")
    if monai_out is None:
        print(f"{'MONAI UltrasoundConfidenceMapTransform':62s} (not installed: pip install -e '.[dev]')")
    else:
        print(f"{'MONAI UltrasoundConfidenceMapTransform (outside baseline)':62s} {t_monai:8.1f} {'':8s} "
              f"{np.abs(monai_out - ref).max():9.1e}")
    labels: dict[Ordering, str] = {"amd": "old: fixed pattern + CHOLMOD (its AMD), symbolic reused",
                                   "nd": "new: the same with the grid nested dissection"}
    for o in ("amd", "nd"):
        med, low, cpu = frames[o]
        print(f"{labels[o]:62s} {med:8.1f} {low:8.1f} {errs[o]:9.1e} {cpu:8.1f}")
    for o in ("amd", "nd"):
        print(f"{'first frame, ' + o + ' (with the symbolic analysis)':62s} {t_first[o]:8.1f}")
    for k, label in (("old", "per-frame assembly, old (edge gathers + bincount)"),
                     ("new", "per-frame assembly, new (image slices, one gather)")):
        med, low, cpu = assembly[k]
        print(f"{label:62s} {med:8.1f} {low:8.1f} {same if k == 'new' else 0.0:9.1e} {cpu:8.1f}")
    print()
    print(f"{'ordering':10s} {'nnz(L) super':>13s} {'flops super':>12s} {'nnz(L) simpl':>13s} {'flops simpl':>12s} "
          f"{'numeric med/min ms':>19s} {'solve med/min ms':>17s}")
    for o in ("amd", "nd"):
        nnz_s, fl_s = factor_stats(maps[o], 2)
        nnz_p, fl_p = factor_stats(maps[o], 0)
        print(f"{o:10s} {nnz_s:13d} {fl_s:12.3g} {nnz_p:13d} {fl_p:12.3g} "
              f"{numeric[o][0]:9.1f}/{numeric[o][1]:<9.1f} {solves[o][0]:8.1f}/{solves[o][1]:<8.1f}")
    print("(numeric and solve: CHOLMOD alone, wall median/min ms; CPU medians: "
          + ", ".join(f"{o} {numeric[o][2]:.1f} + {solves[o][2]:.1f}" for o in ("amd", "nd")) + ")")
    new = frames["nd"][0]
    old_frame = frames["amd"][0] + assembly["old"][0] - assembly["new"][0]  # AMD with the old assembly
    print(f"\nold frame (AMD + old assembly, estimated as AMD frame + assembly difference): {old_frame:.1f} ms; "
          f"new {new:.1f} ms")
    print(f"new over old: {old_frame / new:.2f}x (median); over the baseline {t_base / new:.1f}x; "
          f"goal 100 ms: {'met' if new <= 100 else 'NOT met'}")
    solver_table(image, params, args.repeats * 2, ref)


if __name__ == "__main__":
    main()
