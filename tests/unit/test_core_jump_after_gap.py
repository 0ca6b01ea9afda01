"""Regression (fault campaign): the length-jump check must judge the first reading after a failed read too.

The kernel used to forget its last accepted reading on every failed read ("the helmet may move during a gap"), so
the first reading after a timeout was not checked at all: an encoder glitch there (a 400-count spike: 6.7 mm on
one string, 3.6 mm of pose) came out VALID, and became the reference the next, correct reading was then judged
against -- flagged as a jump and latched until re-homing. Found by tests/integration/test_fault_campaign.py
(glitch spikes with a loaded host's background timeouts).

After a gap the reading is now judged against the last accepted one with the rate bound over the time that really
passed: the host's clock as well as the board's, because a lost reply makes the board's clock (the sum of the
block timestamps the client saw) skip that interval, and the bound must not shrink with it.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from stringpose.config import published_calibration
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits
from stringpose.core.pacer import Tick
from stringpose.kinematics.ik import raw_lengths_from_pose
from stringpose_client.messages import INVALIDATING_FLAGS, Flags, decode_pose
from tests.support.block import Block

TRUE = published_calibration()
CPM = 60.0
PERIOD_NS = 1_000_000
POSE = np.array([1.5, -2.0, 0.8, math.radians(1.0), math.radians(-0.8), math.radians(0.6)])


def counts_of(pose) -> np.ndarray:
    return np.floor(raw_lengths_from_pose(np.asarray(pose, float), TRUE) * CPM).astype(np.int64)


class Rig:
    """One tick per call; ``board_ns`` is the board's clock of the reading (default: the true time)."""

    def __init__(self) -> None:
        cal = ActiveCalibration.from_geometry("cal", TRUE)
        self.acq = Acquisition(cal, Limits(), offsets_counts=[0] * 6, period_ns=PERIOD_NS)
        self.acq.board_identified = True
        self.k = 0

    def tick(self, counts=None, ok=True, board_ns=None):
        self.k += 1
        t = self.k * PERIOD_NS
        tick = Tick(self.k, t, t, 0)
        ticks = round((t if board_ns is None else board_ns) * 49.152e-3)
        c = counts_of(POSE) if counts is None else counts
        block = Block(c, t + 100_000, ok, None if ok else "timeout", ticks)
        return decode_pose(self.acq.sample_from_block(tick, block))


@pytest.mark.parametrize("failed_reads", [1, 2, 3])
def test_a_spike_right_after_failed_reads_is_flagged_and_released(failed_reads):
    """Flagged; and released by the next reading, which is back on the trajectory from before the gap."""
    r = Rig()
    for _ in range(10):
        assert r.tick().valid
    for _ in range(failed_reads):
        s = r.tick(ok=False)
        assert s.flags & Flags.BOARD_TIMEOUT and not s.valid
    spike = counts_of(POSE)
    spike[1] += 400
    s = r.tick(counts=spike)
    assert s.flags & Flags.LENGTH_JUMP and not s.valid, f"a 6.7 mm glitch after a gap came out {s}"
    after = [r.tick() for _ in range(3)]
    # released: no jump; valid, or (two or more failed reads: a blind gap) held AFTER_GAP only
    assert all(a.flags & INVALIDATING_FLAGS in (0, Flags.AFTER_GAP) for a in after), [a.flags for a in after]
    assert not r.acq.jump_latched


def test_a_spike_after_lost_replies_is_flagged_although_the_board_clock_skipped_them():
    r = Rig()
    for _ in range(10):
        r.tick()
    last_board_ns = r.k * PERIOD_NS
    for _ in range(2):
        r.tick(ok=False)
    spike = counts_of(POSE)
    spike[4] -= 400
    s = r.tick(counts=spike, board_ns=last_board_ns + PERIOD_NS)  # the board clock missed the two lost replies
    assert s.flags & Flags.LENGTH_JUMP and not s.valid
    s = r.tick(board_ns=last_board_ns + 2 * PERIOD_NS)
    # released: the latch (on the trajectory again) and the hold carried from the reading before the 3 ms gap
    assert s.flags & INVALIDATING_FLAGS == 0


def test_a_fast_move_across_lost_replies_is_not_a_jump():
    """500 mm/s (the emulated UR3's top speed) along x while 4 replies are lost and the board clock skips them:
    the readings are judged with the host's elapsed time, so real motion is not taken for a jump."""
    r = Rig()
    v_mm_per_ms = 0.5
    x = 0.0
    board_ns = 0
    for _ in range(20):
        x += v_mm_per_ms
        board_ns = r.k * PERIOD_NS + PERIOD_NS
        assert r.tick(counts=counts_of(POSE + [x, 0, 0, 0, 0, 0]), board_ns=board_ns).valid
    for _ in range(4):
        x += v_mm_per_ms
        r.tick(ok=False)
    flags = []
    for k in range(5):
        x += v_mm_per_ms
        board_ns += PERIOD_NS  # the board's timestamps never saw the 4 lost reads
        s = r.tick(counts=counts_of(POSE + [x, 0, 0, 0, 0, 0]), board_ns=board_ns)
        flags.append(s.flags)
        if k == 0:
            assert not s.flags & Flags.LENGTH_JUMP, f"5 ms of real motion (2.5 mm) taken for a jump: {s.flags}"
    assert all(f & Flags.LENGTH_JUMP == 0 for f in flags)
    assert not r.acq.jump_latched


