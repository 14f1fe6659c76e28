"""What the benchmarks read from /proc about the processes of a flow: CPU time, argv, children."""

from __future__ import annotations

import os
from pathlib import Path

CLOCK_TICK_NS = 1_000_000_000 // os.sysconf("SC_CLK_TCK")


def cpu_ns(pid: int) -> int | None:
    """utime + stime of ``pid`` (clock-tick resolution), None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) * CLOCK_TICK_NS


def cmdline(pid: int) -> list[str]:
    """argv of ``pid``; a process forked from the zygote shows its argv as one title, split here alike."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").split()
    except OSError:
        return []


def descendants(pid: int) -> list[int]:
    """``pid`` and every process below it."""
    out = [pid]
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            for child in Path(f"/proc/{pid}/task/{task}/children").read_text().split():
                out += descendants(int(child))
    except OSError:
        pass
    return out


def cpu_model() -> str:
    """The CPU's model name, core count and current clock, printed beside every figure."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return os.uname().machine
    lines = info.splitlines()
    name = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), os.uname().machine)
    mhz = [float(ln.split(":", 1)[1]) for ln in lines if ln.startswith("cpu MHz")]
    clock = f", {sum(mhz) / len(mhz):.0f} MHz now" if mhz else ""
    return f"{name}, {os.cpu_count()} cores{clock}"
