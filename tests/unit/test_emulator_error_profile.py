"""The emulator with a rig error profile: its twin reads the same lengths as the rig model with that profile,
its UR3 reports the profile's systematic robot errors, and the ideal profile (the default) is the twin as before."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stringpose.config import Settings, published_calibration
from stringpose.emulator.app import Emulator
from stringpose.emulator.robot import EmulatedUR3
from stringpose.emulator.twin import RigTwin
from stringpose.kinematics.ik import raw_lengths_from_pose
from stringpose.kinematics.rotations import matrix_from_euler_zyx
from stringpose.rig.errors import PAPER_BUDGET, RigErrorModel
from stringpose.rig.model import RigModel


class FakeClock:
    def __init__(self, t: int = 5_000_000_000) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def _poses(n: int) -> np.ndarray:
    rng = np.random.default_rng(9)
    return np.concatenate([rng.uniform(-12, 12, (n, 3)), rng.uniform(-0.15, 0.15, (n, 3))], axis=1)


def test_twin_with_length_errors_matches_the_rig_model():
    g = published_calibration()
    rig = RigModel(g, errors=PAPER_BUDGET)
    twin = RigTwin(rig, EmulatedUR3(), epoch_ns=0)
    x = _poses(40)
    got = np.array([twin.pose_raw_lengths(tuple(p)) for p in x])
    np.testing.assert_allclose(got, rig.true_raw_lengths_mm(x), atol=1e-9)
    # and the errors are really there: not the ideal lengths
    assert np.abs(got - raw_lengths_from_pose(x, g)).max() > 0.5


def test_default_settings_keep_the_ideal_twin():
    e = Emulator(Settings(), seed=1, clock_ns=FakeClock())
    assert Settings().emulator.error_profile == "ideal"
    x = _poses(10)
    got = np.array([e.twin.pose_raw_lengths(tuple(p)) for p in x])
    np.testing.assert_allclose(got, raw_lengths_from_pose(x, published_calibration()), atol=1e-9)
    assert e.robot.report_errors is None


def test_paper_budget_emulator_lengths_and_robot_report():
    s = Settings.model_validate({"emulator": {"error_profile": "paper-budget", "robot_error_mm": 0.0}})
    e = Emulator(s, seed=1, clock_ns=FakeClock())
    x = _poses(5)
    got = np.array([e.twin.pose_raw_lengths(tuple(p)) for p in x])
    np.testing.assert_allclose(
        got, RigModel(published_calibration(), errors=PAPER_BUDGET).true_raw_lengths_mm(x), atol=1e-9
    )
    assert e.rig.robot_error_mm == 0.0  # the configured robot noise, not the profile's
    # the UR3 (no noise, no jitter) reports the profile's noise-free report of the true pose
    r = EmulatedUR3(error_mm=0.0, error_rad=0.0, jitter_mm=0.0, report_errors=PAPER_BUDGET)
    target = [0.0, 0.0, 0.0, math.radians(6.0), 0.0, 0.0]
    r.move_to(target, 0.0)
    rep = np.array(r.reported_pose_ring_frame(100.0))
    np.testing.assert_allclose(rep, PAPER_BUDGET.systematic_reported_poses(np.array(target)), atol=1e-9)


def test_robot_report_with_only_a_tcp_offset():
    d = (0.0, 0.0, 20.0)
    r = EmulatedUR3(error_mm=0.0, error_rad=0.0, jitter_mm=0.0, report_errors=RigErrorModel(tcp_offset_mm=d))
    target = [0.0, 0.0, 0.0, 0.0, math.radians(5.0), 0.0]
    r.move_to(target, 0.0)
    rep = np.array(r.reported_pose_ring_frame(100.0))
    R = matrix_from_euler_zyx(np.array(target[3:6]))
    np.testing.assert_allclose(rep[0:3], (R - np.eye(3)) @ np.array(d), atol=1e-9)
    assert np.linalg.norm(rep[0:3]) == pytest.approx(2 * 20.0 * math.sin(math.radians(2.5)), rel=1e-9)


def test_unknown_profile_is_refused_by_the_settings():
    with pytest.raises(ValueError, match="error_profile"):
        Settings.model_validate({"emulator": {"error_profile": "made-up"}})


def test_robot_report_while_moving_is_close_to_the_exact_one_and_exact_when_settled():
    r = EmulatedUR3(error_mm=0.0, error_rad=0.0, jitter_mm=0.0, report_errors=PAPER_BUDGET, speed_mm_s=20.0)
    target = [10.0, -5.0, 8.0, math.radians(6.0), math.radians(-4.0), math.radians(3.0)]
    r.move_to(target, 0.0)
    worst = 0.0
    for t in np.linspace(0.01, 2.0, 60):
        p = np.array(r.actual_pose_at(float(t)))
        exact = PAPER_BUDGET.systematic_reported_poses(p)
        got = np.array(r.reported_pose_ring_frame(float(t)))
        worst = max(worst, float(np.abs(got[0:3] - exact[0:3]).max()))
    assert worst < 0.05, worst
    settled = np.array(r.reported_pose_ring_frame(100.0))
    np.testing.assert_allclose(settled, PAPER_BUDGET.systematic_reported_poses(np.array(target)), atol=1e-12)
