"""ROS 2 over Zenoh: a ROS 2 robot driver stands in for the simulated robot, with no bridge process.

rmw_zenoh_cpp (ROS 2's Zenoh middleware) puts each message, as the CDR bytes rosidl wrote, on the key
``<domain_id>/<fully qualified topic>/<DDS type name>/<RIHS01 type hash>`` with a 33-byte attachment
(sequence number, source timestamp, publisher GID) and announces every node, publisher and
subscription with a liveliness token under ``@ros2_lv``. Our payloads are the same CDR, so meeting a
ROS 2 graph takes only its key names, its attachment and its tokens: ``Ros2Robot`` opens a Zenoh
session to the graph's router (``rmw_zenohd``) and speaks those conventions itself. The pure
functions here are the mapping; docs/ros2.md gives the sources and what was verified.

zenoh-bridge-ros2dds (a bridge for ROS 2 over DDS) uses plainer keys, ``<topic>`` with the leading
slash dropped and no attachment; ``convention: ros2dds`` speaks that instead.
"""

from __future__ import annotations

import queue
import re
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any, Literal

import xxhash
import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from sonoflow.errors import MessageError, OperatorError
from sonoflow.messages import (
    TYPESTORE,
    Clock,
    JointState,
    PoseStamped,
    ProbeCommand,
    Tick,
    Vector3,
    Wrench,
    WrenchStamped,
    decode,
    encode,
    header,
    msgtype_of,
    stamp_ns_of,
    time_from_ns,
)
from sonoflow.operator import Context, Source, SourceIO, Yields
from sonoflow.transport import msgtype_from_encoding, open_client, raw_attachment, unpack_attachment

ADMIN_SPACE = "@ros2_lv"
"""rmw_zenoh's liveliness prefix: a verbatim chunk, so ``*``/``**`` never match it by accident."""
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
GID_SIZE = 16
ATTACHMENT = struct.Struct("<qqB16s")
"""rmw_zenoh's attachment in Zenoh's serialization format: int64 sequence number, int64 source
timestamp (ns since the epoch), the GID as a byte sequence (LEB128 length 16, then 16 bytes)."""
DEFAULT_DEPTH = 42
"""The history depth rmw_zenoh assumes when none is given; the QoS part of a token omits defaults."""
PROBE_FRAME = "probe"

_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_MSGTYPE = re.compile(r"([A-Za-z][A-Za-z0-9_]*)/msg/([A-Za-z][A-Za-z0-9_]*)")
_DDS_TYPE = re.compile(r"([A-Za-z][A-Za-z0-9_]*)::msg::dds_::([A-Za-z][A-Za-z0-9_]*)_")


class Ros2NameError(ValueError):
    """A topic, namespace, node or type name ROS 2 would refuse (or that no key can carry)."""


# -- names ----------------------------------------------------------------------------------------
def _check_tokens(name: str, what: str) -> None:
    tokens = name.strip("/").split("/") if name.strip("/") else []
    for token in tokens:
        if not _TOKEN.fullmatch(token):
            raise Ros2NameError(
                f"{what} {name!r}: {token!r} is not a ROS 2 name token (letters, digits and '_', not starting "
                "with a digit; '~' and '{}' substitutions are not supported)"
            )


def check_namespace(namespace: str) -> str:
    """A node namespace: ``/`` or ``/a/b`` (absolute, no trailing slash)."""
    if not namespace.startswith("/") or (namespace != "/" and namespace.endswith("/")):
        raise Ros2NameError(f"namespace {namespace!r} must be '/' or start with '/' and not end with '/'")
    _check_tokens(namespace, "namespace")
    return namespace


def resolve_topic(name: str, namespace: str = "/") -> str:
    """The fully qualified name of topic ``name`` for a node in ``namespace`` (relative names join it)."""
    if not name or name.endswith("/") or "//" in name:
        raise Ros2NameError(f"topic name {name!r} is empty, has an empty token or ends with '/'")
    _check_tokens(name, "topic name")
    if name.startswith("/"):
        return name
    check_namespace(namespace)
    return f"{namespace.rstrip('/')}/{name}"


