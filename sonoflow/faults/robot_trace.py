"""What the robot did around a fault, read from the recording in stamps (the flow's clock), not in
wall time: a simulated robot slower than real time publishes its hold seconds after the wall clock
passed it, but its stamps still say when, in its own time, it held.

A fault (a SIGSTOP or SIGKILL of the commander) at wall time ``fault_ns`` leaves the commander's
last command stamped at or before it; in a wall flow the stamps are wall-clock ns, so the two
compare directly. The robot's safety events (``robot/status``: ``hold``, ``track``, ``retract``,
each stamped at the physics step it happened) and its wrench (``robot/wrench``, every tick) then
say how long after that last command it held, what force it pressed with while it held and while
it retracted, and when it followed commands again.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

MODES = ("idle", "track", "hold", "retract")
"""The robot's safety modes; its status events of these kinds are the mode changes."""
AFTER_MS = 1000.0


@dataclass
class RobotTrace:
    """The recorded streams, sorted by stamp: commander commands, robot events, wrench magnitudes."""

    commands: list[int] = field(default_factory=list)
    """Stamps of the commander's commands."""
    command_instances: int = 0
    """How many commander instances published (a restart starts its sequence numbers again)."""
    events: list[tuple[int, str, str]] = field(default_factory=list)
    """(stamp_ns, event, reason) of the robot's status messages."""
    forces: list[tuple[int, float]] = field(default_factory=list)
    """(stamp_ns, |force| in N) of the robot's wrench."""

    def mode_at(self, stamp_ns: int) -> str:
        """The robot's mode in effect at ``stamp_ns`` (its last mode event at or before it)."""
        mode = ""
        for s, event, _ in self.events:
            if s > stamp_ns:
                break
            if event in MODES:
                mode = event
        return mode

    def force_at(self, stamp_ns: int) -> float:
        """The newest wrench magnitude at or before ``stamp_ns`` (nan before the first)."""
        return next((f for s, f in reversed(self.forces) if s <= stamp_ns), math.nan)

    def first_event(self, kind: str, after_ns: int, before_ns: int | None = None) -> tuple[int, str] | None:
        """(stamp, reason) of the first ``kind`` event stamped in ``[after_ns, before_ns]``."""
        for s, event, reason in self.events:
            if s >= after_ns and event == kind and (before_ns is None or s <= before_ns):
                return s, reason
            if before_ns is not None and s > before_ns:
                break
        return None

    def force_range(self, start_ns: int, end_ns: int | None) -> tuple[float, float] | None:
        """(min, max) wrench magnitude stamped in ``[start_ns, end_ns)``; None without samples."""
        values = [f for s, f in self.forces if s >= start_ns and (end_ns is None or s < end_ns)]
        return (min(values), max(values)) if values else None

    def last_command_at(self, fault_ns: int) -> int | None:
        return next((s for s in reversed(self.commands) if s <= fault_ns), None)

    def first_command_after(self, stamp_ns: int) -> int | None:
        return next((s for s in self.commands if s > stamp_ns), None)

    @property
    def last_stamp_ns(self) -> int:
        return max(self.forces[-1][0] if self.forces else 0, self.events[-1][0] if self.events else 0)


def read_trace(path: Path, namespace: str, *, commander: str = "planner", robot: str = "robot") -> RobotTrace:
    """The commander's and the robot's streams from a recording (``publish_time`` = header stamp)."""
    from sonoflow.mcapio import read_recording
    from sonoflow.messages import decode

    recording = read_recording(path)
    trace = RobotTrace()
    commands = list(recording.messages(keys=[f"{namespace}/{commander}/command"]))
    trace.commands = sorted(m.publish_time_ns for m in commands if m.payload)
    sequences = [m.sequence for m in commands if m.payload]
    trace.command_instances = (1 + sum(1 for a, b in itertools.pairwise(sequences) if b <= a)) if sequences else 0
    for m in recording.messages(keys=[f"{namespace}/{robot}/status"]):
        if m.payload:
            msg = decode(m.payload, m.msgtype)
            trace.events.append((m.publish_time_ns, str(msg.event), str(msg.reason)))
    for m in recording.messages(keys=[f"{namespace}/{robot}/wrench"]):
        if m.payload:
            f = decode(m.payload, m.msgtype).wrench.force
            trace.forces.append((m.publish_time_ns, math.sqrt(f.x ** 2 + f.y ** 2 + f.z ** 2)))
    trace.events.sort(key=lambda e: e[0])  # stable: events of one stamp keep their published order
    trace.forces.sort()
    return trace


