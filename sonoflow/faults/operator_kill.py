"""SIGKILL an analysis operator at a random message, again and again: does the supervisor bring it back
per its restart policy, how fast, and what does the recording lose?

The flow is the demo's shape (a tone source, a Butterworth filter, everything recorded), with the
filter under ``restart: on-failure``. A session of our own counts the filter's outputs; after a
seeded random number of them the filter's process gets SIGKILL, and the time from the kill to the
restarted instance's liveliness token is the restart time (the launcher's reap poll, its backoff,
the zygote's fork, the operator's setup). After a graceful stop the recording must read complete;
every source stamp the filter never answered is a lost message, every stamp answered twice is one
its killed instance had handled but not acknowledged (sim time re-sends those).
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sonoflow.faults import ScenarioResult
from sonoflow.faults.rig import KeyCount, RunningFlow, ScenarioError, percentile, running_flow

NAME = "operator-kill"
KILLS = {"quick": 3, "full": 20}
RESTART_TARGET_S = 1.0
SEED = 13
QUEUE_SIZE = 16
"""The filter's input window: in sim time at most this many messages are in flight to it."""

FLOW = """\
flow: {name}
seed: {seed}
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {{duration_s: 600.0, width: 32, height: 24}}
    inputs: {{frame_tick: timer/hz/30, sample_tick: timer/ms/4}}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    config: {{cutoff_hz: 5.0, sample_rate_hz: 250.0, order: 4}}
    inputs: {{signal: {{source: source/signal, queue_size: {queue}}}}}
    restart: {{policy: on-failure, max: {kills}, backoff_s: 0.0}}
"""


def torch_import_s() -> float:
    """Seconds a fresh interpreter takes to import torch: what a torch operator's restart would add
    without the zygote (which imports the flow's modules once, before any fork)."""
    code = "import time; t = time.perf_counter(); import torch; print(time.perf_counter() - t)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False)
    try:
        return float(out.stdout.strip())
    except ValueError:
        return float("nan")


VARIANT_KILLS = {"quick": 1, "full": 3}
"""Kills in each variant pass (a fresh interpreter per restart; a wall flow), reported as figures."""


@dataclass
class _Pass:
    """One flow, ``kills`` SIGKILLs of its filter: what was measured and what went wrong."""

    restart_s: list[float] = field(default_factory=list)
    exit_seen_s: list[float] = field(default_factory=list)
    restarted_logged: int = 0
    figures: dict[str, float | int | str] = field(default_factory=dict)


def _kill_pass(kills: int, rng: np.random.Generator, run_args: tuple[str, ...], problems: list[str],
               tag: str = "") -> _Pass:
    name = f"faultkill{os.getpid()}{tag}"
    out = _Pass()
    with tempfile.TemporaryDirectory(prefix="sonoflow-faults-") as tmp:
        workdir = Path(tmp)
        rec = workdir / "rec.mcap"
        text = FLOW.format(name=name, seed=SEED, kills=kills, queue=QUEUE_SIZE)
        with running_flow(workdir, name, text, "--record", str(rec), "--grace", "2", *run_args) as flow:
            outputs = KeyCount()
            flow.subscribe(f"{name}/filter/filtered", outputs.on_sample)
            if flow.wait_token("filter", alive=True, after_s=0.0, timeout_s=90) is None:
                raise ScenarioError(f"the filter never became ready: {flow.log()[-2000:]}")
            for index in range(kills):
                target = outputs.count + int(rng.integers(20, 200))
                if not outputs.wait_for(target, 60):
                    problems.append(f"kill {index + 1}: the filter stopped emitting at {outputs.count} outputs")
                    break
                killed = _kill(flow, "filter")
                if killed is None:
                    problems.append(f"kill {index + 1}: no filter process to kill")
                    break
                t_kill, pid = killed
                gone = flow.wait_token("filter", alive=False, after_s=t_kill, timeout_s=30)
                ready = flow.wait_token("filter", alive=True, after_s=gone or t_kill, timeout_s=60)
                if ready is None:
                    problems.append(f"kill {index + 1}: the filter was not restarted within 60 s")
                    break
                if gone is not None:
                    out.exit_seen_s.append(gone - t_kill)
                out.restart_s.append(ready - t_kill)
                if flow.pid_of("filter") == pid:
                    problems.append(f"kill {index + 1}: the same pid {pid} is still the filter")
            if not outputs.wait_for(outputs.count + 20, 60):
                problems.append("the last restarted filter emitted nothing")
            code = flow.stop()
            log = flow.log()
        out.restarted_logged = log.count("[filter] restarting (restart ")
        if code != 0:
            problems.append(f"the run exited {code} (expected 0: the last filter instance ended well)")
        if out.restarted_logged != len(out.restart_s):
            problems.append(f"the launcher says it restarted the filter {out.restarted_logged} times, "
                            f"we saw {len(out.restart_s)}")
        out.figures = _recording_figures(rec, name, problems, bound_lost=not run_args or "--no-zygote" in run_args)
    return out


