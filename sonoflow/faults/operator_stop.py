"""SIGSTOP the operator that commands the robot: in wall time the robot must hold on its own (stale
commands) with the force still inside the safe band, and track again on SIGCONT; in sim time the
flow must wait and say for whom; with a health timeout the frozen operator is restarted.

Wall flow: the sweep planner (100 Hz commands, 8 N, ``late_ticks: skip``) drives the simulated
robot, everything recorded. After a seeded random number of commands the planner gets SIGSTOP for
STOP_S. Everything is read afterwards from the recording, in stamps (wall-clock ns, the clock of
the robot's safety rules), so a robot slower than real time still shows when, in its own time, it
held: the hold comes ``hold stamp - last command stamp`` after the planner's last command; the
force while held is the robot's wrench from the hold to its ``track`` event, which follows the
planner's first command after SIGCONT (sonoflow.faults.robot_trace).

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
from sonoflow.faults.rig import RunningFlow, ScenarioError, process_state, running_flow, wait_for
from sonoflow.faults.robot_trace import FORCE_BAND_N as FORCE_BAND_N  # router_kill reads it here
from sonoflow.faults.robot_trace import (
    HoldReading,
    RobotTrace,
    check_hold,
    command_gaps,
    hold_figures,
    per_fault_text,
    read_hold,
    read_trace,
    seen,
)

NAME = "operator-stop"
STOPS = {"quick": 2, "full": 10}
STOP_S = 0.5
"""How long each SIGSTOP lasts (wall time): well past the 80 ms stale limit, under the robot's 1 s
retract timer, so the robot must hold and then track again. With ``late_ticks: skip`` the planner
sends nothing stamped inside the stop, so the robot sees the silence in its own stamps however far
it runs behind the wall clock (with ``catch_up`` the commands of the missed ticks came at SIGCONT,
stamped inside the stop, and a robot running behind saw no gap: all 10 stops were hidden)."""
STALE_AFTER_MS = 80.0
CATCH_UP_S = 240.0
START_S = 120.0
"""From the flow's start to the planner's first command (every operator's setup, the robot's the slowest)."""
SEED = 15
HEALTH_TIMEOUT_S = 1.5
PHYSICS_HZ = 1000
TICK_HZ = 100
FIRST_FAULT_AFTER = 100
"""Commands before the first fault: the robot (in its stamps) touches the skin ~0.2 s after the
start and ramps to 8 N at 40 N/s, so at 1 s it presses steadily."""
FAULT_SPACING = (20, 80)
"""Seeded random number of commands between one fault's end and the next (0.2-0.8 s): the robot's
stamps are what the scenario waits for, at well under real time here, so they are kept few."""
SETTLE_MS = 1200.0
"""Stamps the robot must pass after the last fault before the flow is stopped: its hold, its
track again (or retract after 1 s) and the force between them are then in the recording."""
ROBOT_COMMAND_QUEUE = 65536
"""The robot's command input queue in the wall flows (the default is 256). The robot's wall loop
fires all its due ticks before it takes new input; a robot seconds behind real time stays in that
loop longer than 256 commands (2.56 s at 100 Hz) take to arrive, and dropped the oldest: 389 in a
40 s run, and then held and retracted on the hole. Kept whole, the commands reach it in order."""

RIG_FLOW = """\
flow: {name}
seed: 3
clock: {clock}
operators:
  - id: planner
    use: simrig.ops.sweep_planner:SweepPlanner
    config: {{speed_mm_s: 3, force_n: 8.0}}
    inputs: {{tick: timer/hz/100}}
    late_ticks: skip
{planner_extra}  - id: robot
    use: simrig.ops.robot_rig:RobotRig
    config: {{physics_hz: {physics_hz}, tissue: ideal, force_sensor: ideal}}
    inputs: {{command: {command}, tick: timer/hz/{tick_hz}}}
    start_timeout_s: 60
{extra}"""
"""The robot-in-the-loop flow of the scenarios: a slow sweep planner and the robot with its default
safety timers (80 ms stale, 1 s retract)."""

WALL_RECORD = """\
record:
  path: "recordings/{flow}-{seed}.mcap"
  keys: [planner/command, robot/status, robot/wrench]
