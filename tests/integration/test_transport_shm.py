"""Large payloads as shared memory through real Zenoh sessions on loopback, and the copy fallback
where a link cannot map the buffer (a second router standing in for a second host)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field

import numpy as np
import pytest
import zenoh

from sonoflow.messages import array_from_image, decode, encode, image_from_array
from sonoflow.shm import ShmPool, ShmSettings
from sonoflow.transport import (
    SequencedPublisher,
    _config,
    free_loopback_endpoint,
    open_client,
    open_router,
    unpack_attachment,
)

pytestmark = pytest.mark.slow  # real sessions, ~2 s a test

KEY = "shmtest/cam/image"
IMAGE = "sensor_msgs/msg/Image"
ON = ShmSettings.model_validate({"enabled": True})
OFF = ShmSettings.model_validate({"enabled": False})


@dataclass
class Taker:
    """A subscriber that keeps, per sequence number, the bytes and whether they came as shm."""

    got: dict[int, tuple[bytes, bool]] = field(default_factory=dict)
    cond: threading.Condition = field(default_factory=threading.Condition)
    reached: threading.Event = field(default_factory=threading.Event)
    """A probe (a payload without our attachment) arrived: the subscription is routed."""

    def __call__(self, sample: zenoh.Sample) -> None:
        att = unpack_attachment(sample.attachment.to_bytes() if sample.attachment is not None else None)
        if att is None:
            self.reached.set()
            return
        with self.cond:
            self.got[att.sequence] = (sample.payload.to_bytes(), sample.payload.as_shm() is not None)
            self.cond.notify_all()

    def wait_for(self, count: int, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while len(self.got) < count and time.monotonic() < deadline:
                self.cond.wait(0.1)
        assert len(self.got) == count, f"got {sorted(self.got)} of {count}"


@contextmanager
def sessions(*opens: object) -> Iterator[list[zenoh.Session]]:
    with ExitStack() as stack:
        out = []
        for make in opens:
            session = make()  # type: ignore[operator]
            stack.callback(session.close)
            out.append(session)
        yield out


def frames() -> list[object]:
    """Three 800x600 images with distinct pixels, and one small 8x8 one (below the threshold)."""
    rng = np.random.default_rng(3)
    sizes = [(600, 800), (600, 800), (8, 8), (600, 800)]
    return [image_from_array(rng.integers(0, 256, size=s, dtype=np.uint8), stamp_ns=i + 1, frame_id="probe")
            for i, s in enumerate(sizes)]


def publish(session: zenoh.Session, pool: ShmPool | None, takers: list[Taker]) -> list[bytes]:
    pub = SequencedPublisher(session, KEY, IMAGE, pool=pool)
    deadline = time.monotonic() + 30
    while not all(t.reached.is_set() for t in takers):  # probes until every subscription is routed
        assert time.monotonic() < deadline, "a subscription never reached the publisher"
        session.put(KEY, b"probe")
        time.sleep(0.02)
    sent = []
    for msg in frames():
        sent.append(bytes(encode(msg)))
        pub.put_message(msg)
    for taker in takers:
        taker.wait_for(len(sent))
    pub.undeclare()
    return sent


def test_large_images_arrive_as_shared_memory_small_ones_by_copy_same_bytes() -> None:
    endpoint = free_loopback_endpoint()
    taker = Taker()
    with sessions(lambda: open_router(endpoint, shm=ON), lambda: open_client(endpoint, shm=ON),
                  lambda: open_client(endpoint, shm=ON)) as (_router, pub_session, sub_session):
        sub = sub_session.declare_subscriber(KEY, taker)
        pool = ShmPool(ON)
        sent = publish(pub_session, pool, [taker])
        sub.undeclare()
    assert [taker.got[i + 1][0] for i in range(len(sent))] == sent
    assert [taker.got[i + 1][1] for i in range(len(sent))] == [True, True, False, True]
    assert pool.stats.as_dict() == {"shared": 3, "exhausted": 0, "unavailable": 0}
    last = decode(memoryview(taker.got[4][0]), IMAGE)  # the operator's view of it
    assert np.array_equal(array_from_image(last), array_from_image(frames()[3]))


def test_a_flow_with_shm_off_copies_every_payload() -> None:
    endpoint = free_loopback_endpoint()
    taker = Taker()
    with sessions(lambda: open_router(endpoint, shm=OFF), lambda: open_client(endpoint, shm=OFF),
                  lambda: open_client(endpoint, shm=OFF)) as (_router, pub_session, sub_session):
        sub = sub_session.declare_subscriber(KEY, taker)
        sent = publish(pub_session, ShmPool(OFF), [taker])
        sub.undeclare()
    assert [taker.got[i + 1] for i in range(len(sent))] == [(b, False) for b in sent]


def test_a_subscriber_behind_a_second_router_without_shm_gets_the_bytes_by_copy() -> None:
    """Router B stands in for another host: its link to router A cannot take shared memory (off
    there, as it would be across machines), so Zenoh copies; a local subscriber still gets shm."""
    endpoint_a, endpoint_b = free_loopback_endpoint(), free_loopback_endpoint()
    near, far = Taker(), Taker()

    def router_b() -> zenoh.Session:
        return zenoh.open(_config("router", listen=[endpoint_b], connect=[endpoint_a], shm=OFF))

    with sessions(lambda: open_router(endpoint_a, shm=ON), router_b, lambda: open_client(endpoint_a, shm=ON),
                  lambda: open_client(endpoint_a, shm=ON), lambda: open_client(endpoint_b, shm=ON)) as (
            _a, _b, pub_session, near_session, far_session):
        subs = [near_session.declare_subscriber(KEY, near), far_session.declare_subscriber(KEY, far)]
        sent = publish(pub_session, ShmPool(ON), [near, far])
        for sub in subs:
            sub.undeclare()
    assert [near.got[i + 1] for i in range(len(sent))] == [(b, i != 2) for i, b in enumerate(sent)]
    assert [far.got[i + 1] for i in range(len(sent))] == [(b, False) for b in sent]
