"""SIGSTOP the operator that commands the robot: in wall time the robot must hold on its own (stale
commands) with the force still inside the safe band, and track again on SIGCONT; in sim time the
flow must wait and say for whom; with a health timeout the frozen operator is restarted.

Wall flow: the sweep planner (100 Hz commands, 8 N) drives the simulated robot. Once in contact,
after a seeded random number of commands, the planner gets SIGSTOP. The robot's next ``hold``
status is stamped in the same clock as the planner's last command, so the hold comes ``hold stamp
- last command stamp`` after it. The force is read from the robot's wrench while it holds; SIGCONT
follows after a few held wrench samples (well before the 1 s retract timer), and the robot's
``track`` status is the resumption.

Sim flow: the same two operators in sim time: with the planner stopped, the robot's status says
``waiting_for``, naming the planner's key; on SIGCONT it runs on.

Health timeout: a pass-through with ``health_timeout_s`` (and a restart policy) is stopped and left
stopped; the launcher must kill it once its status heartbeats are older than the limit and restart it.
"""

from __future__ import annotations

import math
import os
import signal
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sonoflow.faults import ScenarioResult
from sonoflow.faults.rig import RunningFlow, ScenarioError, percentile, process_state, running_flow, wait_for

NAME = "operator-stop"
STOPS = {"quick": 2, "full": 10}
HOLD_TARGET_MS = 100.0
FORCE_BAND_N = (2.0, 15.0)
STOP_S = 3.0
"""How long each SIGSTOP lasts (wall time). After SIGCONT the planner's wall timer catches up: the
commands of the missed ticks come late, stamped inside the stop. A robot whose ticks run more than
the stop behind the wall clock gets them before its ticks reach those stamps and sees no gap at
all, so the stop must outlast the robot's lag (seconds on a loaded 2-core machine) to be seen."""
STALE_AFTER_MS = 80.0
CATCH_UP_S = 240.0
SEED = 15
HEALTH_TIMEOUT_S = 1.5
PHYSICS_HZ = 1000
TICK_HZ = 100
WALL_RETRACT_AFTER_MS = 600_000
"""The robot's physics runs below real time on a loaded small machine, so in a wall flow its ticks
fall seconds behind the commands; any stop would then outlast the 1 s retract timer in the robot's
stamps. The retract is not what this scenario checks (the router scenario's is), so it is put off."""

RIG_FLOW = """\
flow: {name}
seed: 3
clock: {clock}
operators:
  - id: planner
    use: simrig.ops.sweep_planner:SweepPlanner
    config: {{speed_mm_s: 3, force_n: 8.0}}
    inputs: {{tick: timer/hz/100}}
  - id: robot
    use: simrig.ops.robot_rig:RobotRig
    config: {{physics_hz: {physics_hz}, tissue: ideal, force_sensor: ideal, retract_after_ms: {retract_ms}}}
    inputs: {{command: planner/command, tick: timer/hz/{tick_hz}}}
    start_timeout_s: 60
"""

HEALTH_FLOW = """\
flow: {name}
seed: 1
operators:
  - id: source
    use: operators.demo:DemoSource
    config: {{duration_s: 600.0, width: 32, height: 24}}
    inputs: {{frame_tick: timer/hz/30, sample_tick: timer/ms/10}}
  - id: filter
    use: operators.butterworth:ButterworthFilter
    config: {{cutoff_hz: 5.0, sample_rate_hz: 100.0, order: 4}}
    inputs: {{signal: source/signal}}
    restart: {{policy: on-failure, max: 2, backoff_s: 0.0}}
    health_timeout_s: {health}
"""