def dds_type_name(msgtype: str) -> str:
    """``pkg/msg/T`` -> ``pkg::msg::dds_::T_``, the type name rmw implementations put on the wire."""
    match = _MSGTYPE.fullmatch(msgtype)
    if match is None:
        raise Ros2NameError(f"message type {msgtype!r} is not of the form pkg/msg/Type")
    return f"{match[1]}::msg::dds_::{match[2]}_"


def ros2_type_name(dds_type: str) -> str:
    """``pkg::msg::dds_::T_`` -> ``pkg/msg/T``."""
    match = _DDS_TYPE.fullmatch(dds_type)
    if match is None:
        raise Ros2NameError(f"DDS type name {dds_type!r} is not of the form pkg::msg::dds_::Type_")
    return f"{match[1]}/msg/{match[2]}"


@cache
def type_hash(msgtype: str) -> str:
    """The REP-2016 type hash (``RIHS01_<sha256>``) that rmw_zenoh puts in keys, from our typestore."""
    if msgtype not in TYPESTORE.fielddefs:
        raise Ros2NameError(f"message type {msgtype!r} is not in the typestore, so it has no type hash")
    return str(TYPESTORE.hash_rihs01(msgtype))


def topic_key(domain_id: int, topic: str, msgtype: str) -> str:
    """rmw_zenoh's data key: ``<domain_id>/<topic without leading '/'>/<DDS type>/<type hash>``."""
    if domain_id < 0:
        raise Ros2NameError(f"domain id {domain_id} is negative")
    return f"{domain_id}/{resolve_topic(topic)[1:]}/{dds_type_name(msgtype)}/{type_hash(msgtype)}"


@dataclass(frozen=True)
class TopicKey:
    domain_id: int
    topic: str
    msgtype: str
    type_hash: str


def parse_topic_key(key: str) -> TopicKey:
    """Inverse of ``topic_key`` (the topic's own slashes are the middle chunks)."""
    parts = key.split("/")
    if len(parts) < 4 or not parts[0].isdigit() or not parts[-1].startswith("RIHS01_"):
        raise Ros2NameError(f"key {key!r} is not <domain_id>/<topic>/<DDS type>/<RIHS01 hash>")
    return TopicKey(int(parts[0]), "/" + "/".join(parts[1:-2]), ros2_type_name(parts[-2]), parts[-1])


def ros2dds_key(topic: str, bridge_namespace: str = "/") -> str:
    """zenoh-bridge-ros2dds's key for ``topic``: the name without its leading '/', under the bridge's
    ``namespace`` setting if it has one."""
    fq = resolve_topic(topic)
    check_namespace(bridge_namespace)
    return fq[1:] if bridge_namespace == "/" else f"{bridge_namespace[1:]}/{fq[1:]}"


# -- liveliness tokens ----------------------------------------------------------------------------
def mangle(name: str) -> str:
    """rmw_zenoh's mangling for token chunks: every '/' becomes '%' (so '/' alone is '%')."""
    return name.replace("/", "%")


def qos_chunk(*, depth: int = DEFAULT_DEPTH, best_effort: bool = False) -> str:
    """A token's QoS chunk: ``reliability:durability:history,depth:deadline:lifespan:liveliness``,
    each field empty when rmw_zenoh's default (reliable, volatile, keep last 42, infinite)."""
    if depth < 1:
        raise Ros2NameError(f"history depth {depth} must be at least 1")
    reliability = "2" if best_effort else ""  # RMW_QOS_POLICY_RELIABILITY_BEST_EFFORT
    return f"{reliability}::,{'' if depth == DEFAULT_DEPTH else depth}:,:,:,,"


def _entity_chunks(domain_id: int, zid: str, node_id: int, entity_id: int, kind: str, node_name: str,
                   namespace: str, enclave: str) -> str:
    if not node_name or "/" in node_name:
        raise Ros2NameError(f"node name {node_name!r} must be one non-empty token")
    _check_tokens(node_name, "node name")
    check_namespace(namespace)
    return (f"{ADMIN_SPACE}/{domain_id}/{zid}/{node_id}/{entity_id}/{kind}/{mangle(enclave)}/{mangle(namespace)}/"
            f"{node_name}")


