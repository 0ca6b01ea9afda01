"""export/mcap.py: a recording written by the recorder's own writer, converted, and read back with the ``mcap``
reader; ROS 2 messages decoded by rosbags from the ros2msg schema text in the file, Foxglove ones by protobuf from
the FileDescriptorSet in the file, JSON with json."""

from __future__ import annotations

import json
import math

import pytest
from mcap.reader import make_reader
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.msg import get_types_from_msg

from stringpose.export.mcap import McapOptions, McapReport, write
from stringpose.export.options import ExportOptions, ExportReport
from stringpose_client.messages import Flags, Keys, encode_pose_fields
from stringpose_client.recording_format import RecordingWriter, header_map
from tests.support.foxglove_decode import ProtobufDecoder

RIG = "mcaprig"
T0_NS = 1_765_000_000_000_000_000


def make_recording(path, n: int, invalid_every: int = 5) -> dict[int, tuple[bool, int, list[float]]]:
    w = RecordingWriter(path, header_map(RIG, Keys(RIG).pose, 1024))
    truth = {}
    for seq in range(1, n + 1):
        valid = seq % invalid_every != 0
        flags = 0 if valid else int(Flags.BOARD_TIMEOUT)
        t_ns = T0_NS + seq * 1_000_000
        pos = [5.0 * math.sin(seq / 100), -3.0, 150.0 + seq * 0.01]
        half = 0.01 * math.sin(seq / 50)
        quat = [math.cos(half), 0.0, math.sin(half), 0.0]
        payload = encode_pose_fields(seq, t_ns, 10_000 + seq, seq * 49152, pos, quat, [0.0, 2 * half, 0.0],
                                     [400.0] * 6, 1e-4, 3, valid, flags, "paper-table2")  # fmt: skip
        w.write_sample(t_ns + 300_000, 10_000 + seq + 300_000, payload)
        truth[seq] = (valid, t_ns, pos, quat)
    w.close()
    return truth


def test_round_trip_through_the_mcap_reader(tmp_path):
    src, out = tmp_path / "r.sprec", tmp_path / "r.mcap"
    truth = make_recording(src, 3000)
    report = write(src, out, McapOptions(chunk_size=64 * 1024))
    assert isinstance(report, ExportReport)  # like every writer of the registry
    n_valid = sum(v[0] for v in truth.values())
    assert (report.samples, report.valid_samples, report.valid, report.decode_errors) == (3000, n_valid, n_valid, 0)
    assert report.outputs == [str(out)] and report.bytes == report.out_bytes == out.stat().st_size
    assert (report.frames, report.gaps, report.read) == (0, [], {"problems": []})
    p = f"/stringpose/{RIG}"
    assert report.messages[f"{p}/pose"] == n_valid and report.messages[f"{p}/pose_status"] == 3000
    assert not (tmp_path / "r.mcap.partial").exists()

    ros = get_typestore(Stores.EMPTY)
    pb = ProtobufDecoder()
    seen: dict[str, list] = {}
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) > 1  # chunked
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert summary.statistics.message_count == sum(report.messages.values())
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema.encoding == "ros2msg":
                if schema.name not in ros.types:  # the definition text in the file, parsed by rosbags
                    ros.register(_types_from_concatenated(schema.name, schema.data.decode()))
                msg = ros.deserialize_cdr(message.data, schema.name)
            elif schema.encoding == "protobuf":
                msg = pb.decode(schema.name, schema.data, message.data)
            else:
                assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
                msg = json.loads(message.data)
            seen.setdefault(channel.topic, []).append((message.log_time, msg))
    assert set(seen) == set(report.messages)

    poses = seen[f"{p}/pose"]
    assert len(poses) == n_valid
    by_t = {v[1]: (s, v) for s, v in truth.items()}
    for log_time, m in poses:
        seq, (valid, t_ns, pos, quat) = by_t[log_time]
        assert valid and m.header.frame_id == "ring"
        assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == t_ns == log_time
        assert [m.pose.position.x, m.pose.position.y, m.pose.position.z] == pytest.approx([v / 1000 for v in pos])
        assert [m.pose.orientation.w, m.pose.orientation.y] == pytest.approx([quat[0], quat[2]])
    levels = [m.status[0].level for _, m in seen[f"{p}/pose_status"]]
    assert levels.count(2) == 3000 - n_valid and levels.count(0) == n_valid

    fox = seen[f"{p}/foxglove/pose"]
    assert len(fox) == n_valid and len(seen[f"{p}/tf"]) == n_valid
    t, m = fox[10]
    seq, (_, t_ns, pos, _) = by_t[t]
    assert m.frame_id == "ring" and m.timestamp.seconds * 10**9 + m.timestamp.nanos == t_ns
    assert m.pose.position.z == pytest.approx(pos[2] / 1000)
    tf = seen[f"{p}/tf"][0][1].transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("ring", "helmet")
    scene = seen[f"{p}/scene"]
    assert {e.id for e in scene[0][1].entities} == {"ring", "helmet"}
    assert len(scene[0][1].entities[0].spheres) == 6
    strings = [m for _, m in scene[1:]]
    assert strings and all(len(m.entities[0].lines[0].points) == 12 for m in strings)
    assert 0.5 * 3 * 30 <= len(strings) <= 3 * 30 + 2  # 3 s of recording at 30 Hz
    samples = [m for _, m in seen[f"{p}/sample"]]
    assert [s["seq"] for s in samples] == list(range(1, 3001))
    assert samples[4]["valid"] is False and samples[4]["flag_names"] == ["BOARD_TIMEOUT"]


