"""Accuracy metrics against hand-computed cases."""

import math

import numpy as np
import pytest

from stringpose.calibration.metrics import (
    accuracy_table,
    combined_error_mm,
    full_rotation_error_rad,
    full_translation_error_mm,
    pose_errors,
    poses_relative_to,
    rms,
    rotation_error_rad,
    translation_error_mm,
)
from stringpose.kinematics import matrix_from_euler_zyx, matrix_from_rotvec


def test_translation_errors_by_hand():
    te, tr = np.array([3.0, 4.0, 0.0]), np.array([0.0, 0.0, 4.0])
    assert translation_error_mm(te, tr) == pytest.approx(1.0)  # 5 - 4
    assert full_translation_error_mm(te, tr) == pytest.approx(math.sqrt(9 + 16 + 16))
    # right distance, wrong direction: the paper's metric does not see it, the full error does
    assert translation_error_mm(np.array([0, 5.0, 0]), np.array([5.0, 0, 0])) == 0.0
    assert full_translation_error_mm(np.array([0, 5.0, 0]), np.array([5.0, 0, 0])) == pytest.approx(
        5 * math.sqrt(2)
    )


def test_rotation_errors_by_hand():
    Re = matrix_from_rotvec(np.array([0.0, 0.0, math.radians(5)]))
    Rr = matrix_from_rotvec(np.array([math.radians(3), 0.0, 0.0]))
    assert rotation_error_rad(Re, Rr) == pytest.approx(math.radians(2))
    # angle between a 5 deg turn about z and a 3 deg turn about x
    c = math.cos(math.radians(5) / 2) * math.cos(math.radians(3) / 2)
    assert full_rotation_error_rad(Re, Rr) == pytest.approx(2 * math.acos(c), abs=1e-12)
    Rs = matrix_from_rotvec(np.array([0.0, math.radians(4), 0.0]))
    assert rotation_error_rad(Rs, Rs) == 0.0 and full_rotation_error_rad(Rs, Rs) == pytest.approx(
        0, abs=1e-12
    )


def test_combined_error_matches_the_papers_tables():
    # Table 3, overall row: 0.59 and 0.11 deg -> 0.78; Table 4 overall row: 0.76 and 0.40 deg -> 1.45
    assert combined_error_mm(0.59, math.radians(0.11)) == pytest.approx(0.78, abs=0.005)
    assert combined_error_mm(0.76, math.radians(0.40)) == pytest.approx(1.45, abs=0.01)
    assert combined_error_mm(0.0, math.radians(45)) == pytest.approx(100.0)
    assert combined_error_mm(0.5, 0.0, lever_mm=50) == 0.5


def test_combined_error_reproduces_every_row_of_tables_3_and_4_within_rounding():
    from stringpose.calibration.reproduce import PAPER_TABLE3, PAPER_TABLE4

    for table in (PAPER_TABLE3, PAPER_TABLE4):
        for off in (0, 3):
            for dt, dth_deg, eps in table[:, off : off + 3]:
                # printed to 2 decimals: dt +-0.005 mm, dtheta +-0.005 deg, eps +-0.005 mm
                bound = (
                    0.005
                    + 0.005
                    + 100 * (math.tan(math.radians(dth_deg + 0.005)) - math.tan(math.radians(dth_deg)))
                )
                assert abs(combined_error_mm(dt, math.radians(dth_deg)) - eps) <= bound + 1e-12, (
                    dt,
                    dth_deg,
                    eps,
                )


def test_rms():
    assert rms(np.array([3.0, -4.0])) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(rms(np.array([])))


def test_pose_errors_and_table_by_hand():
    # two shells, two poses each; errors chosen to make the RMS values easy
    poses_r = np.array(
        [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [2, 0, 0, 0, 0, 0], [0, 0, 2, 0, 0, 0]], dtype=float
    )
    poses_e = poses_r.copy()
    poses_e[0, 0] = 1.3  # dt = +0.3
    poses_e[1, 1] = 0.6  # dt = -0.4
    poses_e[2, 3] = math.radians(1.0)  # a 1 deg rotation about z
    poses_e[3, 2] = 2.0  # exact
    e = pose_errors(poses_e, poses_r)
    np.testing.assert_allclose(e.dt_mm, [0.3, -0.4, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.degrees(e.dtheta_rad), [0, 0, 1.0, 0], atol=1e-12)
    np.testing.assert_allclose(e.et_mm, [0.3, 0.4, 0, 0], atol=1e-12)
    t = accuracy_table(poses_e, poses_r, np.array([1, 1, 2, 2]))
    assert [r.displacement for r in t.rows] == [1.0, 2.0]
    r1, r2 = t.rows
    assert r1.n == 2 and r1.dt_mm == pytest.approx(math.sqrt((0.09 + 0.16) / 2))
    assert r1.dtheta_deg == 0.0 and r1.epsilon_mm == pytest.approx(r1.dt_mm)
    assert r2.dt_mm == 0.0 and r2.dtheta_deg == pytest.approx(math.sqrt(0.5))
    assert r2.epsilon_mm == pytest.approx(100 * math.tan(math.radians(math.sqrt(0.5))))
    o = t.overall
    assert o.n == 4 and o.dt_mm == pytest.approx(math.sqrt(0.25 / 4)) and o.dtheta_deg == pytest.approx(0.5)


def test_table_leaves_out_invalid_poses_and_counts_them():
    poses_r = np.zeros((3, 6))
    poses_r[:, 0] = [1, 1, 1]
    poses_e = poses_r.copy()
    poses_e[:, 0] = [1.1, 1.1, 50.0]  # the third is a failed FK: must not be scored
    t = accuracy_table(poses_e, poses_r, np.ones(3), valid=np.array([True, True, False]))
    assert t.rows[0].n == 2 and t.rows[0].n_excluded == 1
    assert t.rows[0].dt_mm == pytest.approx(0.1)
    assert t.overall.n_excluded == 1


def test_poses_relative_to_is_a_tare():
    ref = np.array([1.0, -2.0, 9.0, 0.01, 0.02, -0.03])
    x = np.array([4.0, 1.0, 8.0, 0.05, -0.04, 0.02])
    rel = poses_relative_to(np.stack([ref, x]), ref)
    np.testing.assert_allclose(rel[0], 0.0, atol=1e-12)
    R = matrix_from_euler_zyx(ref[3:])
    np.testing.assert_allclose(rel[1, :3], R.T @ (x[:3] - ref[:3]), atol=1e-12)
    np.testing.assert_allclose(
        matrix_from_euler_zyx(rel[1, 3:]), R.T @ matrix_from_euler_zyx(x[3:]), atol=1e-12
    )
