"""What the benchmarks read from /proc about the processes of a flow: CPU time, argv, children.

The readers live in ``sonoflow.procfs`` (the load scenario of ``sonoflow doctor`` needs them too, and
the runtime never imports from benchmarks/); they are re-exported here under the names the
benchmark scripts import. Only the CPU description is the benchmarks' own.
"""

from __future__ import annotations

import os
from pathlib import Path

from sonoflow.procfs import CLOCK_TICK_NS, cmdline, cpu_ns, cpu_pct, descendants, rss_bytes, stop_group

__all__ = ["CLOCK_TICK_NS", "cmdline", "cpu_model", "cpu_ns", "cpu_pct", "descendants", "rss_bytes", "stop_group"]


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