"""
"""The wall scenarios record (``--record`` into their private directory) only the keys they read:
the recorder's CPU is the robot's on a small machine."""


def rig_flow(name: str, *, clock: str = "wall", command_queue: int | None = None, record: bool = False,
             planner_extra: str = "", extra: str = "") -> str:
    """RIG_FLOW for ``name``; ``command_queue``: the robot's command queue (None: the default 256),
    ``record``: WALL_RECORD's keys; ``planner_extra``: more lines of the planner's entry (a restart
    policy), ``extra``: more operators."""
    command = "planner/command" if command_queue is None else \
        f"{{source: planner/command, queue_size: {command_queue}}}"
    return RIG_FLOW.format(name=name, clock=clock, planner_extra=planner_extra,
                           extra=extra + (WALL_RECORD if record else ""),
                           physics_hz=PHYSICS_HZ, tick_hz=TICK_HZ, command=command)


def wall_rig_flow(name: str, *, planner_extra: str = "", extra: str = "") -> str:
    """The robot-in-the-loop wall scenarios' flow: every command kept (ROBOT_COMMAND_QUEUE), recorded."""
    return rig_flow(name, command_queue=ROBOT_COMMAND_QUEUE, record=True, planner_extra=planner_extra,
                    extra=extra)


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

    def next_fault(self, target: int, rng: np.random.Generator, problems: list[str], label: str) -> int | None:
        """Wait for the planner's command count to pass ``target`` plus a random spacing; the new
        target, or None (with a problem named ``label``) when the planner stopped commanding."""
        target += int(rng.integers(*FAULT_SPACING))
        if not self.wait(lambda: self.commands >= target, 60):
            problems.append(f"{label}: the planner stopped commanding at {self.commands}")
            return None
        return target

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


PARTS = ("wall", "sim", "health")


def run(profile: str = "quick", parts: tuple[str, ...] = PARTS) -> ScenarioResult:
    """The scenario; ``parts`` picks some of its three flows (the tests run them apart, each short)."""
    stops = STOPS[profile]
    injected = {
        "wall": f"SIGSTOP of the planner commanding the robot (late_ticks: skip) in a recorded wall flow, "
                f"{stops} times for {STOP_S:g} s each",
        "sim": "once in a sim flow",
        "health": f"one filter left stopped under health_timeout_s {HEALTH_TIMEOUT_S:g}",
    }
    result = ScenarioResult(scenario=NAME, injected="; ".join(injected[p] for p in parts), reaction="")
    reactions = []
    with tempfile.TemporaryDirectory(prefix="sonoflow-faults-") as tmp:
        workdir = Path(tmp)
        if "wall" in parts:
            wall = _wall(workdir, stops, result.problems)
            readings: list[HoldReading] = wall["readings"]
            held = [r for r in readings if seen(r) and r.hold_ns is not None]
            n_seen = sum(seen(r) for r in readings)
            result.figures.update({
                "wall stops held / robot tracking at the stop / made": f"{len(held)} / {n_seen} / {len(readings)}",
                "per stop": per_fault_text(readings),
                **hold_figures(readings),
                "planner's next command→track, max (ms of stamps)": round(
                    max((r.back_ms for r in held), default=float("nan")), 1),
                "other command silences > 80 ms (the planner's own)": wall["other_holds"],
                "planner ticks skipped (late)": wall["skipped"],
                "robot commands dropped": wall["dropped"],
                "robot behind the wall clock, most (s)": round(wall["lag_s"], 2),
            })
            reactions.append(f"wall: the robot held at {len(held)} of the {n_seen} stops it was tracking at "
                             f"(in stamps after the planner's last command) and tracked again after each")
        if "sim" in parts:
            sim = _sim(workdir, result.problems)
            result.figures["sim: waiting_for"] = sim or "(not seen)"
            reactions.append(f"sim: the robot {'said it waits for ' + sim if sim else 'did not say what it waits for'}")
        if "health" in parts:
            health = _health(workdir, result.problems)
            result.figures["health: SIGSTOP→restarted (s)"] = (
                round(health, 2) if health is not None else "(not restarted)")
            did = "restarted the frozen filter" if health is not None else "did NOT restart it"
            reactions.append(f"health timeout: {did}")
    result.ok = not result.problems
    result.reaction = "; ".join(reactions)
    return result


