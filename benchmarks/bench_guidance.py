"""The injection-guidance flow's short profile as a multiple of real time, per stage, beside the plain
rig sweep over the same simulated duration, in one run.

    python benchmarks/bench_guidance.py [--seed 3] [--skip-baseline]
    python benchmarks/bench_guidance.py --frames-only [--repeats 20]

Method: ``sonoflow run flows/injection_guidance.yaml`` with docs/guidance.md's short profile
(target L4-L5, a 110 mm transverse sweep, 24 mm sagittal sweeps at 8 mm/s; the integration test's
until it was shortened further) at ``--rate max``, recorded. Wall s is the command's own (process start to exit,
so operator start-up is in it); "flow wall" is the recording's first to last receive time
(``log_time``), the flow's running part. Simulated s is the summary's ``sim_time_s``. Per stage:
simulated s from the summary's ``stages``, wall s from the receive times of the first
``guidance/planner/stage`` message of each stage and the next. CPU s: user + system of all the
command's processes (``RUSAGE_CHILDREN``: the launcher waits for its operators).

Baseline: ``flows/rig_sweep.yaml`` (planner, robot, emulator; no classifiers, no count, no facets),
the same seed, a 110 mm transverse sweep at 20 mm/s held at its end so that its simulated time is
the guidance run's, also at ``--rate max`` and recorded. The difference is what the guidance's
operators (level count in the planner, two classifiers, the summary, the extra recorded keys) cost
on top of the rig. The machine is shared: read the figures beside each other, not alone.

``--frames-only``: per sagittal frame, in-process through the harness's host (no Zenoh), the
enhancer of flows/facet_igtl.yaml (``operators.facets.enhanced_op.FacetEnhancer``: bone map, U-Net,
scan conversion and enhancement) on a facet frame and on a frame it only scan-converts, beside the
facet frame classifier the guidance flow already runs on every such frame (the baseline); one
torch thread, the rig frame of ``operators.facets.enhanced_figure.rig_example``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.procfs import cpu_model
from sonoflow.mcapio import read_recording
from sonoflow.messages import decode

ROOT = Path(__file__).resolve().parents[1]
SONOFLOW = [sys.executable, "-m", "sonoflow.cli"]
SHORT = ["--set", "planner.target=L4-L5", "--set", "planner.length_mm=110", "--set",
         "planner.sagittal_length_mm=24", "--set", "planner.sagittal_speed_mm_s=8"]
BASELINE_LENGTH_MM, BASELINE_SPEED_MM_S = 110.0, 20.0


def run_timed(args: list[str], timeout_s: float) -> tuple[float, float, str]:
    """(wall s, CPU s of the children, output) of one ``sonoflow`` command; fails loudly on an error."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    result = subprocess.run([*SONOFLOW, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout_s,
                            check=False)
    wall_s = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if result.returncode != 0:
        raise SystemExit(f"sonoflow {' '.join(args)} failed ({result.returncode}):\n{result.stderr[-3000:]}")
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall_s, cpu_s, result.stdout + result.stderr


def recording_span(path: Path, sim_key: str) -> tuple[float, float, int]:
    """(receive-time span s of all messages, stamp span s of ``sim_key``, messages) of a recording. The
    simulated time is read from one key of the rig (the robot's pose, 100 Hz): the runtime's status
    keys carry wall-clock stamps."""
    logs, stamps, n = [], [], 0
    for m in read_recording(path).messages():
        logs.append(m.log_time_ns)
        if m.key == sim_key:
            stamps.append(m.publish_time_ns)
        n += 1
    return (max(logs) - min(logs)) / 1e9, (max(stamps) - min(stamps)) / 1e9, n


def stage_wall_s(path: Path) -> dict[str, float]:
    """Receive time (s from the first stage message) at which each stage was first seen."""
    first: dict[str, float] = {}
    t0: int | None = None
    for m in read_recording(path).messages(keys=["guidance/planner/stage"]):
        t0 = m.log_time_ns if t0 is None else t0
        stage = str(decode(m.payload, m.msgtype).stage)
        first.setdefault(stage, (m.log_time_ns - t0) / 1e9)
    return first


