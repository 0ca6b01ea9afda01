"""The hold after a blind gap (core; AFTER_GAP): a string that comes off while the core sees no reading is never VALID.

Found by a sweep (this file's first test, before the hold): a string reeling in at 500 mm/s whose onset fell inside a
gap of as little as 3 failed reads, or a host stall of that length, passed the length-jump check -- its onset is a
velocity step the check sees only across the gap, where the acceleration allowance (amax g^2 / 2) takes it in, and
after it the reel-in is smooth -- and every sample until the string left the encoder's window was VALID, up to 15 mm
off. Now the samples after such a gap are held (AFTER_GAP, invalid) until no string shortens at half the reel-in
speed (at least ``hold_min_ms``), or until a string that came off would have reached its stop.

On a starved host (no real-time) the readings come 2-4 ms apart, each gap a blind gap, and a hold that
restarted at every gap released almost nothing (36 % valid). The reel-in test now carries across readings: a gap
during a hold does not restart it, and a short gap (``hold_carry_ms``) after a reading that was not held starts the
hold at that reading, so the reading after the gap is judged at once -- released only if no leg shortened at the
release rate across the gap and it lies on the trajectory of the readings before the gap within the helmet's own
acceleration (``hold_release_accel_m_s2``). The second sweep (strings coming off between the sparse readings of a
starved host) holds that to the same bound; without the trajectory test it finds VALID samples up to 0.8 mm off
(19 of 200 cases; with the bound at the jump check's 60 m/s^2 too; at 40 m/s^2 4, at 30 1, at 20 and below none).

The sweeps are seeded; each case is judged against the true pose of every tick.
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
BOUND_MM = 0.3  # a VALID sample further than this from the truth (position) is a failure
START = 30  # the tick after which the gap starts


class Rig:
    """One tick per call, dated on the board's clock; a stall advances time without a reading or a failure."""

    def __init__(self, limits: Limits | None = None) -> None:
        cal = ActiveCalibration.from_geometry("cal", TRUE)
        self.acq = Acquisition(cal, limits or Limits(), offsets_counts=[0] * 6, period_ns=PERIOD_NS)
        self.acq.board_identified = True
        self.k = 0

    def tick(self, raw_mm=None, ok=True):
        self.k += 1
        t = self.k * PERIOD_NS
        raw = raw_lengths_from_pose(POSE, TRUE) if raw_mm is None else raw_mm
        counts = np.floor(np.asarray(raw) * CPM).astype(np.int64)
        block = Block(counts, t + 100_000, ok, None if ok else "timeout", round(t * 49.152e-3))
        return decode_pose(self.acq.sample_from_block(Tick(self.k, t, t, 0), block))

    def stall(self) -> None:
        self.k += 1


def walking(k: int) -> np.ndarray:
    t = k / 1000.0
    w = 2 * math.pi
    return POSE + np.array([3 * math.sin(w * 1.9 * t), 2 * math.cos(w * 1.3 * t), 1.5 * math.sin(w * 0.7 * t),
                            math.radians(2) * math.sin(w * t), 0.0, 0.0])  # fmt: skip


def still(k: int) -> np.ndarray:
    return POSE


def run(gap: int, onset: float, leg: int, speed_mm_ms: float, motion, stall: bool, limits=None, ticks: int = 220):
    """``gap`` ticks without a reading (failed reads, or a stalled host) after tick START; string ``leg`` comes off at
    tick START + ``onset`` (fractional; ``speed_mm_ms`` 0: it stays on) and reels in to 0.5 mm.
    -> (VALID samples further than BOUND_MM from the truth, the worst of them, samples held AFTER_GAP)."""
    r = Rig(limits)
    bad, worst, held = 0, 0.0, 0
    on_mm = raw_lengths_from_pose(motion(START + onset), TRUE)[leg]
    for k in range(1, ticks):
        truth = motion(k)
        raw = raw_lengths_from_pose(truth, TRUE)
        if speed_mm_ms > 0 and k > START + onset:
            raw[leg] = max(0.5, on_mm - speed_mm_ms * (k - START - onset))
        if START < k <= START + gap:
            r.stall() if stall else r.tick(ok=False)
            continue
        s = r.tick(raw)
        held += bool(s.flags & Flags.AFTER_GAP)
        if s.valid:
            err = float(np.linalg.norm(np.asarray(s.pos_mm) - truth[:3]))
            if err > BOUND_MM:
                bad, worst = bad + 1, max(worst, err)
    return bad, worst, held


def held_at(rng) -> object:
    """A helmet held anywhere in the workspace the core accepts (``Limits``: |t| up to max_translation_mm, each angle
    up to max_rotation_rad -- the whole configured region, not only the paper's), drawn from ``rng``."""
    lim = Limits()
    t = rng.uniform(-1.0, 1.0, 3)
    t *= rng.uniform(0.0, lim.max_translation_mm) / max(float(np.linalg.norm(t)), 1e-9)
    pose = np.r_[t, rng.uniform(-lim.max_rotation_rad, lim.max_rotation_rad, 3)]

    def anywhere(k: int) -> np.ndarray:
        return pose

    return anywhere


