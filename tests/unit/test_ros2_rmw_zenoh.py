"""The ROS 2 bridge's formats, without processes: rmw_zenoh key expressions, liveliness tokens (parsed by the
rmw_zenoh rules of tests/support/rmw_zenoh_subscriber.py), the 33-byte attachment, and the CDR messages read back
by rosbags' own deserializer."""

from __future__ import annotations

import struct

import pytest
import xxhash
import zenoh
import zenoh.ext as zext

from stringpose.bridges import rmw_zenoh as rz
from stringpose.interop.ros2_messages import POSE_TYPE, STATUS_TYPE, Ros2Messages, type_hash, typestore
from stringpose_client.messages import Flags, PoseSample
from tests.support.rmw_zenoh_subscriber import Rejected, parse_qos, parse_token

POSE_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"  # geometry_msgs PoseStamped
NODE = rz.NodeInfo(0, "4f2a9c1d0e8b7a6f5e4d3c2b1a09f8e7", 0, "/stringpose", "rig1_bridge")


def sample(valid: bool = True, flags: int = 0, seq: int = 7) -> PoseSample:
    return PoseSample(seq, 1_765_000_000_123_456_789, 42, 0, [12.5, -3.0, 151.25], [0.9998, 0.0175, 0.0, 0.0],
                      [0.0, 0.0, 0.035], [400.0] * 6, 1e-4, 3, valid, flags, "paper-table2")  # fmt: skip


def test_the_data_key_expression_is_rmw_zenohs():
    assert type_hash(POSE_TYPE, "jazzy") == type_hash(POSE_TYPE, "kilted") == POSE_HASH
    key = rz.topic_key_expr(0, "/stringpose/rig1/pose", POSE_TYPE, POSE_HASH)
    assert key == f"0/stringpose/rig1/pose/geometry_msgs::msg::dds_::PoseStamped_/{POSE_HASH}"
    assert rz.topic_key_expr(17, "/a", STATUS_TYPE, "H") == "17/a/diagnostic_msgs::msg::dds_::DiagnosticArray_/H"
    zenoh.KeyExpr(key)  # a valid Zenoh key expression


def test_tokens_are_accepted_by_rmw_zenohs_parser():
    node = parse_token(rz.node_token(NODE))
    assert (node.kind, node.domain_id, node.zid, node.nid, node.id) == ("NN", 0, NODE.zid, "0", "0")
    assert (node.enclave, node.namespace, node.node) == ("/", "/stringpose", "rig1_bridge")
    tok = rz.publisher_token(NODE, 1, "/stringpose/rig1/pose", POSE_TYPE, POSE_HASH, rz.Qos())
    assert tok.split("/")[9] == "%stringpose%rig1%pose"  # the topic, mangled
    mp = parse_token(tok)
    assert (mp.kind, mp.id, mp.topic, mp.type_name, mp.type_hash) == (
        "MP",
        "1",
        "/stringpose/rig1/pose",
        "geometry_msgs::msg::dds_::PoseStamped_",
        POSE_HASH,
    )
    assert mp.qos == {"reliability": "1", "durability": "2", "history": "1", "depth": "10"}
    best_effort = rz.Qos(reliability=rz.BEST_EFFORT, depth=5).token_part()
    assert parse_qos(best_effort)["reliability"] == "2"
    zenoh.KeyExpr(tok)


@pytest.mark.parametrize("bad", [
    "@ros2_lv/0/zid/0/0/NN/%/%",  # too few parts
    "@ros2_lv/0/zid/0/0/NN//%ns/node",  # an empty part
    "@ros2/0/zid/0/0/NN/%/%ns/node",  # wrong admin space
    "@ros2_lv/0/zid/0/0/XX/%/%ns/node",  # unknown entity kind
    "@ros2_lv/0/zid/0/1/MP/%/%ns/node/%t/T/H",  # a publisher without QoS
    "@ros2_lv/0/zid/0/1/MP/%/%ns/node/%t/T/H/9:2:1,10:,:,:,,",  # unknown reliability
    "@ros2_lv/0/zid/0/1/MP/%/%ns/node/%t/T/H/1:2:1,x:,:,:,,",  # depth not a number
])  # fmt: skip
def test_the_token_parser_rejects_what_rmw_zenoh_rejects(bad):
    with pytest.raises(Rejected):
        parse_token(bad)