def frames_only(repeats: int) -> None:
    """Per-frame cost of the enhancer and of the facet classifier (baseline), median and minimum ms."""
    import statistics

    import torch

    from operators.facets.enhanced_figure import rig_example
    from operators.facets.enhanced_op import FacetEnhancer
    from operators.guidance.facet_ops import FacetFrameClassifier
    from sonoflow.host import OperatorHost
    from sonoflow.messages import Sample, header, image_from_array

    torch.set_num_threads(1)
    ex = rig_example()
    rows = []
    cases = [("facet classifier (baseline)", FacetFrameClassifier, {}, None),
             ("enhancer, facet frame", FacetEnhancer, {}, 0.9),
             ("enhancer, no facet (scan conversion only)", FacetEnhancer, {}, 0.1)]
    for name, cls, config, facet in cases:
        host = OperatorHost(cls, operator_id="op", config=config, seed=0, wired_inputs=list(cls.inputs),
                            timer_inputs=[])
        host.setup()
        times = []
        for k in range(repeats + 1):
            stamp_ns = (k + 1) * 77_000_000
            info = type(ex.info)(**{**{f: getattr(ex.info, f) for f in ex.info.__dataclass_fields__},
                                    "header": header(stamp_ns, "probe")})
            msgs: list[tuple[str, object]] = [("image_info", info)]
            if "probe_pose" in cls.inputs:
                pose = type(ex.pose_msg)(header=header(stamp_ns, "patient"), pose=ex.pose_msg.pose)
                msgs.insert(0, ("probe_pose", pose))
            if facet is not None:
                msgs.append(("facet", Sample(header=header(stamp_ns, "probe"), value=facet)))
            image = image_from_array(ex.frame, stamp_ns=stamp_ns, frame_id="probe")
            for port, msg in msgs:
                host.push(port, msg)
            start = time.perf_counter()
            host.push("image", image)
            for port in cls.inputs:  # release the frame from the stamp merge
                host.advance(port, stamp_ns + 1)
            if k:  # the first frame warms up (allocations, caches)
                times.append((time.perf_counter() - start) * 1000)
        host.stop()
        rows.append((name, statistics.median(times), min(times)))
    print(f"CPU: {cpu_model()}; one torch thread; frame {ex.frame.shape[0]} x {ex.frame.shape[1]} "
          f"(samples x lines), {repeats} frames each")
    print()
    print("| per sagittal frame | median ms | min ms |")
    print("|---|---|---|")
    for name, med, low in rows:
        print(f"| {name} | {med:.1f} | {low:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--skip-baseline", action="store_true")
    parser.add_argument("--timeout-s", type=float, default=1800)
    parser.add_argument("--frames-only", action="store_true")
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    if args.frames_only:
        frames_only(args.repeats)
        return
    rows: list[tuple[str, float, float, float, float, float, int]] = []
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        rec, summary_path = Path(tmp) / "guidance.mcap", Path(tmp) / "summary.json"
        wall_s, cpu_s, _ = run_timed(["run", "flows/injection_guidance.yaml", *SHORT, "--seed", str(args.seed),
                                      "--rate", "max", "--record", str(rec), "--summary", str(summary_path)],
                                     args.timeout_s)
        summary = json.loads(summary_path.read_text())
        sim_s = float(summary["sim_time_s"])
        flow_wall_s, pose_sim_s, n = recording_span(rec, "guidance/robot/probe_pose")
        rows.append(("guidance, short profile", wall_s, flow_wall_s, sim_s, cpu_s, sim_s / flow_wall_s, n))
        stages = summary["stages"]
        seen = stage_wall_s(rec)
        if not args.skip_baseline:
            base_rec = Path(tmp) / "rig.mcap"
            sweep_s = BASELINE_LENGTH_MM / BASELINE_SPEED_MM_S
            hold_s = max(0.5, sim_s - sweep_s - 1.0)  # ~1 s of approach before the sweep; measured below
            b_wall, b_cpu, _ = run_timed(["run", "flows/rig_sweep.yaml", "--seed", str(args.seed), "--rate", "max",
                                          "--set", f"planner.length_mm={BASELINE_LENGTH_MM}",
                                          "--set", f"planner.speed_mm_s={BASELINE_SPEED_MM_S}",
                                          "--set", f"planner.hold_s={hold_s:.2f}", "--record", str(base_rec)],
                                         args.timeout_s)
            b_flow_wall, b_sim, b_n = recording_span(base_rec, "rig/robot/probe_pose")
            rows.append(("rig sweep (baseline)", b_wall, b_flow_wall, b_sim, b_cpu, b_sim / b_flow_wall, b_n))
    print(f"CPU: {cpu_model()}; seed {args.seed}; guidance outcome {summary['outcome']}; its robot pose spans "
          f"{pose_sim_s:.2f} s of stamps (the summary: {sim_s:.2f} s); load average {load_before:.1f} at the "
          f"start, {os.getloadavg()[0]:.1f} at the end")
    print()
    print("| flow | wall s | flow wall s | simulated s | CPU s (all processes) | real-time factor (sim / flow wall) "
          "| recorded messages |")
    print("|---|---|---|---|---|---|---|")
    for name, w, fw, s, c, rtf, msgs in rows:
        print(f"| {name} | {w:.1f} | {fw:.1f} | {s:.2f} | {c:.1f} | {rtf:.3f} | {msgs} |")
    print()
    print("| stage | simulated s | wall s | real-time factor |")
    print("|---|---|---|---|")
    for k, stage in enumerate(stages[:-1]):  # the last ("done" or "failed") has no duration
        name = str(stage["stage"])
        nxt = stages[k + 1]["stage"]
        sim_d = float(stages[k + 1]["start_s"]) - float(stage["start_s"])
        wall_d = (seen[nxt] - seen[name]) if (nxt in seen and name in seen) else float("nan")
        rtf = sim_d / wall_d if wall_d and wall_d == wall_d and wall_d > 0 else float("nan")
        print(f"| {name} | {sim_d:.2f} | {wall_d:.1f} | {rtf:.3f} |")


if __name__ == "__main__":
    main()
