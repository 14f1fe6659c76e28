"""The shared-memory pool and its flow settings: real Zenoh pools, no session."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from sonoflow.errors import FlowError
from sonoflow.flow import parse_flow
from sonoflow.protocol import Status
from sonoflow.shm import ShmPool, ShmSettings, default_shm_settings, metadata, session_config

KIB = 1024
ROOT = Path(__file__).resolve().parents[2]


def settings(**kw: object) -> ShmSettings:
    """Settings on unless ``enabled`` is given (a flow's default depends on its clock)."""
    return ShmSettings.model_validate({"enabled": True, **kw})


def test_defaults_are_on_in_wall_time_with_a_64_kib_threshold_and_a_pool_that_holds_dozens_of_images() -> None:
    s = default_shm_settings()
    assert s.enabled is None and s.threshold_bytes == 64 * KIB and s.policy == "garbage-collect" and s.wait_ms == 0
    assert s.pool_bytes // 480_052 >= 32
    assert s.for_clock("wall").enabled is True and s.for_clock("sim").enabled is False
    assert s.for_clock("sim").pool_bytes == s.pool_bytes
    assert settings().for_clock("sim").enabled is True  # said in the flow: as said


def test_session_config_bounds_zenohs_own_optimisation_by_the_threshold_or_turns_shm_off() -> None:
    assert session_config(None) == {}
    on = session_config(settings(threshold_bytes=100_000))
    assert on["transport/shared_memory/enabled"] == "true"
    assert on["transport/shared_memory/transport_optimization/message_size_threshold"] == "100000"
    assert session_config(settings(enabled=False)) == {"transport/shared_memory/enabled": "false"}
    for path, value in on.items():  # zenoh takes every entry
        zenoh.Config().insert_json5(path, value)


def test_a_small_payload_keeps_the_copy_path_and_a_large_one_carries_the_same_bytes_in_shm() -> None:
    pool = ShmPool(settings(pool_bytes=1024 * KIB, threshold_bytes=64 * KIB))
    small = bytearray(b"x" * (64 * KIB - 1))
    assert pool.payload(small) is small
    large = bytearray(range(256)) * 400  # 100 KiB, every byte value
    out = pool.payload(large)
    assert isinstance(out, zenoh.ZBytes) and out.as_shm() is not None
    assert out.to_bytes() == bytes(large)
    assert pool.stats.as_dict() == {"shared": 1, "exhausted": 0, "unavailable": 0}


def test_disabled_never_opens_a_pool() -> None:
    opened: list[int] = []
    pool = ShmPool(settings(enabled=False), provider_factory=lambda n: opened.append(n))
    data = bytearray(1 << 20)
    assert pool.payload(data) is data and opened == [] and pool.stats.shared == 0


def test_an_exhausted_pool_sends_by_copy_counts_it_and_recovers_once_buffers_are_released() -> None:
    pool = ShmPool(settings(pool_bytes=256 * KIB, threshold_bytes=64 * KIB))
    data = bytearray(b"\x07" * (100 * KIB))
    held = []
    for _ in range(8):  # subscribers that never let go
        out = pool.payload(data)
        if not isinstance(out, zenoh.ZBytes):
            break
        held.append(out)
    assert 1 <= len(held) < 8
    assert out is data  # the same bytes, by copy, and no wait
    assert pool.stats.exhausted == 1 and pool.stats.shared == len(held)
    held.clear()  # released: garbage collection reclaims the buffers
    again = pool.payload(data)
    assert isinstance(again, zenoh.ZBytes) and again.to_bytes() == bytes(data)


def test_wait_ms_retries_while_a_subscriber_releases_a_buffer() -> None:
    held: list[zenoh.ZBytes] = []
    slept: list[float] = []

    def sleep(seconds: float) -> None:  # the subscriber lets go of its buffer meanwhile
        slept.append(seconds)
        held.clear()

    pool = ShmPool(settings(pool_bytes=256 * KIB, threshold_bytes=64 * KIB, wait_ms=1000), sleep=sleep)
    data = bytearray(100 * KIB)
    while not slept:
        out = pool.payload(data)
        assert isinstance(out, zenoh.ZBytes), "a pool with a waiting policy fell back before it waited"
        held.append(out)
    assert pool.stats.exhausted == 0 and len(slept) == 1


def test_a_pool_that_cannot_be_created_is_reported_and_payloads_go_by_copy() -> None:
    def no_shm(_size: int) -> None:
        raise zenoh.ZError("no /dev/shm")

    pool = ShmPool(settings(), provider_factory=no_shm)
    data = bytearray(1 << 20)
    assert pool.payload(data) is data and pool.payload(data) is data
    assert pool.stats.unavailable == 2 and pool.error is not None and "no /dev/shm" in pool.error


def test_status_block_and_recording_metadata_carry_the_counts() -> None:
    status = Status(id="us", state="running", shm={"shared": 5, "exhausted": 2, "unavailable": 0})
    decoded = Status.decode(status.encode())
    assert decoded is not None and decoded.shm == {"shared": 5, "exhausted": 2, "unavailable": 0}
    record = metadata(settings(pool_bytes=1 << 20), {"us": decoded.shm})
    assert json.loads(record["settings"])["pool_bytes"] == 1 << 20
    assert json.loads(record["us"])["exhausted"] == 2


FLOW = """\
flow: shm-test
operators:
  - id: echo
    use: tests.operators.bench:Echo
    inputs:
      image: {key: shm-test/driver/image}
"""


def test_the_flow_takes_an_shm_block_and_defaults_without_one_to_copies_in_sim_time_only() -> None:
    assert parse_flow(FLOW).shm == settings(enabled=False)  # sim time: nothing may be lost
    assert parse_flow(FLOW, clock="wall").shm == settings(enabled=True)
    flow = parse_flow(FLOW + "shm: {threshold_bytes: 200000, pool_bytes: 8388608, policy: defragment, wait_ms: 2}\n",
                      clock="wall")
    assert flow.shm == settings(enabled=True, threshold_bytes=200_000, pool_bytes=8 << 20, policy="defragment",
                                wait_ms=2)
    assert parse_flow(FLOW + "shm: {enabled: false}\n", clock="wall").shm.enabled is False
    assert parse_flow(FLOW + "shm: {enabled: true}\n").shm.enabled is True


@pytest.mark.parametrize(("block", "message"), [
    ("shm: {polcy: defragment}", "<string>:7:7: shm.polcy: unknown field (did you mean 'policy'?)"),
    ("shm: {policy: block}", "<string>:7:15: shm.policy: Input should be 'garbage-collect' or 'defragment'"),
    ("shm: {threshold_bytes: 70000, pool_bytes: 65536}",
     "<string>:7:6: shm: threshold_bytes (70000) is larger than pool_bytes (65536)"),
    ("shm: {wait_ms: -1}", "<string>:7:16: shm.wait_ms"),
])
def test_bad_shm_settings_are_located(block: str, message: str) -> None:
    with pytest.raises(FlowError) as err:
        parse_flow(FLOW + block + "\n")
    assert message in str(err.value)
