"""Calibration plan and accuracy test sets: sizes, radii, rotations, determinism."""

import math

import numpy as np
import pytest

from stringpose.calibration.plans import (
    PAPER_REPORTED_CALIBRATION_POSES,
    calibration_plan,
    lattice_points_in_ball,
    rotation_test_set,
    shell_points,
    translation_test_set,
)


def test_lattice_in_closed_15mm_ball_has_123_points():
    pts = lattice_points_in_ball(5.0, 15.0)
    assert pts.shape == (123, 3)
    np.testing.assert_array_equal(pts[0], [0, 0, 0])  # the centre first
    r = np.linalg.norm(pts, axis=1)
    assert r.max() == pytest.approx(15.0) and np.all(r <= 15.0 + 1e-9)
    assert np.all(np.diff(r) >= -1e-12)  # sorted by distance
    assert len({tuple(p) for p in pts}) == 123
    np.testing.assert_allclose(pts / 5.0, np.round(pts / 5.0))  # on the 5 mm lattice
    # every lattice point of the closed ball is there: (15,0,0) and (10,10,5)/... included, (10,10,10) not
    assert (np.linalg.norm(pts - [15, 0, 0], axis=1) == 0).any()
    assert not (np.linalg.norm(pts - [10, 10, 10], axis=1) == 0).any()
    assert lattice_points_in_ball(5.0, 14.99).shape[0] == 93  # the open ball


def test_calibration_plan_is_738_poses_not_the_papers_732():
    plan = calibration_plan(seed=0)
    assert plan.n_poses == 738 == 6 * 123
    assert PAPER_REPORTED_CALIBRATION_POSES == 732
    assert "738" in plan.describe() and "732" in plan.describe()
    assert plan.poses.shape == (738, 6)
    np.testing.assert_array_equal(np.bincount(plan.pass_index), [123] * 6)
    for p in range(6):
        np.testing.assert_array_equal(plan.poses[plan.pass_index == p, :3], plan.waypoints_mm)


def test_first_pass_identity_then_one_random_rotation_per_pass():
    plan = calibration_plan(seed=4)
    rot = plan.poses[:, 3:]
    np.testing.assert_array_equal(rot[plan.pass_index == 0], 0.0)
    distinct = []
    for p in range(1, 6):
        r = rot[plan.pass_index == p]
        np.testing.assert_array_equal(r, np.broadcast_to(r[0], r.shape))
        distinct.append(tuple(r[0]))
    assert len(set(distinct)) == 5


def test_rotation_angles_are_normal_with_3_deg_sigma():
    plan = calibration_plan(seed=1, rotation_per="pose")
    a = np.degrees(plan.poses[plan.pass_index > 0, 3:]).ravel()
    assert len(set(a.tolist())) == a.size
    assert abs(a.mean()) < 0.3 and 2.7 < a.std() < 3.3  # 1845 draws: sd of the sd ~ 0.05 deg


def test_plan_is_seeded():
    np.testing.assert_array_equal(calibration_plan(seed=7).poses, calibration_plan(seed=7).poses)
    assert not np.array_equal(calibration_plan(seed=7).poses, calibration_plan(seed=8).poses)


def test_plan_rejects_bad_arguments():
    with pytest.raises(ValueError, match="rotation_per"):
        calibration_plan(rotation_per="shell")
    with pytest.raises(ValueError, match="pass"):
        calibration_plan(passes=0)


def test_shells_have_14_points_each_on_their_radius():
    pts, rad = shell_points()
    assert pts.shape == (140, 3)
    np.testing.assert_array_equal(np.unique(rad), np.arange(1, 11))
    np.testing.assert_array_equal(np.bincount(rad.astype(int))[1:], [14] * 10)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), rad, atol=1e-12)
    for r in range(1, 11):
        s = pts[rad == r]
        axes = s[:6]
        np.testing.assert_array_equal(np.sort(np.abs(axes).max(axis=1)), [r] * 6)
        assert (np.count_nonzero(axes, axis=1) == 1).all()
        octs = s[6:]
        np.testing.assert_allclose(np.abs(octs), r / math.sqrt(3.0))  # not the paper's sqrt(r/3)
        assert len({tuple(np.sign(o)) for o in octs}) == 8


def test_paper_octant_coordinate_is_off_the_shell():
    # the printed +-sqrt(r/3) puts the point at radius sqrt(r): on the shell only for r = 1
    r = 10.0
    assert np.linalg.norm([math.sqrt(r / 3)] * 3) == pytest.approx(math.sqrt(r))
    assert math.sqrt(r) != pytest.approx(r)


def test_translation_and_rotation_sets():
    tt, rt = translation_test_set(), rotation_test_set()
    assert tt.poses.shape == rt.poses.shape == (140, 6)
    np.testing.assert_array_equal(tt.poses[:, 3:], 0.0)
    np.testing.assert_array_equal(rt.poses[:, :3], 0.0)
    np.testing.assert_allclose(np.degrees(rt.poses[:, 3:]), tt.poses[:, :3])
    assert (tt.unit, rt.unit) == ("mm", "deg")
    np.testing.assert_array_equal(tt.displacement, rt.displacement)
