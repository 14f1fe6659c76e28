"""Sim-time flow control on real Zenoh sessions (router + clients on loopback): a publisher waits
a window ahead of its slowest consumer, re-sends to a restarted one, and never waits for one that
has ended."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from sonoflow.protocol import Ack, ack_key, resend_key
from sonoflow.shm import ShmSettings
from sonoflow.transport import (
    FlowControl,
    SequencedPublisher,
    free_loopback_endpoint,
    open_client,
    open_router,
    unpack_attachment,
)

NS = "fc"
KEY = "fc/producer/out"
TYPE = "sonoflow_msgs/msg/Sample"
Sessions = tuple[zenoh.Session, zenoh.Session]


@pytest.fixture
def sessions() -> Iterator[Sessions]:
    endpoint = free_loopback_endpoint()
    router = open_router(endpoint)
    producer, consumer = open_client(endpoint), open_client(endpoint)
    try:
        yield producer, consumer
    finally:
        for s in (producer, consumer, router):
            s.close()


class Received:
    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.sequences: list[int] = []
        self.flags: list[int] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        att = unpack_attachment(sample.attachment.to_bytes() if sample.attachment else None)
        assert att is not None
        with self.cond:
            self.sequences.append(att.sequence)
            self.flags.append(att.flags)
            self.cond.notify_all()

    def wait_count(self, n: int, timeout_s: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: len(self.sequences) >= n, timeout_s)


def _ack(consumer_session: zenoh.Session, consumer: str, key: str, ack: Ack) -> None:
    """Put an acknowledgement once the producer's subscription to it has reached the router (in a
    flow the start barrier guarantees that; here the producer was declared a moment ago)."""
    pub = consumer_session.declare_publisher(ack_key(NS, consumer, key))
    deadline = time.monotonic() + 10
    while not pub.matching_status.matching:
        assert time.monotonic() < deadline, "the producer's acknowledgement subscription never arrived"
        time.sleep(0.005)
    pub.put(ack.encode())
    pub.undeclare()


def _publish_in_thread(pub: SequencedPublisher, count: int) -> tuple[threading.Thread, list[int]]:
    done: list[int] = []

    def run() -> None:
        for i in range(count):
            pub.put(b"x" * 8)
            done.append(i + 1)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, done


def test_a_publisher_waits_a_window_ahead_of_its_consumer_and_goes_on_when_acknowledged(sessions: Sessions) -> None:
    producer, consumer = sessions
    live = Received()
    sub = consumer.declare_subscriber(KEY, live)
    waits: list[str] = []
    pub = SequencedPublisher(producer, KEY, TYPE, flow_control=FlowControl(NS, {"c": 4}, on_wait=waits.append))
    deadline = time.monotonic() + 10
    while not pub._publisher.matching_status.matching:  # the consumer's subscription has reached the router
        assert time.monotonic() < deadline
        time.sleep(0.005)
    thread, done = _publish_in_thread(pub, 10)
    assert live.wait_count(4)
    thread.join(1.0)
    assert thread.is_alive() and len(done) == 4  # a window of 4 and no acknowledgement: it waits
    assert waits and waits[-1] == f"c to take {KEY}"
    _ack(consumer, "c", KEY, Ack(0, 6, 0))  # handled through 6: room up to 10
    thread.join(10.0)
    assert not thread.is_alive() and live.wait_count(10)
    assert live.sequences == list(range(1, 11))
    sub.undeclare()
    pub.undeclare()


def test_a_restarted_consumer_gets_what_its_predecessor_had_not_handled(sessions: Sessions) -> None:
    producer, consumer = sessions
    pub = SequencedPublisher(producer, KEY, TYPE, flow_control=FlowControl(NS, {"c": 100}, retain=True))
    for _ in range(8):
        pub.put(b"y" * 8)
    _ack(consumer, "c", KEY, Ack(0, 3, 0))  # the first instance handled 1..3, then died
    resent = Received()
    sub = consumer.declare_subscriber(resend_key(NS, "c", KEY), resent)
    _ack(consumer, "c", KEY, Ack(0, 0, 1))  # instance 1 asks for what is missing
    for _ in range(500):  # until the request has arrived: the node's loop calls serve(); here the test does
        pub.serve()
        if resent.wait_count(1, timeout_s=0.02):
            break
    assert resent.wait_count(6)
    assert resent.sequences == [4, 5, 6, 7, 8, 8]  # 4..8 again, then the marker: done through 8
    assert resent.flags[-1] & 0x02 and not resent.flags[-1] & 0x01  # re-send done, stream not ended
    sub.undeclare()
    pub.undeclare()


def test_nobody_waits_for_a_consumer_that_has_ended(sessions: Sessions) -> None:
    producer, consumer = sessions
    pub = SequencedPublisher(producer, KEY, TYPE, flow_control=FlowControl(NS, {"c": 2}))
    pub.put(b"z")
    pub.put(b"z")
    _ack(consumer, "c", KEY, Ack.gone(0))
    thread, done = _publish_in_thread(pub, 20)
    thread.join(10.0)
    assert not thread.is_alive() and len(done) == 20
    pub.end()
    pub.wait_taken()  # returns: the ended consumer counts as having taken everything
    pub.undeclare()


def test_a_bounded_wait_for_the_takers_gives_up_or_returns_once_all_is_acknowledged(sessions: Sessions) -> None:
    """What a failed instance does before it closes: wait, at most so long, for its consumers."""
    producer, consumer = sessions
    pub = SequencedPublisher(producer, KEY, TYPE, flow_control=FlowControl(NS, {"c": 8}))
    for _ in range(3):
        pub.put(b"z")
    assert not pub.wait_taken(timeout_s=0.2)  # nobody acknowledged: gives up
    _ack(consumer, "c", KEY, Ack(0, 2, 0))
    assert not pub.wait_taken(timeout_s=0.2)  # 3 is still not taken
    _ack(consumer, "c", KEY, Ack(0, 3, 0))
    assert pub.wait_taken(timeout_s=10.0)
    pub.undeclare()


def test_while_one_key_waits_the_process_still_re_sends_on_its_other_keys(sessions: Sessions) -> None:
    """The deadlock this prevents: a source waits for consumer A of its images, A waits for the
    filter, and the restarted filter waits for the source to re-send its samples."""
    producer, consumer = sessions
    other_key = "fc/producer/samples"
    pubs: list[SequencedPublisher] = []

    def serve_all() -> None:
        for p in pubs:
            p.serve()

    images = SequencedPublisher(producer, KEY, TYPE, flow_control=FlowControl(NS, {"a": 1}, serve_all=serve_all))
    samples = SequencedPublisher(producer, other_key, TYPE,
                                 flow_control=FlowControl(NS, {"f": 10}, retain=True, serve_all=serve_all))
    pubs += [images, samples]
    samples.put(b"s1")
    samples.put(b"s2")
    images.put(b"i1")
    resent = Received()
    consumer.declare_subscriber(resend_key(NS, "f", other_key), resent)
    thread, done = _publish_in_thread(images, 1)  # a is one behind: this put waits
    thread.join(0.3)
    assert thread.is_alive()
    _ack(consumer, "f", other_key, Ack(0, 0, 1))  # the restarted filter asks
    assert resent.wait_count(3), "no re-send while the image key waited"
    assert resent.sequences == [1, 2, 2]
    _ack(consumer, "a", KEY, Ack(0, 1, 0))
    thread.join(10.0)
    assert not thread.is_alive() and done == [1]


_CONSUMER = """
import json, os, sys, threading
from sonoflow.shm import ShmSettings
from sonoflow.transport import open_client, unpack_attachment
session = open_client(sys.argv[1], shm=ShmSettings(enabled=False), lossless=sys.argv[2] == "1")
got, ended = [], threading.Event()
def on_sample(sample):
    att = unpack_attachment(sample.attachment.to_bytes())
    ended.set() if att.end_of_stream else got.append(att.sequence)