@dataclass
class _RigWatch:
    """What our own session sees of the planner and the robot, in arrival order."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    commands: int = 0
    last_command_ns: int = 0
    command_stamps: list[int] = field(default_factory=list)
    modes: list[tuple[int, int, str, str]] = field(default_factory=list)
    """(arrival in wall-clock ns, stamp_ns, mode, event) of every robot status."""
    forces: list[tuple[int, int, float]] = field(default_factory=list)
    """(arrival in wall-clock ns, stamp_ns, |force| in N) of every wrench."""
    lag_s: float = 0.0
    """How far the robot's newest status stamp is behind the wall clock at its arrival (most seen)."""
    waiting: list[tuple[float, str]] = field(default_factory=list)
    """(arrival, waiting_for) of the robot's runtime status."""

    def on_command(self, sample: Any) -> None:
        if not sample.payload.to_bytes():
            return  # an end-of-stream marker
        from sonoflow.messages import stamp_ns_from_cdr

        stamp = stamp_ns_from_cdr(sample.payload.to_bytes(), "sonoflow_msgs/msg/ProbeCommand") or 0
        with self.cond:
            self.commands += 1
            self.last_command_ns = stamp
            self.command_stamps.append(stamp)
            self.cond.notify_all()

    def on_status(self, sample: Any) -> None:
        if not sample.payload.to_bytes():
            return  # an end-of-stream marker
        from sonoflow.messages import decode, stamp_ns_of

        msg = decode(sample.payload.to_bytes(), "sonoflow_msgs/msg/RigStatus")
        with self.cond:
            self.modes.append((time.time_ns(), stamp_ns_of(msg) or 0, str(msg.mode), str(msg.event)))
            self.cond.notify_all()

    def on_wrench(self, sample: Any) -> None:
        if not sample.payload.to_bytes():
            return  # an end-of-stream marker
        from sonoflow.messages import decode, stamp_ns_of

        msg = decode(sample.payload.to_bytes(), "geometry_msgs/msg/WrenchStamped")
        f = msg.wrench.force
        stamp_ns = stamp_ns_of(msg) or 0
        with self.cond:
            self.forces.append((time.time_ns(), stamp_ns, math.sqrt(f.x ** 2 + f.y ** 2 + f.z ** 2)))
            self.lag_s = max(self.lag_s, (time.time_ns() - stamp_ns) / 1e9)
            self.cond.notify_all()

    def on_runtime_status(self, sample: Any) -> None:
        if not sample.payload.to_bytes():
            return  # an end-of-stream marker
        from sonoflow.protocol import Status

        status = Status.decode(sample.payload.to_bytes())
        if status is not None:
            with self.cond:
                self.waiting.append((time.monotonic(), status.waiting_for))
                self.cond.notify_all()

    def wait(self, predicate: Any, timeout_s: float) -> bool:
        with self.cond:
            return bool(self.cond.wait_for(predicate, timeout_s))

    def mode_after(self, after_ns: int, mode: str) -> int | None:
        """The stamp of the robot's first status in ``mode`` stamped at or after ``after_ns``."""
        return next((s for _, s, m, _ in self.modes if s >= after_ns and m == mode), None)


def _watch(flow: RunningFlow) -> _RigWatch:
    watch = _RigWatch()
    ns = flow.namespace
    flow.subscribe(f"{ns}/planner/command", watch.on_command)
    flow.subscribe(f"{ns}/robot/status", watch.on_status)
    flow.subscribe(f"{ns}/robot/wrench", watch.on_wrench)
    flow.subscribe(f"{ns}/@status/robot", watch.on_runtime_status)
    return watch


def run(profile: str = "quick") -> ScenarioResult:
    stops = STOPS[profile]
    result = ScenarioResult(
        scenario=NAME,
        injected=f"SIGSTOP of the planner commanding the robot in a wall flow, {stops} times for "
                 f"{STOP_S:g} s each; once in a sim flow; one filter left stopped under "
                 f"health_timeout_s {HEALTH_TIMEOUT_S:g}",
        reaction="",
    )
    with tempfile.TemporaryDirectory(prefix="sonoflow-faults-") as tmp:
        workdir = Path(tmp)
        wall = _wall(workdir, stops, result.problems)
        sim = _sim(workdir, result.problems)
        health = _health(workdir, result.problems)
    holds_ms, resume_ms, force_range = wall["holds_ms"], wall["resume_ms"], wall["force"]
    worst_hold = max(holds_ms, default=float("nan"))
    lo, hi = force_range
    band_ok = FORCE_BAND_N[0] <= lo and hi <= FORCE_BAND_N[1]
    result.figures = {
        "wall stops held / seen / hidden by robot lag": f"{len(holds_ms)} / {stops - wall['hidden']} / "
                                                         f"{wall['hidden']}",
        "last command→hold median (ms of stamps)": round(percentile(holds_ms, 0.5), 1),
        "last command→hold max (ms of stamps)": round(worst_hold, 1),
        "force while held (N)": f"{lo:.1f}-{hi:.1f}",
        "SIGCONT→track max (ms of stamps, <0: before)": round(max(resume_ms, default=float("nan")), 1),
        "robot behind the wall clock, most (s)": round(wall["lag_s"], 2),
        "sim: waiting_for": sim or "(not seen)",
        "health: SIGSTOP→restarted (s)": round(health, 2) if health is not None else "(not restarted)",
        f"target hold ≤ {HOLD_TARGET_MS:g} ms": (
            "not measured (no stop seen)" if not holds_ms
            else f"{'pass' if worst_hold <= HOLD_TARGET_MS else 'FAIL'} (max {worst_hold:.1f} ms)"),
        f"target force {FORCE_BAND_N[0]:g}-{FORCE_BAND_N[1]:g} N": (
            "not measured (no hold)" if not holds_ms else f"{'pass' if band_ok else 'FAIL'} ({lo:.1f}-{hi:.1f} N)"),
    }
    result.ok = not result.problems
    result.reaction = (
        f"wall: the robot held at {len(holds_ms)} of the {stops - wall['hidden']} stops it could see "
        f"({wall['hidden']} hidden: it ran more than the stop behind the wall clock) and tracked again "
        f"after {len(resume_ms)}; "
        f"sim: the robot {'said it waits for ' + sim if sim else 'did not say what it waits for'}; "
        f"health timeout: {'restarted the frozen filter' if health is not None else 'did NOT restart it'}"
    )
    return result