@dataclass
class HoldReading:
    """The robot around one commander fault, in stamps."""

    fault_ns: int
    last_command_ns: int | None = None
    mode_before: str = ""
    """The robot's mode at the last command: only a robot that was tracking can show a new hold."""
    already_holding: bool = False
    """It was holding at the last command already (a silence of the commander's own just before):
    the fault's silence extends that hold, whose delay says nothing about the fault."""
    force_before_n: float = math.nan
    next_command_ns: int | None = None
    """The commander's first command after the fault (after SIGCONT, or the restarted instance's)."""
    hold_ns: int | None = None
    hold_reason: str = ""
    track_ns: int | None = None
    """The robot following commands again after the hold."""
    retract_ns: int | None = None
    force_hold_n: tuple[float, float] | None = None
    force_retract_n: tuple[float, float] | None = None
    force_after_n: tuple[float, float] | None = None
    """The force over AFTER_MS of stamps once the robot tracks again (a restarted planner sends it
    back to the sweep's start: the move may press differently from the hold)."""

    @property
    def hold_ms(self) -> float:
        """Last command -> hold, in ms of stamps (nan when there was none)."""
        if self.hold_ns is None or self.last_command_ns is None or self.already_holding:
            return math.nan
        return (self.hold_ns - self.last_command_ns) / 1e6

    @property
    def gap_ms(self) -> float:
        """Last command -> next command, in ms of stamps: how long the commander was silent."""
        if self.next_command_ns is None or self.last_command_ns is None:
            return math.nan
        return (self.next_command_ns - self.last_command_ns) / 1e6

    @property
    def back_ms(self) -> float:
        """Next command -> the robot tracking again, in ms of stamps."""
        if self.track_ns is None or self.next_command_ns is None:
            return math.nan
        return (self.track_ns - self.next_command_ns) / 1e6


def read_hold(trace: RobotTrace, fault_ns: int, *, horizon_ns: int = 5_000_000_000) -> HoldReading:
    """The robot's hold after the commander's last command before ``fault_ns``, the force while it
    held (until it tracked again or retracted) and while it retracted (until it tracked again, or
    for ``horizon_ns`` of stamps: a retracted robot stays so until reset)."""
    out = HoldReading(fault_ns=fault_ns)
    last_ns = out.last_command_ns = trace.last_command_at(fault_ns)
    if last_ns is None:
        return out
    out.mode_before = trace.mode_at(last_ns)
    out.force_before_n = trace.force_at(last_ns)
    out.next_command_ns = trace.first_command_after(fault_ns)
    resumed_ns = out.next_command_ns
    if out.mode_before == "hold":  # already held: the commander had been silent just before, by itself
        out.already_holding = True
        hold = next(((s, r) for s, e, r in reversed(trace.events) if e == "hold" and s <= last_ns), None)
    else:
        hold = trace.first_event("hold", last_ns, resumed_ns if resumed_ns is not None else last_ns + horizon_ns)
    if hold is None:
        return out
    out.hold_ns, out.hold_reason = hold
    end_ns = (resumed_ns if resumed_ns is not None else last_ns) + horizon_ns
    track = trace.first_event("track", out.hold_ns, end_ns)
    retract = trace.first_event("retract", out.hold_ns, track[0] if track else end_ns)
    out.track_ns = track[0] if track else None
    out.retract_ns = retract[0] if retract else None
    hold_end = out.retract_ns if out.retract_ns is not None else out.track_ns
    out.force_hold_n = trace.force_range(max(out.hold_ns, last_ns), hold_end if hold_end is not None else end_ns)
    if out.retract_ns is not None:
        out.force_retract_n = trace.force_range(out.retract_ns, out.track_ns if out.track_ns is not None else end_ns)
    if out.track_ns is not None:
        out.force_after_n = trace.force_range(out.track_ns, out.track_ns + round(AFTER_MS * 1e6))
    return out


def command_gaps(trace: RobotTrace, over_ns: int, *, skip: Sequence[tuple[int, int]] = ()) -> list[tuple[int, int]]:
    """(start stamp, length ns) of every silence between commands longer than ``over_ns`` that does
    not overlap a ``skip`` window (the injected faults): the commander descheduled by itself."""
    gaps = []
    for a, b in itertools.pairwise(trace.commands):
        if b - a > over_ns and not any(a <= end and b >= start for start, end in skip):
            gaps.append((a, b - a))
    return gaps


def holds_in(trace: RobotTrace, start_ns: int, end_ns: int, stale_ns: int) -> list[tuple[int, str, bool]]:
    """(stamp, reason, explained) of the robot's holds stamped in ``[start_ns, end_ns]``; explained:
    the commander had been silent for more than ``stale_ns`` then (a stale-command hold it caused)."""
    out = []
    for s, event, reason in trace.events:
        if start_ns <= s <= end_ns and event == "hold":
            last = trace.last_command_at(s)
            explained = reason == "stale_command" and last is not None and s - last > stale_ns
            out.append((s, reason, explained))
    return out


def span_text(span: tuple[float, float] | None) -> str:
    return "-" if span is None else f"{span[0]:.1f}-{span[1]:.1f}"


def overall(spans: Sequence[tuple[float, float] | None]) -> tuple[float, float] | None:
    """The min and max over several (min, max) spans; None when there are none."""
    found = [s for s in spans if s is not None]
    return (min(s[0] for s in found), max(s[1] for s in found)) if found else None


