"""SIGKILL with the robot in the loop: the commander (the sweep planner) again and again, and an
analysis operator that is not the commander, in a recorded wall flow.

Commander: the planner runs under ``restart: on-failure`` (backoff 0) and ``late_ticks: skip``;
after a seeded random number of its commands it gets SIGKILL. The robot must hold on its own (the
commands went stale), press inside 2-15 N while it holds, and follow the restarted planner's
commands again: the sweep resumes (from its start: the planner keeps no state across a restart, so
the robot moves back there at its speed limit). Read from the recording in stamps, like
operator-stop (sonoflow.faults.robot_trace): a robot slower than real time shows its hold as late
in wall time as it runs behind, but at its true place in its own stamps. A silence longer than the
robot's 1 s retract timer (a restart slower than that) makes it retract instead, and a retracted
robot stays retracted until reset: reported, not hidden.

Analysis operator: the force processor (``operators.levels.ops:ForceProcessor``, on the robot's
wrench and pose, ``restart: on-failure``) gets SIGKILL while the robot tracks. Nothing of the
robot's control depends on it, so the robot must not hold because of it and its force must stay
inside 2-15 N; a hold in that window counts against the kill unless the planner had itself been
silent past the stale limit then (this machine deschedules it at times: those holds are the
commander's, and are counted apart).
"""

from __future__ import annotations

import os
import signal
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sonoflow.faults import ScenarioResult
from sonoflow.faults.operator_stop import (
    CATCH_UP_S,
    FIRST_FAULT_AFTER,
    SETTLE_MS,
    STALE_AFTER_MS,
    START_S,
    _dropped,
    _skipped_ticks,
    _watch,
    wall_rig_flow,
)
from sonoflow.faults.rig import RunningFlow, ScenarioError, percentile, running_flow
from sonoflow.faults.robot_trace import (
    FORCE_BAND_N,
    HoldReading,
    RobotTrace,
    check_hold,
    command_gaps,
    hold_figures,
    holds_in,
    overall,
    per_fault_text,
    read_hold,
    read_trace,
    seen,
    span_text,
)

NAME = "commander-kill"
KILLS = {"quick": 2, "full": 20}
ANALYSIS_KILLS = {"quick": 1, "full": 5}
MAX_FLOWS = {"quick": 1, "full": 6}
"""Flows a profile may start for its kills: a kill whose silence outlasts the robot's retract timer
retracts it for good (until reset), so the next kills need a fresh flow."""
SEED = 17
RESTART_TARGET_S = 1.0
WINDOW_MS = 1000.0
"""How long after an analysis kill the robot's holds and force are read (stamps): the force
processor's restart (about 0.5 s here) and then some."""
RESUMED_COMMANDS = 30
"""Commands the restarted planner must send (0.3 s at 100 Hz) before the next kill: the robot is
tracking again by then, in its own stamps, and the sweep has resumed."""
RETRACT_AFTER_MS = 1000.0
"""The robot's retract timer (its default): stale this long after the hold, it retracts."""
TICK_MS = 10.0
RETRACT_SILENCE_MS = STALE_AFTER_MS + RETRACT_AFTER_MS
"""A commander silent longer than this (in stamps) makes the robot retract, give or take a tick:
it holds a physics step after the stale limit and retracts RETRACT_AFTER_MS later, but takes a
command a tick before its stamp (commands merge before the tick of the same stamp), so a silence of
1090 ms still ended in tracking, and one of 1100 ms or more retracts."""

ANALYSIS = """\
  - id: force
    use: operators.levels.ops:ForceProcessor
    config: {{smooth_cutoff_hz: 1.0}}
    inputs: {{wrench: robot/wrench, probe_pose: robot/probe_pose}}
    restart: {{policy: on-failure, max: {max}, backoff_s: 0.0}}
"""


def flow_text(name: str, kills: int, analysis_kills: int) -> str:
    return wall_rig_flow(
        name,
        planner_extra=f"    restart: {{policy: on-failure, max: {kills}, backoff_s: 0.0}}\n",
        extra=ANALYSIS.format(max=analysis_kills) if analysis_kills else "",
    )


PARTS = ("commander", "analysis")