def _wall(workdir: Path, stops: int, problems: list[str]) -> dict[str, Any]:
    """Stop the planner of a wall flow for STOP_S, ``stops`` times; then read, in the flow's stamps
    (wall-clock ns, the clock of the robot's safety rules), when the robot held and tracked again.
    The robot may run behind the wall clock (its physics is slow on a small machine): the stops do
    not wait for it, the reading does, until its stamps have passed the last SIGCONT."""
    rng = np.random.default_rng(SEED)
    name = f"faultstop{os.getpid()}"
    windows: list[tuple[int, int]] = []
    text = RIG_FLOW.format(name=name, clock="wall", physics_hz=PHYSICS_HZ, tick_hz=TICK_HZ,
                           retract_ms=WALL_RETRACT_AFTER_MS)
    pause = threading.Event()  # never set: its timed wait is the length of the injected freeze
    with running_flow(workdir, name, text, "--no-record", "--grace", "1") as flow:
        watch = _watch(flow)
        if not watch.wait(lambda: sum(1 for _, _, f in watch.forces if f >= FORCE_BAND_N[0]) >= 20, 120):
            raise ScenarioError(f"the robot never pressed the skin: {flow.log()[-2000:]}")
        pid = flow.pid_of("planner")
        if pid is None:
            raise ScenarioError("no planner process")
        for index in range(stops):
            target = watch.commands + int(rng.integers(30, 120))
            if not watch.wait(lambda target=target: watch.commands >= target, 60):
                problems.append(f"stop {index + 1}: the planner stopped commanding at {watch.commands}")
                break
            os.kill(pid, signal.SIGSTOP)
            try:
                if not wait_for(lambda: process_state(pid) == "T", 5):
                    problems.append(f"stop {index + 1}: the planner did not stop")
                    break
                stop_ns = time.time_ns()  # the planner stamps its commands with this clock
                pause.wait(STOP_S)
            finally:
                os.kill(pid, signal.SIGCONT)
            windows.append((stop_ns, time.time_ns()))
        end_ns = (windows[-1][1] if windows else time.time_ns()) + 1_000_000_000
        if not watch.wait(lambda: bool(watch.forces) and watch.forces[-1][1] >= end_ns, CATCH_UP_S):
            problems.append(f"the robot's stamps did not pass the last SIGCONT within {CATCH_UP_S:g} s")
        flow.stop()
    return _read_wall(watch, windows, problems)


