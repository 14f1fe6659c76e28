"""Start-up: from ``sonoflow run`` to the first message, and from a SIGKILL to the restarted
operator's first output, with where the time goes.

Runs ``sonoflow run flows/demo.yaml --set source.duration_s=8 --record TMP`` (the README's first
flow), kills the ``filter`` node 3 s after the first message (its policy restarts it after a
0.5 s backoff), and reads the recording's receive times: the first message after the command, and
the first ``demo/filter/filtered`` after the kill, with the operators forked from the pre-loaded
zygote (the default) and, as the baseline in the same run, as fresh interpreters. Then the pieces
a process start is made of, each a fresh interpreter (median of 3): the interpreter, the runtime's
imports, a node's flow load (its own operator only), and opening a Zenoh session. Goals (issue 8):
first message within 2 s of the command, a restarted operator back within 1 s.

    python benchmarks/bench_startup.py [--runs 3]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from procfs import cmdline, cpu_model, descendants

from sonoflow.mcapio import read_recording

ROOT = Path(__file__).resolve().parents[1]
PIECES = [
    ("interpreter (python -c pass)", "pass"),
    ("import zenoh", "import zenoh"),
    ("import sonoflow.node (messages, flow schema, zenoh)", "import sonoflow.node"),
    ("node's flow load (its operator only: scipy for filter)",
     "from sonoflow.flow import load_flow; load_flow('flows/demo.yaml', clock='sim', only='filter')"),
    ("launcher's flow load (every operator)", "from sonoflow.flow import load_flow; load_flow('flows/demo.yaml')"),
    ("router session open + close",
     "from sonoflow.transport import open_router as o, free_loopback_endpoint as e; o(e()).close()"),
]


def one_run(*extra: str) -> tuple[float, float]:
    """(s from the command to the first recorded message, s from the kill to the filter's next output)."""
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "demo.mcap"
        t0_ns = time.time_ns()
        proc = subprocess.Popen([sys.executable, "-m", "sonoflow.cli", "run", "flows/demo.yaml",
                                 "--set", "source.duration_s=8", "--record", str(rec), *extra],
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        assert proc.stderr is not None
        for line in proc.stderr:  # the status block shows the filter running once the flow started
            if line.lstrip().startswith("filter") and "running" in line:
                break
        time.sleep(3.0)
        filter_pid = next(p for p in descendants(proc.pid) if "--operator" in cmdline(p)
                          and cmdline(p)[cmdline(p).index("--operator") + 1] == "filter")
        kill_ns = time.time_ns()
        os.kill(filter_pid, signal.SIGKILL)
        proc.communicate(timeout=120)
        messages = list(read_recording(rec).messages())
    first_ns = min(m.log_time_ns for m in messages)
    # The restarted instance numbers its messages from 1 again (in-flight ones of the killed one may
    # still arrive after the kill).
    back_ns = min(m.log_time_ns for m in messages
                  if m.key == "demo/filter/filtered" and m.sequence == 1 and m.log_time_ns > kill_ns)
    return (first_ns - t0_ns) / 1e9, (back_ns - kill_ns) / 1e9


def piece_s(code: str) -> float:
    samples = []
    for _ in range(3):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    print(f"CPU: {cpu_model()}; load average {os.getloadavg()[0]:.2f}")
    modes = {"forked from the zygote": (), "baseline: fresh interpreters (--no-zygote)": ("--no-zygote",)}
    runs: dict[str, list[tuple[float, float]]] = {name: [] for name in modes}
    for _ in range(args.runs):  # interleaved, so a neighbour's load hits both alike
        for name, extra in modes.items():
            runs[name].append(one_run(*extra))
    print(f"{'measure (sonoflow run flows/demo.yaml)':<58} {'median s':>9} {'runs':>24}  goal")
    for name, results in runs.items():
        firsts, backs = [r[0] for r in results], [r[1] for r in results]
        print(name)
        print(f"{'  command -> first recorded message':<58} {statistics.median(firsts):9.2f} "
              f"{' '.join(f'{x:.2f}' for x in firsts):>24}  2.0")
        print(f"{'  SIGKILL of filter -> its next output (0.5 s backoff)':<58} {statistics.median(backs):9.2f} "
              f"{' '.join(f'{x:.2f}' for x in backs):>24}  1.0")
    print()
    print(f"{'piece of a process start (fresh interpreter each)':<58} {'median s':>9}")
    for name, code in PIECES:
        print(f"{name:<58} {piece_s(code):9.2f}")


if __name__ == "__main__":
    main()
