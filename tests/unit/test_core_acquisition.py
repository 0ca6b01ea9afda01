"""The core's sample builder and flags logic (Acquisition + kernel), on synthetic board reads."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stringpose.config import designed_geometry, published_calibration
from stringpose.core import kernel
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits, tare_from_pose, tared_pose
from stringpose.core.pacer import Tick
from stringpose.kinematics.ik import raw_lengths_from_pose
from stringpose.kinematics.rotations import quat_wxyz_from_euler_zyx
from stringpose_client.messages import INVALIDATING_FLAGS, Flags, decode_pose, encode_pose_fields
from tests.support.block import Block

TRUE = published_calibration()
CPM = 60.0
PERIOD_NS = 1_000_000


def abs_counts(pose, geometry=TRUE):
    return np.floor(raw_lengths_from_pose(np.asarray(pose, float), geometry) * CPM).astype(np.int64)


class Rig:
    """An Acquisition fed with the counts of a true pose, one tick per call."""

    def __init__(self, geometry=TRUE, uncalibrated=False, offsets=(0,) * 6, limits=None, identified=True):
        cal = ActiveCalibration.from_geometry("cal-a", geometry, uncalibrated=uncalibrated)
        self.acq = Acquisition(cal, limits or Limits(), offsets_counts=offsets, period_ns=PERIOD_NS)
        self.acq.board_identified = identified
        self.k = 0

    def tick(self, counts=None, pose=None, ok=True, error=None, missed=0, late_ns=0, sampled_ns=None):
        """One tick; ``sampled_ns``: when the board sampled (its clock), default the tick's due time."""
        if counts is None:
            counts = abs_counts(np.zeros(6) if pose is None else pose)
        self.k += 1 + missed
        t = self.k * PERIOD_NS
        tick = Tick(self.k, t, t + late_ns, missed)
        ticks = round((t if sampled_ns is None else sampled_ns) * 49.152e-3)
        return decode_pose(self.acq.sample_from_block(tick, Block(counts, t + 100_000, ok, error, ticks)))


def pose_of(s):
    return np.array(s.pos_mm + s.euler_zyx_rad)


POSE = np.array([1.5, -2.0, 0.8, math.radians(1.0), math.radians(-0.8), math.radians(0.6)])


def test_homed_sample_is_valid_and_tracks_the_pose():
    r = Rig()
    first = r.tick(pose=POSE)
    assert first.flags == Flags.SEED_RESET and first.valid  # seeded from nominal once
    s = r.tick(pose=POSE)
    assert s.flags == 0 and s.valid
    assert np.allclose(pose_of(s)[:3], POSE[:3], atol=0.05) and np.allclose(pose_of(s)[3:], POSE[3:], atol=4e-4)
    expected_readings = (abs_counts(POSE) + 0.5) / CPM
    assert np.allclose(s.lengths_mm, expected_readings)  # raw readings, before dL
    assert np.allclose(s.quat_wxyz, quat_wxyz_from_euler_zyx(np.array(s.euler_zyx_rad)))
    assert s.residual_mm < 0.01 and s.iterations == 0 and first.iterations >= 1 and s.calibration == "cal-a"
    assert s.seq == r.k and s.board_ticks == r.k * 49152


def test_not_homed_publishes_identity_and_no_lengths():
    r = Rig()
    r.acq.clear_offsets()
    s = r.tick(pose=POSE)
    assert not s.valid and s.flags & Flags.NOT_HOMED
    assert s.pos_mm == [0.0, 0.0, 0.0] and s.quat_wxyz == [1.0, 0.0, 0.0, 0.0] and s.lengths_mm == [0.0] * 6
    assert s.residual_mm == -1.0 and s.iterations == 0


def test_homing_mode_is_not_homed_but_reports_readings():
    r = Rig()
    r.acq.homing_mode = True
    s = r.tick(pose=POSE)
    assert not s.valid and s.flags & Flags.NOT_HOMED and s.pos_mm == [0.0, 0.0, 0.0]
    assert np.allclose(s.lengths_mm, (abs_counts(POSE) + 0.5) / CPM)
    r.acq.homing_mode = False
    assert r.tick(pose=POSE).valid


def test_offsets_turn_board_counts_into_absolute_lengths():
    power_up = abs_counts(np.array([3.0, 0, 0, 0, 0, 0]))  # the board counted from 0 at this pose
    r = Rig(offsets=power_up)
    s = r.tick(counts=abs_counts(POSE) - power_up)
    s = r.tick(counts=abs_counts(POSE) - power_up)
    assert s.valid and np.allclose(pose_of(s)[:3], POSE[:3], atol=0.05)


def test_designed_geometry_is_flagged_uncalibrated_but_can_be_valid():
    r = Rig(geometry=designed_geometry(), uncalibrated=True)
    r.tick(counts=abs_counts(POSE, designed_geometry()))
    s = r.tick(counts=abs_counts(POSE, designed_geometry()))
    assert s.flags == Flags.UNCALIBRATED and s.valid