session.declare_subscriber(sys.argv[3], on_sample)
print("ready", flush=True)
ended.wait(60)
print(json.dumps(got), flush=True)
os._exit(0)
"""


def _stalled_consumer_receives(*, lossless: bool, frames: int = 60, stall_s: float = 7.0) -> list[int]:
    """Sequences a consumer process gets of ``frames`` 480 KB BLOCK puts while it is stopped for
    ``stall_s`` (a recorder behind on a loaded machine), all sessions ``lossless`` or not. By copy,
    as a flow sends frames once its shared-memory pool is exhausted (shared, they queue no bytes)."""
    endpoint = free_loopback_endpoint()
    copy = ShmSettings(enabled=False)
    router = open_router(endpoint, shm=copy, lossless=lossless)
    producer = open_client(endpoint, shm=copy, lossless=lossless)
    consumer = subprocess.Popen([sys.executable, "-c", _CONSUMER, endpoint, "1" if lossless else "0", KEY],
                                stdout=subprocess.PIPE, text=True)
    try:
        assert consumer.stdout is not None and consumer.stdout.readline().strip() == "ready"
        pub = SequencedPublisher(producer, KEY, TYPE, flow_control=FlowControl(NS, {"c": frames}))
        deadline = time.monotonic() + 10
        while not pub._publisher.matching_status.matching:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        os.kill(consumer.pid, signal.SIGSTOP)
        try:
            frame = bytes(480_000)
            thread = threading.Thread(target=lambda: [pub.put(frame) for _ in range(frames)], daemon=True)
            thread.start()
            thread.join(stall_s)  # it blocks once the links' queues are full
        finally:
            os.kill(consumer.pid, signal.SIGCONT)
        thread.join(30)
        for _ in range(60):  # again until it arrives: a link Zenoh closed takes a moment to come back
            pub.end()
            try:
                out, _ = consumer.communicate(timeout=1)
                break
            except subprocess.TimeoutExpired:
                continue
        pub.undeclare()
        return list(json.loads(out))
    finally:
        consumer.kill()
        for s in (producer, router):
            s.close()


@pytest.mark.slow
def test_in_sim_time_a_consumer_stalled_past_zenohs_block_timeout_loses_nothing() -> None:
    # Zenoh's own BLOCK timeout (5 s) closes the stalled link and drops what it held; the session
    # reconnects and the stream goes on with a gap. A sim flow's sessions wait instead.
    assert _stalled_consumer_receives(lossless=True) == list(range(1, 61))
    default = _stalled_consumer_receives(lossless=False)
    assert len(default) < 60, "Zenoh kept a link stalled past its 5 s BLOCK timeout"


def test_a_flow_recorded_with_the_record_flag_alone_paces_every_output_by_the_recorder(sessions: Sessions) -> None:
    """``sonoflow run FLOW --record PATH`` on a flow with no ``record`` section: the recorder takes
    every key, so every output must wait for it. Before, none did: an operator whose outputs only
    the recorder took ended and closed at once, and what Zenoh still queued died with the process
    (a loaded test: 7 of 21 augmented frames recorded, then a hang)."""
    from sonoflow.flow import parse_flow
    from sonoflow.node import RECORDER_WINDOW, Node
    from sonoflow.protocol import RECORDER_ID
    from tests.conftest import demo_flow_text_without_record

    flow = parse_flow(demo_flow_text_without_record(), clock="sim")
    assert flow.record is None
    producer, _ = sessions
    node = Node(flow, flow.operators["source"], producer, instance=0, recorder=True)
    try:
        windows = {pub.key: pub._credit.control.windows for pub in node.publishers.values() if pub._credit}
    finally:
        node.close()
    assert set(windows) == {out.key for out in flow.operators["source"].outputs.values()}
    assert all(w.get(RECORDER_ID) == RECORDER_WINDOW for w in windows.values()), windows