def sweep(limits: Limits | None, seed: int, trials_per_gap: int):
    rng = np.random.default_rng(seed)
    failures = []
    for gap in (1, 2, 3, 4, 6, 9, 15, 25, 40):
        for _ in range(trials_per_gap):
            kind = int(rng.integers(3))
            motion = (still, walking)[kind] if kind < 2 else held_at(rng)
            case = dict(gap=gap, onset=float(rng.uniform(-2.0, gap + 6.0)), leg=int(rng.integers(6)),
                        speed_mm_ms=float(rng.choice([0.5, 0.8])), motion=motion,
                        stall=bool(rng.integers(2)))  # fmt: skip
            bad, worst, _ = run(limits=limits, **case)
            if bad:
                failures.append((case["gap"], round(case["onset"], 2), case["leg"], case["speed_mm_ms"],
                                 case["motion"].__name__, case["stall"], bad, round(worst, 2)))  # fmt: skip
    return failures


def test_without_the_hold_the_sweep_finds_valid_poses_of_a_detached_string():
    """The sweep can fail: with the hold off (a blind gap of 1 s) it finds the defect it was written for."""
    failures = sweep(Limits(blind_gap_ms=1000.0), seed=11, trials_per_gap=2)
    assert failures and max(f[-1] for f in failures) > 5.0, failures


def test_a_string_coming_off_around_a_gap_is_never_valid():
    """Gaps of 1-40 ticks (failed reads and host stalls), onsets from 2 ticks before the gap to 6 after it, still
    near nominal, walking, or held anywhere in the workspace, reel-in at 500 and 800 mm/s: no VALID sample further
    than 0.3 mm from the truth."""
    assert sweep(None, seed=7, trials_per_gap=4) == []


@pytest.mark.parametrize("motion", [still, walking])
@pytest.mark.parametrize("gap", [5, 40])
def test_a_gap_without_a_detach_costs_the_least_hold(gap, motion):
    """No string came off: the hold lasts hold_min_ms (3 samples at 1 kHz), then the samples are valid again."""
    bad, _, held = run(gap, onset=0.0, leg=0, speed_mm_ms=0.0, motion=motion, stall=False)
    assert bad == 0 and held == 3


@pytest.mark.parametrize("motion", [still, walking])
@pytest.mark.parametrize("stall", [False, True])
@pytest.mark.parametrize("gap", [2, 3])
def test_a_short_gap_is_carried_from_the_reading_before_it(gap, stall, motion):
    """2-3 ticks without a reading (3-4 ms between readings, within hold_carry_ms), no string came off: the hold
    starts at the reading before the gap, and the reading after it, consistent, is released at once."""
    bad, _, held = run(gap, onset=0.0, leg=0, speed_mm_ms=0.0, motion=motion, stall=stall)
    assert bad == 0 and held == 0


def test_one_failed_read_or_a_late_reading_is_no_blind_gap():
    r = Rig()
    for _ in range(10):
        r.tick()
    r.tick(ok=False)
    s = r.tick()
    assert s.valid and not s.flags & Flags.AFTER_GAP
    assert r.acq.counters.gap_holds == 0


def test_each_blind_gap_is_a_hold_and_each_held_sample_is_counted():
    r = Rig()
    for _ in range(10):
        r.tick()
    for _ in range(5):  # 6 ms between readings: beyond hold_carry_ms, the hold starts after the gap
        r.tick(ok=False)
    flags = [r.tick().flags for _ in range(8)]
    assert [bool(f & Flags.AFTER_GAP) for f in flags] == [True] * 3 + [False] * 5
    assert all(f & INVALIDATING_FLAGS == Flags.AFTER_GAP for f in flags[:3])  # held: the only reason
    c = r.acq.counters
    assert c.gap_holds == 1 and c.after_gap == 3


def test_a_string_shortening_fast_keeps_the_hold_until_it_would_have_reached_its_stop():
    """A leg that keeps shortening faster than half the reel-in speed holds the samples; the hold ends once a
    detached string reeling in from the hold's first reading would be below the encoder's window (it is not: so
    this one is attached), here with a fast reel-in (2000 mm/s) to keep the numbers small."""
    lim = Limits(reel_speed_mm_s=2000.0, max_length_rate_mm_s=2000.0)
    r = Rig(lim)
    raw = raw_lengths_from_pose(POSE, TRUE).copy()
    for _ in range(10):
        r.tick(raw)
    for _ in range(5):  # beyond hold_carry_ms
        r.tick(ok=False)
    start_mm = raw[0]
    # the longest leg's length above the window's 2 mm edge / the reel-in speed, plus the two-period margin
    until_ms = (np.floor(raw * CPM).max() + 0.5 - lim.min_length_mm * CPM) / CPM / 2.0 + 2.0
    held = []
    for k in range(60):
        raw[0] = start_mm - 1.2 * k  # 1200 mm/s, above the release rate of 1000 mm/s
        held.append(bool(r.tick(raw).flags & Flags.AFTER_GAP))
    first_free = held.index(False)
    assert until_ms <= first_free < until_ms + 1.5, (first_free, until_ms)