def node_token(domain_id: int, zid: str, node_id: int, node_name: str, namespace: str = "/",
               enclave: str = "/") -> str:
    """``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<name>`` (enclave, namespace mangled)."""
    return _entity_chunks(domain_id, zid, node_id, node_id, NODE, node_name, namespace, enclave)


def entity_token(domain_id: int, zid: str, node_id: int, entity_id: int, kind: str, node_name: str,
                 topic: str, msgtype: str, *, namespace: str = "/", qos: str | None = None,
                 enclave: str = "/") -> str:
    """A publisher's (MP) or subscription's (MS) token: its node's chunks with the entity id, then the
    mangled fully qualified topic, the DDS type name, the type hash and the QoS chunk."""
    if kind not in (PUBLISHER, SUBSCRIPTION):
        raise Ros2NameError(f"entity kind {kind!r} is not {PUBLISHER!r} or {SUBSCRIPTION!r}")
    base = _entity_chunks(domain_id, zid, node_id, entity_id, kind, node_name, namespace, enclave)
    fq = resolve_topic(topic, namespace)
    qos = qos if qos is not None else qos_chunk()
    return f"{base}/{mangle(fq)}/{dds_type_name(msgtype)}/{type_hash(msgtype)}/{qos}"


@dataclass(frozen=True)
class Token:
    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    enclave: str
    namespace: str
    node_name: str
    topic: str | None = None
    msgtype: str | None = None
    type_hash: str | None = None
    qos: str | None = None


def parse_token(key: str) -> Token:
    """A liveliness token key as rmw_zenoh's graph cache reads it (9 chunks for a node, 13 else)."""
    parts = key.split("/")
    if parts[0] != ADMIN_SPACE or len(parts) not in (9, 13) or not all(parts) or not parts[1].isdigit():
        raise Ros2NameError(f"liveliness key {key!r} is not an rmw_zenoh token (9 or 13 non-empty chunks)")
    unmangle = lambda s: s.replace("%", "/")  # noqa: E731
    common = (int(parts[1]), parts[2], parts[3], parts[4], parts[5], unmangle(parts[6]), unmangle(parts[7]),
              unmangle(parts[8]))
    if len(parts) == 9:
        return Token(*common)
    return Token(*common, topic=unmangle(parts[9]), msgtype=ros2_type_name(parts[10]), type_hash=parts[11],
                 qos=parts[12])


def xxh3_128(data: bytes) -> bytes:
    """XXH3-128 of ``data`` as rmw_zenoh lays it in a GID (low 64 bits then high, little endian)."""
    return xxhash.xxh3_128_intdigest(data).to_bytes(16, "little")


def entity_gid(token: str) -> bytes:
    """An entity's 16-byte GID: rmw_zenoh hashes the token key with XXH3-128, so every reader of the
    token derives the same GID."""
    return xxh3_128(token.encode())


# -- attachments ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Ros2Attachment:
    sequence: int
    source_timestamp_ns: int
    gid: bytes