def test_board_timeout_and_error_are_invalid_identity_then_reseeded():
    r = Rig()
    r.tick(pose=POSE)
    r.tick(pose=POSE)
    t = r.tick(pose=POSE, ok=False, error="timeout")
    assert t.flags & Flags.BOARD_TIMEOUT and not t.valid
    assert t.pos_mm == [0.0, 0.0, 0.0] and t.quat_wxyz == [1.0, 0.0, 0.0, 0.0] and t.lengths_mm == [0.0] * 6
    e = r.tick(pose=POSE, ok=False, error="malformed")
    assert e.flags & Flags.BOARD_ERROR and not e.flags & Flags.BOARD_TIMEOUT and not e.valid
    back = r.tick(pose=POSE)
    # two reads without a reading are a blind gap, carried from the reading before it (test_core_gap_hold.py): this
    # consistent reading is released at once; the pose searched afresh
    assert back.flags & Flags.SEED_RESET and back.flags & INVALIDATING_FLAGS == 0
    assert np.allclose(pose_of(back), POSE, atol=0.02)  # (counts quantization)
    after = [r.tick(pose=POSE) for _ in range(3)]
    assert [s.valid for s in after] == [True] * 3
    c = r.acq.counters
    assert c.board_timeouts == 1 and c.board_errors == 1


def test_unidentified_board_is_a_board_error():
    r = Rig(identified=False)
    s = r.tick(pose=POSE)
    assert s.flags & Flags.BOARD_ERROR and not s.valid


def test_late_and_missed_ticks_are_flagged_but_not_invalid():
    r = Rig()
    r.tick(pose=POSE)
    s = r.tick(pose=POSE, missed=1)
    assert s.flags & Flags.LATE and s.valid and s.seq == r.k
    s = r.tick(pose=POSE, late_ns=600_000)
    assert s.flags & Flags.LATE and s.valid
    assert r.acq.counters.missed_ticks == 1 and r.acq.counters.late == 2
    s = r.tick(pose=POSE, missed=2)  # a stall of two periods: a blind gap, carried from the reading before it
    assert s.flags & Flags.LATE and s.flags & INVALIDATING_FLAGS == 0
    s = r.tick(pose=POSE, missed=6)  # a longer stall (7 ms, beyond hold_carry_ms): held after it
    assert s.flags & Flags.LATE and s.flags & INVALIDATING_FLAGS == Flags.AFTER_GAP


def test_reading_outside_the_encoder_window_is_out_of_range():
    r = Rig()
    counts = abs_counts(POSE)
    counts[2] = int(1.0 * CPM)  # 1 mm: below the 2 mm window
    r.tick(counts=counts)
    s = r.tick(counts=counts)
    assert s.flags & Flags.LENGTH_OUT_OF_RANGE and not s.valid


def test_fk_failure_is_flagged_and_the_next_solve_starts_from_nominal():
    r = Rig()
    r.tick(pose=POSE)
    bad = np.full(6, int(190 * CPM))  # six strings at 190 mm: no pose of this rig
    s = r.tick(counts=bad)
    assert not s.valid and s.flags & (Flags.FK_NOT_CONVERGED | Flags.LENGTH_JUMP)
    assert s.flags & Flags.FK_NOT_CONVERGED
    assert s.pos_mm == [0.0, 0.0, 0.0] and s.iterations > 0
    r.acq.reset_references()  # (the jump latch would keep the next one flagged; re-homing clears it)
    ok = r.tick(pose=POSE)
    assert ok.valid and ok.flags & Flags.SEED_RESET


def test_pose_outside_the_workspace_is_invalid():
    r = Rig()
    far = np.array([35.0, 0.0, 0.0, 0, 0, 0])  # 35 mm sideways: the helmet would be through the ring
    r.tick(pose=far)
    s = r.tick(pose=far)
    assert s.flags & Flags.OUT_OF_WORKSPACE and not s.valid
    assert abs(s.pos_mm[0] - 35.0) < 0.1  # the (fresh, converged) FK result is still reported


def test_a_one_sample_spike_is_flagged_then_released():
    r = Rig()
    for _ in range(5):
        assert r.tick(pose=POSE).flags & Flags.LENGTH_JUMP == 0
    spike = abs_counts(POSE)
    spike[1] += 400
    s = r.tick(counts=spike)
    assert s.flags & Flags.LENGTH_JUMP and not s.valid
    s = r.tick(pose=POSE)
    assert not s.flags & Flags.LENGTH_JUMP and s.valid
    assert not r.acq.jump_latched


