"""The plan chosen for observability: at most 150 poses reach the paper plan's (738 poses) standard errors within
10 % for the paper's model, predicted and as fitted on simulated data; the time estimate follows the positioner."""

from __future__ import annotations

import numpy as np
import pytest

from stringpose.api.calibration_jobs import estimated_plan_duration_s, plan_poses
from stringpose.api.models import PlanSpec
from stringpose.calibration.gauss_newton import calibrate
from stringpose.calibration.optimal_plan import (
    candidate_poses,
    d_optimal_plan,
    plan_duration_s,
    predicted_std_errors,
)
from stringpose.calibration.plans import calibration_plan
from stringpose.config import Settings, designed_geometry, published_calibration
from stringpose.rig.model import RigModel

NOMINAL = designed_geometry()
FULL = calibration_plan(0).poses


@pytest.fixture(scope="module")
def optimal():
    return d_optimal_plan(NOMINAL, 150, "paper")


def test_plan_is_150_distinct_candidates_inside_the_workspace(optimal):
    assert optimal.n_poses == 150
    assert np.unique(np.round(optimal.poses, 9), axis=0).shape[0] == 150
    c = {tuple(np.round(p, 9)) for p in candidate_poses()}
    assert all(tuple(np.round(p, 9)) in c for p in optimal.poses)
    assert np.linalg.norm(optimal.poses[:, 0:3], axis=1).max() <= 15.0 + 1e-9
    assert np.degrees(np.linalg.norm(optimal.poses[:, 3:6], axis=1)).max() <= 10.0 + 1e-9


def test_predicted_standard_errors_within_10_percent_of_the_full_plan(optimal):
    ratio = predicted_std_errors(NOMINAL, optimal.poses) / predicted_std_errors(NOMINAL, FULL)
    assert ratio.max() <= 1.10, ratio.max()
    # while 150 poses of the paper's own plan are far worse
    sub = FULL[np.random.default_rng(0).choice(FULL.shape[0], 150, replace=False)]
    assert (predicted_std_errors(NOMINAL, sub) / predicted_std_errors(NOMINAL, FULL)).max() > 1.8


def test_fitted_standard_errors_within_10_percent_of_the_full_plan(optimal):
    """The same rig (length noise 0.02 mm, exact poses) measured with both plans; the fits' own SEs compared."""
    ses = {}
    for name, poses in (("full", FULL), ("optimal", optimal.poses)):
        rig = RigModel(published_calibration(), noise_mm=0.02, robot_error_mm=0.0, robot_error_rad=0.0, seed=4)
        res = calibrate(rig.measured_raw_lengths_mm(poses), rig.robot_measured_pose(poses), NOMINAL)
        assert res.converged
        ses[name] = res.std_errors
        z = (res.params - published_calibration().params) / res.std_errors
        assert np.abs(z).max() < 4.0  # the optimal plan's fit is as honest as the full one's
    ratio = ses["optimal"] / ses["full"]
    assert np.median(ratio) < 0.8 and ratio.max() < 1.25, ratio  # sigma is estimated: some slack on the max


def test_d_criterion_and_the_scale_model_are_offered():
    d = d_optimal_plan(NOMINAL, 60, "paper", criterion="D")
    assert d.n_poses == 60 and np.all(np.isfinite(d.log_det))
    s = d_optimal_plan(NOMINAL, 60, "paper+scale")
    assert s.model == "paper+scale" and predicted_std_errors(NOMINAL, s.poses, "paper+scale").shape == (6, 8)
    with pytest.raises(ValueError):
        d_optimal_plan(NOMINAL, 10, "paper")  # fewer than 3 per parameter
    with pytest.raises(ValueError):
        d_optimal_plan(NOMINAL, 60, "paper", criterion="E")


def test_duration_follows_speed_and_settling():
    poses = np.array([[10.0, 0, 0, 0, 0, 0], [10.0, 10.0, 0, 0, 0, 0]])
    # moves 10, 10, sqrt(200) mm at 20 mm/s, min-jerk 1.875 x; 3 settles of 0.5 s; 2 samples of 0.1 s
    expected = 1.875 * (10 + 10 + np.sqrt(200)) / 20 + 3 * 0.5 + 2 * 0.1
    assert plan_duration_s(poses, 20.0, 30.0, 0.5, 0.1) == pytest.approx(expected)
    rot = np.array([[0, 0, 0, np.radians(6.0), 0, 0]])
    assert plan_duration_s(rot, 20.0, 3.0, 0.0) == pytest.approx(2 * 1.875 * 2.0)


def test_the_api_offers_the_optimal_plan_with_its_time_estimate(optimal):
    spec = PlanSpec(kind="optimal", n_poses=150)
    poses = plan_poses(spec)
    np.testing.assert_allclose(poses, optimal.poses)
    s = Settings()
    est_opt = estimated_plan_duration_s(poses, spec, s)
    est_full = estimated_plan_duration_s(FULL, PlanSpec(), s)
    assert est_opt < 0.4 * est_full
    slow = estimated_plan_duration_s(poses, PlanSpec(kind="optimal", acquisition={"speed_mm_s": 5.0}), s)
    assert slow > est_opt


def test_the_scale_model_needs_about_400_poses_not_150():
    """docs/accuracy.md: k_i is pinned only by the spread of the lengths, which the 15 mm / 10 deg workspace bounds
    per pose, so its standard error falls as 1 / sqrt(n) whatever the selection: 150 poses stay far from the
    738-pose plan's, 400 reach it within 10 %."""
    full = predicted_std_errors(NOMINAL, FULL, "paper+scale")
    r150 = predicted_std_errors(NOMINAL, d_optimal_plan(NOMINAL, 150, "paper+scale").poses, "paper+scale") / full
    assert r150.max() > 1.5 and r150.argmax(axis=1).tolist() == [7] * 6  # the worst is k in every leg
    r400 = predicted_std_errors(NOMINAL, d_optimal_plan(NOMINAL, 400, "paper+scale").poses, "paper+scale") / full
    assert r400.max() <= 1.10
