"""Command parsing/validation of the core: bad input -> CommandError saying what was wrong, and nothing changes."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from stringpose.config import designed_geometry, published_calibration
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits
from stringpose.core.commands import (
    CommandError,
    apply_calibration,
    apply_homing,
    apply_tare,
    counts_state,
    decode_command,
    parse_activate_calibration,
    parse_counters,
    parse_homing,
    parse_tare,
)
from stringpose.core.pacer import Tick
from stringpose.kinematics.ik import raw_lengths_from_pose
from stringpose_client.messages import Flags, decode_pose, encode_map
from tests.support.block import Block

DESIGNED = designed_geometry()
TRUE = published_calibration()


def geometry_map(g=TRUE, **leg_changes):
    d = g.to_dict()
    for i, change in leg_changes.items():
        d["legs"][int(i[1:])].update(change)
    return d


def acquisition(offsets=(0,) * 6):
    acq = Acquisition(ActiveCalibration.from_geometry("designed", DESIGNED, True), Limits(), offsets_counts=offsets)
    acq.board_identified = True
    return acq


def feed(acq, pose=None, n=2, geometry=DESIGNED):
    pose = np.zeros(6) if pose is None else pose
    counts = np.floor(raw_lengths_from_pose(pose, geometry) * 60).astype(np.int64)
    s = None
    for k in range(n):
        rx = (k + 1) * 10**6
        block = Block(counts, rx, board_ticks=1, t_ns=rx)
        s = decode_pose(acq.sample_from_block(Tick(k, k * 10**6, k * 10**6, 0), block))
    return s


# ---------------------------------------------------------------- payloads
def test_decode_command_accepts_maps_with_or_without_version():
    assert decode_command(encode_map({"action": "set"}), "tare") == {"action": "set"}
    assert decode_command(msgpack.packb({"action": "set"}), "tare") == {"action": "set"}
    assert decode_command(None, "counters") == {} and decode_command(b"", "counters") == {}


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"\xc1", "not valid msgpack"),
        (msgpack.packb([1, 2]), "must be a msgpack map"),
        (msgpack.packb({"v": 2, "action": "set"}), "wire version 2"),
    ],
)
def test_decode_command_refuses_bad_payloads(payload, match):
    with pytest.raises(CommandError, match=match):
        decode_command(payload, "tare")


# ---------------------------------------------------------------- activate_calibration
def test_a_good_calibration_is_accepted_and_swapped():
    acq = acquisition()
    req = parse_activate_calibration({"id": "cal-7", "geometry": geometry_map()}, DESIGNED)
    assert req.id == "cal-7" and not req.uncalibrated
    assert np.allclose(req.geometry.params, TRUE.params)
    reply = apply_calibration(acq, req)
    assert reply == {"ok": True, "id": "cal-7", "previous": "designed", "uncalibrated": False}
    assert acq.calibration.id == "cal-7" and not acq.calibration.uncalibrated
    s = feed(acq, geometry=TRUE)
    assert s.calibration == "cal-7" and not s.flags & Flags.UNCALIBRATED


def test_designed_alone_goes_back_to_the_designed_geometry():
    req = parse_activate_calibration({"id": "designed"}, DESIGNED)
    assert req.uncalibrated and np.allclose(req.geometry.params, DESIGNED.params)


@pytest.mark.parametrize(
    "payload, match",
    [
        ({"geometry": geometry_map()}, "id must be a non-empty"),
        ({"id": "", "geometry": geometry_map()}, "id must be a non-empty"),
        ({"id": "x" * 200, "geometry": geometry_map()}, "at most 128"),
        ({"id": "c1"}, "geometry is missing for id 'c1'"),
        ({"id": "c1", "geometry": [1, 2]}, "geometry must be a map"),
        ({"id": "c1", "geometry": {"legs": geometry_map()["legs"][:5]}}, "malformed"),
        ({"id": "c1", "geometry": geometry_map(l2={"B_mm": [1.0, 2.0]})}, "malformed"),
        ({"id": "c1", "geometry": geometry_map(l3={"dL_mm": math.nan})}, "non-finite|malformed"),
        ({"id": "c1", "geometry": geometry_map(l1={"H_mm": [5000.0, 0.0, 0.0]})}, "from the origin"),
        ({"id": "c1", "geometry": geometry_map(l4={"dL_mm": 80.0})}, "dL of leg 5"),
        ({"id": "c1", "geometry": geometry_map(l0={"dL_mm": 44.0})}, "outside the encoder window"),
        ({"id": "c1", "geometry": {**geometry_map(), "extra": 1}}, "malformed"),
        ({"id": "c1", "geometry": geometry_map(), "force": True}, "unknown field"),
    ],
)
def test_bad_calibrations_are_refused_with_the_reason(payload, match):
    with pytest.raises(CommandError, match=match):
        parse_activate_calibration(payload, DESIGNED)


def test_a_singular_geometry_is_refused():
    d = geometry_map()
    for leg in d["legs"]:  # every string from one base point to one helmet point: rank-deficient
        leg["B_mm"] = [0.0, 0.0, 73.0]
        leg["H_mm"] = [0.0, 0.0, 30.0]
    with pytest.raises(CommandError, match="singular"):
        parse_activate_calibration({"id": "flat", "geometry": d}, DESIGNED)


# ---------------------------------------------------------------- homing
def test_homing_actions_change_the_state():
    acq = acquisition(offsets=None)
    assert feed(acq).flags & Flags.NOT_HOMED
    r = apply_homing(acq, parse_homing({"action": "enter"}))
    assert r["homing_mode"] and not r["homed"]
    r = apply_homing(acq, parse_homing({"action": "set_offsets", "offsets_counts": [0, 0, 0, 0, 0, 0]}))
    assert r == {"ok": True, "homed": True, "homing_mode": True, "offsets_counts": [0] * 6}
    assert feed(acq).flags & Flags.NOT_HOMED  # still in homing mode
    apply_homing(acq, parse_homing({"action": "leave"}))
    assert feed(acq).valid
    apply_homing(acq, parse_homing({"action": "clear"}))
    assert not acq.homed and feed(acq).flags & Flags.NOT_HOMED


@pytest.mark.parametrize(
    "payload, match",
    [
        ({}, "action must be one of"),
        ({"action": "home"}, "action must be one of"),
        ({"action": "enter", "offsets_counts": [0] * 6}, "only for action 'set_offsets'"),
        ({"action": "set_offsets"}, "list of 6 integers"),
        ({"action": "set_offsets", "offsets_counts": [0] * 5}, "list of 6 integers"),
        ({"action": "set_offsets", "offsets_counts": [0, 0, 0, 0.5, 0, 0]}, r"offsets_counts\[3\] = 0.5"),
        ({"action": "set_offsets", "offsets_counts": [0, True, 0, 0, 0, 0]}, r"offsets_counts\[1\] = True"),
        ({"action": "set_offsets", "offsets_counts": [0, 0, 0, 0, 0, 2**50]}, "not an integer count"),
        ({"action": "enter", "force": 1}, "unknown field"),
    ],
)
def test_bad_homing_requests_are_refused(payload, match):
    with pytest.raises(CommandError, match=match):
        parse_homing(payload)


def test_offsets_that_put_a_string_outside_its_travel_are_refused_and_nothing_changes():
    acq = acquisition(offsets=[0] * 6)
    feed(acq)
    before = acq.offsets_counts.copy()
    req = parse_homing({"action": "set_offsets", "offsets_counts": [0, 0, -100_000, 0, 0, 0]})
    with pytest.raises(CommandError, match="leg 3 would read"):
        apply_homing(acq, req)
    assert np.array_equal(acq.offsets_counts, before)


# ---------------------------------------------------------------- tare
def test_tare_needs_a_valid_pose_then_sets_and_clears():
    acq = acquisition(offsets=None)
    feed(acq)
    with pytest.raises(CommandError, match="not a valid pose"):
        apply_tare(acq, parse_tare({"action": "set"}))
    assert acq.tare is None
    acq.set_offsets([0] * 6)
    feed(acq, pose=np.array([1.0, 0, 0, 0, 0, 0]))
    r = apply_tare(acq, parse_tare({"action": "set"}))
    assert r["ok"] and r["tared"] and abs(r["tare_pose"][0] - 1.0) < 0.05
    s = feed(acq, pose=np.array([1.0, 0, 0, 0, 0, 0]))
    assert s.flags & Flags.TARED and abs(s.pos_mm[0]) < 1e-6
    assert apply_tare(acq, parse_tare({"action": "clear"}))["tared"] is False and acq.tare is None


@pytest.mark.parametrize("payload", [{}, {"action": "zero"}, {"action": "set", "pose": [0] * 6}])
def test_bad_tare_requests_are_refused(payload):
    with pytest.raises(CommandError):
        parse_tare(payload)


# ---------------------------------------------------------------- counters
def test_counters_request_and_counts_state():
    assert parse_counters({}) is True and parse_counters({"latches": False}) is False
    with pytest.raises(CommandError, match="latches must be true or false"):
        parse_counters({"latches": "yes"})
    acq = acquisition(offsets=[10, 20, 30, 40, 50, 60])
    feed(acq)
    st = counts_state(acq)
    offsets = [10, 20, 30, 40, 50, 60]
    assert len(st["counts"]) == 6 and st["abs_counts"] == [c + o for c, o in zip(st["counts"], offsets, strict=True)]
    assert st["homed"] and st["offsets_counts"] == [10, 20, 30, 40, 50, 60]
