"""What the runtime's measurements (``sonoflow doctor``'s load scenario) and the benchmarks read from
/proc about the processes of a flow: CPU time, resident memory, argv, children; and how they stop one.

Linux only, like the rest of these measurements; a process that is gone reads as None or empty.
``benchmarks/procfs.py`` re-exports these for the benchmark scripts (the runtime never imports
from benchmarks/).
"""

from __future__ import annotations

import os
import signal
import subprocess
from contextlib import suppress
from pathlib import Path

CLOCK_TICK_NS = 1_000_000_000 // os.sysconf("SC_CLK_TCK")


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


def cpu_ns(pid: int) -> int | None:
    """utime + stime of ``pid`` (clock-tick resolution), None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) * CLOCK_TICK_NS


def rss_bytes(pid: int) -> int | None:
    """Resident set size of ``pid`` (VmRSS), None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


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


def cpu_pct(samples: list[tuple[float, int]], t_a: float, t_b: float) -> float:
    """% of one core used between ``t_a`` and ``t_b`` (s), from ``(t_s, cpu_ns)`` samples of one
    process: the first and the last sample inside the window; NaN with fewer than two."""
    inside = [c for c in samples if t_a <= c[0] <= t_b]
    if len(inside) < 2 or inside[-1][0] <= inside[0][0]:
        return float("nan")
    return (inside[-1][1] - inside[0][1]) / 1e9 / (inside[-1][0] - inside[0][0]) * 100


def stop_group(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> None:
    """SIGTERM the process group of ``proc`` (started with ``start_new_session``), SIGKILL it after
    ``timeout_s``, and reap ``proc``; a group already gone is fine."""
    if proc.poll() is None:
        with suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
