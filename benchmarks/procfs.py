"""What the benchmarks read from /proc about the processes of a flow: CPU time, argv, children.

The readers live in ``sonoflow.procfs`` (the load scenario of ``sonoflow doctor`` needs them too, and
the runtime never imports from benchmarks/); they are re-exported here under the names the
benchmark scripts import.
"""

from __future__ import annotations

from sonoflow.procfs import CLOCK_TICK_NS, cmdline, cpu_model, cpu_ns, cpu_pct, descendants, rss_bytes, stop_group

__all__ = ["CLOCK_TICK_NS", "cmdline", "cpu_model", "cpu_ns", "cpu_pct", "descendants", "rss_bytes", "stop_group"]
