"""Calibration for seven or eight strings: the plan checked on every string (calibration/plan_n.py), the guide models
fitted on every string, and the calibration storing each string's measured bound (calibration/solve.py) on the
twin's paper-budget rig of eight strings (reproduce.redundant_rig)."""

from __future__ import annotations

import numpy as np
import pytest

from stringpose.calibration.guide_model import fit_guide_model
from stringpose.calibration.plan_n import PlanError, calibration_plan_n, check_plan
from stringpose.calibration.plans import calibration_plan
from stringpose.calibration.references import corrected_poses, fit_robot_errors
from stringpose.calibration.reproduce import REFERENCE_SEED_OFFSET, redundant_rig, rig_errors
from stringpose.calibration.solve import solve_calibration
from stringpose.calibration.twin_references import LabPlan, measure_references
from stringpose.config import CONFIG_DIR, load_geometry
from stringpose.kinematics.geometry import Geometry
from stringpose.kinematics.ik import raw_lengths_from_pose
from stringpose.rig.model import RigModel

EIGHT = load_geometry(CONFIG_DIR / "geometry-table2-plus-2.yaml")


def _short_string_8(fraction: float) -> Geometry:
    """EIGHT with string 8's helmet point moved towards its ring point: a short string (``fraction`` of its length)."""
    h = EIGHT.helmet_mm.copy()
    # the helmet point in the ring frame at the nominal pose is H itself (identity pose)
    h[7] = EIGHT.base_mm[7] + fraction * (EIGHT.helmet_mm[7] - EIGHT.base_mm[7])
    return Geometry(EIGHT.base_mm, h, EIGHT.dl_mm, name="short-8")


def test_the_papers_plan_keeps_every_string_of_the_proposal_inside_its_window():
    plan, check = calibration_plan_n(EIGHT)
    assert plan.n_poses == calibration_plan(0).n_poses and check.dropped.size == 0
    r = raw_lengths_from_pose(plan.poses, EIGHT)
    assert r.min() >= 7.0 and r.max() <= 193.0
    np.testing.assert_array_equal(check.reading_min_mm, r.min(axis=0))
    assert (check.reading_max_mm - check.reading_min_mm).min() > 20.0  # every string exercised


def test_poses_that_take_a_string_out_of_its_window_are_left_out_or_refused_by_name():
    g = _short_string_8(0.3)
    full = calibration_plan(0)
    r8 = raw_lengths_from_pose(full.poses, g)[:, 7]
    out = (r8 < 7.0) | (r8 > 193.0)
    assert 0 < out.sum() < len(r8) // 2  # the short string leaves the window at some poses
    plan, check = calibration_plan_n(g)
    assert plan.n_poses == (~out).sum() and check.dropped.tolist() == np.flatnonzero(out).tolist()
    assert raw_lengths_from_pose(plan.poses, g)[:, 7].min() >= 7.0
    with pytest.raises(PlanError, match="string 8 leaves its window"):
        check_plan(full.poses, g, drop=False)


def test_a_string_outside_its_window_everywhere_or_not_exercised_is_refused():
    dl = EIGHT.dl_mm.copy()
    dl[7] = 150.0  # string 8 would read its length less 150 mm: below the window at every pose
    with pytest.raises(PlanError, match="string 8 leaves it"):
        calibration_plan_n(Geometry(EIGHT.base_mm, EIGHT.helmet_mm, dl, name="off"))
    still = np.zeros((40, 6))
    still[:, 0] = np.linspace(0.0, 0.5, 40)  # the helmet barely moves: no string sweeps 5 mm
    with pytest.raises(PlanError, match="does not exercise it"):
        check_plan(still, EIGHT)
    with pytest.raises(PlanError, match="finite"):
        check_plan(np.full((30, 6), np.nan), EIGHT)


@pytest.fixture(scope="module")
def twin8():
    """The paper's experiment on eight strings, paper-budget profile, seed 0: (nominal, L, X robot, X corrected)."""
    truth, nominal = redundant_rig(str(CONFIG_DIR / "geometry-table2-plus-2.yaml"), 0)
    errors = rig_errors("paper-budget", None, None).for_strings(8, 0)
    rig = RigModel(truth, noise_mm=0.0, errors=errors, seed=0)
    plan, _check = calibration_plan_n(nominal)
    L, X = rig.measured_raw_lengths_mm(plan.poses), rig.robot_measured_pose(plan.poses)
    refs = fit_robot_errors(measure_references(errors, np.random.default_rng(REFERENCE_SEED_OFFSET), LabPlan()))
    return nominal, L, X, corrected_poses(X, refs)


def test_the_guide_models_fit_every_one_of_eight_strings(twin8):
    nominal, L, _, X_refs = twin8
    fit = fit_guide_model("paper+scale+guide", L, X_refs, nominal)
    assert fit.params.shape == (8, 9) and fit.converged
    g = fit.geometry
    assert g.n_legs == 8 and g.has_guide and g.has_length_scale
    # the profile's guide (3.369 mm) is found on every string, the extra two included
    np.testing.assert_allclose(fit.guide_radius_mm, 3.369, atol=0.4)
    assert fit.residual_rms_mm.max() < 0.08  # the robot's noise (0.06 mm RMS) against the poses


def test_a_guided_calibration_stores_each_strings_bound_the_paper_model_has_it_refused(twin8):
    nominal, L, X, X_refs = twin8
    report, g = solve_calibration(L, X_refs, nominal, holdout_every=10, model="paper+scale+guide")
    sb = report["string_bounds"]
    assert sb["stored"] and g.length_error_bound_mm is not None
    assert g.length_error_bound_mm.max() < 0.05 and sb["c_mm"] == g.length_error_bound_mm.tolist()
    assert g.has_guide and g.n_legs == 8
    report_p, g_p = solve_calibration(L, X, nominal, holdout_every=10, model="paper")
    assert not report_p["string_bounds"]["stored"] and report_p["string_bounds"]["refused"]
    assert g_p.length_error_bound_mm is None
    # averaged readings: a single reading's spread added in quadrature, never a smaller bound
    report_s, g_s = solve_calibration(L, X_refs, nominal, 10, "paper+scale+guide", reading_std_mm=np.full(8, 0.004))
    assert report_s["string_bounds"]["stored"]
    assert np.all(g_s.length_error_bound_mm > g.length_error_bound_mm)


def test_the_control_plane_keeps_the_poses_that_suit_the_strings_and_refuses_a_plan_by_name():
    from stringpose.api.calibration_jobs import checked_plan_poses
    from stringpose.api.errors import BadInput
    from stringpose.config import EncoderConfig

    enc = EncoderConfig()
    poses, report = checked_plan_poses(calibration_plan(0).poses, _short_string_8(0.3), enc)
    assert len(report["poses_dropped"]) > 0 and len(poses) == report["poses_kept"]
    assert [s["string"] for s in report["strings"]] == list(range(1, 9))
    dl = EIGHT.dl_mm.copy()
    dl[7] = 150.0
    with pytest.raises(BadInput, match="8 strings: .*string 8"):
        checked_plan_poses(calibration_plan(0).poses, Geometry(EIGHT.base_mm, EIGHT.helmet_mm, dl), enc)
