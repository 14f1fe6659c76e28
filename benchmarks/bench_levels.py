"""Level counting, signal side: the cost per message of the live chains and of the fusion's networks.

1. Force chain per wrench: ours (``ForceChain``: two primed 2nd-order sections in plain floats)
   beside the baseline of calling ``scipy.signal.sosfilt`` per message with the state carried
   (``zi``), both filters, and beside refiltering the whole sweep so far per message (what a
   stateless operator would do; measured at the sweep's end, 1,000 samples in).
2. ``ForceProcessor`` per message through the harness (pose pairing, chain, spatial resampling,
   messages built), on a synthetic 100 Hz sweep; ``ProbabilityProcessor`` likewise at 30 Hz.
3. MS-TCN (3 stages x 9 layers, 32 channels) inference on a 250-sample sweep: ours (the dilated
   convolutions as one 1x1 convolution over three shifted copies) beside torch's ``Conv1d`` with
   ``dilation`` (same weights, same output), 1 thread and the default thread count.
4. ``LevelFusion`` per live update (a new grid point) with the CPD and with the TCN.

Run from the repository root: ``python benchmarks/bench_levels.py [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import torch
from scipy import signal

from benchmarks.procfs import cpu_model
from operators.levels.force import ForceChain, process_force
from operators.levels.ops import ForceProcessor, LevelFusion, ProbabilityProcessor
from operators.levels.synthetic import jittered_tips, synthetic_sweep, synthetic_truth
from operators.levels.tcn import MultiStageTcn, TcnArchitecture, save_tcn
from sonoflow.harness import run_operator
from sonoflow.messages import Point, Pose, PoseStamped, Quaternion, Sample, Vector3, Wrench, WrenchStamped, header


def best_of(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall time of ``fn`` in seconds."""
    return paired([fn], repeats)[0]


