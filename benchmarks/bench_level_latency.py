"""Live latency of the main job: from a frame's stamp to the level update it causes (issue 10).

Runs ``flows/spine_scan.yaml`` at ``--rate 1`` (or reads a recording of it) and measures, from the
recorder's receive times, how long after a frame arrived the fusion published the level estimate
that had seen it: the image -> classifier -> probability -> fusion hops with their compute. Also
counts frames the classifier did not answer (in ``sim`` time none is dropped; a gap here would be a
bug). Goal: p99 at most 100 ms.

    python benchmarks/bench_level_latency.py                        # one sweep of seed 3 (~1.5 min)
    python benchmarks/bench_level_latency.py --recording recordings/spine-scan-3.mcap
"""

from __future__ import annotations

import argparse
import bisect
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.procfs import cpu_model
from sonoflow.mcapio import read_recording
from sonoflow.messages import decode, stamp_ns_of

NS = "spine"


def latencies_ms(path: Path) -> tuple[np.ndarray, int, int]:
    """(latency per frame in ms, frames, frames without a probability)."""
    rec = read_recording(path)
    by_key: dict[str, list[tuple[int, int]]] = {}
    for m in rec.messages(keys=[f"{NS}/us/image", f"{NS}/classifier/probability", f"{NS}/fusion/levels"]):
        stamp = stamp_ns_of(decode(m.payload, m.msgtype))
        by_key.setdefault(m.key, []).append((int(stamp or 0), m.log_time_ns))
    images = by_key.get(f"{NS}/us/image", [])
    probs = dict(by_key.get(f"{NS}/classifier/probability", []))
    levels = sorted(by_key.get(f"{NS}/fusion/levels", []), key=lambda sl: sl[1])
    level_logs = [log for _, log in levels]
    out = []
    for stamp, image_log in images:
        if stamp not in probs:
            continue
        start = bisect.bisect_left(level_logs, probs[stamp])  # published after the frame's probability
        answer = next((log for s, log in levels[start:] if s >= stamp), None)
        if answer is not None:
            out.append((answer - image_log) / 1e6)
    return np.array(out), len(images), sum(1 for s, _ in images if s not in probs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recording", type=Path, help="a recording of flows/spine_scan.yaml (else run it)")
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()
    print(f"CPU: {cpu_model()}")
    path = args.recording
    if path is None:
        path = Path(tempfile.mkdtemp()) / "scan.mcap"
        cmd = [sys.executable, "-m", "sonoflow.cli", "run", "flows/spine_scan.yaml", "--seed", str(args.seed),
               "--rate", "1", "--record", str(path)]
        subprocess.run(cmd, check=True, capture_output=True, cwd=Path(__file__).resolve().parents[1])
    lat, frames, unanswered = latencies_ms(path)
    print(f"recording: {path}")
    print(f"{'frames':>7s} {'unanswered':>10s} {'p50 ms':>8s} {'p90 ms':>8s} {'p99 ms':>8s} {'max ms':>8s}")
    if lat.size:
        p50, p90, p99 = np.percentile(lat, [50, 90, 99])
        print(f"{frames:7d} {unanswered:10d} {p50:8.1f} {p90:8.1f} {p99:8.1f} {lat.max():8.1f}")
    else:
        print(f"{frames:7d} {unanswered:10d}  (no level update followed a frame)")
    print("goal: p99 at most 100 ms, no frame unanswered")


if __name__ == "__main__":
    main()