def run(profile: str = "quick", parts: tuple[str, ...] = PARTS) -> ScenarioResult:
    """The scenario in one flow; ``parts`` leaves out the commander's or the analysis operator's
    kills (the tests run them in flows of their own, each short)."""
    kills = KILLS[profile] if "commander" in parts else 0
    analysis_kills = ANALYSIS_KILLS[profile] if "analysis" in parts else 0
    rng = np.random.default_rng(SEED)
    injected = []
    if kills:
        injected.append(f"SIGKILL of the planner commanding the robot (restart on-failure, backoff 0, "
                        f"late_ticks: skip) at a seeded random command, {kills} times")
    if analysis_kills:
        injected.append(f"SIGKILL of the force processor (not the commander) {analysis_kills} times")
    result = ScenarioResult(scenario=NAME, injected="; ".join(injected) + " in a recorded wall flow", reaction="")
    segments: list[_Measured] = []
    with tempfile.TemporaryDirectory(prefix="sonoflow-faults-") as tmp:
        left = kills
        for segment in range(MAX_FLOWS[profile]):
            # A retracted robot stays so until reset: the kills go on in a fresh flow.
            measured = _measure(Path(tmp), left, analysis_kills if segment == 0 else 0, result.problems,
                                rng=rng, tag=str(segment))
            segments.append(measured)
            left -= len(measured.kills_ns)
            if left <= 0 or not measured.retract_stop:
                break
    readings: list[HoldReading] = []
    restart_s: list[float] = []
    own: list[tuple[int, int]] = []
    stale_ns = round(STALE_AFTER_MS * 1e6)
    for measured in segments:
        trace = measured.trace
        got = [read_hold(trace, kill_ns) for kill_ns in measured.kills_ns]
        for reading in got:
            _judge_kill(reading, f"kill {len(readings) + 1}", result.problems)
            readings.append(reading)
        restart_s += measured.restart_s
        faults = [(r.last_command_ns or r.fault_ns, r.next_command_ns or r.fault_ns) for r in got]
        own += command_gaps(trace, stale_ns, skip=faults)
        if kills and trace.command_instances != len(got) + 1:
            result.problems.append(f"a recording has {trace.command_instances} planner instances, "
                                   f"expected {len(got) + 1}")
    first = segments[0]
    analysis = [_judge_analysis(first.trace, k, f"analysis kill {i + 1}", result.problems)
                for i, k in enumerate(first.analysis_ns)]
    resumed = sum(1 for r in readings if r.track_ns is not None)
    retracted = sum(1 for r in readings if r.retract_ns is not None)
    instances = sum(m.trace.command_instances for m in segments)
    stops = [m.retract_stop for m in segments if m.retract_stop]
    commander: dict[str, float | int | str] = {
        "commander kills": (f"{len(readings)} in {len(segments)} flows (a fresh flow after each retract)"
                            if len(segments) > 1 else len(readings)),
        "retracts that ended a flow": "; ".join(stops) or "none",
        "held / robot tracking at the kill": f"{sum(1 for r in readings if r.hold_ns is not None)} / "
                                             f"{sum(seen(r) for r in readings)}",
        "per kill": per_fault_text(readings, [f"restart {s:.2f} s" for s in restart_s]),
        **hold_figures(readings),
        "silence (last→restarted planner's first command) median (ms of stamps)": round(
            percentile([r.gap_ms for r in readings], 0.5), 1),
        "silence max (ms of stamps)": round(max((r.gap_ms for r in readings), default=float("nan")), 1),
        "kill→restarted planner ready median (s)": round(percentile(restart_s, 0.5), 3),
        "kill→restarted planner ready max (s)": round(max(restart_s, default=float("nan")), 3),
        "sweep resumed (robot tracking the restarted planner)": f"{resumed} / {len(readings)}",
        "force in the 1 s after tracking again (N)": span_text(overall([r.force_after_n for r in readings])),
        "retracted (silence > stale + retract timer)": retracted,
        "planner instances in the recordings": instances,
    }
    worst = max(restart_s, default=float("inf"))
    commander[f"target restart ≤ {RESTART_TARGET_S:g} s"] = (
        f"{'pass' if worst <= RESTART_TARGET_S else 'FAIL'} (max {worst:.3f} s)")
    analysed: dict[str, float | int | str] = {
        "analysis kills": len(analysis),
        "analysis: robot holds caused / the planner's own": (
            f"{sum(a.caused for a in analysis)} / {sum(a.own for a in analysis)}"),
        "analysis: force in the window (N)": ", ".join(a.force for a in analysis) or "-",
        "analysis: kill→force processor ready max (s)": round(
            max(first.analysis_restart_s, default=float("nan")), 3),
    }
    result.figures = {**(commander if kills else {}), **(analysed if analysis_kills else {}),
        "other command silences > 80 ms (the planner's own)": f"{len(own)} (longest "
                                                              f"{max((g for _, g in own), default=0) / 1e6:.0f} ms)",
        "planner ticks skipped (late)": _total([m.skipped for m in segments]),
        "robot commands dropped": _total([m.dropped for m in segments]),
        "robot behind the wall clock, most (s)": round(max(m.lag_s for m in segments), 2),
    }
    result.ok = not result.problems
    reactions = []
    if kills:
        reactions.append(f"the robot held after {sum(1 for r in readings if r.hold_ns is not None)} of "
                         f"{len(readings)} planner kills (in stamps after the last command), followed the "
                         f"restarted planner {resumed} times, retracted {retracted} times")
    if analysis_kills:
        reactions.append(f"after {len(analysis)} kills of the force processor the robot held "
                         f"{sum(a.caused for a in analysis)} times because of them")
    result.reaction = "; ".join(reactions)
    return result


