"""Timers and the runtime protocol records: pure, no Zenoh."""

from __future__ import annotations

import time

import pytest

from sonoflow.host import StampMerge
from sonoflow.protocol import Ack, Control, Status
from sonoflow.timers import Timers, parse_rate


def test_rates_parse_and_bad_ones_say_what_is_allowed() -> None:
    assert parse_rate("1") == 1.0 and parse_rate("4") == 4.0 and parse_rate("max") is None
    for bad in ("0", "-2", "fast", "inf"):
        with pytest.raises(ValueError, match="positive multiple of real time"):
            parse_rate(bad)


def test_sim_ticks_are_stamped_k_times_the_period_from_zero_and_unpaced_at_max() -> None:
    timers = Timers({"tick": 10_000_000, "frame": 33_333_333}, clock="sim", rate=None)
    timers.start()
    assert timers.seconds_to(10**12) == 0.0  # 1000 s of virtual time may fire at once
    ticks = [timers.pop("frame") for _ in range(4)]
    assert [t.index for t in ticks] == [0, 1, 2, 3]
    assert [t.header.stamp.sec * 10**9 + t.header.stamp.nanosec for t in ticks] == [0, 33_333_333, 66_666_666,
                                                                                       99_999_999]
    assert timers.next_stamp_ns("tick") == 0


def test_a_rate_keeps_virtual_time_at_most_that_multiple_of_real_time() -> None:
    timers = Timers({"tick": 10_000_000}, clock="sim", rate=2.0)
    timers.start()
    wait_s = timers.seconds_to(1_000_000_000)  # 1 s of virtual time at 2x: about 0.5 s from now
    assert 0.45 < wait_s <= 0.5


def test_wall_ticks_fall_on_period_boundaries_of_the_epoch() -> None:
    timers = Timers({"tick": 10_000_000}, clock="wall")
    before_ns = time.time_ns()
    timers.start()
    first_ns = timers.next_stamp_ns("tick")
    assert first_ns % 10_000_000 == 0 and before_ns <= first_ns <= before_ns + 10_000_000 + 10**6
    assert timers.pop("tick").index == first_ns // 10_000_000


def test_the_merge_counts_what_it_released_per_port() -> None:
    merge = StampMerge(["a", "b"])
    merge.push("a", 10, "a10")
    merge.push("a", 20, "a20")
    assert list(merge.pop_ready()) == []  # b has said nothing yet
    assert merge.pending("a") == 2
    merge.push("b", 15, "b15")
    assert [item for _, item in merge.pop_ready()] == ["a10", "b15"]  # a20 waits for b to pass 20
    assert merge.released == {"a": 1, "b": 1} and merge.pending("a") == 1


def test_protocol_records_round_trip() -> None:
    ack = Ack(producer_instance=2, sequence=123456789012, consumer_instance=1)
    assert Ack.decode(ack.encode()) == ack and not ack.is_gone
    assert Ack.decode(Ack.gone(3).encode()).is_gone  # type: ignore[union-attr]
    assert Ack.decode(b"short") is None
    assert Control.decode(Control.STOP.encode()) is Control.STOP and Control.decode(b"reboot") is None
    status = Status(id="us", state="running", received=5, emitted=4, dropped_by_key={"k": 2}, waiting_for="x")
    decoded = Status.decode(status.encode())
    assert decoded == status and decoded is not None and decoded.dropped == 2
    assert Status.decode(b"{not json") is None
