"""Frames per second the video bridge delivers from an 800x600 file, beside a bare OpenCV read() loop.

Run from the repository root: ``python benchmarks/bench_video_capture.py [--frames N] [--codec FFV1]``.
The file is written first (the grabber's 800x600); every case then reads all of it in the same process:
the bare ``cv2.VideoCapture.read()`` loop, that loop plus the bridge's crop and conversion inline, and
VideoCapture through ``sonoflow.harness.run_source`` (reader thread, rate gate, Image messages), so the
table says what the bridge costs over decoding. A live grabber is bound by its 30 fps, not by this.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2
import numpy as np

from operators.bridges.video import Crop, VideoCapture, convert_frame, crop_frame
from sonoflow.harness import run_source

WIDTH, HEIGHT = 800, 600
CROP = Crop(x=80, y=60, width=640, height=480)


def write_file(path: Path, frames: int, codec: str) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), 30.0, (WIDTH, HEIGHT))
    if not writer.isOpened():
        raise SystemExit(f"this OpenCV cannot write {codec!r}")
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:HEIGHT, 0:WIDTH]
    base = ((xx + 2 * yy) % 200).astype(np.uint8)
    for index in range(frames):
        grey = base + rng.integers(0, 40, size=base.shape, dtype=np.uint8)  # speckle: not trivially compressible
        grey[:, (8 * index) % WIDTH : (8 * index) % WIDTH + 4] = 255
        writer.write(cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR))
    writer.release()


def raw_loop(path: Path, process: Callable[[np.ndarray], object] | None = None) -> int:
    cap = cv2.VideoCapture(str(path))
    count = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        if process is not None:
            process(frame)
        count += 1
    cap.release()
    return count


def bridge(path: Path, config: dict[str, object]) -> int:
    out = run_source(VideoCapture, config={"device": str(path), **config}, timeout_s=600)
    return sum(1 for port, _ in out if port == "image")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--codec", default="FFV1", help="FourCC to write the file with (FFV1, MJPG, ...)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    cases: list[tuple[str, Callable[[Path], int]]] = [
        ("cv2 read() loop", raw_loop),
        ("cv2 read() + crop + mono8 inline", lambda p: raw_loop(p, lambda f: convert_frame(crop_frame(f, CROP),
                                                                                           "mono8"))),
        ("VideoCapture mono8, 640x480 crop", lambda p: bridge(p, {"crop": CROP.model_dump()})),
        ("VideoCapture mono8, full frame", lambda p: bridge(p, {})),
        ("VideoCapture rgb8, full frame", lambda p: bridge(p, {"encoding": "rgb8"})),
    ]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "screen.avi"
        write_file(path, args.frames, args.codec)
        size_mb = path.stat().st_size / 1e6
        print(f"{args.frames} frames {WIDTH}x{HEIGHT}, {args.codec}, {size_mb:.1f} MB; best and median of "
              f"{args.repeats} runs per case, round robin, one process\n")
        print(f"{'case':<36} {'frames':>6} {'best fps':>9} {'median fps':>11} {'vs read()':>9}")
        rates: dict[str, list[float]] = {name: [] for name, _ in cases}
        for _ in range(args.repeats):  # round robin, so load from elsewhere falls on every case alike
            for name, run in cases:
                start = time.perf_counter()
                count = run(path)
                rates[name].append(count / (time.perf_counter() - start))
                if count != args.frames:
                    raise SystemExit(f"{name}: {count} frames of {args.frames}")
        reference = statistics.median(rates[cases[0][0]])
        for name, _ in cases:
            best, median = max(rates[name]), statistics.median(rates[name])
            print(f"{name:<36} {args.frames:>6} {best:>9.0f} {median:>11.0f} {median / reference:>8.2f}x")

if __name__ == "__main__":
    main()