def _read_wall(watch: _RigWatch, windows: list[tuple[int, int]], problems: list[str]) -> dict[str, Any]:
    """Per stop: the first hold after the last command, the first track after the hold, the force between."""
    holds_ms: list[float] = []
    resume_ms: list[float] = []
    held: list[float] = []
    with watch.cond:
        modes, forces, commands = list(watch.modes), list(watch.forces), sorted(watch.command_stamps)
    hidden = 0
    for index, (stop_ns, cont_ns) in enumerate(windows):
        # When the robot's ticks passed the stale limit after the stop: after SIGCONT, the late
        # commands of the missed ticks reach it first and it never sees the gap (see STOP_S).
        due_ns = stop_ns + round(2 * STALE_AFTER_MS * 1e6)
        reached = next((arrival for arrival, s, _ in forces if s >= due_ns), None)
        if reached is None or reached >= cont_ns:
            hidden += 1
            continue
        # The planner's last command before it froze; after SIGCONT its timer catches up, and the
        # commands of the missed ticks come late with stamps inside the window.
        last_ns = max((s for s in commands if s <= stop_ns), default=stop_ns)
        in_effect = [m for _, s, m, _ in modes if s <= last_ns]
        if in_effect and in_effect[-1] != "track":
            hidden += 1  # already holding (or idle) when the planner froze: nothing new to see
            continue
        hold_ns = next((s for _, s, m, _ in modes if m == "hold" and s >= last_ns), None)
        if hold_ns is None or hold_ns > cont_ns + 1_000_000_000:
            problems.append(f"stop {index + 1}: the robot did not hold while the planner was stopped")
            continue
        holds_ms.append((hold_ns - last_ns) / 1e6)
        back_ns = next((s for _, s, m, _ in modes if m == "track" and s > hold_ns), None)
        if back_ns is None:
            problems.append(f"stop {index + 1}: the robot did not track again after SIGCONT")
            continue
        resume_ms.append((back_ns - cont_ns) / 1e6)
        held += [f for _, s, f in forces if hold_ns <= s < back_ns]
        if any(m == "retract" and last_ns <= s <= back_ns for _, s, m, _ in modes):
            problems.append(f"stop {index + 1}: the robot retracted while the planner was stopped")
    if holds_ms and not held:
        problems.append("no wrench sample while the robot held")
    return {"holds_ms": holds_ms, "resume_ms": resume_ms, "lag_s": watch.lag_s, "hidden": hidden,
            "force": (min(held, default=float("nan")), max(held, default=float("nan")))}


def _sim(workdir: Path, problems: list[str]) -> str:
    """Stop the planner in a sim flow: the robot must say it waits, and name the planner's key."""
    name = f"faultsim{os.getpid()}"
    text = RIG_FLOW.format(name=name, clock="sim", physics_hz=PHYSICS_HZ, tick_hz=TICK_HZ, retract_ms=1000)
    with running_flow(workdir, name, text, "--no-record", "--grace", "1") as flow:
        watch = _watch(flow)
        if not watch.wait(lambda: watch.commands >= 50, 90):
            raise ScenarioError(f"the sim flow did not run: {flow.log()[-2000:]}")
        pid = flow.pid_of("planner")
        if pid is None:
            raise ScenarioError("no planner process in the sim flow")
        os.kill(pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            said = watch.wait(lambda: any(t > t_stop + 0.6 and "planner" in w for t, w in watch.waiting), 10)
            text = next((w for t, w in watch.waiting if t > t_stop + 0.6 and "planner" in w), "")
            if not said:
                seen = sorted({w for t, w in watch.waiting if t > t_stop})
                problems.append(f"sim: the robot's status never named the planner (waiting_for seen: {seen})")
        finally:
            os.kill(pid, signal.SIGCONT)
        before = watch.commands
        if not watch.wait(lambda: watch.commands >= before + 50, 30):
            problems.append("sim: the flow did not run on after SIGCONT")
        flow.stop()
    return text


def _health(workdir: Path, problems: list[str]) -> float | None:
    """Freeze a filter for good: its health timeout must have the launcher kill and restart it."""
    name = f"faulthealth{os.getpid()}"
    text = HEALTH_FLOW.format(name=name, health=HEALTH_TIMEOUT_S)
    with running_flow(workdir, name, text, "--no-record", "--grace", "1") as flow:
        if flow.wait_token("filter", alive=True, after_s=0.0, timeout_s=90) is None:
            raise ScenarioError(f"the filter never became ready: {flow.log()[-2000:]}")
        outputs = threading.Semaphore(0)
        flow.subscribe(f"{name}/filter/filtered", lambda _sample: outputs.release())
        for _ in range(50):  # it runs, and sends heartbeats, before it freezes
            if not outputs.acquire(timeout=30):
                raise ScenarioError(f"the filter emitted nothing: {flow.log()[-2000:]}")
        pid = flow.pid_of("filter")
        if pid is None:
            raise ScenarioError("no filter process")
        os.kill(pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        back = flow.wait_token("filter", alive=True, after_s=t_stop, timeout_s=HEALTH_TIMEOUT_S + 30)
        log = flow.log()
        flow.stop()
    if back is None:
        problems.append(f"health: the frozen filter was not restarted within {HEALTH_TIMEOUT_S + 30:g} s")
        return None
    if "health timeout" not in log:
        problems.append("health: the launcher's log does not name the health timeout")
    return back - t_stop