def test_a_re_identified_link_holds_the_first_readings():
    r = Rig()
    for _ in range(10):
        r.tick()
    r.acq.reset_references(keep_latch=True, keep_trust=True)  # what the core does when the link is identified again
    flags = [r.tick().flags for _ in range(7)]
    assert [bool(f & Flags.AFTER_GAP) for f in flags] == [True] * 3 + [False] * 4


def test_homing_ends_a_hold():
    r = Rig()
    for _ in range(10):
        r.tick()
    for _ in range(5):
        r.tick(ok=False)
    assert r.tick().flags & Flags.AFTER_GAP
    r.acq.set_offsets([0] * 6)  # homed again: every string attached, by the operator's procedure
    s = r.tick()
    assert not s.flags & Flags.AFTER_GAP and s.valid


# ---------------------------------------------------------------- a starved host: readings 2-4 ms apart
def starved(seed: int, limits: Limits | None = None, detach: bool = True, ticks: int = 400):
    """Readings 1 ms apart for 50 ticks, then 2-4 ms apart (the host's stalls, drawn from ``seed``); with ``detach``
    a string comes off at a random tick 60-300 and reels in at 500 or 800 mm/s.
    -> (VALID samples further than BOUND_MM from the truth, the worst of them, VALID samples, readings)."""
    rng = np.random.default_rng(seed)
    kind = int(rng.integers(3))
    motion = (still, walking)[kind] if kind < 2 else held_at(rng)
    leg, speed = int(rng.integers(6)), float(rng.choice([0.5, 0.8]))
    onset = float(rng.uniform(60, 300)) if detach else math.inf
    on_mm = raw_lengths_from_pose(motion(onset), TRUE)[leg] if detach else 0.0
    r = Rig(limits)
    bad, worst, valid, n, k = 0, 0.0, 0, 0, 1
    while k < ticks:
        truth = motion(k)
        raw = raw_lengths_from_pose(truth, TRUE)
        if k > onset:
            raw[leg] = max(0.5, on_mm - speed * (k - onset))
        s = r.tick(raw)
        n += 1
        if s.valid:
            valid += 1
            err = float(np.linalg.norm(np.asarray(s.pos_mm) - truth[:3]))
            if err > BOUND_MM:
                bad, worst = bad + 1, max(worst, err)
        step = 1 if k < 50 else int(rng.integers(2, 5))
        for _ in range(step - 1):
            r.stall()
        k += step
    return bad, worst, valid, n


def starved_sweep(limits: Limits | None, seeds) -> list[tuple[int, int, float]]:
    return [(seed, bad, round(worst, 2)) for seed in seeds for bad, worst, _, _ in [starved(seed, limits)] if bad]


def test_a_string_coming_off_between_the_readings_of_a_starved_host_is_never_valid():
    """80 cases: still, walking or held anywhere in the workspace, a string coming off at a random time between
    readings 2-4 ms apart: no VALID sample further than 0.3 mm from the truth."""
    assert starved_sweep(None, range(80)) == []


def test_without_the_release_trajectory_test_the_starved_sweep_finds_valid_poses_of_a_detached_string():
    """The sweep can fail: with the release test's acceleration bound out of the way (1e6 m/s^2) it finds VALID
    samples of a string that came off just before a reading."""
    failures = starved_sweep(Limits(hold_release_accel_m_s2=1e6), range(80))
    assert failures and max(f[-1] for f in failures) > 0.3, failures


@pytest.mark.parametrize("motion", ["still", "walking"])
def test_the_consistent_readings_of_a_starved_host_are_valid(motion):
    """No string came off: readings 2-4 ms apart are valid as readings 1 ms apart are (when the hold restarted at
    every gap: 36 % valid). Seeds whose draw is still / walking."""
    seeds = [s for s in range(40) if int(np.random.default_rng(s).integers(3)) == ("still", "walking").index(motion)]
    for seed in seeds[:4]:
        bad, _, valid, n = starved(seed, detach=False)
        assert bad == 0 and valid == n, (seed, valid, n)


def test_a_gap_during_a_hold_does_not_restart_it():
    """A hold after a long gap (10 failed reads), then readings 3 ms apart (a starved host): the hold goes on from
    its start and releases at the second reading; it used to restart at each gap and never release."""
    r = Rig()
    for _ in range(10):
        r.tick()
    for _ in range(10):
        r.tick(ok=False)
    flags = []
    for _ in range(6):
        flags.append(r.tick().flags)
        r.stall()
        r.stall()
    assert [bool(f & Flags.AFTER_GAP) for f in flags] == [True] + [False] * 5
    # one after the long gap (the second reading goes on with it), then one carried across each further short gap
    assert r.acq.counters.gap_holds == 1 + 4
