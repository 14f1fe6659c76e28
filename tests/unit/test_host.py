"""The transport-free engine: stamp merge, lifecycle, output checks, seeded generators."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy import signal

from operators.butterworth import ButterworthFilter, design_butterworth
from operators.demo import DemoSource, SummarySink
from sonoflow.errors import OperatorError
from sonoflow.harness import run_operator
from sonoflow.host import OperatorHost, StampMerge, lagged_inputs
from sonoflow.messages import Sample, header, image_from_array
from sonoflow.operator import Context, Operator, derive_rng

TICKS = {"frame_tick": 10**9 // 30, "sample_tick": 4_000_000}


def sample(stamp_ns: int, value: float = 0.0) -> Any:
    return Sample(header=header(stamp_ns), value=value)


def test_merge_releases_in_stamp_order_whatever_the_arrival_order() -> None:
    rng = np.random.default_rng(5)
    streams = {"a": list(range(0, 1000, 7)), "b": list(range(3, 1000, 11)), "c": list(range(1, 1000, 13))}
    expected = sorted((s, "abc".index(p), p) for p, stamps in streams.items() for s in stamps)
    for _ in range(20):
        cursors = dict.fromkeys(streams, 0)
        merge = StampMerge(list(streams))
        released = []
        while any(cursors[p] < len(streams[p]) for p in streams):
            port = rng.choice([p for p in streams if cursors[p] < len(streams[p])])
            stamp = streams[port][cursors[port]]
            cursors[port] += 1
            merge.push(port, stamp, stamp)
            if cursors[port] == len(streams[port]):
                merge.end(port)
            released.extend((item, port) for port, item in merge.pop_ready())
        assert released == [(s, p) for s, _, p in expected]


def test_merge_waits_for_a_silent_input_until_it_ends() -> None:
    merge = StampMerge(["a", "b"])
    merge.push("a", 10, "a10")
    assert list(merge.pop_ready()) == []
    merge.end("b")
    assert list(merge.pop_ready()) == [("a", "a10")]


def test_unordered_inputs_bypass_the_merge() -> None:
    merge = StampMerge(["a", "b", "cmd"], unordered=["cmd"])
    merge.push("a", 10, "a10")
    merge.push("cmd", 99, "cmd99")
    assert list(merge.pop_ready()) == [("cmd", "cmd99")]


def run_feedback_loop(rng: np.random.Generator, ticks: int = 120) -> list[tuple[str, int]]:
    """A planner's merge in a loop through a robot (pose each tick, status on events) and an
    emulator (a frame every 10th tick), with the loop's messages arriving whenever they happen to
    (each producer's in order, as one Zenoh session sends them). What the planner handles, in order."""
    lags = {"pose": (20, "robot"), "status": (20, "robot"), "frame": (150, "us")}
    merge = StampMerge(["tick", "pose", "status", "frame"], lags=lags)
    channels: dict[str, list[tuple[str, int]]] = {"robot": [], "us": []}
    handled: list[tuple[str, int]] = []
    next_tick, pending_tick = 0, False
    while len([h for h in handled if h[0] == "tick"]) < ticks:
        ready = [c for c, queue in channels.items() if queue]
        if not pending_tick and (not ready or rng.random() < 0.3):
            merge.push("tick", next_tick, next_tick)
            merge.advance("tick", next_tick + 9)  # the timer's promise up to its next tick
            next_tick, pending_tick = next_tick + 10, True
        elif ready:
            port, stamp = channels[str(rng.choice(ready))].pop(0)
            merge.push(port, stamp, stamp)
        else:
            raise AssertionError(f"the loop deadlocked at tick {next_tick - 10}")
        for port, stamp in merge.pop_ready():
            handled.append((port, stamp))
            if port == "tick":  # the command of this tick reaches the robot, then the emulator
                pending_tick = False
                if stamp % 70 == 0:
                    channels["robot"].append(("status", stamp))
                channels["robot"].append(("pose", stamp))
                if stamp % 100 == 0:
                    channels["us"].append(("frame", stamp))
    return handled


def test_lagged_feedback_is_handled_in_one_order_whatever_the_arrival_order() -> None:
    runs = [run_feedback_loop(np.random.default_rng(seed)) for seed in range(20)]
    assert all(run == runs[0] for run in runs)
    lag = {"tick": 0, "pose": 20, "status": 20, "frame": 150}
    rank = {"tick": 0, "pose": 1, "status": 2, "frame": 3}
    assert runs[0] == sorted(runs[0], key=lambda h: (h[1] + lag[h[0]], rank[h[0]]))
    assert ("status", 70) in runs[0] and ("frame", 100) in runs[0]  # events and slow feedback came in


def test_a_lagged_producer_that_stamps_out_of_order_is_an_error() -> None:
    merge = StampMerge(["tick", "pose", "status"], lags={"pose": (20, "robot"), "status": (20, "robot")})
    merge.push("pose", 100, "pose100")
    merge.push("status", 100, "status100")  # the same stamp is in order
    with pytest.raises(OperatorError, match="'status' got a message stamped 90 ns after 'status' of the same"):
        merge.push("status", 90, "status90")


def test_pushing_after_end_is_an_error() -> None:
    merge = StampMerge(["a"])
    merge.end("a")
    with pytest.raises(OperatorError, match="after it ended"):
        merge.push("a", 1, None)


def test_streaming_filter_equals_batch_filter() -> None:
    rng = np.random.default_rng(1)
    values = rng.standard_normal(500)
    msgs = [sample(i * 4_000_000, float(v)) for i, v in enumerate(values)]
    out = run_operator(ButterworthFilter, {"signal": msgs}, config={"cutoff_hz": 10.0, "order": 3})
    sos = design_butterworth(cutoff_hz=10.0, sample_rate_hz=250.0, order=3)
    np.testing.assert_allclose([m.value for _, m in out], signal.sosfilt(sos, values), rtol=0, atol=1e-12)
    assert [m.header for _, m in out] == [m.header for m in msgs]


def test_demo_source_is_a_function_of_seed_and_id() -> None:
    def run(seed: int, op_id: str = "source") -> list[bytes]:
        out = run_operator(DemoSource, config={"duration_s": 0.5}, timers=TICKS, seed=seed, operator_id=op_id)
        return [bytes(m.data) if port == "image" else repr(m.value).encode() for port, m in out]

    first = run(7)
    assert first == run(7)
    assert first != run(8)
    assert first != run(7, "other")
    out = run_operator(DemoSource, config={"duration_s": 0.5}, timers=TICKS, seed=7)
    assert sum(port == "image" for port, _ in out) == 16  # ticks k * (1e9 // 30) ns < 0.5 s: k = 0..15
    assert sum(port == "signal" for port, _ in out) == 125


def test_derived_generators_differ_per_operator_and_repeat_per_seed() -> None:
    assert derive_rng(1, "a").integers(1 << 60) == derive_rng(1, "a").integers(1 << 60)
    assert derive_rng(1, "a").integers(1 << 60) != derive_rng(1, "b").integers(1 << 60)
    assert derive_rng(1, "a").integers(1 << 60) != derive_rng(2, "a").integers(1 << 60)


class _BadPort(Operator):
    inputs = {"signal": Sample}
    outputs = {"out": Sample}

    def on_input(self, port: str, msg: Any, ctx: Context) -> Any:
        return [("outt", msg)]


class _BadType(_BadPort):
    def on_input(self, port: str, msg: Any, ctx: Context) -> Any:
        return [("out", header(0))]


def test_an_undeclared_output_port_is_named() -> None:
    with pytest.raises(OperatorError, match=r"emitted on unknown output port 'outt' \(declares \['out'\]\)"):
        run_operator(_BadPort, {"signal": [sample(1)]})


def test_a_wrong_output_type_is_named() -> None:
    with pytest.raises(OperatorError, match=r"emitted std_msgs__msg__Header on 'out'.*sonoflow_msgs/msg/Sample"):
        run_operator(_BadType, {"signal": [sample(1)]})


def test_finish_stops_delivery_and_on_stop_runs_once() -> None:
    host = OperatorHost(DemoSource, operator_id="s", config={"duration_s": 0.01}, wired_inputs=["frame_tick"])
    host.setup()
    from sonoflow.harness import tick

    assert len(host.push("frame_tick", tick(0, 10**9 // 30))) == 1
    assert host.push("frame_tick", tick(1, 10**9 // 30)) == []
    assert host.finished
    assert host.stop() == [] and host.stop() == []


def test_ticks_past_the_end_of_the_data_are_not_delivered() -> None:
    """Live, how many ticks fire before an input's end marker arrives is a matter of timing."""
    host = OperatorHost(SummarySink, operator_id="s", wired_inputs=["image", "signal"], timer_inputs=["image"])
    host.setup()
    frames = [image_from_array(np.zeros((2, 2), np.uint8), stamp_ns=t) for t in (0, 10, 20, 30)]
    host.push("signal", sample(15))
    for frame in frames:
        host.push("image", frame)
    host.end_input("signal")
    assert host.finished
    summary = host.stop()[0][1]
    assert (summary.frames, summary.samples) == (2, 1)  # frames at 0 and 10 precede the last sample


def _spine_fusion_merge(*, clocks: bool) -> StampMerge:
    """The fusion's merge as flows/spine_scan.yaml wires it (``clocks=False``: without the clock inputs
    and with the spatial inputs unlagged, the wiring before them)."""
    from pathlib import Path

    from sonoflow.flow import load_flow

    flow = load_flow(Path(__file__).resolve().parents[2] / "flows" / "spine_scan.yaml")
    inputs = {p: i for p, i in flow.operators["fusion"].inputs.items() if clocks or not p.endswith("_clock")}
    lags = {p: lag for p, lag in lagged_inputs(inputs).items() if clocks or p.endswith("_final")}
    return StampMerge(list(inputs), lags=lags)


@pytest.mark.parametrize("clocks", [True, False])
def test_the_spine_flows_clocks_release_the_last_grid_point_before_the_other_signal_ends(clocks: bool) -> None:
    """At the sweep's end the force's last grid sample (12.66 s) comes before the probability's
    (12.692 s) and the force speaks on ``spatial`` no more; its per-sample ``signal`` (100 Hz) must
    let the probability's sample through once it passes 12.692 s, not the end of its stream 0.5 s
    later."""
    merge = _spine_fusion_merge(clocks=clocks)
    ms = 1_000_000

    def push(*items: tuple[str, int]) -> list[str]:
        for port, stamp_ms in items:
            if clocks or not port.endswith("_clock"):
                merge.push(port, stamp_ms * ms, f"{port} {stamp_ms}")
        return [item for _, item in merge.pop_ready()]

    first = push(("force_clock", 12_660), ("force", 12_660), ("probability_clock", 12_692), ("probability", 12_692),
                 ("force_clock", 12_670))
    assert first == (["force 12660", "force_clock 12660"] if clocks else ["force 12660"])
    if clocks:  # the force may still bring a grid sample before 12.692 s until a later clock says not
        assert push(("force_clock", 12_700)) == ["force_clock 12670", "probability 12692"]
    else:  # held until the force's stream ends
        assert push() == []
        merge.end("force")
        assert [item for _, item in merge.pop_ready()] == ["probability 12692"]