def _types_from_concatenated(name: str, text: str) -> dict:
    """ros2msg schema data: the type's definition, then ``===`` separated ``MSG: pkg/Name`` dependencies."""
    parts = text.split("=" * 80 + "\n")
    types = dict(get_types_from_msg(parts[0], name))
    for part in parts[1:]:
        head, _, body = part.partition("\n")
        pkg, _, short = head.removeprefix("MSG: ").strip().partition("/")
        types.update(get_types_from_msg(body, f"{pkg}/msg/{short}"))
    return types


def test_the_ros2_profile_has_only_ros2_channels(tmp_path):
    src, out = tmp_path / "r.sprec", tmp_path / "r.mcap"
    make_recording(src, 200)
    write(src, out, McapOptions(profile="ros2", compression="lz4"))
    with open(out, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert {(c.message_encoding) for c in summary.channels.values()} == {"cdr"}
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}


def test_bad_input_changes_nothing(tmp_path):
    src, out = tmp_path / "r.sprec", tmp_path / "r.mcap"
    make_recording(src, 10)
    out.write_bytes(b"keep")
    with pytest.raises(FileExistsError):
        write(src, out)
    assert out.read_bytes() == b"keep"
    for bad, match in (
        ({"profile": "rosbag"}, "profile"),
        ({"chunk_size": 10}, "chunk_size"),
        ({"scene_hz": -1}, "scene"),
    ):
        with pytest.raises(ValueError, match=match):
            McapOptions(**bad)  # refused when made, before anything is read or written
    not_a_recording = tmp_path / "junk.sprec"
    not_a_recording.write_bytes(b"hello")
    with pytest.raises(ValueError, match="not a stringpose recording"):
        write(not_a_recording, tmp_path / "y.mcap")
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "y.mcap").exists()
    assert not list(tmp_path.glob("*.partial"))


def test_export_to_mcap_through_the_registry(tmp_path):
    """``stringpose export --to mcap``: the registry's writer, read back with the mcap reader."""
    from stringpose.export import writer

    rec = tmp_path / "run.sprec"
    truth = make_recording(rec, 40)
    out = tmp_path / "run.mcap"
    report = writer("mcap")(rec, out, ExportOptions())
    assert isinstance(report, McapReport) and report.profile == "foxglove+ros2" and report.compression == "zstd"
    rep = report.as_dict()
    assert rep["format"] == "mcap" and rep["samples"] == len(truth) and rep["read"]["problems"] == []
    write(rec, tmp_path / "defaults.mcap", McapOptions())  # plain export options: the MCAP's defaults, to the byte
    assert (tmp_path / "defaults.mcap").read_bytes() == out.read_bytes()
    with out.open("rb") as f:
        topics = {ch.topic for _, ch, _ in make_reader(f).iter_messages()}
    assert topics and any("pose" in t for t in topics)
    with pytest.raises(FileExistsError):  # an existing file is not overwritten unless asked
        writer("mcap")(rec, out, ExportOptions())