def paired(fns: list[Callable[[], Any]], repeats: int) -> list[float]:
    """Median wall time of each of ``fns`` (s), called in turn so that a load that comes and goes on
    a shared machine falls on all of them alike."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, out in zip(fns, times, strict=True):
            t = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t)
    return [float(np.median(t)) for t in times]


def scipy_per_message(x: np.ndarray) -> None:
    lo = signal.butter(2, 0.05, fs=100.0, output="sos")
    sm = signal.butter(2, 0.3, fs=100.0, output="sos")
    zi_lo = signal.sosfilt_zi(lo) * x[0]
    zi_sm: np.ndarray | None = None
    for v in x:
        d, zi_lo = signal.sosfilt(lo, [v], zi=zi_lo)
        r = v - d[0]
        if zi_sm is None:
            zi_sm = signal.sosfilt_zi(sm) * r
        _, zi_sm = signal.sosfilt(sm, [r], zi=zi_sm)


def messages(sweep: Any) -> tuple[list[tuple[str, Any]], list[tuple[str, Any]]]:
    q = Quaternion(x=0.0, y=1.0, z=0.0, w=0.0)
    poses = [("probe_pose", PoseStamped(header=header(int(t), "patient"), pose=Pose(
        position=Point(x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=q)))
        for t, p in zip(sweep.pose_stamps_ns, sweep.positions_m, strict=True)]
    force: list[tuple[str, Any]] = []
    for pose, f in zip(poses, sweep.force_n, strict=True):
        force += [pose, ("wrench", WrenchStamped(header=pose[1].header, wrench=Wrench(
            force=Vector3(x=0.0, y=float(f), z=10.0), torque=Vector3(x=0.0, y=0.0, z=0.0))))]
    probs = [("probability", Sample(header=header(int(t), "patient"), value=float(v)))
             for t, v in zip(sweep.frame_stamps_ns, sweep.probability, strict=True)]
    return force, poses + probs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    r = args.repeats
    print(f"CPU: {cpu_model()}; torch {torch.__version__}, {torch.get_num_threads()} threads by default")
    rows: list[tuple[str, str, float, str]] = []

    # 1. the chain per wrench
    x = 3.0 + np.random.default_rng(0).normal(0, 0.3, 1000)

    def ours() -> None:
        chain = ForceChain(100.0)
        for v in x:
            chain.step(v)

    t_ours, t_scipy, t_refilter = paired([ours, lambda: scipy_per_message(x),
                                          lambda: process_force(x, 100.0, zero_phase=False)], r)
    rows.append(("force chain per wrench", "ours: ForceChain.step", t_ours / x.size * 1e6, "us"))
    rows.append(("", "baseline: scipy sosfilt per message (zi carried)", t_scipy / x.size * 1e6, "us"))
    rows.append(("", "baseline: refilter the sweep so far (at 1000 samples)", t_refilter * 1e6, "us"))

    # 2. the processors per message
    truth = synthetic_truth(jittered_tips(3))
    sweep = synthetic_sweep(truth, seed=1)
    force_msgs, prob_msgs = messages(sweep)
    t_force = best_of(lambda: run_operator(ForceProcessor, force_msgs), max(1, r // 2))
    rows.append(("ForceProcessor per message", f"harness, {len(force_msgs)} messages (pose + wrench)",
                 t_force / len(force_msgs) * 1e6, "us"))
    t_prob = best_of(lambda: run_operator(ProbabilityProcessor, prob_msgs), max(1, r // 2))
    rows.append(("ProbabilityProcessor per message", f"harness, {len(prob_msgs)} messages",
                 t_prob / len(prob_msgs) * 1e6, "us"))

    # 3. TCN inference on 250 samples
    torch.manual_seed(0)
    model = MultiStageTcn(TcnArchitecture(in_channels=2)).eval()
    inp = torch.randn(1, 2, 250)

    def reference(x_in: torch.Tensor) -> torch.Tensor:
        """The same network with torch's dilated Conv1d (what the layer would be written as)."""
        from torch.nn import functional as F

        outputs, out = [], x_in
        for k, stage in enumerate(model.stages):
            h = stage.conv_in(out if k == 0 else F.softmax(out, dim=1))
            for layer in stage.layers:
                h = h + layer.conv_1x1(F.relu(layer.conv_dilated(h)))
            out = stage.conv_out(h)
            outputs.append(out)
        return torch.stack(outputs)

    default_threads = torch.get_num_threads()
    for threads in sorted({1, default_threads}):
        torch.set_num_threads(threads)
        with torch.inference_mode():
            ref_out, our_out = reference(inp), model(inp)
            err = float((ref_out - our_out).abs().max())
            t_model, t_ref = paired([lambda: model(inp), lambda: reference(inp)], r * 4)
            rows.append((f"MS-TCN, 250 samples, {threads} thread(s)", "ours: unfolded dilated conv", t_model * 1e3,
                         "ms"))
            rows.append(("", f"baseline: torch Conv1d(dilation) (max diff {err:.1e})", t_ref * 1e3, "ms"))
    torch.set_num_threads(default_threads)

    # 4. the fusion per live update
    force_out = run_operator(ForceProcessor, force_msgs)
    prob_out = run_operator(ProbabilityProcessor, prob_msgs)
    fusion_in = [("force", m) for p, m in force_out if p == "spatial"]
    fusion_in += [("probability", m) for p, m in prob_out if p == "spatial"]
    fusion_in += [("force_final", m) for p, m in force_out if p == "final"]
    fusion_in += [("probability_final", m) for p, m in prob_out if p == "final"]
    updates = len({m.index for p, m in force_out if p == "spatial"} & {m.index for p, m in prob_out if p == "spatial"})
    t_cpd = best_of(lambda: run_operator(LevelFusion, fusion_in), max(1, r // 2))
    rows.append(("LevelFusion per live update", f"CPD, fusion, {updates} updates + final", t_cpd / updates * 1e3,
                 "ms"))
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        weights = Path(tmp) / "fusion.pt"
        save_tcn(model, weights, signals="fusion")
        cfg = {"method": "tcn", "weights": str(weights)}
        t_tcn = best_of(lambda: run_operator(LevelFusion, fusion_in, config=cfg), 1)
    rows.append(("", f"TCN, fusion, {updates} updates + final (untrained weights)", t_tcn / updates * 1e3, "ms"))

    width = max(len(a) for a, *_ in rows)
    wide = max(len(b) for _, b, *_ in rows)
    for a, b, v, unit in rows:
        print(f"{a:<{width}}  {b:<{wide}}  {v:10.2f} {unit}")


if __name__ == "__main__":
    main()