def run(profile: str = "quick", *, measure_torch: bool = True, variants: bool = True) -> ScenarioResult:
    kills = KILLS[profile]
    rng = np.random.default_rng(SEED)
    result = ScenarioResult(
        scenario=NAME,
        injected=f"SIGKILL of the filter (Butterworth, restart on-failure, backoff 0) at a seeded random "
                 f"output message, {kills} times in a sim flow"
                 + (f"; {VARIANT_KILLS[profile]} more each without the zygote and in a wall flow" if variants else ""),
        reaction="",
    )
    main = _kill_pass(kills, rng, (), result.problems)
    restart_s = main.restart_s
    figures: dict[str, float | int | str] = {
        "kills": len(restart_s),
        "restarts logged": main.restarted_logged,
        "kill→token gone max (s)": round(max(main.exit_seen_s, default=float("nan")), 3),
        "kill→ready median (s)": round(percentile(restart_s, 0.5), 3),
        "kill→ready max (s)": round(max(restart_s, default=float("nan")), 3),
        **main.figures,
    }
    worst = max(restart_s, default=float("inf"))
    figures[f"target restart ≤ {RESTART_TARGET_S:g} s"] = (
        f"{'pass' if worst <= RESTART_TARGET_S else 'FAIL'} (max {worst:.3f} s)")
    if variants:
        # Measured, not judged: what the zygote saves, and what a wall flow loses while the filter is down.
        side: list[str] = []
        plain = _kill_pass(VARIANT_KILLS[profile], rng, ("--no-zygote",), side, tag="p")
        figures["no zygote: kill→ready max (s)"] = round(max(plain.restart_s, default=float("nan")), 3)
        wall = _kill_pass(VARIANT_KILLS[profile], rng, ("--clock", "wall"), side, tag="w")
        figures["wall: kill→ready max (s)"] = round(max(wall.restart_s, default=float("nan")), 3)
        figures["wall: lost stamps"] = wall.figures.get("lost stamps", "?")
        figures["wall: lost (ms of stamps)"] = wall.figures.get("lost (ms of stamps)", "?")
        figures["wall: recording complete"] = wall.figures.get("recording complete", "?")
        if side:
            figures["variant problems"] = "; ".join(side)
    if measure_torch:
        figures["torch import, fresh interpreter (s)"] = round(torch_import_s(), 2)
    result.figures = figures
    result.ok = not result.problems
    result.reaction = (
        f"restarted {len(restart_s)}/{kills} times (pids new each time); recording "
        f"{'complete' if figures.get('recording complete') == 'yes' else 'NOT complete'}; "
        f"{figures.get('lost stamps', '?')} source stamps lost, {figures.get('stamps handled twice', '?')} "
        f"handled twice (re-sent after the kill)"
        + (f"; in a wall flow {figures['wall: lost stamps']} stamps lost while the filter was down"
           if variants else "")
    )
    return result


def _kill(flow: RunningFlow, operator: str) -> tuple[float, int] | None:
    pid = flow.pid_of(operator)
    if pid is None:
        return None
    t_kill = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    return t_kill, pid


def _recording_figures(rec: Path, ns: str, problems: list[str], *, bound_lost: bool = True
                       ) -> dict[str, float | int | str]:
    """What the recording kept: complete or not, lost and repeated source stamps, the recorded gap.
    ``bound_lost``: sim time, where only the in-flight window may be lost (a wall flow loses what
    came while the filter was down)."""
    from sonoflow.errors import SonoflowError
    from sonoflow.mcapio import read_recording

    try:
        recording = read_recording(rec)
        source = [m.publish_time_ns for m in recording.messages(keys=[f"{ns}/source/signal"])]
        filtered = [m.publish_time_ns for m in recording.messages(keys=[f"{ns}/filter/filtered"])]
        sequences = [m.sequence for m in recording.messages(keys=[f"{ns}/filter/filtered"])]
    except (OSError, SonoflowError) as exc:
        problems.append(f"the recording does not read: {exc}")
        return {"recording complete": "no"}
    if not recording.complete:
        problems.append(f"the recording is not complete: {recording.note}")
    lost = sorted(set(source) - set(filtered))
    twice = len(filtered) - len(set(filtered))
    instances = 1 + sum(1 for a, b in itertools.pairwise(sequences) if b <= a)
    missed_meta = recording.metadata.get("sonoflow.missed", {}).get(f"{ns}/filter/filtered", "?")
    period_ns = int(np.median(np.diff(sorted(set(source))))) if len(set(source)) > 1 else 0
    kills = instances - 1
    if bound_lost and len(lost) > max(kills, 1) * QUEUE_SIZE:
        problems.append(f"{len(lost)} source stamps were never filtered: more than the {QUEUE_SIZE} in flight "
                        f"per kill")
    return {
        "recording complete": "yes" if recording.complete else "no",
        "source messages": len(source),
        "lost stamps": len(lost),
        "lost (ms of stamps)": round(len(lost) * period_ns / 1e6, 1),
        "stamps handled twice": twice,
        "filter instances in recording": instances,
        "recorded missed (metadata)": missed_meta,
    }