def test_after_a_long_outage_real_motion_is_not_a_jump():
    r = Rig()
    for _ in range(10):
        r.tick()
    for _ in range(200):  # 200 ms without a reply while the helmet moved 8 mm and 3 deg
        r.tick(ok=False)
    moved = POSE + [8.0, 0, 0, math.radians(3), 0, 0]
    s = r.tick(counts=counts_of(moved))
    assert not s.flags & Flags.LENGTH_JUMP and s.flags & INVALIDATING_FLAGS == Flags.AFTER_GAP
    held = [r.tick(counts=counts_of(moved)).valid for _ in range(6)]
    assert held == [False] * 2 + [True] * 4


@pytest.mark.parametrize("failed_reads", [1, 3])
def test_a_slip_right_after_failed_reads_stays_latched(failed_reads):
    """Regression (fault campaign, encoder slip 400 counts with a background timeout): after a failed read the
    history restarts; the latched slip was then judged by the rate bound alone, which grows with the time since the
    event, and after ~7 ms 'fitted': the latch released and every later sample was VALID with the slip (3.7 mm)."""
    r = Rig()
    for _ in range(20):
        assert r.tick().valid
    for _ in range(failed_reads):
        r.tick(ok=False)
    slipped = counts_of(POSE)
    slipped[1] += 400
    flags = [r.tick(counts=slipped).flags for _ in range(300)]
    assert all(f & Flags.LENGTH_JUMP for f in flags), [i for i, f in enumerate(flags) if not f & Flags.LENGTH_JUMP][:5]
    assert r.acq.jump_latched


def test_a_latch_kept_over_a_re_identified_link_flags_the_first_reading_too():
    r = Rig()
    for _ in range(20):
        r.tick()
    slipped = counts_of(POSE)
    slipped[3] -= 400
    assert r.tick(counts=slipped).flags & Flags.LENGTH_JUMP
    r.acq.reset_references(keep_latch=True)  # what the core does when the board link is identified again
    s = r.tick(counts=slipped)
    assert s.flags & Flags.LENGTH_JUMP and not s.valid
    assert all(r.tick(counts=slipped).flags & Flags.LENGTH_JUMP for _ in range(50))


@pytest.mark.parametrize("failed_reads", [2, 5, 8])
def test_a_slip_inside_a_gap_is_caught(failed_reads):
    """Regression (fault campaign on a loaded host, where stalled reads are BOARD_TIMEOUT): with the history restarted
    at every failed read, only the rate bound judged the first reading after a gap -- 60 counts per ms of gap --
    so a 400-count slip after 7 failed reads passed for motion and every later sample was VALID 3.6 mm off.
    Now the trajectory from before the gap judges it. (A limit remains, by physics: over a gap of g the largest
    acceleration, 60 m/s^2, allows a deviation of amax g^2 / 2 -- 3 mm after 10 ms, 12 mm after 20 ms.)"""
    r = Rig()
    for _ in range(20):
        assert r.tick().valid
    for _ in range(failed_reads):
        r.tick(ok=False)
    slipped = counts_of(POSE)
    slipped[1] += 400
    flags = [r.tick(counts=slipped).flags for _ in range(100)]
    assert all(f & Flags.LENGTH_JUMP for f in flags[:50]), flags[:10]
    assert not any(f & 0x7FD == 0 for f in flags)  # never valid (no invalidating flag would be 0)


def test_a_string_detaching_inside_a_gap_is_never_valid():
    """The string is released during 5 failed reads and reels in at 500 mm/s: smooth after its start, so only the
    jump at its onset (seen across the gap) gives it away."""
    r = Rig()
    for _ in range(20):
        r.tick()
    start = raw_lengths_from_pose(POSE, TRUE)
    for _ in range(5):
        r.tick(ok=False)
    valid = []
    for k in range(6, 150):
        raw = start.copy()
        raw[2] = max(0.5, raw[2] - 0.5 * k)
        valid.append(r.tick(counts=np.floor(raw * CPM).astype(np.int64)).valid)
    assert not any(valid), valid.index(True)


def test_walking_across_gaps_is_not_a_jump():
    """Walking motion (3 mm bob at 1.9 Hz) with 1-10 failed reads every 50 ms: no false jump, valid throughout."""
    r = Rig()
    flagged = 0
    k = 0
    for cycle in range(40):
        for _ in range(50):
            k += 1
            t = k / 1000.0
            pose = POSE + [0.0, 4.0 * math.sin(math.pi * 1.9 * t), 3.0 * math.sin(2 * math.pi * 1.9 * t), 0, 0, 0]
            s = r.tick(counts=counts_of(pose))
            flagged += bool(s.flags & Flags.LENGTH_JUMP)
        for _ in range(1 + cycle % 10):
            k += 1
            r.tick(ok=False)
    assert flagged == 0