def encode_attachment(sequence: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The 33 bytes an rmw_zenoh subscription needs with every sample (it drops samples without)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, not {len(gid)}")
    return ATTACHMENT.pack(sequence, source_timestamp_ns, GID_SIZE, gid)


def decode_attachment(raw: bytes | None) -> Ros2Attachment | None:
    """rmw_zenoh's attachment, or None for anything else (none, ours, zenoh-bridge-ros2dds')."""
    if raw is None or len(raw) != ATTACHMENT.size:
        return None
    sequence, stamp_ns, gid_len, gid = ATTACHMENT.unpack(raw)
    if gid_len != GID_SIZE:
        return None
    return Ros2Attachment(sequence, stamp_ns, gid)


# -- renaming -------------------------------------------------------------------------------------
Rules = Sequence[tuple[str, str]]


def rename(name: str, rules: Rules) -> str:
    """Apply the first rule whose prefix matches ``name`` at a '/' boundary: ``("rig/robot", "/robot")``
    turns ``rig/robot/wrench`` into ``/robot/wrench``. A clear error when no rule matches."""
    for old, new in rules:
        old_stem, new_stem = old.rstrip("/"), new.rstrip("/")
        if name == old_stem or name.startswith(old_stem + "/"):
            return new_stem + name[len(old_stem):]
    raise Ros2NameError(f"no renaming rule matches {name!r} (prefixes: {[old for old, _ in rules]})")


def invert(rules: Rules) -> list[tuple[str, str]]:
    """The rules that rename back."""
    return [(new, old) for old, new in rules]


def key_to_topic(key: str, rules: Rules = ()) -> str:
    """A ROS 2 topic for one of our keys: renamed by ``rules`` if given, else ``/`` + key."""
    topic = rename(key, rules) if rules else "/" + key
    return resolve_topic(topic)


# -- the command mapping --------------------------------------------------------------------------
def command_to_ros2(cmd: Any) -> tuple[Any, Any]:
    """A ProbeCommand as two standard messages: the target as ``geometry_msgs/PoseStamped`` (the
    command's header, patient frame) and the force setpoint as ``geometry_msgs/WrenchStamped`` with
    ``force.z = force_n`` along the probe axis (frame ``probe``), the convention of our wrench key."""
    target = PoseStamped(header=cmd.header, pose=cmd.target)
    stamp_ns = stamp_ns_of(cmd) or 0
    force = WrenchStamped(header=header(stamp_ns, PROBE_FRAME),
                          wrench=Wrench(force=Vector3(x=0.0, y=0.0, z=float(cmd.force_n)),
                                        torque=Vector3(x=0.0, y=0.0, z=0.0)))
    return target, force


# -- the bridge -----------------------------------------------------------------------------------
@dataclass
class Endpoint:
    """One ROS 2 topic the bridge subscribes to (kind MS, feeding ``port``) or publishes (MP)."""

    kind: str
    port: str
    topic: str
    msgtype: str
    key: str
    token: str
    gid: bytes
    publisher: Any = None
    sequence: int = 0


_Event = tuple[str, Endpoint, bytes, bytes | None]
_TOPIC_FIELDS = ("joint_states_topic", "probe_pose_topic", "wrench_topic", "target_pose_topic", "target_wrench_topic",
                 "command_topic", "clock_topic")


class Ros2Robot(Source):
    """A ROS 2 robot driver in the simulated robot's place: its joint state, probe pose and wrench
    topics come out on the robot's ports; each probe command goes to its target pose and target
    wrench topics; each tick goes out as /clock, so nodes with ``use_sim_time`` keep the flow's time
    (the stamps of what they publish are passed on as they are). Payloads stay the same CDR."""

    class Config(BaseModel):
        model_config = ConfigDict(frozen=True, extra="forbid")
        connect: str = Field("tcp/127.0.0.1:7447", description="the ROS 2 graph's Zenoh router (rmw_zenohd)")
        domain_id: int = Field(0, ge=0, le=232, description="ROS_DOMAIN_ID")
        convention: Literal["rmw_zenoh", "ros2dds"] = "rmw_zenoh"
        ros2dds_namespace: str = Field("/", description="zenoh-bridge-ros2dds's namespace setting")
        node_name: str = "sonoflow_robot"
        node_namespace: str = "/"
        joint_states_topic: str = "/joint_states"
        probe_pose_topic: str = "/probe/pose"
        wrench_topic: str = "/probe/wrench"
        target_pose_topic: str = Field("/probe/target_pose", description="'' to not publish it")
        target_wrench_topic: str = Field("/probe/target_wrench", description="'' to not publish it")
        command_topic: str = Field("", description="our ProbeCommand as is, for a side that has sonoflow_msgs")
        clock_topic: str = Field("/clock", description="'' to not publish tick stamps as rosgraph_msgs/Clock")
        depth: int = Field(10, ge=1, le=10_000, description="history depth announced in the tokens")
        queue_size: int = Field(1000, ge=1, description="arrivals buffered for the device thread")

        @field_validator("node_namespace", "ros2dds_namespace")
        @classmethod
        def _namespace(cls, value: str) -> str:
            return check_namespace(value)

        @field_validator(*_TOPIC_FIELDS, mode="before")
        @classmethod
        def _no_topic(cls, value: Any) -> Any:
            return "" if value is None else value  # `--set robot.clock_topic=` turns it off

        @field_validator(*_TOPIC_FIELDS)
        @classmethod
        def _topic(cls, value: str) -> str:
            if value:
                resolve_topic(value)  # relative names are resolved against node_namespace in setup
            return value

        @field_validator("node_name")
        @classmethod
        def _node_name(cls, value: str) -> str:
            node_token(0, "0", 0, value)
            return value

    inputs = {"command": ProbeCommand, "tick": Tick}
    outputs = {"joint_states": JointState, "probe_pose": PoseStamped, "wrench": WrenchStamped, "clock": Clock}
    NODE_ID = 0

    def setup(self, ctx: Context) -> None:
        cfg = ctx.config
        self._cfg, self._log = cfg, ctx.log
        self._rmw = cfg.convention == "rmw_zenoh"
        self._events: queue.Queue[_Event] = queue.Queue()  # arrivals bounded by queue_size, commands never dropped
        self._accepting = threading.Event()
        self._dropped = 0
        self._undecodable: dict[str, int] = {}
        self._foreign: set[str] = set()
        self._last_seq: dict[tuple[str, bytes], int] = {}
        self.missed: dict[str, int] = {}
        try:
            self._session = open_client(cfg.connect)
        except Exception as exc:  # zenoh raises its own error type for a refused or timed-out connect
            raise OperatorError(f"{ctx.operator_id}: cannot reach the ROS 2 Zenoh router at {cfg.connect}: "
                                f"{exc}") from exc
        self.zid = str(self._session.info.zid())
        self.tokens: list[str] = []
        self._declared: list[Any] = []
        self._subscribers: list[Any] = []
        if self._rmw:
            self._declare(node_token(cfg.domain_id, self.zid, self.NODE_ID, cfg.node_name, cfg.node_namespace))
        specs = [
            (SUBSCRIPTION, "joint_states", cfg.joint_states_topic, JointState),
            (SUBSCRIPTION, "probe_pose", cfg.probe_pose_topic, PoseStamped),
            (SUBSCRIPTION, "wrench", cfg.wrench_topic, WrenchStamped),
            (PUBLISHER, "target_pose", cfg.target_pose_topic, PoseStamped),
            (PUBLISHER, "target_wrench", cfg.target_wrench_topic, WrenchStamped),
            (PUBLISHER, "command", cfg.command_topic, ProbeCommand),
            (PUBLISHER, "clock", cfg.clock_topic, Clock),
        ]
        self.endpoints: dict[str, Endpoint] = {}
        for entity_id, (kind, port, topic, cls) in enumerate(((k, p, t, c) for k, p, t, c in specs if t), 1):
            end = self._endpoint(kind, port, topic, msgtype_of(cls), entity_id)
            if kind == SUBSCRIPTION:
                self._subscribers.append(self._session.declare_subscriber(end.key, self._on_sample_for(end)))
            else:
                end.publisher = self._session.declare_publisher(end.key)
            self.endpoints[f"{kind}:{port}"] = end
            ctx.log.info("%s %s (%s) as key %s", "subscribes to" if kind == SUBSCRIPTION else "publishes",
                         end.topic, end.msgtype, end.key)
        self._outbound = {e.port: e for e in self.endpoints.values() if e.kind == PUBLISHER}

    def _endpoint(self, kind: str, port: str, topic: str, msgtype: str, entity_id: int) -> Endpoint:
        cfg = self._cfg
        try:
            fq = resolve_topic(topic, cfg.node_namespace)
            key = topic_key(cfg.domain_id, fq, msgtype) if self._rmw else ros2dds_key(fq, cfg.ros2dds_namespace)
            token = entity_token(cfg.domain_id, self.zid, self.NODE_ID, entity_id, kind, cfg.node_name, fq,
                                 msgtype, namespace=cfg.node_namespace, qos=qos_chunk(depth=cfg.depth))
        except Ros2NameError as exc:
            raise OperatorError(f"config for {port!r}: {exc}") from exc
        if self._rmw:
            self._declare(token)
        return Endpoint(kind, port, fq, msgtype, key, token, entity_gid(token))

    def _declare(self, key: str) -> None:
        self.tokens.append(key)
        self._declared.append(self._session.liveliness().declare_token(key))

    def _on_sample_for(self, end: Endpoint) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            if not self._accepting.is_set():
                return  # what a running robot published before the flow started (or after) is not the flow's
            if self._events.qsize() >= self._cfg.queue_size:
                self._dropped += 1
                return
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            self._events.put(("in", end, sample.payload.to_bytes(), att))
        return on_sample

    # -- flow side: runs on the node's main thread -------------------------------------------------
    def on_input(self, port: str, msg: Any, ctx: Context) -> Yields:
        if port == "tick":
            clock = Clock(clock=time_from_ns(stamp_ns_of(msg) or 0))
            self._send("clock", clock)
            yield "clock", clock
            return
        target, force = command_to_ros2(msg)
        self._send("target_pose", target)
        self._send("target_wrench", force)
        self._send("command", msg)

    def _send(self, port: str, msg: Any) -> None:
        end = self._outbound.get(port)
        if end is not None:  # the device thread stamps it and puts it out
            self._events.put(("out", end, bytes(encode(msg)), None))

    # -- device side: its own thread ---------------------------------------------------------------
    def run_source(self, ctx: Context, io: SourceIO) -> None:
        self._accepting.set()
        while not io.stopping():
            try:
                event = self._events.get(timeout=0.05)
            except queue.Empty:
                continue
            self._handle(event, io)
            if self._dropped:
                ctx.log.warning("%d arrivals dropped: the queue of %d was full", self._dropped, self._cfg.queue_size)
                self._dropped = 0
        self._accepting.clear()
        while True:  # stopping: what the flow still sent goes out, arrivals no longer count
            try:
                event = self._events.get_nowait()
            except queue.Empty:
                return
            if event[0] == "out":
                self._handle(event, io)

    def _handle(self, event: _Event, io: SourceIO) -> None:
        direction, end, payload, att = event
        if direction == "out":
            end.sequence += 1  # rmw_zenoh numbers from 1 per publisher
            attachment = encode_attachment(end.sequence, io.receive_stamp_ns(), end.gid) if self._rmw else None
            end.publisher.put(payload, attachment=attachment)
            return
        self._observe(end, att)
        try:
            msg = decode(payload, end.msgtype)
        except MessageError as exc:
            count = self._undecodable[end.key] = self._undecodable.get(end.key, 0) + 1
            if count == 1:
                self._log.error("undecodable payload on %s (key %s): %s; skipping such payloads", end.topic,
                                end.key, exc)
            return
        io.emit(end.port, msg)

    def _observe(self, end: Endpoint, raw: bytes | None) -> None:
        """Count messages lost per ROS 2 publisher from the sequence numbers of its attachments."""
        att = decode_attachment(raw)
        if att is None:
            if self._rmw and end.key not in self._foreign:
                self._foreign.add(end.key)
                self._log.warning("samples on %s come without an rmw_zenoh attachment (not a ROS 2 node?)", end.key)
            return
        last = self._last_seq.get((end.key, att.gid))
        if last is not None and att.sequence > last + 1:
            lost = att.sequence - last - 1
            self.missed[end.topic] = self.missed.get(end.topic, 0) + lost
            self._log.warning("%s: %d messages lost before sequence %d", end.topic, lost, att.sequence)
        self._last_seq[(end.key, att.gid)] = att.sequence

    def on_stop(self, ctx: Context) -> None:
        """Leave the ROS 2 graph: tokens first, so tools see us go before the session closes."""
        for token in self._declared:
            token.undeclare()
        for sub in self._subscribers:
            sub.undeclare()
        self._session.close()


# -- the mirror: our keys as ROS 2 topics, for rviz2, ros2 topic echo and ros2 bag -----------------
class Mirror:
    """Republishes our keys onto a ROS 2 graph as rmw_zenoh topics: the same CDR bytes, rmw_zenoh's
    attachment, one publisher token per topic (declared when its first message arrives; the type
    comes from the ``application/cdr;<type>`` encoding our publishers set). End-of-stream markers
    and payloads of unknown types are not mirrored."""

    def __init__(self, source: zenoh.Session, graph: zenoh.Session, key_expr: str, *, rules: Rules = (),
                 domain_id: int = 0, node_name: str = "sonoflow_mirror", depth: int = 10) -> None:
        self._graph = graph
        self._rules = rules
        self._domain_id = domain_id
        self._node_name = node_name
        self._qos = qos_chunk(depth=depth)
        self._lock = threading.Lock()
        self._zid = str(graph.info.zid())
        self.topics: dict[str, Endpoint] = {}
        self.skipped: dict[str, str] = {}
        self._tokens = [graph.liveliness().declare_token(node_token(domain_id, self._zid, 0, node_name))]
        self._sub = source.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        ours = unpack_attachment(raw_attachment(sample))
        if ours is not None and ours.end_of_stream:
            return
        with self._lock:
            end = self.topics.get(key)
            if end is None and key not in self.skipped:
                end = self._declare(key, msgtype_from_encoding(sample.encoding))
            if end is None:
                return
            end.sequence += 1  # a tool process, not an operator: it stamps with the wall clock itself
            end.publisher.put(sample.payload.to_bytes(),
                              attachment=encode_attachment(end.sequence, time.time_ns(), end.gid))

    def _declare(self, key: str, msgtype: str | None) -> Endpoint | None:
        try:
            if msgtype is None:
                raise Ros2NameError("its encoding names no message type")
            topic = key_to_topic(key, self._rules)
            token = entity_token(self._domain_id, self._zid, 0, len(self.topics) + 1, PUBLISHER, self._node_name,
                                 topic, msgtype, qos=self._qos)
            end = Endpoint(PUBLISHER, key, topic, msgtype, topic_key(self._domain_id, topic, msgtype), token,
                           entity_gid(token))
        except Ros2NameError as exc:
            self.skipped[key] = str(exc)
            return None
        end.publisher = self._graph.declare_publisher(end.key)
        self._tokens.append(self._graph.liveliness().declare_token(token))
        self.topics[key] = end
        return end

    def close(self) -> None:
        self._sub.undeclare()
        with self._lock:
            for token in self._tokens:
                token.undeclare()
            for end in self.topics.values():
                end.publisher.undeclare()


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m operators.bridges.ros2 --from ENDPOINT --to ENDPOINT [--key 'rig/**']``: mirror a
    running flow's keys onto a ROS 2 graph until interrupted."""
    import argparse
    import signal

    parser = argparse.ArgumentParser(prog="python -m operators.bridges.ros2", description=main.__doc__)
    parser.add_argument("--from", dest="source", required=True, help="the flow's router, e.g. tcp/127.0.0.1:7448")
    parser.add_argument("--to", dest="graph", default="tcp/127.0.0.1:7447", help="the ROS 2 graph's router")
    parser.add_argument("--key", default="**", help="key expression of the keys to mirror")
    parser.add_argument("--rename", action="append", default=[], metavar="OURS=THEIRS",
                        help="prefix rule, e.g. rig/us=/us (repeatable; default: '/' + key)")
    parser.add_argument("--domain-id", type=int, default=0)
    parser.add_argument("--node-name", default="sonoflow_mirror")
    args = parser.parse_args(argv)
    if any("=" not in r for r in args.rename):
        parser.error("--rename takes OURS=THEIRS")
    rules = [(ours, theirs) for ours, _, theirs in (r.partition("=") for r in args.rename)]
    source = open_client(args.source)
    graph = source if args.graph == args.source else open_client(args.graph)
    mirror = Mirror(source, graph, args.key, rules=rules, domain_id=args.domain_id, node_name=args.node_name)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    reported: set[str] = set()
    while not done.wait(0.5):
        for key, end in list(mirror.topics.items()):
            if key not in reported:
                reported.add(key)
                print(f"{key} -> {end.topic} ({end.msgtype})", flush=True)
        for key, why in list(mirror.skipped.items()):
            if key not in reported:
                reported.add(key)
                print(f"{key}: not mirrored: {why}", flush=True)
    mirror.close()
    for session in {id(source): source, id(graph): graph}.values():
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
