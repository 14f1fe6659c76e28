"""Timer inputs: ticks with deterministic stamps, in the flow's clock.

Sim time: tick k of a timer with period P is stamped k * P from 0, whatever the machine is doing;
``rate`` only limits how fast virtual time may run against the wall clock (None: as fast as the
operators go). Wall time: ticks are stamped in wall-clock ns since the epoch (multiples of P), the
domain of the bridges' receipt and device stamps, and fire when the wall clock reaches them.

Late wall ticks (the process was frozen, descheduled or slower than its period): ``catch_up``
fires every missed tick at once with the stamps of the missed periods, so an operator that counts
ticks (a simulated robot stepping its physics) sees every one. ``skip`` fires only the newest due
tick and counts the others as skipped. A commander wants skip: a command computed after SIGCONT
but stamped inside the stop is one its operator could not have sent then, and a robot running
behind the wall clock takes such back-filled commands as proof the link was alive all along
(sonoflow/faults/operator_stop.py: every stop was hidden that way). The newest due boundary, not
the next one, is the stamp: it is never in the future, it is at most one period old (as any tick
that fires a little late), and the operator answers now instead of a period later.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Literal

from sonoflow.messages import Tick, header

Clock = Literal["sim", "wall"]
LateTicks = Literal["catch_up", "skip"]
LATE_TICKS: tuple[LateTicks, ...] = ("catch_up", "skip")


def tick(index: int, period_ns: int) -> Any:
    """The Tick a timer of ``period_ns`` fires at its ``index``-th period (stamp = index * period)."""
    return Tick(header=header(index * period_ns, "timer"), index=index)


def parse_rate(text: str) -> float | None:
    """``--rate``: a positive multiple of real time, or ``max`` (None: unpaced)."""
    if text == "max":
        return None
    try:
        rate = float(text)
    except ValueError:
        rate = 0.0
    if not rate > 0 or rate == float("inf"):
        raise ValueError(f"--rate {text!r}: give a positive multiple of real time (1, 4, 0.5) or 'max'")
    return rate


class Timers:
    """The timers of one operator. ``next_stamp_ns(port)`` is the stamp its next tick will carry;
    ``skipped[port]`` counts the late wall ticks dropped under ``late_ticks="skip"``."""

    def __init__(self, periods_ns: dict[str, int], *, clock: Clock = "sim", rate: float | None = 1.0,
                 late_ticks: LateTicks = "catch_up", wall_ns: Callable[[], int] = time.time_ns) -> None:
        """``wall_ns``: the wall clock (tests pass a fake one to make ticks late without sleeping)."""
        if late_ticks not in LATE_TICKS:
            raise ValueError(f"late_ticks {late_ticks!r}: give one of {', '.join(LATE_TICKS)}")
        self.periods_ns = periods_ns
        self.clock = clock
        self.rate = rate
        self.late_ticks = late_ticks
        self.next_index = dict.fromkeys(periods_ns, 0)
        self.skipped = dict.fromkeys(periods_ns, 0)
        self._t0_ns = 0
        self._wall_ns = wall_ns

    @property
    def skipped_total(self) -> int:
        return sum(self.skipped.values())

    def start(self) -> None:
        """Sim: virtual time 0 is now. Wall: the first tick is the first period boundary from now."""
        if self.clock == "sim":
            self._t0_ns = time.monotonic_ns()
            return
        now_ns = self._wall_ns()
        for port, period_ns in self.periods_ns.items():
            self.next_index[port] = -(-now_ns // period_ns)

    def next_stamp_ns(self, port: str) -> int:
        return self.next_index[port] * self.periods_ns[port]

    def pop(self, port: str) -> Any:
        """The next tick of ``port``; the caller decides it is due."""
        index = self.next_index[port]
        self.next_index[port] = index + 1
        return tick(index, self.periods_ns[port])

    def now_ns(self) -> int | None:
        """The latest stamp allowed to fire now, in the timers' clock; None: no limit (sim, max)."""
        if self.clock == "wall":
            return self._wall_ns()
        if self.rate is None:
            return None
        return int((time.monotonic_ns() - self._t0_ns) * self.rate)

    def skip_late(self, now_ns: int) -> None:
        """Wall time under ``skip``: move each timer past its missed ticks to the newest due one
        (the last period boundary at or before ``now_ns``), counting what it passed over."""
        if self.clock != "wall" or self.late_ticks != "skip":
            return
        for port, period_ns in self.periods_ns.items():
            newest = now_ns // period_ns
            missed = newest - self.next_index[port]
            if missed > 0:
                self.skipped[port] += missed
                self.next_index[port] = newest

    def due(self) -> list[tuple[str, Any]]:
        """Wall time: every tick whose time has come (under ``skip`` only the newest of each
        timer), in stamp order (ties by port order)."""
        now_ns = self.now_ns()
        if now_ns is not None:
            self.skip_late(now_ns)
        out: list[tuple[int, int, str, Any]] = []
        for rank, port in enumerate(self.periods_ns):
            while now_ns is None or self.next_stamp_ns(port) <= now_ns:
                stamp_ns = self.next_stamp_ns(port)
                out.append((stamp_ns, rank, port, self.pop(port)))
                if now_ns is None:
                    break
        out.sort(key=lambda e: (e[0], e[1]))
        return [(port, msg) for _, _, port, msg in out]

    def seconds_to(self, stamp_ns: int) -> float:
        """Wall seconds until a tick stamped ``stamp_ns`` may fire (0 if it may now)."""
        now_ns = self.now_ns()
        if now_ns is None:
            return 0.0
        scale = 1.0 if self.clock == "wall" or self.rate is None else self.rate
        return max(0.0, (stamp_ns - now_ns) / 1e9 / scale)

    def seconds_to_next(self, default_s: float) -> float:
        if not self.periods_ns:
            return default_s
        return self.seconds_to(min(self.next_stamp_ns(p) for p in self.periods_ns))