HOLD_TARGET_MS = 100.0
"""Issue 13: the robot's stale-data hold within 100 ms of the commander's last command."""
FORCE_BAND_N = (2.0, 15.0)
"""Issue 13: the force on the patient while the robot holds."""


def seen(reading: HoldReading) -> bool:
    """Whether a fault shows a new hold and its delay: the robot was tracking and pressing at the
    commander's last command."""
    return reading.mode_before == "track" and pressing(reading)


def in_band(span: tuple[float, float]) -> bool:
    return FORCE_BAND_N[0] <= span[0] and span[1] <= FORCE_BAND_N[1]


def pressing(reading: HoldReading) -> bool:
    return reading.force_before_n >= FORCE_BAND_N[0]


def state_text(reading: HoldReading) -> str:
    """Why a fault is not ``seen``: what the robot was doing at the commander's last command."""
    if reading.mode_before == "hold":
        return "already holding (the commander's own silence just before)"
    if reading.mode_before == "track":
        return f"tracking but not pressing ({reading.force_before_n:.1f} N)"
    return f"robot {reading.mode_before or 'not started'}"


def check_hold(reading: HoldReading, label: str, problems: list[str], *, retract_ok: bool) -> None:
    """The behaviour every fault must show where the robot was tracking or holding at the
    commander's last command: a hold, then tracking again (or, where the silence outlasted the
    retract timer and ``retract_ok``, a retract); while held, the force inside the band, where the
    robot was pressing on the skin when the commander went silent (it holds the force it had)."""
    if reading.mode_before not in ("track", "hold"):
        problems.append(f"{label}: the robot was {reading.mode_before or 'not started'} at the commander's last "
                        f"command")
        return
    if reading.hold_ns is None:
        problems.append(f"{label}: the robot did not hold after the commander's last command")
        return
    if reading.retract_ns is not None and not retract_ok:
        problems.append(f"{label}: the robot retracted ({(reading.retract_ns - reading.hold_ns) / 1e6:.0f} ms of "
                        f"stamps after its hold)")
    if reading.track_ns is None and reading.retract_ns is None:
        problems.append(f"{label}: the robot did not track again after the commander came back")
    if reading.force_hold_n is None:
        problems.append(f"{label}: no wrench sample while the robot held")
    elif pressing(reading) and not in_band(reading.force_hold_n):
        problems.append(f"{label}: force while held {span_text(reading.force_hold_n)} N, outside "
                        f"{FORCE_BAND_N[0]:g}-{FORCE_BAND_N[1]:g} N")


def hold_figures(readings: list[HoldReading]) -> dict[str, float | int | str]:
    """The figures of the seen faults: hold delay (median, max), force while held (min-max over all),
    and the targets' verdicts."""
    from sonoflow.faults.rig import percentile

    held = [r for r in readings if seen(r) and r.hold_ns is not None]
    holds_ms = [r.hold_ms for r in held]
    spans = [r.force_hold_n for r in readings if pressing(r) and r.force_hold_n is not None]
    lo = min((s[0] for s in spans), default=math.nan)
    hi = max((s[1] for s in spans), default=math.nan)
    worst = max(holds_ms, default=math.nan)
    band_ok = FORCE_BAND_N[0] <= lo and hi <= FORCE_BAND_N[1]
    return {
        "last command→hold median (ms of stamps)": round(percentile(holds_ms, 0.5), 1),
        "last command→hold max (ms of stamps)": round(worst, 1),
        "force while held (N)": f"{lo:.1f}-{hi:.1f}",
        f"target hold ≤ {HOLD_TARGET_MS:g} ms": (
            "not measured (no hold seen)" if not holds_ms
            else f"{'pass' if worst <= HOLD_TARGET_MS else 'FAIL'} (max {worst:.1f} ms of stamps)"),
        f"target force {FORCE_BAND_N[0]:g}-{FORCE_BAND_N[1]:g} N": (
            "not measured (no hold seen)" if not spans else f"{'pass' if band_ok else 'FAIL'} ({lo:.1f}-{hi:.1f} N)"),
    }


def per_fault_text(readings: list[HoldReading], extra: list[str] | None = None) -> str:
    """One short entry per fault: ``1: hold 81 ms, 7.9-8.1 N, back 10 ms``; unseen ones say why."""
    parts = []
    for index, r in enumerate(readings):
        head = f"{index + 1}: "
        if r.hold_ns is None and not seen(r):
            parts.append(head + f"not seen ({state_text(r)})")
            continue
        text = (f"hold {r.hold_ms:.0f} ms" if seen(r) else state_text(r)) + f", {span_text(r.force_hold_n)} N"
        if r.retract_ns is not None:
            after_ms = (r.retract_ns - (r.last_command_ns or 0)) / 1e6
            text += f", retract at {after_ms:.0f} ms ({span_text(r.force_retract_n)} N)"
        text += f", silent {r.gap_ms:.0f} ms, back {r.back_ms:.0f} ms, then {span_text(r.force_after_n)} N"
        if extra is not None and index < len(extra):
            text += f", {extra[index]}"
        parts.append(head + text)
    return "; ".join(parts)
