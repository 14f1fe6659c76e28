"""ROS 2 interop, shown with real processes on loopback Zenoh.

(1) A recording of the rig flow decodes, message by message, with mcap_ros2 (an independent ROS 2
decoder) to the same field values rosbags gives. (2) A process playing a ROS 2 robot driver with
rmw_zenoh's documented conventions (raw zenoh, its own key strings, attachments and liveliness
tokens, written here from rmw_zenoh's docs/design.md and not from the bridge's code) meets the
Ros2Robot bridge inside a real ``sonoflow run``. It is a stand-in, not a real rmw_zenoh node: no
ROS 2 installation can run here.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from operators.bridges.ros2 import Ros2Robot
from sonoflow.harness import run_source
from sonoflow.host import OperatorHost, SourceRunner
from sonoflow.mcapio import read_recording
from sonoflow.messages import (
    TYPESTORE,
    JointState,
    Point,
    Pose,
    PoseStamped,
    ProbeCommand,
    Quaternion,
    Vector3,
    Wrench,
    WrenchStamped,
    decode,
    encode,
    header,
    msgdef,
)
from sonoflow.transport import free_loopback_endpoint, open_router
from tests.conftest import REPO, run_cli

# -- (1) a recording decoded by mcap_ros2 ----------------------------------------------------------


def _ros1_time_in_schemas() -> bool:
    """rosbags' msgdef writes ROS 1's ``time`` builtin unless asked for ROS 2 text (ros_version=2)."""
    return any(line.split()[:1] == ["time"] for line in msgdef("std_msgs/msg/Header").splitlines())


def _plain(value: Any) -> Any:
    """A decoded message (rosbags dataclass or mcap_ros2 namespace) as nested plain Python values."""
    # Numbers and bytes become lists of Python ints and floats in C (tolist, list(bytes)): walking an
    # image's 131 072 elements one by one here took most of a minute per recording.
    if isinstance(value, np.ndarray) and value.dtype != object:
        return value.tolist()
    if isinstance(value, bytes | bytearray | memoryview):
        return list(bytes(value))
    if isinstance(value, np.ndarray | list | tuple):
        return [_plain(v) for v in (value.tolist() if isinstance(value, np.ndarray) else value)]
    if isinstance(value, SimpleNamespace):  # mcap_ros2's generated classes keep their fields in __slots__
        return {k: _plain(getattr(value, k)) for k in value.__slots__}
    fields = getattr(value, "__dataclass_fields__", None)
    if fields is not None:
        return {k: _plain(getattr(value, k)) for k in fields if k != "__msgtype__"}
    if isinstance(value, np.generic):
        return value.item()
    return value


def _compare_all(path: Path, schema_text: Any) -> dict[str, int]:
    """Decode every message with mcap_ros2 (schemas as ``schema_text`` gives them) and with rosbags;
    assert equal fields; return messages per type."""
    factory = DecoderFactory()
    counts: dict[str, int] = defaultdict(int)
    with path.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            fed = dataclasses.replace(schema, data=schema_text(schema))
            decoder = factory.decoder_for(channel.message_encoding, fed)
            assert decoder is not None
            theirs = _plain(decoder(message.data))
            ours = _plain(decode(message.data, schema.name))
            assert theirs == ours, f"{channel.topic} ({schema.name}) decodes differently"
            counts[schema.name] += 1
    return dict(counts)


@pytest.fixture(scope="module")
def rig_recording(rig_sweep_recording: Path) -> Path:
    return rig_sweep_recording  # tests/conftest.py: the rig sweep recorded once per session


def test_recorded_schemas_are_ros2_text() -> None:
    assert not _ros1_time_in_schemas()
    assert "builtin_interfaces/Time stamp" in msgdef("std_msgs/msg/Header")


def test_every_recorded_message_decodes_with_mcap_ros2_to_what_rosbags_decodes(rig_recording: Path) -> None:
    """mcap_ros2 parses the schemas as recorded and decodes every message to the same fields."""
    counts = _compare_all(rig_recording, lambda schema: schema.data)
    for msgtype in ("sensor_msgs/msg/Image", "sensor_msgs/msg/JointState", "geometry_msgs/msg/PoseStamped",
                    "geometry_msgs/msg/WrenchStamped", "rosgraph_msgs/msg/Clock", "sonoflow_msgs/msg/ProbeCommand"):
        assert counts.get(msgtype, 0) > 0, f"no {msgtype} in the recording: {counts}"
    images = [m for m in read_recording(rig_recording).messages(keys=["rig/us/image"])]
    first = decode(images[0].payload, "sensor_msgs/msg/Image")
    assert (first.height, first.width, first.encoding) == (512, 256, "mono8")  # the emulator's defaults


# -- (2) a ROS 2 node with rmw_zenoh's conventions meets the bridge --------------------------------

DOMAIN = 0
FAKE_NODE = "fake_iiwa_driver"
QOS = "::,10:,:,:,,"  # design.md's example for depth 10, everything else default
JOINTS = [f"iiwa_joint_{i + 1}" for i in range(7)]


def _dds(msgtype: str) -> str:
    pkg, _, name = msgtype.split("/")
    return f"{pkg}::msg::dds_::{name}_"


def _key(topic: str, msgtype: str) -> str:
    # design.md: <domain_id>/<fully_qualified_name>/<type_name>/<type_hash>, example 0/chatter/std_msgs::...
    return f"{DOMAIN}/{topic.lstrip('/')}/{_dds(msgtype)}/{TYPESTORE.hash_rihs01(msgtype)}"


def _token(zid: str, entity: int, kind: str, topic: str | None = None, msgtype: str | None = None) -> str:
    node = f"@ros2_lv/{DOMAIN}/{zid}/0/{entity}/{kind}/%/%/{FAKE_NODE}"
    if topic is None or msgtype is None:
        return node
    return f"{node}/{topic.replace('/', '%')}/{_dds(msgtype)}/{TYPESTORE.hash_rihs01(msgtype)}/{QOS}"


def _attachment(seq: int, gid: bytes) -> bytes:
    # design.md: int64 LE sequence, int64 LE ns since the epoch, 1 byte GID length (16), 16 bytes GID.
    return struct.pack("<q", seq) + struct.pack("<q", time.time_ns()) + bytes([16]) + gid


OUT_TOPICS = {"/joint_states": "sensor_msgs/msg/JointState", "/probe/pose": "geometry_msgs/msg/PoseStamped",
              "/probe/wrench": "geometry_msgs/msg/WrenchStamped"}
IN_TOPICS = {"/probe/target_pose": "geometry_msgs/msg/PoseStamped",
             "/probe/target_wrench": "geometry_msgs/msg/WrenchStamped", "/clock": "rosgraph_msgs/msg/Clock"}


def fake_node_main() -> None:
    """A robot driver as an rmw_zenoh node would appear: a peer session connected to the router,
    publishers and subscriptions with their tokens; on each /clock it publishes joint states, the
    probe at the last target pose and the last target force, stamped with that clock (use_sim_time)."""
    endpoint, log_path = sys.argv[1], sys.argv[2]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    zid = str(session.info.zid())
    log = open(log_path, "w")  # noqa: SIM115 (closed at exit)
    lock = threading.Lock()

    def write(**entry: Any) -> None:
        with lock:
            log.write(json.dumps(entry) + "\n")
            log.flush()

    tokens = [session.liveliness().declare_token(_token(zid, 0, "NN"))]
    pubs: dict[str, Any] = {}
    for entity, (topic, msgtype) in enumerate(OUT_TOPICS.items(), 1):
        tokens.append(session.liveliness().declare_token(_token(zid, entity, "MP", topic, msgtype)))
        pubs[topic] = (session.declare_publisher(_key(topic, msgtype)), os.urandom(16), [0])
    state: dict[str, Any] = {"pose": Pose(position=Point(x=0.0, y=0.0, z=0.1),
                                          orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
                             "force_n": 0.0, "clocks": 0}
    first_clock = threading.Event()

    def publish(topic: str, msg: Any) -> None:
        pub, gid, seq = pubs[topic]
        seq[0] += 1
        payload = bytes(encode(msg))
        pub.put(payload, attachment=_attachment(seq[0], gid))
        write(event="sent", topic=topic, payload=payload.hex())

    def on_sample_for(topic: str) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            att = sample.attachment.to_bytes().hex() if sample.attachment is not None else None
            payload = sample.payload.to_bytes()
            write(event="recv", topic=topic, key=str(sample.key_expr), payload=payload.hex(), attachment=att)
            msg = decode(payload, IN_TOPICS[topic])
            with lock:
                if topic == "/probe/target_pose":
                    state["pose"] = msg.pose
                elif topic == "/probe/target_wrench":
                    state["force_n"] = msg.wrench.force.z
            if topic != "/clock":
                return
            stamp_ns = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
            with lock:
                state["clocks"] += 1
                n, pose, force_n = state["clocks"], state["pose"], state["force_n"]
            publish("/joint_states", JointState(header=header(stamp_ns, "iiwa_base"), name=JOINTS,
                                                position=np.array([0.001 * n * (j + 1) for j in range(7)]),
                                                velocity=np.zeros(7), effort=np.full(7, 0.5)))
            publish("/probe/pose", PoseStamped(header=header(stamp_ns, "patient"), pose=pose))
            publish("/probe/wrench", WrenchStamped(header=header(stamp_ns, "probe"), wrench=Wrench(
                force=Vector3(x=0.0, y=0.0, z=force_n), torque=Vector3(x=0.0, y=0.0, z=0.0))))
            first_clock.set()
        return on_sample

    subs = []
    for entity, (topic, msgtype) in enumerate(IN_TOPICS.items(), len(OUT_TOPICS) + 1):
        subs.append(session.declare_subscriber(_key(topic, msgtype), on_sample_for(topic)))
        tokens.append(session.liveliness().declare_token(_token(zid, entity, "MS", topic, msgtype)))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print("ready", flush=True)
    while not stop.is_set():  # once the bridge is up, look at the graph as `ros2 node list` would
        if first_clock.wait(0.05):
            graph = [str(reply.ok.key_expr) for reply in session.liveliness().get(f"@ros2_lv/{DOMAIN}/**")
                     if reply.ok is not None]
            write(event="graph", keys=graph)
            break
    stop.wait()
    for sub in subs:
        sub.undeclare()
    session.close()
    log.close()


def _parse_log(path: Path) -> dict[str, Any]:
    sent: dict[str, list[bytes]] = defaultdict(list)
    recv: dict[str, list[tuple[bytes, str | None, str]]] = defaultdict(list)
    graph: list[str] = []
    for line in path.read_text().splitlines():
        entry = json.loads(line)
        if entry["event"] == "sent":
            sent[entry["topic"]].append(bytes.fromhex(entry["payload"]))
        elif entry["event"] == "recv":
            recv[entry["topic"]].append((bytes.fromhex(entry["payload"]), entry["attachment"], entry["key"]))
        else:
            graph = entry["keys"]
    return {"sent": sent, "recv": recv, "graph": graph}


@pytest.fixture(scope="module")
def ros2_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("ros2-node")
    endpoint = free_loopback_endpoint()
    router = open_router(endpoint)  # plays rmw_zenohd; the flow joins it with --connect, as docs/ros2.md says
    log_path = tmp / "node.jsonl"
    node = subprocess.Popen(
        [sys.executable, "-c", "from tests.integration.test_ros2_interop import fake_node_main; fake_node_main()",
         endpoint, str(log_path)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert node.stdout is not None and node.stdout.readline().strip() == "ready"
        rec = tmp / "ros2.mcap"
        result = run_cli("run", "flows/rig_sweep_ros2.yaml", "--connect", endpoint, "--set",
                         f"robot.connect={endpoint}", "--set", "planner.length_mm=10", "--record", str(rec))
    finally:
        node.send_signal(signal.SIGTERM)
        _, node_err = node.communicate(timeout=30)
        router.close()
    assert result.returncode == 0, result.stderr[-4000:]
    assert node.returncode == 0, node_err[-3000:]
    recording = read_recording(rec)
    by_key: dict[str, list[bytes]] = defaultdict(list)
    for m in recording.messages():
        by_key[m.key].append(bytes(m.payload))
    return {"log": _parse_log(log_path), "recorded": by_key, "stderr": result.stderr}


@pytest.mark.parametrize(("key", "topic"), [("rig/robot/joint_states", "/joint_states"),
                                            ("rig/robot/probe_pose", "/probe/pose"),
                                            ("rig/robot/wrench", "/probe/wrench")])
def test_what_the_ros2_node_published_is_recorded_byte_for_byte_in_order(ros2_run: dict[str, Any], key: str,
                                                                        topic: str) -> None:
    sent = ros2_run["log"]["sent"][topic]
    recorded = ros2_run["recorded"][key]
    assert len(recorded) >= max(10, len(sent) // 2), (len(recorded), len(sent))
    # What the node published after the bridge stopped listening is the only thing that may be missing.
    assert recorded == sent[: len(recorded)]
    stamps = [decode(p, "geometry_msgs/msg/PoseStamped" if topic == "/probe/pose" else
                     "sensor_msgs/msg/JointState" if topic == "/joint_states" else "geometry_msgs/msg/WrenchStamped")
              .header.stamp for p in recorded]
    stamps_ns = [s.sec * 1_000_000_000 + s.nanosec for s in stamps]
    assert stamps_ns == sorted(set(stamps_ns)) and all(ns % 10_000_000 == 0 for ns in stamps_ns)  # 100 Hz ticks


def test_every_probe_command_reaches_the_ros2_node_as_a_target_pose_and_force(ros2_run: dict[str, Any]) -> None:
    commands = [decode(p, "sonoflow_msgs/msg/ProbeCommand") for p in ros2_run["recorded"]["rig/planner/command"]]
    poses = ros2_run["log"]["recv"]["/probe/target_pose"]
    forces = ros2_run["log"]["recv"]["/probe/target_wrench"]
    assert len(commands) > 50 and len(poses) == len(forces) == len(commands)
    for cmd, (pose_raw, _, _), (force_raw, _, _) in zip(commands, poses, forces, strict=True):
        pose = decode(pose_raw, "geometry_msgs/msg/PoseStamped")
        force = decode(force_raw, "geometry_msgs/msg/WrenchStamped")
        assert pose.header == cmd.header and pose.pose == cmd.target
        assert force.header.stamp == cmd.header.stamp and force.header.frame_id == "probe"
        assert force.wrench.force.z == cmd.force_n and force.wrench.force.x == force.wrench.force.y == 0.0
    assert poses[0][2] == _key("/probe/target_pose", "geometry_msgs/msg/PoseStamped")


@pytest.mark.parametrize("topic", ["/probe/target_pose", "/probe/target_wrench", "/clock"])
def test_the_bridge_sends_rmw_zenoh_attachments_numbered_from_one(ros2_run: dict[str, Any], topic: str) -> None:
    received = ros2_run["log"]["recv"][topic]
    assert received
    fields = [struct.unpack("<qqB16s", bytes.fromhex(att)) for _, att, _ in received if att is not None]
    assert len(fields) == len(received) and all(len(bytes.fromhex(att)) == 33 for _, att, _ in received)
    assert [seq for seq, *_ in fields] == list(range(1, len(fields) + 1))
    assert {(n, gid) for _, _, n, gid in fields} == {(16, fields[0][3])}  # one GID per publisher
    stamps = [ts for _, ts, _, _ in fields]
    assert stamps == sorted(stamps) and abs(stamps[0] - time.time_ns()) < 3600 * 1_000_000_000  # ns since epoch


def test_the_clock_carries_the_flow_ticks(ros2_run: dict[str, Any]) -> None:
    clocks = [decode(p, "rosgraph_msgs/msg/Clock").clock for p, _, _ in ros2_run["log"]["recv"]["/clock"]]
    ns = [c.sec * 1_000_000_000 + c.nanosec for c in clocks]
    # A flow with a ROS 2 driver runs in wall time: timer/hz/100 ticks on 10 ms boundaries of the
    # epoch, every one of them (none lost), starting at the flow's start.
    assert ns[0] % 10_000_000 == 0 and abs(ns[0] - time.time_ns()) < 3600 * 1_000_000_000
    assert ns == [ns[0] + i * 10_000_000 for i in range(len(ns))]
    assert ros2_run["recorded"]["rig/robot/clock"] == [p for p, _, _ in ros2_run["log"]["recv"]["/clock"]]


def test_the_ros2_graph_sees_the_bridge_node_and_its_topics(ros2_run: dict[str, Any]) -> None:
    """The keys a ROS 2 node's graph cache would read: rmw_zenoh's 9-chunk node and 13-chunk entity tokens."""
    ours = [k.split("/") for k in ros2_run["log"]["graph"] if f"/{FAKE_NODE}" not in k]
    nodes = [p for p in ours if len(p) == 9]
    assert [(p[5], p[6], p[7], p[8]) for p in nodes] == [("NN", "%", "%", "sonoflow_robot")]
    zid = nodes[0][2]
    entities = {(p[5], p[9], p[10], p[11], p[12]) for p in ours if len(p) == 13}
    assert all(p[2] == zid and p[8] == "sonoflow_robot" for p in ours)
    expected = {("MS", t, _dds(m), TYPESTORE.hash_rihs01(m), QOS) for t, m in
                {"%joint_states": "sensor_msgs/msg/JointState", "%probe%pose": "geometry_msgs/msg/PoseStamped",
                 "%probe%wrench": "geometry_msgs/msg/WrenchStamped"}.items()}
    expected |= {("MP", t, _dds(m), TYPESTORE.hash_rihs01(m), QOS) for t, m in
                 {"%probe%target_pose": "geometry_msgs/msg/PoseStamped",
                  "%probe%target_wrench": "geometry_msgs/msg/WrenchStamped",
                  "%clock": "rosgraph_msgs/msg/Clock"}.items()}
    assert entities == expected


def test_the_emulator_renders_from_the_ros2_robots_pose(ros2_run: dict[str, Any]) -> None:
    """The loop closes: planner -> bridge -> ROS 2 node -> bridge -> emulator, frames stamped in flow time."""
    images = ros2_run["recorded"]["rig/us/image"]
    assert len(images) >= 5
    stamps = [decode(p, "sensor_msgs/msg/Image").header.stamp for p in images]
    assert all((s.sec * 1_000_000_000 + s.nanosec) % (10**9 // 30) == 0 for s in stamps)  # timer/hz/30


# -- the mirror: our keys seen from a ROS 2 graph ------------------------------------------------


def test_the_mirror_shows_a_running_flows_images_to_a_ros2_subscriber(tmp_path: Path) -> None:
    """The demo flow's 800x600 frames, mirrored by ``python -m operators.bridges.ros2``, reach a
    subscriber on rmw_zenoh's key for /demo/source/image as the recorded bytes, with attachments."""
    endpoint = free_loopback_endpoint()
    router = open_router(endpoint)  # one router for the flow and the ROS 2 graph, as with rmw_zenohd
    image_key = _key("/demo/source/image", "sensor_msgs/msg/Image")
    got: list[tuple[bytes, bytes]] = []
    sub = router.declare_subscriber(image_key, lambda s: got.append(
        (s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment is not None else b"")))
    mirror = subprocess.Popen([sys.executable, "-m", "operators.bridges.ros2", "--from", endpoint, "--to", endpoint,
                               "--key", "demo/**"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
    try:
        rec = tmp_path / "demo.mcap"
        result = run_cli("run", "flows/demo.yaml", "--connect", endpoint, "--record", str(rec))
        assert result.returncode == 0, result.stderr[-3000:]
        graph = [str(r.ok.key_expr) for r in router.liveliness().get("@ros2_lv/0/**") if r.ok is not None]
    finally:
        mirror.send_signal(signal.SIGTERM)
        out, err = mirror.communicate(timeout=30)
        sub.undeclare()
        router.close()
    assert mirror.returncode == 0, err[-3000:]
    assert "demo/source/image -> /demo/source/image (sensor_msgs/msg/Image)" in out
    recorded = [bytes(m.payload) for m in read_recording(rec).messages(keys=["demo/source/image"])]
    payloads = [p for p, _ in got]
    assert len(payloads) >= max(10, len(recorded) // 2)
    position = 0  # mirrored frames are recorded frames, in order (DROP may cost some on a loaded machine)
    for payload in payloads:
        position = recorded.index(payload, position) + 1
    seqs = [struct.unpack("<qqB16s", att)[0] for _, att in got]
    assert seqs == sorted(set(seqs)) and seqs[0] == 1
    tokens = [k.split("/") for k in graph]
    assert ["MP", "%demo%source%image", "sensor_msgs::msg::dds_::Image_",
            TYPESTORE.hash_rihs01("sensor_msgs/msg/Image")] in [p[5:6] + p[9:12] for p in tokens if len(p) == 13]
    assert any(len(p) == 9 and p[5] == "NN" and p[8] == "sonoflow_mirror" for p in tokens)


# -- the other convention, and bad input -----------------------------------------------------------


def test_ros2dds_convention_takes_plain_topic_keys_without_attachments() -> None:
    """zenoh-bridge-ros2dds puts a DDS topic's CDR on ``<topic>`` (leading '/' dropped), nothing attached."""
    endpoint = free_loopback_endpoint()
    router = open_router(endpoint)
    sent = [JointState(header=header(i * 1_000_000, "base"), name=JOINTS, position=np.arange(7.0) * i,
                       velocity=np.zeros(7), effort=np.zeros(7)) for i in range(5)]
    done = threading.Event()

    def feed() -> None:
        pub = router.declare_publisher("bot1/joint_states")
        while not done.is_set():  # until the bridge takes them: it drops what came before it started
            for msg in sent:
                pub.put(bytes(encode(msg)))
            done.wait(0.05)

    feeder = threading.Thread(target=feed)
    feeder.start()
    try:
        out = run_source(Ros2Robot, config={"connect": endpoint, "convention": "ros2dds",
                                            "ros2dds_namespace": "/bot1"}, max_outputs=10, timeout_s=20)
    finally:
        done.set()
        feeder.join()
        router.close()
    got = [msg for port, msg in out if port == "joint_states"]
    assert len(got) >= 5
    stamps = [m.header.stamp.nanosec for m in got]
    start = stamps.index(0)  # a whole round of the five, in order, values intact
    assert [bytes(encode(m)) for m in got[start:start + 5]] == [bytes(encode(m)) for m in sent]


def test_the_probe_command_itself_can_go_out_for_a_ros2_side_that_has_sonoflow_msgs() -> None:
    """Our own type on an rmw_zenoh key: DDS name and type hash from sonoflow_msgs' definition."""
    endpoint = free_loopback_endpoint()
    router = open_router(endpoint)
    got: list[tuple[str, bytes, bytes | None]] = []
    arrived = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got.append((str(sample.key_expr), sample.payload.to_bytes(),
                    sample.attachment.to_bytes() if sample.attachment is not None else None))
        arrived.set()

    sub = router.declare_subscriber("0/probe/command/**", on_sample)
    host = OperatorHost(Ros2Robot, operator_id="robot", wired_inputs=["command"],
                        config={"connect": endpoint, "command_topic": "probe/command", "target_pose_topic": "",
                                "target_wrench_topic": "", "clock_topic": ""})
    host.setup()
    runner = SourceRunner(host, lambda outputs: None)
    runner.start()
    cmd = ProbeCommand(header=header(5_000_000, "patient"), force_n=3.0, target=Pose(
        position=Point(x=0.1, y=0.2, z=0.3), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))
    try:
        assert host.push("command", cmd) == []
        assert arrived.wait(10)
    finally:
        runner.stop()
        host.stop()
        sub.undeclare()
        router.close()
    (key, payload, att), = got
    assert key == ("0/probe/command/sonoflow_msgs::msg::dds_::ProbeCommand_/"
                   f"{TYPESTORE.hash_rihs01('sonoflow_msgs/msg/ProbeCommand')}")
    assert payload == bytes(encode(cmd))
    assert att is not None and struct.unpack("<qqB16s", att)[0::2] == (1, 16)


def test_an_unreachable_ros2_router_fails_the_start_naming_it() -> None:
    endpoint = free_loopback_endpoint()  # nothing listens there
    with pytest.raises(Exception, match=rf"cannot reach the ROS 2 Zenoh router at {endpoint}"):
        run_source(Ros2Robot, config={"connect": endpoint}, max_outputs=1, timeout_s=1)


@pytest.mark.parametrize(("setting", "named"), [("joint_states_topic=/a//b", "'/a//b'"),
                                               ("node_namespace=robot", "'robot'"), ("node_name=iiwa-1", "'iiwa-1'")])
def test_a_name_ros2_would_refuse_fails_the_flow_check_naming_field_and_value(setting: str, named: str) -> None:
    result = run_cli("check", "flows/rig_sweep_ros2.yaml", "--set", f"robot.{setting}")
    assert result.returncode == 2
    field = setting.split("=")[0]
    assert f"operators[1].config.{field}" in result.stderr and named in result.stderr
