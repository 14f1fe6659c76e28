"""The load scenario's pure figures (sonoflow/faults/load.py) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np

from sonoflow.faults import load
from sonoflow.flow import parse_flow


def test_sequence_gaps_count_holes_and_the_lost_tail() -> None:
    assert load.sequence_gaps([1, 2, 3], 3) == 0
    assert load.sequence_gaps([1, 3, 4], 4) == 1
    assert load.sequence_gaps([2, 3], 5) == 3  # the first and a tail of two
    assert load.sequence_gaps([], 4) == 4
    assert load.sequence_gaps([1, 5], None) == 3  # no published count: up to the highest seen


def test_percentiles_are_in_ms_and_empty_is_nan() -> None:
    p50, p99, top = load.percentiles_ms(np.arange(1, 101, dtype=np.int64) * 1_000_000)
    assert (p50, top) == (50.5, 100.0)
    assert math.isclose(p99, 99.01)
    assert all(math.isnan(v) for v in load.percentiles_ms(np.zeros(0, dtype=np.int64)))


def test_thirds_compare_the_start_and_the_end_of_the_window() -> None:
    flat = [(t / 10, 100_000_000) for t in range(0, 91)]
    assert load.thirds_mb(flat, 0.0, 9.0) == (100.0, 100.0)
    rising = [(t / 10, int(1e6 * t)) for t in range(0, 91)]  # 1 MB per 0.1 s
    first, last = load.thirds_mb(rising, 0.0, 9.0)
    assert (first, last) == (15.0, 75.0)
    outside = [(t, 1) for t in (20.0, 21.0)]
    assert all(math.isnan(v) for v in load.thirds_mb(outside, 0.0, 9.0))


def test_key_latency_splits_warm_up_steady_and_stall() -> None:
    trace = load.KeyTrace()
    t0 = 1_000 * 1_000_000_000
    for i in range(10_000):  # 10 s at 1 kHz: 1 ms late, 50 ms late in the first 2 s, 9 ms in the stall
        stamp = t0 + i * 1_000_000
        late_ms = 50 if i < 2000 else 9 if 5000 <= i < 6000 else 1
        trace.stamp_ns.append(stamp)
        trace.arrival_ns.append(stamp + late_ms * 1_000_000)
        trace.sequence.append(i + 1)
    stall = ((t0 + 5_000_000_000) / 1e9, (t0 + 5_000_000_000) / 1e9 + 0.0)  # stopped and resumed; +1 s after
    fig = load.key_latency("ns/rig/wrench", 10_000, trace, stall)
    assert (fig.probe_received, fig.probe_missed) == (10_000, 0)
    assert fig.steady_latency_ms == (1.0, 1.0, 1.0)
    assert fig.stall_latency_ms[2] == 9.0
    assert fig.latency_ms[2] == 50.0


def test_the_flow_is_wall_time_with_a_queue_of_one_for_the_classifier() -> None:
    flow = parse_flow(load.flow_text("ns", duration_s=5.0))
    assert flow.clock == "wall"
    assert flow.operators["classifier"].inputs["image"].queue_size == 1
    assert {i.period_ns for i in flow.operators["rig"].inputs.values()} == {1_000_000, 10_000_000}
    assert flow.operators["camera"].inputs["frame_tick"].period_ns == load.FRAME_PERIOD_NS