def test_a_slip_stays_flagged_until_homed_again():
    r = Rig()
    for _ in range(5):
        r.tick(pose=POSE)
    slipped = abs_counts(POSE)
    slipped[4] += 400
    flags = [r.tick(counts=slipped).flags for _ in range(100)]
    assert all(f & Flags.LENGTH_JUMP for f in flags)
    assert r.acq.jump_latched
    r.acq.set_offsets(np.zeros(6, np.int64))  # re-homing re-references the counts
    r.tick(counts=slipped)
    assert r.tick(counts=slipped).valid


def test_a_step_small_enough_to_be_motion_is_not_latched_for_good():
    """18 lost counts (0.3 mm): inside what the helmet could have done within the release window; taken back."""
    r = Rig()
    for _ in range(5):
        r.tick(pose=POSE)
    stepped = abs_counts(POSE)
    stepped[1] += 18
    flags = [r.tick(counts=stepped).flags for _ in range(20)]
    assert not r.acq.jump_latched and not flags[-1] & Flags.LENGTH_JUMP


def test_a_detached_string_reeling_in_is_never_valid():
    r = Rig()
    for _ in range(5):
        r.tick(pose=POSE)
    start = raw_lengths_from_pose(POSE, TRUE)
    valid = []
    flags = 0
    for k in range(1, 200):  # leg 3 reels in at 500 mm/s down to a 0.5 mm stop, the others stay
        raw = start.copy()
        raw[2] = max(0.5, raw[2] - 0.5 * k)
        s = r.tick(counts=np.floor(raw * CPM).astype(np.int64))
        valid.append(s.valid)
        flags |= s.flags
    assert not any(valid) and flags & Flags.LENGTH_JUMP


@pytest.mark.parametrize("jitter_ms", [0.0, 0.45])
def test_fast_smooth_robot_moves_are_not_taken_for_jumps(jitter_ms):
    """Minimum-jerk moves at the emulated UR3's top speeds (500 mm/s, 180 deg/s) with 5 um noise, sampled on
    time or with the reads jittered by up to +-0.45 ms (a loaded host): the board's clock dates each reading."""
    rng = np.random.default_rng(3)
    r = Rig()
    a = np.zeros(6)
    b = np.array([14.0, -8.0, 6.0, math.radians(10), math.radians(-8), math.radians(6)])
    dist = np.linalg.norm(b[:3])
    duration = max(1.875 * dist / 500.0, 1.875 * math.degrees(np.linalg.norm(b[3:])) / 180.0, 0.05)
    n = int(duration * 1000) + 20
    flagged = 0
    for _ in range(n):
        t_s = (r.k + 1) / 1000.0 + rng.uniform(-jitter_ms, jitter_ms) / 1000.0
        tau = min(max(t_s - 0.001, 0.0) / duration, 1.0)
        s_ = tau**3 * (10 - 15 * tau + 6 * tau * tau)
        pose = a + s_ * (b - a)
        raw = raw_lengths_from_pose(pose, TRUE) + rng.normal(0, 0.005, 6)
        s = r.tick(counts=np.floor(raw * CPM).astype(np.int64), sampled_ns=round(t_s * 1e9))
        flagged += bool(s.flags & Flags.LENGTH_JUMP)
    assert flagged == 0


def test_tare_reports_the_displacement_since_the_tare():
    r = Rig()
    r.tick(pose=POSE)
    s0 = r.tick(pose=POSE)
    r.acq.tare = tare_from_pose(r.acq.pose_untared)
    s = r.tick(pose=POSE)
    assert s.flags & Flags.TARED and s.valid
    assert np.allclose(pose_of(s), 0.0, atol=1e-9)
    moved = POSE + np.array([1.0, 0.5, -0.5, 0.01, 0.0, -0.01])
    r.tick(pose=moved)
    s = r.tick(pose=moved)
    untared = r.acq.pose_untared
    assert np.allclose(pose_of(s), tared_pose(untared, tare_from_pose(pose_of(s0))), atol=1e-9)
    assert np.allclose(s.quat_wxyz, quat_wxyz_from_euler_zyx(np.array(s.euler_zyx_rad)))
    r.acq.tare = None
    assert not r.tick(pose=moved).flags & Flags.TARED


def test_calibration_swap_changes_id_and_lengths_between_ticks():
    r = Rig()
    r.tick(pose=POSE)
    a = r.tick(pose=POSE)
    long_id = "a-much-longer-calibration-id-" + "x" * 300
    r.acq.calibration = ActiveCalibration.from_geometry(long_id, designed_geometry())
    b = r.tick(pose=POSE)
    assert a.calibration == "cal-a" and b.calibration.startswith("a-much-longer") and b.seq == a.seq + 1
    assert b.lengths_mm == a.lengths_mm and b.valid
    assert np.linalg.norm(np.array(b.pos_mm) - np.array(a.pos_mm)) > 0.1  # other geometry, other pose