def test_names_are_checked_before_anything_is_declared():
    with pytest.raises(ValueError, match="not a valid token"):
        rz.topic_key_expr(0, "/stringpose/1rig/pose", POSE_TYPE, POSE_HASH)
    with pytest.raises(ValueError, match="node name"):
        rz.NodeInfo(0, "abc", 0, "/stringpose", "bad-name")
    with pytest.raises(ValueError, match="start with"):
        rz.check_ros_name("relative/name")


def test_the_attachment_is_33_bytes_of_zenoh_ext_serialization():
    gid = bytes(range(100, 116))
    a = rz.encode_attachment(5, 1_765_000_000_000_000_001, gid)
    assert len(a) == 33 == rz.ATTACHMENT_SIZE
    assert struct.unpack_from("<qq", a) == (5, 1_765_000_000_000_000_001) and a[16] == 16 and a[17:] == gid
    # zenoh's own deserializer (what rmw_zenoh's zenoh::ext::Deserializer reads) gives the same three values
    assert zext.z_deserialize(tuple[zext.Int64, zext.Int64, bytes], zenoh.ZBytes(a)) == (5, 1_765_000_000_000_000_001,
                                                                                        gid)  # fmt: skip
    assert rz.decode_attachment(a) == (5, 1_765_000_000_000_000_001, gid)
    with pytest.raises(ValueError, match="33 bytes"):
        rz.decode_attachment(a[:-1])
    with pytest.raises(ValueError, match="16 bytes"):
        rz.encode_attachment(1, 0, gid[:-1])
    with pytest.raises(ValueError, match="start at 1"):
        rz.encode_attachment(0, 0, gid)


def test_the_gid_is_xxh3_128_of_the_token_low_half_first():
    tok = rz.node_token(NODE)
    d = xxhash.xxh3_128(tok.encode()).digest()  # big-endian canonical: high64 then low64
    assert rz.entity_gid(tok) == d[8:][::-1] + d[:8][::-1]
    assert rz.entity_gid(tok) == parse_token(tok).gid
    assert rz.entity_gid(tok) != rz.entity_gid(tok + "x")


def test_pose_stamped_cdr_reads_back_with_rosbags():
    m = Ros2Messages("rig1")
    s = sample()
    cdr = m.pose_cdr(s)
    assert cdr[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    back = typestore("jazzy").deserialize_cdr(cdr, POSE_TYPE)
    assert back.header.frame_id == "ring"
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (1_765_000_000, 123_456_789)
    p, q = back.pose.position, back.pose.orientation
    assert (p.x, p.y, p.z) == pytest.approx((0.0125, -0.003, 0.15125))  # metres
    assert (q.w, q.x, q.y, q.z) == pytest.approx((0.9998, 0.0175, 0.0, 0.0))


def test_an_invalid_sample_never_becomes_a_pose():
    with pytest.raises(ValueError, match="not valid"):
        Ros2Messages("rig1").pose_cdr(sample(valid=False, flags=int(Flags.BOARD_TIMEOUT)))


@pytest.mark.parametrize(("valid", "flags", "level", "words"), [
    (True, 0, 0, ["valid"]),
    (True, int(Flags.UNCALIBRATED | Flags.LATE), 1, ["valid", "UNCALIBRATED", "LATE"]),
    (False, int(Flags.NOT_HOMED | Flags.LENGTH_JUMP), 2, ["INVALID", "NOT_HOMED", "LENGTH_JUMP"]),
])  # fmt: skip
def test_status_levels_and_flags_read_back(valid, flags, level, words):
    m = Ros2Messages("rig1")
    back = typestore("jazzy").deserialize_cdr(m.status_cdr(sample(valid, flags)), STATUS_TYPE)
    (st,) = back.status
    assert st.level == level and st.hardware_id == "rig1" and st.name == "stringpose/rig1/pose"
    assert all(w in st.message for w in words)
    values = {kv.key: kv.value for kv in st.values}
    assert values == {"seq": "7", "valid": str(valid).lower(), "flags": str(flags), "calibration": "paper-table2",
                      "t_mono_ns": "42"}  # fmt: skip
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (1_765_000_000, 123_456_789)
    stale = typestore("jazzy").deserialize_cdr(m.stale_cdr(5_000_000_001, "core gone"), STATUS_TYPE)
    assert stale.status[0].level == 3 and "core gone" in stale.status[0].message


def test_an_unknown_distribution_is_a_clear_error():
    with pytest.raises(ValueError, match="jazzy, kilted"):
        Ros2Messages("rig1", distro="humble")
