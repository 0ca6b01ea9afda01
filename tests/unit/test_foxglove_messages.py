"""The Foxglove side without processes: messages decoded with protobuf from their own schemas, the strings drawn
where the pose puts the helmet points, and the shipped layout equal to the one the code builds."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stringpose.bridges.foxglove_layout import layout_json
from stringpose.config import published_calibration
from stringpose.interop import foxglove_messages as fx
from stringpose_client.messages import Flags, PoseSample
from tests.support.foxglove_decode import ProtobufDecoder
from tests.support.processes import REPO

G = published_calibration()


def decode(msg):
    sc = type(msg).get_schema()
    return ProtobufDecoder().decode(sc.name, bytes(sc.data), msg.encode())


def sample(valid=True, flags=0):
    half = math.radians(10) / 2  # 10 degrees about z
    return PoseSample(3, 1_765_000_000_250_000_000, 9, 0, [10.0, -20.0, 150.0], [math.cos(half), 0, 0, math.sin(half)],
                      [math.radians(10), 0, 0], [400.0] * 6, 1e-4, 3, valid, flags, "paper-table2")  # fmt: skip


def test_pose_and_transform_in_metres_with_the_samples_stamp():
    m = decode(fx.pose_in_frame(sample()))
    assert m.frame_id == "ring" and (m.timestamp.seconds, m.timestamp.nanos) == (1_765_000_000, 250_000_000)
    assert (m.pose.position.x, m.pose.position.y, m.pose.position.z) == pytest.approx((0.01, -0.02, 0.15))
    assert m.pose.orientation.z == pytest.approx(math.sin(math.radians(5)))
    tf = decode(fx.frame_transforms(sample())).transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("ring", "helmet")
    assert tf.translation.z == pytest.approx(0.15)


def test_an_invalid_sample_has_no_pose_and_red_strings():
    bad = sample(valid=False, flags=int(Flags.FK_NOT_CONVERGED))
    with pytest.raises(ValueError, match="not valid"):
        fx.pose_in_frame(bad)
    with pytest.raises(ValueError, match="not valid"):
        fx.frame_transforms(bad)
    line = decode(fx.strings_scene(G.base_mm, G.helmet_mm, bad)).entities[0].lines[0]
    assert line.color.r > 0.8 and line.color.g < 0.3
    assert fx.sample_json(bad)["flag_names"] == ["FK_NOT_CONVERGED"] and fx.sample_json(bad)["valid"] is False


def test_strings_join_each_base_point_to_the_moved_helmet_point():
    s = sample()
    ent = decode(fx.strings_scene(G.base_mm, G.helmet_mm, s)).entities[0]
    assert (ent.id, ent.frame_id) == ("strings", "ring")
    pts = np.array([[p.x, p.y, p.z] for p in ent.lines[0].points]) * 1000.0
    c, sn = math.cos(math.radians(10)), math.sin(math.radians(10))
    rz = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(pts[0::2], G.base_mm, atol=1e-9)
    np.testing.assert_allclose(pts[1::2], G.helmet_mm @ rz.T + np.array(s.pos_mm), atol=1e-9)


def test_the_fixed_scene_has_ring_and_helmet_points():
    ents = {e.id: e for e in decode(fx.rig_scene(G.base_mm, G.helmet_mm, 0)).entities}
    assert set(ents) == {"ring", "helmet"}
    assert (ents["ring"].frame_id, ents["helmet"].frame_id) == ("ring", "helmet")
    assert ents["helmet"].spheres[2].pose.position.x == pytest.approx(G.helmet_mm[2][0] / 1000)


def test_the_shipped_layout_is_the_generated_one_and_names_the_bridges_topics():
    shipped = (REPO / "docs/foxglove/stringpose-layout.json").read_text()
    assert shipped == layout_json("rig1"), "regenerate: python -m stringpose.bridges.foxglove_layout > docs/..."
    text = json.dumps(json.loads(shipped))
    for topic in (
        "/stringpose/rig1/scene",
        "/stringpose/rig1/pose",
        "/stringpose/rig1/sample",
        "/stringpose/rig1/status",
    ):
        assert topic in text
    assert '"fixedFrame": "ring"' in text