def _wall(workdir: Path, stops: int, problems: list[str]) -> dict[str, Any]:
    """Stop the planner of a recorded wall flow for STOP_S, ``stops`` times; then read, in the
    recording's stamps, when the robot held and tracked again. The robot may run behind the wall
    clock (its physics is slow on a small machine): the stops do not wait for it, the flow's stop
    does, until the robot's stamps have passed the last SIGCONT by SETTLE_MS."""
    rng = np.random.default_rng(SEED)
    name = f"faultstop{os.getpid()}"
    windows: list[tuple[int, int]] = []
    rec = workdir / f"{name}.mcap"
    pause = threading.Event()  # never set: its timed wait is the length of the injected freeze
    with running_flow(workdir, name, wall_rig_flow(name), "--record", str(rec), "--grace", "1") as flow:
        watch = _watch(flow)
        if not watch.wait(lambda: watch.commands > 0, START_S):
            raise ScenarioError(f"the planner sent no command: {flow.log()[-2000:]}")
        pid = flow.pid_of("planner")
        if pid is None:
            raise ScenarioError("no planner process")
        target = FIRST_FAULT_AFTER
        for index in range(stops):
            next_target = watch.next_fault(target, rng, problems, f"stop {index + 1}")
            if next_target is None:
                break
            target = next_target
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
            target = watch.commands  # the next stop counts from here, after the stop's silence
        end_ns = (windows[-1][1] if windows else time.time_ns()) + round(SETTLE_MS * 1e6)
        if not watch.wait(lambda: bool(watch.forces) and watch.forces[-1][1] >= end_ns, CATCH_UP_S):
            problems.append(f"the robot's stamps did not pass the last SIGCONT within {CATCH_UP_S:g} s")
        flow.stop()
        skipped = _skipped_ticks(flow.log(), "planner")  # the launcher's last board
    trace = read_trace(rec, name)
    read = _read_stops(trace, windows, problems)
    read.update(lag_s=watch.lag_s, skipped=skipped, dropped=_dropped(rec, name))
    return read


def _read_stops(trace: RobotTrace, windows: list[tuple[int, int]], problems: list[str]) -> dict[str, Any]:
    """Per stop: the hold after the planner's last command, the force while held, tracking again.
    The hold's delay is measured where the robot was tracking and pressing then; already held by a
    silence of the planner's own just before, the stop must extend that hold."""
    stale_ns = round(STALE_AFTER_MS * 1e6)
    readings = []
    for index, (stop_ns, _cont_ns) in enumerate(windows):
        reading = read_hold(trace, stop_ns)
        readings.append(reading)
        if reading.last_command_ns is None:
            problems.append(f"stop {index + 1}: no planner command before it in the recording")
        elif reading.mode_before in ("track", "hold"):
            check_hold(reading, f"stop {index + 1}", problems, retract_ok=False)
    if windows and not any(seen(r) for r in readings):
        problems.append("the robot was tracking at none of the stops")
    spans = [(r.last_command_ns or s, r.next_command_ns or c) for r, (s, c) in zip(readings, windows, strict=True)]
    gaps = command_gaps(trace, stale_ns, skip=spans)
    return {"readings": readings, "other_holds": f"{len(gaps)} (longest silence "
                                                   f"{max((g for _, g in gaps), default=0) / 1e6:.0f} ms)"}


def _skipped_ticks(log: str, operator: str) -> int | str:
    """The launcher board's ``skipped N late ticks`` for ``operator`` (its newest line)."""
    import re

    found = re.findall(rf"^\s*{operator}\s.*?skipped (\d+) late ticks", log, flags=re.MULTILINE)
    return int(found[-1]) if found else 0


def _dropped(rec: Path, namespace: str) -> int | str:
    """Commands the robot's input queue dropped (the recording's ``sonoflow.dropped`` metadata)."""
    from sonoflow.errors import SonoflowError
    from sonoflow.mcapio import read_recording

    try:
        dropped = read_recording(rec).metadata.get("sonoflow.dropped", {})
    except (OSError, SonoflowError) as exc:
        return f"(unreadable: {exc})"
    return sum(int(v) for k, v in dropped.items() if k.startswith("robot:"))  # "operator:key" -> count


def _sim(workdir: Path, problems: list[str]) -> str:
    """Stop the planner in a sim flow: the robot must say it waits, and name the planner's key."""
    name = f"faultsim{os.getpid()}"
    text = rig_flow(name, clock="sim")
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
