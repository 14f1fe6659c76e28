"""The /proc readers the load scenario and the benchmarks share (sonoflow/procfs.py)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sonoflow import procfs


def _gone_pid() -> int:
    """A pid no process can have (above the kernel's pid_max)."""
    return int(Path("/proc/sys/kernel/pid_max").read_text()) + 1


def test_the_readers_see_this_process() -> None:
    me = os.getpid()
    cpu = procfs.cpu_ns(me)
    assert cpu is not None and cpu > 0 and cpu % procfs.CLOCK_TICK_NS == 0
    rss = procfs.rss_bytes(me)
    assert rss is not None and rss > 1_000_000 and rss % 1024 == 0
    assert Path(procfs.cmdline(me)[0]).name.startswith("python")
    assert procfs.descendants(me)[0] == me


def test_a_process_that_is_gone_reads_as_none_or_empty() -> None:
    gone = _gone_pid()
    assert procfs.cpu_ns(gone) is None
    assert procfs.rss_bytes(gone) is None
    assert procfs.cmdline(gone) == []
    assert procfs.descendants(gone) == [gone]


@pytest.mark.slow
def test_stop_group_ends_the_whole_group_even_one_that_ignores_sigterm() -> None:
    script = ("import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN);"
              "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)']); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
    try:
        for _ in range(200):
            if len(procfs.descendants(proc.pid)) == 2:
                break
            time.sleep(0.02)
        child = procfs.descendants(proc.pid)[1]
        procfs.stop_group(proc, timeout_s=0.5)
        assert proc.returncode == -9
        for _ in range(200):  # the killed grandchild, an orphan, is reaped by init: its argv reads empty
            if not procfs.cmdline(child):
                break
            time.sleep(0.02)
        assert procfs.cmdline(child) == []
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
    procfs.stop_group(proc)  # already gone: nothing to do, no error


def test_cpu_pct_is_the_window_s_first_to_last_sample() -> None:
    samples = [(0.0, 0), (1.0, 250_000_000), (2.0, 750_000_000), (3.0, 2_000_000_000)]
    assert procfs.cpu_pct(samples, 0.0, 2.0) == pytest.approx(37.5)  # 0.75 s of CPU in 2 s
    assert procfs.cpu_pct(samples, 0.5, 3.0) == pytest.approx(87.5)  # from the sample at 1 s
    assert math.isnan(procfs.cpu_pct(samples, 2.5, 3.0))  # one sample inside
    assert math.isnan(procfs.cpu_pct([], 0.0, 1.0))