def test_valid_is_exactly_no_invalidating_flag():
    r = Rig()
    seen = []
    for case in range(6):
        if case == 1:
            r.acq.clear_offsets()
        if case == 2:
            r.acq.set_offsets(np.zeros(6, np.int64))
        s = r.tick(pose=POSE, ok=case != 3, error="timeout", missed=1 if case == 4 else 0)
        seen.append(s)
    for s in seen:
        assert s.valid == ((s.flags & INVALIDATING_FLAGS) == 0)


@settings(max_examples=200, derandomize=True, deadline=None)
@given(
    seq=st.integers(0, 2**63 - 1),
    t=st.integers(0, 2**63 - 1),
    ticks=st.integers(0, 2**63 - 1),
    floats=st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=17, max_size=17),
    it=st.integers(0, 1000),
    valid=st.booleans(),
    flags=st.integers(0, 2**16),
    cal_id=st.text(min_size=1, max_size=200),
)
def test_kernel_encoding_decodes_like_the_reference_encoder(seq, t, ticks, floats, it, valid, flags, cal_id):
    template, slots = kernel.build_template()
    buf = np.zeros(len(template) + 1024, np.uint8)
    buf[: len(template)] = np.frombuffer(template, np.uint8)
    suffix = kernel.calibration_suffix(cal_id)
    buf[len(template) : len(template) + len(suffix)] = np.frombuffer(suffix, np.uint8)
    scratch = np.zeros(1)
    pos, quat, eul, lengths, res = floats[0:3], floats[3:7], floats[7:10], floats[10:16], floats[16]
    for i, v in enumerate([seq, t, t // 3]):
        kernel._u64(buf, slots[i], v)
    kernel._u64(buf, slots[3], ticks)
    for i, v in enumerate(pos + quat + eul + lengths + [res]):
        kernel._f64(buf, slots[4 + i], v, scratch)
    kernel._u64(buf, slots[21], it)
    buf[slots[22]] = 0xC3 if valid else 0xC2
    kernel._u64(buf, slots[23], flags)
    got = msgpack.unpackb(buf[: len(template) + len(suffix)].tobytes())
    ref = msgpack.unpackb(
        encode_pose_fields(seq, t, t // 3, ticks, pos, quat, eul, lengths, res, it, valid, flags, cal_id)
    )
    assert got == ref


def test_counters_add_up():
    r = Rig()
    for _ in range(10):
        r.tick(pose=POSE)
    r.tick(pose=POSE, ok=False, error="timeout")
    c = r.acq.counters.as_dict()
    assert c["samples"] == 11 and c["valid"] == 10 and c["board_timeouts"] == 1


@pytest.mark.parametrize("rate_hz", [1000.0, 5000.0])
def test_the_jump_checks_work_in_time_at_any_rate(rate_hz):
    """At 5 kHz as at 1 kHz: a robot move at 500 mm/s is never a jump; a string reeling in at 500 mm/s is caught
    within 1 ms (before it is 0.25 mm short: inside the system's accuracy) and never valid after that."""
    period = int(1e9 / rate_hz)
    acq = Acquisition(ActiveCalibration.from_geometry("c", TRUE), Limits(), [0] * 6, period_ns=period)
    acq.board_identified = True
    rng = np.random.default_rng(5)

    def tick(k, raw):
        t = k * period
        counts = np.floor((raw + rng.normal(0, 0.005, 6)) * CPM).astype(np.int64)
        block = Block(counts, t + period // 10, board_ticks=round(t * 49.152e-3))
        return decode_pose(acq.sample_from_block(Tick(k, t, t, 0), block))

    n_move = int(0.08 * rate_hz)
    k = 0
    for k in range(1, n_move):  # 0 -> 20 mm in x, minimum jerk, peak 500 mm/s
        tau = k / n_move
        x = 20.0 * tau**3 * (10 - 15 * tau + 6 * tau * tau)
        s = tick(k, raw_lengths_from_pose(np.array([x, 0, 0, 0, 0, 0]), TRUE))
        assert not s.flags & Flags.LENGTH_JUMP, (k, s.flags)
    start = raw_lengths_from_pose(np.array([20.0, 0, 0, 0, 0, 0]), TRUE)
    for j in range(1, int(0.01 * rate_hz)):
        tick(k + j, start)
    k += j
    flagged_from = None
    for j in range(1, int(0.05 * rate_hz)):
        raw = start.copy()
        raw[0] = max(0.5, raw[0] - 500.0 * j / rate_hz)
        s = tick(k + j, raw)
        if flagged_from is None and s.flags & Flags.LENGTH_JUMP:
            flagged_from = j
        if s.valid:
            assert flagged_from is None and start[0] - raw[0] < 0.25, f"tick {j} of the detach came out valid"
    assert flagged_from is not None and flagged_from / rate_hz <= 0.001
