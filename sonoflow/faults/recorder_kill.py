"""SIGKILL the recorder mid-run, once per run: how much does ``sonoflow recover`` get back?

The recorder finishes a chunk by size or by age (50 ms of receive time) and writes every sample to
its side journal as it arrives, so a killed recorder should lose only what had not reached it. A
session of our own subscribes to the source's key beside the recorder; at the kill (after a
seeded random number of messages) the newest stamp it has seen is what the recording could at best
hold. ``sonoflow recover`` (the real command) rewrites the cut file; the loss is that stamp minus
the newest recovered one, in ms of stamps.

Where a loss comes from: ``unsaved`` is the wall time from the newest saved message's receive time
(its MCAP log time, stamped in the recorder's Zenoh callback) to the kill. The open chunk accounts
for at most the age limit of it; anything beyond is the writer's backlog (received, queued, not yet
written). The recorder's side journal (mcapio.Journal) holds both, and ``recover`` merges it;
"from the journal" counts the messages only it had.
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from sonoflow.faults import ScenarioResult
from sonoflow.faults.rig import REPO, KeyCount, ScenarioError, percentile, running_flow, sonoflow_argv

NAME = "recorder-kill"
KILLS = {"quick": 3, "full": 20}
LOSS_TARGET_MS = 100.0
SEED = 14

FLOW = """\
flow: {name}
seed: {seed}
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {{duration_s: 600.0, width: 64, height: 48}}
    inputs: {{frame_tick: timer/hz/30, sample_tick: timer/ms/4}}
"""


def run(profile: str = "quick") -> ScenarioResult:
    kills = KILLS[profile]
    rng = np.random.default_rng(SEED)
    result = ScenarioResult(
        scenario=NAME,
        injected=f"SIGKILL of the recorder after a seeded random number of source messages, once per run, "
                 f"{kills} runs; then `sonoflow recover`",
        reaction="",
    )
    lost_ms: list[float] = []
    lost_messages: list[int] = []
    unsaved_ms: list[float] = []
    from_journal: list[float] = []
    recovered_runs = 0
    for index in range(kills):
        outcome = _one_run(index, int(rng.integers(150, 600)), result.problems)
        if outcome is not None:
            recovered_runs += 1
            lost_ms.append(outcome[0])
            lost_messages.append(outcome[1])
            unsaved_ms.append(outcome[2])
            from_journal.append(float(outcome[3]))
    worst = max(lost_ms, default=float("nan"))
    result.figures = {
        "runs": kills,
        "recovered complete": recovered_runs,
        "lost median (ms of stamps)": round(percentile(lost_ms, 0.5), 1),
        "lost max (ms of stamps)": round(worst, 1),
        "lost max (messages on the 250 Hz key)": max(lost_messages, default=0),
        "unsaved at the kill median (ms wall)": round(percentile(unsaved_ms, 0.5), 1),
        "unsaved at the kill max (ms wall)": round(max(unsaved_ms, default=float("nan")), 1),
        "from the journal median (messages on the 250 Hz key)": round(percentile(from_journal, 0.5), 1),
        "lost per run (ms)": " ".join(f"{v:.0f}" for v in lost_ms),
        "unsaved per run (ms)": " ".join(f"{v:.0f}" for v in unsaved_ms),
        f"target loss ≤ {LOSS_TARGET_MS:g} ms": f"{'pass' if worst <= LOSS_TARGET_MS else 'FAIL'} (max {worst:.1f} ms)",
    }
    result.ok = not result.problems and recovered_runs == kills
    result.reaction = (f"run ended as failed ({'every time' if recovered_runs == kills else 'see problems'}); "
                       f"the cut file read as truncated; recover wrote a complete file {recovered_runs}/{kills} times")
    return result


def _one_run(index: int, after_messages: int, problems: list[str]) -> tuple[float, int, float, int] | None:
    """One flow, one kill; (ms of stamps lost, messages lost, ms of wall time unsaved at the kill,
    messages of the key only the journal had) or None with a problem noted."""
    from sonoflow.errors import SonoflowError
    from sonoflow.mcapio import journal_paths, read_recording
    from sonoflow.messages import stamp_ns_from_cdr

    name = f"faultrec{os.getpid()}x{index}"
    key = f"{name}/source/signal"
    with tempfile.TemporaryDirectory(prefix="sonoflow-faults-") as tmp:
        workdir = Path(tmp)
        rec, fixed = workdir / "cut.mcap", workdir / "fixed.mcap"
        with running_flow(workdir, name, FLOW.format(name=name, seed=index), "--record", str(rec),
                          "--grace", "1") as flow:
            seen = KeyCount()
            flow.subscribe(key, seen.on_sample)
            if not seen.wait_for(after_messages, 90):
                raise ScenarioError(f"run {index + 1}: only {seen.count} source messages came: {flow.log()[-2000:]}")
            pid = flow.recorder_pid()
            if pid is None:
                problems.append(f"run {index + 1}: no recorder process")
                return None
            with seen.cond:
                os.kill(pid, signal.SIGKILL)
                kill_ns = time.time_ns()
                last_payload, seen_count = seen.payload, seen.count
            code = flow.stop()
            log = flow.log()
        if code == 0 or "[_recorder] failed (exit code -9)" not in log:
            problems.append(f"run {index + 1}: the launcher did not report the killed recorder (exit {code})")
        try:
            cut = read_recording(rec)
            if cut.complete:
                problems.append(f"run {index + 1}: the cut file claims to be complete")
            if not journal_paths(rec):
                problems.append(f"run {index + 1}: no journal beside the cut file")
            in_chunks = sum(1 for _ in cut.messages(keys=[key]))
            out = subprocess.run(sonoflow_argv("recover", str(rec), "--out", str(fixed)), cwd=REPO,
                                 capture_output=True, text=True, timeout=120, check=False)
            if out.returncode != 0:
                problems.append(f"run {index + 1}: recover failed: {out.stderr[-500:]}")
                return None
            recovered = read_recording(fixed)
            saved = list(recovered.messages(keys=[key]))
            stamps = [m.publish_time_ns for m in saved]
            msgtype = recovered.channels.get(key, "")
        except (OSError, SonoflowError) as exc:
            problems.append(f"run {index + 1}: {exc}")
            return None
        if not recovered.complete or not stamps:
            problems.append(f"run {index + 1}: recovered file complete={recovered.complete}, {len(stamps)} messages")
            return None
        last_seen_ns = stamp_ns_from_cdr(last_payload, msgtype) if msgtype else None
        if last_seen_ns is None:
            problems.append(f"run {index + 1}: the last message seen has no stamp")
            return None
        unsaved_ms = (kill_ns - max(m.log_time_ns for m in saved)) / 1e6
        return (max(0.0, (last_seen_ns - max(stamps)) / 1e6), max(0, seen_count - len(stamps)), unsaved_ms,
                len(saved) - in_chunks)

