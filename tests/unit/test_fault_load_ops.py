"""The load scenario's sources end ``duration_s`` after their first tick (sonoflow/faults/load_ops.py)."""

from __future__ import annotations

from sonoflow.faults.load_ops import LoadCamera, LoadRig
from sonoflow.harness import run_operator

FRAME_PERIOD_NS = 1_000_000_000 // 30


def test_the_rig_publishes_for_its_duration_then_finishes() -> None:
    out = run_operator(LoadRig, timers={"force_tick": 1_000_000, "command_tick": 10_000_000},
                       config={"duration_s": 0.05}, until_ns=1_000_000_000)
    wrench = [msg.header.stamp for port, msg in out if port == "wrench"]
    command = [msg.header.stamp for port, msg in out if port == "command"]
    assert len(wrench) == 50  # ticks at 0..49 ms; the one at 50 ms ends the run
    assert len(command) == 5  # 0, 10, .., 40 ms
    assert max(s.sec * 1_000_000_000 + s.nanosec for s in wrench) == 49_000_000


def test_the_camera_publishes_for_its_duration_then_finishes() -> None:
    out = run_operator(LoadCamera, timers={"frame_tick": FRAME_PERIOD_NS},
                       config={"duration_s": 0.2, "width": 8, "height": 6}, until_ns=1_000_000_000)
    stamps = [msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec for _, msg in out]
    assert stamps == [i * FRAME_PERIOD_NS for i in range(7)]  # 6 periods are 199.99998 ms < 0.2 s