def _judge_kill(reading: HoldReading, label: str, problems: list[str]) -> None:
    """A commander kill must show a hold (or the one it was in go on), the force inside the band
    while held, and tracking again once the restarted planner commands (or, after a silence past
    the retract timer, a retract: the robot's rule)."""
    if reading.last_command_ns is None:
        problems.append(f"{label}: no planner command before it in the recording")
        return
    if reading.next_command_ns is None:
        problems.append(f"{label}: the restarted planner sent no command")
        return
    # The robot's rule: a silence past stale + retract timer retracts it (for good, until reset).
    must_retract = reading.gap_ms > RETRACT_SILENCE_MS + 2 * TICK_MS
    may_retract = reading.gap_ms > RETRACT_SILENCE_MS
    check_hold(reading, label, problems, retract_ok=may_retract)
    if must_retract and reading.retract_ns is None:
        problems.append(f"{label}: the robot did not retract after a {reading.gap_ms:.0f} ms silence (stamps)")


@dataclass
class _Analysis:
    """The robot after one kill of the force processor."""

    caused: int
    own: int
    force: str


def _judge_analysis(trace: RobotTrace, kill_ns: int, label: str, problems: list[str]) -> _Analysis:
    """The robot over WINDOW_MS of stamps after the force processor's kill: holds not explained by
    a silence of the planner's own are caused by the kill; the force must stay inside the band."""
    end_ns = kill_ns + round(WINDOW_MS * 1e6)
    stale_ns = round(STALE_AFTER_MS * 1e6)
    mode = trace.mode_at(kill_ns)
    holds = holds_in(trace, kill_ns, end_ns, stale_ns)
    caused = [h for h in holds if not h[2]]
    span = trace.force_range(kill_ns, end_ns)
    if mode not in ("track", "hold") or not trace.force_at(kill_ns) >= FORCE_BAND_N[0]:
        # (hold: a silence of the planner's own may hold it at that moment, and it presses on)
        problems.append(f"{label}: the robot was not pressing on the skin at the kill ({mode or 'no mode'}, "
                        f"{trace.force_at(kill_ns):.1f} N)")
    if caused:
        problems.append(f"{label}: the robot held {len(caused)} times with the planner commanding "
                        f"({', '.join(r for _, r, _ in caused)})")
    if span is None:
        problems.append(f"{label}: no wrench sample in the {WINDOW_MS:g} ms after the kill")
    elif not (FORCE_BAND_N[0] <= span[0] and span[1] <= FORCE_BAND_N[1]):
        problems.append(f"{label}: force {span_text(span)} N in the {WINDOW_MS:g} ms after the kill, outside "
                        f"{FORCE_BAND_N[0]:g}-{FORCE_BAND_N[1]:g} N")
    return _Analysis(caused=len(caused), own=len(holds) - len(caused), force=span_text(span))


def _kill_and_wait(flow: RunningFlow, operator: str, problems: list[str], label: str) -> tuple[int, float] | None:
    """SIGKILL ``operator``; (kill stamp in wall-clock ns, kill→restarted instance's token in s)."""
    pid = flow.pid_of(operator)
    if pid is None:
        problems.append(f"{label}: no {operator} process to kill")
        return None
    t_kill, kill_ns = time.monotonic(), time.time_ns()
    os.kill(pid, signal.SIGKILL)
    gone = flow.wait_token(operator, alive=False, after_s=t_kill, timeout_s=30)
    ready = flow.wait_token(operator, alive=True, after_s=gone or t_kill, timeout_s=60)
    if ready is None:
        problems.append(f"{label}: {operator} was not restarted within 60 s")
        return None
    if flow.pid_of(operator) == pid:
        problems.append(f"{label}: the same pid {pid} is still the {operator}")
    return kill_ns, ready - t_kill


