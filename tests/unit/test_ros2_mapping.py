"""The ROS 2 mapping against documented vectors: rmw_zenoh's docs/design.md (keys, tokens, attachment
layout), Zenoh's own serializer (the format rmw_zenoh's attachment is written in), type hashes seen
on real ROS 2 graphs, and zenoh-plugin-ros2dds's key rule."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import zenoh
import zenoh.ext as zext

from operators.bridges.ros2 import (
    Ros2NameError,
    check_namespace,
    command_to_ros2,
    dds_type_name,
    decode_attachment,
    encode_attachment,
    entity_gid,
    entity_token,
    invert,
    key_to_topic,
    node_token,
    parse_token,
    parse_topic_key,
    qos_chunk,
    rename,
    resolve_topic,
    ros2_type_name,
    ros2dds_key,
    topic_key,
    type_hash,
    xxh3_128,
)
from sonoflow.messages import Point, Pose, ProbeCommand, Quaternion, header
from sonoflow.transport import pack_attachment

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"  # design.md
LISTENER_ZID = "aac3178e146ba6f1fc6e6a4085e77f21"  # design.md's examples
TALKER_ZID = "8b20917502ee955ac4476e0266340d5c"


# -- type names and hashes -------------------------------------------------------------------------
@pytest.mark.parametrize(("msgtype", "dds"), [
    ("std_msgs/msg/String", "std_msgs::msg::dds_::String_"),  # design.md
    ("sensor_msgs/msg/Image", "sensor_msgs::msg::dds_::Image_"),
    ("geometry_msgs/msg/PoseStamped", "geometry_msgs::msg::dds_::PoseStamped_"),
])
def test_type_names_are_mangled_as_on_the_wire_and_back(msgtype: str, dds: str) -> None:
    assert dds_type_name(msgtype) == dds
    assert ros2_type_name(dds) == msgtype


@pytest.mark.parametrize("bad", ["std_msgs/String", "std_msgs/srv/AddTwoInts", "String", "std_msgs/msg/", ""])
def test_a_type_name_not_of_the_msg_form_is_refused_naming_it(bad: str) -> None:
    with pytest.raises(Ros2NameError, match=repr(bad)):
        dds_type_name(bad)


@pytest.mark.parametrize(("msgtype", "expected"), [
    ("std_msgs/msg/String", STRING_HASH),  # rmw_zenoh docs/design.md
    # Seen with `ros2 topic info -v` on real ROS 2 graphs (Jazzy), quoted in projects found in the search:
    ("sensor_msgs/msg/Image", "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"),
    ("rosgraph_msgs/msg/Clock", "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564"),
    # In several independent ROS 2 client libraries' tables:
    ("geometry_msgs/msg/PoseStamped", "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"),
    ("sensor_msgs/msg/JointState", "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"),
])
def test_type_hashes_match_the_documented_vectors(msgtype: str, expected: str) -> None:
    assert type_hash(msgtype) == expected


def test_a_type_outside_the_typestore_has_no_hash() -> None:
    with pytest.raises(Ros2NameError, match="my_msgs/msg/Nope"):
        type_hash("my_msgs/msg/Nope")


# -- topic names and keys --------------------------------------------------------------------------
def test_topic_keys_are_the_documented_examples() -> None:
    assert topic_key(0, "/chatter", "std_msgs/msg/String") == f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    namespaced = topic_key(0, resolve_topic("chatter", "/robot1"), "std_msgs/msg/String")
    assert namespaced == f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    assert topic_key(2, "/chatter", "std_msgs/msg/String").startswith("2/chatter/")


def test_a_topic_key_parses_back() -> None:
    parsed = parse_topic_key(topic_key(7, "/rig/robot/joint_states", "sensor_msgs/msg/JointState"))
    assert (parsed.domain_id, parsed.topic, parsed.msgtype) == (7, "/rig/robot/joint_states",
                                                                "sensor_msgs/msg/JointState")
    assert parsed.type_hash == type_hash("sensor_msgs/msg/JointState")
    with pytest.raises(Ros2NameError, match="not <domain_id>"):
        parse_topic_key("rig/robot/joint_states")


@pytest.mark.parametrize(("name", "namespace", "fq"), [
    ("/chatter", "/", "/chatter"), ("chatter", "/", "/chatter"), ("chatter", "/robot1", "/robot1/chatter"),
    ("probe/pose", "/lbr", "/lbr/probe/pose"), ("/probe/pose", "/lbr", "/probe/pose"),
])
def test_topic_names_resolve_against_the_node_namespace(name: str, namespace: str, fq: str) -> None:
    assert resolve_topic(name, namespace) == fq


@pytest.mark.parametrize("bad", ["", "/", "a//b", "a/", "/1abc", "~/x", "/a/{node}", "/a-b", "/a b"])
def test_names_ros2_would_refuse_are_refused_naming_them(bad: str) -> None:
    with pytest.raises(Ros2NameError, match=repr(bad) if bad else "empty"):
        resolve_topic(bad)


@pytest.mark.parametrize("bad", ["robot", "/robot/", "//", "/9lives"])
def test_bad_namespaces_are_refused(bad: str) -> None:
    with pytest.raises(Ros2NameError, match="namespace"):
        check_namespace(bad)


def test_ros2dds_keys_drop_the_leading_slash_under_the_bridge_namespace() -> None:
    # zenoh-plugin-ros2dds ros2_utils.rs ros2_name_to_key_expr: name[1..], or namespace[1..] / name[1..].
    assert ros2dds_key("/chatter") == "chatter"
    assert ros2dds_key("/probe/pose", "/bot1") == "bot1/probe/pose"
    assert ros2dds_key("/a/b/c", "/fleet/bot2") == "fleet/bot2/a/b/c"


# -- liveliness tokens -----------------------------------------------------------------------------
def test_node_tokens_are_the_documented_example() -> None:
    assert node_token(2, LISTENER_ZID, 0, "listener") == f"@ros2_lv/2/{LISTENER_ZID}/0/0/NN/%/%/listener"
    assert node_token(0, LISTENER_ZID, 3, "driver", "/lbr") == f"@ros2_lv/0/{LISTENER_ZID}/3/3/NN/%/%lbr/driver"


def test_entity_tokens_are_the_documented_examples() -> None:
    sub = entity_token(2, LISTENER_ZID, 0, 10, "MS", "listener", "/chatter", "std_msgs/msg/String",
                       qos=qos_chunk(depth=10))
    assert sub == (f"@ros2_lv/2/{LISTENER_ZID}/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
                   f"{STRING_HASH}/::,10:,:,:,,")
    pub = entity_token(2, TALKER_ZID, 0, 10, "MP", "talker", "/chatter", "std_msgs/msg/String",
                       qos=qos_chunk(depth=7))
    assert pub == (f"@ros2_lv/2/{TALKER_ZID}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
                   f"{STRING_HASH}/::,7:,:,:,,")


def test_a_namespaced_entity_token_mangles_every_slash() -> None:
    token = entity_token(0, TALKER_ZID, 1, 2, "MP", "driver", "probe/pose", "geometry_msgs/msg/PoseStamped",
                         namespace="/lbr")
    parts = token.split("/")
    assert len(parts) == 13 and parts[7] == "%lbr" and parts[9] == "%lbr%probe%pose"


def test_tokens_parse_back_as_the_graph_cache_reads_them() -> None:
    token = parse_token(f"@ros2_lv/2/{TALKER_ZID}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
                        f"{STRING_HASH}/::,7:,:,:,,")
    assert (token.domain_id, token.zid, token.node_id, token.entity_id, token.kind) == (2, TALKER_ZID, "0", "10", "MP")
    assert (token.enclave, token.namespace, token.node_name, token.topic) == ("/", "/", "talker", "/chatter")
    assert (token.msgtype, token.type_hash, token.qos) == ("std_msgs/msg/String", STRING_HASH, "::,7:,:,:,,")
    node = parse_token(f"@ros2_lv/2/{LISTENER_ZID}/0/0/NN/%/%/listener")
    assert node.kind == "NN" and node.topic is None
    with pytest.raises(Ros2NameError, match="9 or 13"):
        parse_token("@ros2_lv/0/abc/0/0/NN/%/%")


def test_qos_chunks_leave_rmw_zenoh_defaults_empty() -> None:
    assert qos_chunk() == "::,:,:,:,,"  # reliable, volatile, keep last 42: all defaults
    assert qos_chunk(depth=10) == "::,10:,:,:,,"
    assert qos_chunk(depth=5, best_effort=True) == "2::,5:,:,:,,"
    with pytest.raises(Ros2NameError):
        qos_chunk(depth=0)


def test_a_bad_entity_kind_or_node_name_is_refused() -> None:
    with pytest.raises(Ros2NameError, match="'SS'"):
        entity_token(0, TALKER_ZID, 0, 1, "SS", "n", "/t", "std_msgs/msg/String")
    with pytest.raises(Ros2NameError, match="node name"):
        node_token(0, TALKER_ZID, 0, "a/b")


# -- GIDs ------------------------------------------------------------------------------------------
def test_gids_are_xxh3_128_of_the_token_as_rmw_zenoh_computes_them() -> None:
    # XXH3-128 of the empty input is 99aa06d3014798d8 6001c324468d497f (high, low); rmw_zenoh copies the
    # low 64 bits first, then the high 64, each little endian.
    assert xxh3_128(b"") == struct.pack("<QQ", 0x6001C324468D497F, 0x99AA06D3014798D8)
    token = f"@ros2_lv/0/{TALKER_ZID}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{STRING_HASH}/"
    assert entity_gid(token) == xxh3_128(token.encode()) and len(entity_gid(token)) == 16
    assert entity_gid(token) != entity_gid(token + "x")


def test_the_attachment_is_what_zenohs_serializer_writes_for_the_same_values() -> None:
    """rmw_zenoh writes it with zenoh::ext::Serializer (int64, int64, std::array<uint8_t, 16>); Zenoh's
    Python serializer implements the same format (arrays as LEB128-length sequences)."""
    gid = bytes(range(16))
    theirs = zext.z_serialize((zext.Int64(42), zext.Int64(-7), [zext.UInt8(b) for b in gid])).to_bytes()
    assert encode_attachment(42, -7, gid) == theirs
    # ... and what we write, Zenoh's deserializer reads as rmw_zenoh's subscription does.
    seq, stamp, back = zext.z_deserialize(tuple[zext.Int64, zext.Int64, list[zext.UInt8]],
                                          zenoh.ZBytes(encode_attachment(9, 1_700_000_000_000_000_001, gid)))
    assert (seq, stamp, bytes(back)) == (9, 1_700_000_000_000_000_001, gid)


def test_attachments_round_trip_and_foreign_ones_are_not_taken_for_ros2() -> None:
    gid = b"\x01" * 16
    att = decode_attachment(encode_attachment(2**62, -1, gid))
    assert att is not None and (att.sequence, att.source_timestamp_ns, att.gid) == (2**62, -1, gid)
    assert decode_attachment(None) is None
    assert decode_attachment(pack_attachment(3)) is None  # sonoflow's own 16 bytes
    assert decode_attachment(encode_attachment(1, 1, gid)[:-1]) is None
    bad_len = bytearray(encode_attachment(1, 1, gid))
    bad_len[16] = 15
    assert decode_attachment(bytes(bad_len)) is None
    with pytest.raises(ValueError, match="16 bytes"):
        encode_attachment(1, 1, b"short")


# -- renaming and the command mapping --------------------------------------------------------------
def test_renaming_works_both_ways_at_token_boundaries() -> None:
    rules = [("rig/robot", "/lbr"), ("rig/us", "/us")]
    assert rename("rig/robot/joint_states", rules) == "/lbr/joint_states"
    assert rename("rig/us/image", rules) == "/us/image"
    assert rename("/lbr/joint_states", invert(rules)) == "rig/robot/joint_states"
    assert rename("rig/robot/wrench", [("rig/robot", "/")]) == "/wrench"
    assert rename("/wrench", [("/", "rig/robot")]) == "rig/robot/wrench"
    with pytest.raises(Ros2NameError, match="rig/robotics/x"):
        rename("rig/robotics/x", rules)  # a prefix only matches whole tokens


def test_our_keys_become_ros2_topics() -> None:
    assert key_to_topic("rig/robot/joint_states") == "/rig/robot/joint_states"
    assert key_to_topic("rig/robot/joint_states", [("rig/robot", "/")]) == "/joint_states"
    with pytest.raises(Ros2NameError):
        key_to_topic("rig/@alive/robot")


def test_a_probe_command_becomes_a_target_pose_and_a_force_along_the_probe_axis() -> None:
    pose = Pose(position=Point(x=0.01, y=-0.02, z=0.03), orientation=Quaternion(x=0.0, y=1.0, z=0.0, w=0.0))
    cmd = ProbeCommand(header=header(1_234_000_000, "patient"), target=pose, force_n=12.5)
    target, force = command_to_ros2(cmd)
    assert target.header == cmd.header and target.pose == pose
    assert (force.header.stamp, force.header.frame_id) == (cmd.header.stamp, "probe")
    assert np.allclose([force.wrench.force.x, force.wrench.force.y, force.wrench.force.z], [0, 0, 12.5])
    assert (force.wrench.torque.x, force.wrench.torque.y, force.wrench.torque.z) == (0.0, 0.0, 0.0)
