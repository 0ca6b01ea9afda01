"""The trust chain of the core's FK (kinematics/uniqueness.py, core/kernel.py ``_pose``): a VALID pose is never the
platform's other solution.

On Table 2 a pose pitched 10 deg has a second solution of its lengths inside the default workspace (15 mm / 15 deg):
from a cold start it is AMBIGUOUS; reached continuously from a unique pose it is tracked; after a short gap
continuity resolves it; after a long one it is AMBIGUOUS again until the pose is unique.
"""

from __future__ import annotations

import math

import numpy as np

from stringpose.core import kernel
from stringpose.core.acquisition import ActiveCalibration
from stringpose.kinematics import uniqueness as uq
from stringpose.kinematics.ik import lengths_from_pose
from stringpose_client.messages import INVALIDATING_FLAGS, Flags

from .test_core_acquisition import TRUE, Rig, abs_counts, pose_of

PITCH10 = np.array([0, 0, 0, 0, math.radians(10.0), 0])


def _eps_mm(s, truth) -> float:
    e = pose_of(s) - truth
    return float(np.linalg.norm(e[:3]) + 100.0 * np.linalg.norm(e[3:]))


def test_pitch10_has_another_solution_inside_the_workspace():
    """The premise of the tests below, checked rather than assumed."""
    sols = uq.all_solutions(TRUE, lengths_from_pose(PITCH10, TRUE), 15.0, math.radians(15.0))
    assert len(sols) == 2
    other = sols[np.argmax(np.linalg.norm(sols - PITCH10, axis=1))]
    assert np.linalg.norm(other[:3] - PITCH10[:3]) > 3.0  # millimetres away: a wrong pose, not noise


def test_cold_start_at_nominal_is_unique_and_valid():
    r = Rig()
    s = r.tick(pose=np.zeros(6))
    assert s.valid and s.flags & Flags.SEED_RESET and not s.flags & Flags.AMBIGUOUS
    assert r.acq.search_solutions == 1
    assert _eps_mm(s, np.zeros(6)) < 0.1
    s2 = r.tick(pose=np.zeros(6))
    assert s2.valid and not s2.flags & Flags.SEED_RESET  # the next tick tracks
    assert r.acq.search_solutions == 0


def test_cold_start_where_another_solution_exists_is_ambiguous():
    r = Rig()
    for _ in range(5):
        s = r.tick(pose=PITCH10)
        assert not s.valid and s.flags & Flags.AMBIGUOUS and s.flags & Flags.SEED_RESET, s.flags
    assert r.acq.counters.ambiguous == 5


def _walk_to(r: Rig, target: np.ndarray, steps: int):
    """Move from the rig's current pose to target in ``steps`` ticks (0.1 deg/ms at most: a plausible head)."""
    out = []
    start = r._pose if hasattr(r, "_pose") else np.zeros(6)
    for k in range(1, steps + 1):
        p = start + (target - start) * k / steps
        out.append((p, r.tick(pose=p)))
    r._pose = target
    return out


def test_tracked_continuously_into_the_ambiguous_region_it_stays_valid_and_true():
    r = Rig()
    r.tick(pose=np.zeros(6))
    for p, s in _walk_to(r, PITCH10, 400):  # 10 deg in 0.4 s
        assert s.valid, (np.degrees(p[4]), s.flags)
        assert _eps_mm(s, p) < 0.2


def test_a_short_gap_is_resolved_by_continuity():
    r = Rig()
    r.tick(pose=np.zeros(6))
    _walk_to(r, PITCH10, 400)
    before = r.acq.counters.resolved_by_continuity
    for _ in range(3):
        r.tick(pose=PITCH10, ok=False, error="timeout")
    s = r.tick(pose=PITCH10)
    # resolved (not AMBIGUOUS) and valid: the 4 ms gap is carried from the reading before it, and this reading is
    # consistent with it (the hold's test, test_core_gap_hold.py)
    assert s.flags & Flags.SEED_RESET and s.flags & INVALIDATING_FLAGS == 0, s.flags
    assert r.acq.search_solutions == 2
    assert r.acq.counters.resolved_by_continuity == before + 1
    assert _eps_mm(s, PITCH10) < 0.1


def test_a_long_gap_leaves_it_ambiguous_until_the_pose_is_unique_again():
    r = Rig()
    r.tick(pose=np.zeros(6))
    _walk_to(r, PITCH10, 400)
    for _ in range(80):  # 80 ms: the reach (500 mm/s, 180 deg/s) takes in the other solution
        r.tick(pose=PITCH10, ok=False, error="timeout")
    s = r.tick(pose=PITCH10)
    assert not s.valid and s.flags & Flags.AMBIGUOUS
    valid_again = None
    for p, s in _walk_to(r, np.zeros(6), 400):
        if s.valid:
            valid_again = valid_again if valid_again is not None else p
            assert _eps_mm(s, p) < 0.2
    assert valid_again is not None and abs(valid_again[4]) < math.radians(10.0)