@dataclass
class _Measured:
    """What a run of the flow left: the recording's streams and the kills' wall-clock facts."""

    trace: RobotTrace
    kills_ns: list[int] = field(default_factory=list)
    restart_s: list[float] = field(default_factory=list)
    analysis_ns: list[int] = field(default_factory=list)
    analysis_restart_s: list[float] = field(default_factory=list)
    skipped: int | str = 0
    dropped: int | str = 0
    lag_s: float = 0.0
    retract_stop: str = ""
    """Why the kills ended early: a silence long enough to retract the robot for good."""


def _silence_ms(stamps: list[int], kill_ns: int) -> float:
    """Last command at or before ``kill_ns`` -> first after it, in ms of stamps (as they arrived)."""
    before = max((s for s in stamps if s <= kill_ns), default=kill_ns)
    after = min((s for s in stamps if s > kill_ns), default=kill_ns)
    return (after - before) / 1e6


def _total(values: list[int | str]) -> int | str:
    """The sum of per-flow counts, or the first that is not a count (an unreadable recording)."""
    return next((v for v in values if isinstance(v, str)), sum(v for v in values if isinstance(v, int)))


def _measure(workdir: Path, kills: int, analysis_kills: int, problems: list[str], *,
             rng: np.random.Generator, tag: str = "") -> _Measured:
    """Run a flow, inject the kills (analysis ones first, while the first planner runs), wait for
    the robot's stamps to pass the last one, and read the recording."""
    name = f"faultcmd{os.getpid()}x{tag}"
    rec = workdir / f"{name}.mcap"
    out = _Measured(trace=RobotTrace())
    with running_flow(workdir, name, flow_text(name, kills, analysis_kills), "--record", str(rec),
                      "--grace", "1") as flow:
        watch = _watch(flow)
        if not watch.wait(lambda: watch.commands > 0, START_S):
            raise ScenarioError(f"the planner sent no command: {flow.log()[-2000:]}")
        target = FIRST_FAULT_AFTER
        for index in range(analysis_kills):
            next_target = watch.next_fault(target, rng, problems, f"analysis kill {index + 1}")
            if next_target is None:
                break
            target = next_target
            killed = _kill_and_wait(flow, "force", problems, f"analysis kill {index + 1}")
            if killed is None:
                break
            out.analysis_ns.append(killed[0])
            out.analysis_restart_s.append(killed[1])
            target = watch.commands + round(WINDOW_MS / 10)  # the window passes before the next fault
        for index in range(kills):
            next_target = watch.next_fault(target, rng, problems, f"kill {index + 1}")
            if next_target is None:
                break
            target = next_target
            killed = _kill_and_wait(flow, "planner", problems, f"kill {index + 1}")
            if killed is None:
                break
            kill_ns, took_s = killed
            out.kills_ns.append(kill_ns)
            out.restart_s.append(took_s)

            def resumed(kill_ns: int = kill_ns) -> bool:
                return sum(1 for s in watch.command_stamps if s > kill_ns) >= RESUMED_COMMANDS

            if not watch.wait(resumed, 60):
                problems.append(f"kill {index + 1}: the restarted planner sent fewer than {RESUMED_COMMANDS} commands")
                break
            target = watch.commands
            silence_ms = _silence_ms(watch.command_stamps, kill_ns)
            if silence_ms > RETRACT_SILENCE_MS + TICK_MS:
                out.retract_stop = (f"after kill {index + 1} (silent {silence_ms:.0f} ms of stamps) the robot "
                                    f"retracts and stays retracted until reset: no further kill")
                break
        end_ns = time.time_ns() + round(SETTLE_MS * 1e6)
        if not watch.wait(lambda: bool(watch.forces) and watch.forces[-1][1] >= end_ns, CATCH_UP_S):
            problems.append(f"the robot's stamps did not pass the last kill within {CATCH_UP_S:g} s")
        flow.stop()
        out.skipped = _skipped_ticks(flow.log(), "planner")
    logged = flow.log().count("[planner] restarting (restart ")
    if logged != len(out.kills_ns):
        problems.append(f"the launcher says it restarted the planner {logged} times, we killed it "
                        f"{len(out.kills_ns)}")
    out.trace = read_trace(rec, name)
    out.dropped = _dropped(rec, name)
    out.lag_s = watch.lag_s
    return out
