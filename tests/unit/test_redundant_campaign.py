"""The single-string fault campaign on the proposed 8-string geometry (kinematics/redundant_campaign.py), bounded.

Every fault (detach, slip, glitch, a string moving on its own) on every one of the eight strings, at onset and with
its onset inside a gap of 7 readings (seeded): no VALID sample more than 0.5 mm off the truth, never a good string
excluded, a step fault caught (the sample invalid or the string excluded) within 2 readings of the first reading
that shows it, a detach named. The full campaign with gaps of 1-40 readings is bench/redundant_faults.py.
"""

from __future__ import annotations

import pytest

from stringpose.config import REPO_ROOT, load_geometry
from stringpose.kinematics import redundant_campaign as rc

GEOMETRY = load_geometry(REPO_ROOT / "config" / "geometry-table2-plus-2.yaml")


@pytest.fixture(scope="module")
def runs():
    return rc.campaign(GEOMETRY, seed=11, gaps=(0, 7), repeats=1, readings=60, onset=25)


def test_no_valid_sample_is_more_than_half_a_millimetre_off_and_no_good_string_is_excluded(runs):
    assert len(runs) == 4 * 8 * 2
    for r in runs:
        assert r.worst_valid_error_mm <= 0.5, r
        assert not r.wrong_string, r


def test_a_step_fault_is_caught_within_two_readings_of_the_first_that_shows_it(runs):
    for r in runs:
        if r.fault == "drift":
            assert r.caught_after is not None, r  # a string moving on its own at 50 mm/s: caught once it shows
        elif r.seen:
            assert r.caught_after is not None and r.caught_after <= 2, r
        else:
            assert r.fault == "glitch" and r.gap > 0  # its one reading was lost in the gap


def test_a_detached_string_is_named_and_the_pose_without_it_stays_on_the_truth(runs):
    detach = [r for r in runs if r.fault == "detach"]
    assert sum(r.named for r in detach) >= 0.9 * len(detach)
    s = rc.summary(runs)
    assert s["detach"]["excluded_median_error_mm"] <= 0.05


def _readings(n: int, k_fault: int, string: int, fault_mm: float, once: bool):
    import math

    import numpy as np

    from stringpose.kinematics.ik import lengths_from_pose

    rng = np.random.default_rng(3)
    center = np.array([2.0, -1.0, 1.0, math.radians(2.0), math.radians(-1.0), 0.0])
    for k in range(n):
        x = center + np.array([0.5 * math.sin(k / 50.0), 0.0, 0.0, 0.0, 0.0, 0.0])
        raw = lengths_from_pose(x, GEOMETRY) - GEOMETRY.dl_mm
        if k == k_fault or (k > k_fault and not once):
            raw[string] += fault_mm
        yield x, (np.floor(raw * 60) + 0.5) / 60 + GEOMETRY.dl_mm + rng.uniform(-0.005, 0.005, 8)


def test_an_excluded_string_comes_back_after_three_consistent_readings_and_a_slip_stays_out_until_rehomed():
    from stringpose.kinematics.redundant import RedundantTracker

    tr = RedundantTracker(GEOMETRY)
    states = [tr.step(lm) for _x, lm in _readings(20, 10, 7, 2.0, once=True)]  # a glitch on string 8
    assert states[9].excluded == () and states[9].valid
    assert states[10].named == 7 and states[10].excluded == (7,) and states[10].valid
    assert [s.excluded for s in states[11:14]] == [(7,), (7,), ()]  # consistent at 11, 12, 13: back at the third
    assert all(s.valid for s in states[10:])
    tr = RedundantTracker(GEOMETRY)
    states = [tr.step(lm) for _x, lm in _readings(30, 10, 7, 2.0, once=False)]  # a slip on string 8
    assert all(s.excluded == (7,) and s.valid for s in states[10:])
    tr.rehome()
    assert tr.excluded == set() and tr.trust is None



def test_reference_rule_names_no_string_from_a_cold_start():
    """The Python rule as the core's: a fault present at the first reading is flagged, never named (no trusted
    pose yet: the inconsistency may be the calibration's own); once a trusted pose exists the same fault is named."""
    from stringpose.kinematics.redundant import RedundantTracker

    tr = RedundantTracker(GEOMETRY)
    states = [tr.step(lm) for _x, lm in _readings(20, 0, 2, 1.5, once=False)]  # slipped before the first reading
    assert not any(s.valid or s.excluded for s in states)
    tr = RedundantTracker(GEOMETRY)
    states = [tr.step(lm) for _x, lm in _readings(20, 10, 2, 1.5, once=False)]  # the same slip after a trusted pose
    assert all(s.valid for s in states) and all(s.excluded == (2,) for s in states[10:])