def test_an_invalid_sample_is_not_trusted_but_its_pose_seeds_the_search():
    r = Rig()
    for _ in range(5):  # a history the length-jump latch can be released against
        r.tick(pose=np.zeros(6))
    p = np.array([0.02, 0, 0, 0, 0, 0])
    s = r.tick(counts=abs_counts(p) + np.array([900, 0, 0, 0, 0, 0]))  # a 15 mm spike on string 1: LENGTH_JUMP
    assert s.flags & Flags.LENGTH_JUMP and not s.valid
    assert r.acq.wi[kernel.I_RESEED] == 1  # the next tick searches
    trusted = r.acq.wf[kernel.F_TRUST : kernel.F_TRUST + 6].copy()
    assert np.allclose(trusted, 0.0, atol=1e-2)  # still the last valid pose
    if r.acq.wi[kernel.I_HAS_POSE]:  # FK converged on the spiked lengths: that pose is the search's first seed
        assert np.allclose(r.acq.wf[kernel.F_SEED : kernel.F_SEED + 6], pose_of(s))
    s2 = r.tick(pose=p)
    assert s2.valid and s2.flags & Flags.SEED_RESET and _eps_mm(s2, p) < 0.1


def test_new_homing_and_a_new_calibration_forget_the_trusted_pose():
    r = Rig()
    r.tick(pose=np.zeros(6))
    r.tick(pose=np.zeros(6))
    assert r.acq.wi[kernel.I_HAVE_TRUST] == 1
    r.acq.set_offsets([0] * 6)
    assert r.acq.wi[kernel.I_HAVE_TRUST] == 0
    assert r.tick(pose=np.zeros(6)).flags & Flags.SEED_RESET
    assert not r.tick(pose=np.zeros(6)).flags & Flags.SEED_RESET
    r.acq.calibration = ActiveCalibration.from_geometry("cal-b", TRUE)
    s = r.tick(pose=np.zeros(6))
    assert s.flags & Flags.SEED_RESET and s.calibration == "cal-b"


def test_a_tracking_solve_that_jumps_further_than_the_reach_is_searched():
    """The lengths of a pose 5 mm away one tick later (faster than 500 mm/s): not taken as tracked."""
    r = Rig()
    r.tick(pose=np.zeros(6))
    assert not r.tick(pose=np.zeros(6)).flags & Flags.SEED_RESET
    p = np.array([0, 0, 1.5, 0, 0, 0])  # 1.5 mm in 1 ms: beyond 0.5 mm + 500 mm/s x 1 ms
    s = r.tick(pose=p)
    assert s.flags & Flags.SEED_RESET


def test_a_helmet_turned_past_the_rotation_limit_is_never_valid():
    """Beyond the 15 deg box (no robot stops a head) the only solution inside is the other one, ~13.7 deg: the
    search's 5 deg margin counts the true one too, so the sample is not valid (with a 0.5 deg margin all of these
    were VALID, 3-6 mm off)."""
    rng = np.random.default_rng(4)
    for pitch_deg in (15.5, 16.0, 17.0, 18.0, 19.0):
        for _ in range(5):
            p = np.r_[rng.uniform(-2, 2, 3), np.radians([rng.uniform(-2, 2), pitch_deg, rng.uniform(-2, 2)])]
            s = Rig().tick(pose=p)
            assert not s.valid, (pitch_deg, pose_of(s).round(3).tolist(), s.flags)


# ---------------------------------------------------------------- the resolution rule alone
REACH_1MM_1DEG = (1.0, math.radians(1.0))


def _rule(sols, trust=None, reach=REACH_1MM_1DEG, margin=2.0):
    a = np.array(sols, dtype=float).reshape(-1, 6)
    t = np.zeros(6) if trust is None else np.asarray(trust, float)
    buf = np.zeros((max(len(a), 1), 6))
    buf[: len(a)] = a
    return uq.choose(buf, len(a), t, trust is not None, reach[0], reach[1], margin)


def test_choose_the_resolution_rule():
    far = [0, 0, 20.0, 0, 0.2, 0]
    near = [0.3, 0, 0, 0, 0, 0]
    assert _rule([]) == (uq.NO_SOLUTION, -1)
    assert _rule([far]) == (uq.UNIQUE, 0)
    assert _rule([near, far])[0] == uq.AMBIGUOUS  # no trusted pose
    assert _rule([far, near], trust=np.zeros(6)) == (uq.CONTINUITY, 1)
    # a second solution within the margin (2 reaches) of the trusted pose: no resolution
    assert _rule([near, [0, 1.5, 0, 0, 0, 0]], trust=np.zeros(6))[0] == uq.AMBIGUOUS
    # nothing within reach: no resolution either
    assert _rule([[5.0, 0, 0, 0, 0, 0], far], trust=np.zeros(6))[0] == uq.AMBIGUOUS
    # the rotation counts as much as the translation
    assert _rule([near, [0.3, 0, 0, 0, math.radians(1.5), 0]], trust=np.zeros(6))[0] == uq.AMBIGUOUS
