"""Workspace analysis (kinematics/workspace.py): the core's rules per pose, Monte-Carlo fractions, sensitivity and
the quantization bound checked against FK itself, slices, the figure."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest

from stringpose.config import Settings, designed_geometry, published_calibration
from stringpose.core.acquisition import Limits
from stringpose.kinematics import uniqueness as uq
from stringpose.kinematics import workspace as ws
from stringpose.kinematics.fk import FkOptions, ForwardKinematics
from stringpose.kinematics.ik import lengths_from_pose
from stringpose.kinematics.rotations import angle_from_matrix, matrix_from_euler_zyx

R = math.radians
LIM = ws.WorkspaceLimits()
TABLE1 = designed_geometry()
TABLE2 = published_calibration()


def pose(t=(0.0, 0.0, 0.0), deg=(0.0, 0.0, 0.0)) -> np.ndarray:
    return np.array([*t, *(R(a) for a in deg)], dtype=float)


def all_solutions(geometry, x: np.ndarray) -> np.ndarray:
    """uniqueness.all_solutions of x's own lengths, as the classification runs it (x and nominal as seeds)."""
    L = lengths_from_pose(x, geometry)
    seeds = np.stack([x, np.zeros(6)])
    return uq.all_solutions(geometry, L, LIM.max_translation_mm, LIM.max_rotation_rad, extra_seeds=seeds,
                            margin_mm=LIM.search_margin_mm, margin_rad=LIM.search_margin_rad)  # fmt: skip


def test_limits_are_the_cores():
    assert ws.WorkspaceLimits.from_limits(Limits()) == LIM
    assert ws.WorkspaceLimits.from_settings(Settings()) == LIM
    s = Settings.model_validate({"core": {"max_translation_mm": 10, "max_rotation_deg": 10, "min_jacobian_sigma": 0.2}})
    lim = ws.WorkspaceLimits.from_settings(s, max_translation_mm=12.0)
    assert (lim.max_translation_mm, lim.max_rotation_deg, lim.min_jacobian_sigma) == (12.0, pytest.approx(10.0), 0.2)
    with pytest.raises(ValueError, match="max_rotation_rad"):
        ws.WorkspaceLimits(max_rotation_rad=R(85))


@pytest.mark.parametrize("geometry", [TABLE1, TABLE2], ids=["table1", "table2"])
def test_the_nominal_pose_is_valid(geometry):
    assert ws.classify_pose(geometry, np.zeros(6)) == "valid"


def test_table2_near_plus_14_deg_pitch_is_singular():
    x = pose(deg=(0, 14, 0))
    c = ws.classify(TABLE2, x[None], LIM)
    assert c.sigma_min[0] < LIM.min_jacobian_sigma
    assert ws.REGION_NAMES[c.region[0]] == "singular"
    # the gate is what decides: a degree lower sigma_min clears it (and the pose is not called singular)
    lower = ws.classify(TABLE2, pose(deg=(0, 12.5, 0))[None], LIM)
    assert lower.sigma_min[0] > LIM.min_jacobian_sigma and lower.region[0] != ws.SINGULAR


def test_a_pose_with_a_second_solution_inside_is_ambiguous():
    """10 deg pitch on Table 2: the search finds another exact solution of the same six lengths inside the
    (widened) workspace -- verified here from scratch, nothing about it is assumed."""
    x = pose(deg=(0, 10, 0))
    L = lengths_from_pose(x, TABLE2)
    sols = all_solutions(TABLE2, x)
    assert len(sols) >= 2
    others = [s for s in sols if np.linalg.norm(s[:3] - x[:3]) > 1.0 or np.max(np.abs(s[3:] - x[3:])) > R(1)]
    assert others, sols
    other = others[0]
    assert np.max(np.abs(lengths_from_pose(other, TABLE2) - L)) < 1e-3  # the same lengths, another pose
    assert np.linalg.norm(other[:3]) <= LIM.max_translation_mm + LIM.search_margin_mm
    assert np.all(np.abs(other[3:]) <= LIM.max_rotation_rad + LIM.search_margin_rad)
    assert ws.classify_pose(TABLE2, x) == "ambiguous"
    # the core's own search sees it too: lengths alone cannot tell the two apart
    assert ws.solution_counts(TABLE2, x[None], LIM, stop_at=0)[0] == len(sols)


def test_outside_the_workspace():
    assert ws.classify_pose(TABLE2, pose(t=(10, 10, 10))) == "outside"  # |t| = 17.3 mm > 15 (a ball, not a box)
    assert ws.classify_pose(TABLE2, pose(deg=(16, 0, 0))) == "outside"


def test_solution_counts_are_those_of_all_solutions():
    """The batch search is uniqueness.all_solutions, pose by pose (the core's seeds, widened box, same seeds)."""
    X = ws.sample_workspace(LIM, 40, seed=5)
    got = ws.solution_counts(TABLE2, X, LIM, stop_at=0, workers=2)
    ref = [len(all_solutions(TABLE2, x)) for x in X]
    assert got.tolist() == ref
    assert set(ref) >= {1, 2}  # both kinds of pose are in the sample


def test_dense_seeds_agree_with_the_cores_inside_the_validated_workspace():
    X = ws.sample_workspace(LIM, 12, seed=2)
    core = ws.solution_counts(TABLE2, X, LIM, ws.CORE, stop_at=0) >= 2
    dense = ws.solution_counts(TABLE2, X, LIM, ws.DENSE, stop_at=2) >= 2
    assert core.tolist() == dense.tolist()
    assert len(ws.seeds_unit(ws.DENSE)) == 4**6
    np.testing.assert_array_equal(ws.seeds_unit(ws.DENSE)[: len(uq.SEEDS_UNIT)], uq.SEEDS_UNIT)


def test_fractions_are_seeded_and_add_up():
    a = ws.analyze(TABLE2, LIM, n_poses=150, seed=3, with_slices=False)
    b = ws.analyze(TABLE2, LIM, n_poses=150, seed=3, with_slices=False, workers=1)
    assert a["counts"] == b["counts"] and a["fractions"] == b["fractions"]
    assert sum(a["counts"].values()) == 150
    assert sum(a["fractions"].values()) == pytest.approx(1.0)
    assert a["counts"]["valid"] > 0 and a["counts"]["ambiguous"] > 0 and a["counts"]["singular"] > 0
    # each sampled pose's region is what classify_pose says of it alone
    X = ws.sample_workspace(LIM, 150, seed=3)
    names = [ws.classify_pose(TABLE2, x) for x in X[:25]]
    c = ws.classify(TABLE2, X, LIM)
    assert names == [ws.REGION_NAMES[k] for k in c.region[:25]]
    assert ws.inside(X, LIM).all()
    assert a["seed_set"]["name"] == "core" and a["seed_set"]["beyond_validated_workspace"] is False
    assert a["slices"] is None
    json.dumps(a, allow_nan=False)


def test_a_larger_workspace_warns_about_the_seed_set():
    big = ws.WorkspaceLimits(max_translation_mm=30.0, max_rotation_rad=R(25))
    r = ws.analyze(TABLE2, big, n_poses=20, with_slices=False)
    assert r["seed_set"]["beyond_validated_workspace"] is True
    assert r["warnings"] and "dense" in r["warnings"][0]
    assert not ws.analyze(TABLE2, big, n_poses=5, seed_set=ws.DENSE, with_slices=False)["warnings"]


def test_sampling_is_uniform_in_the_ball_and_box():
    X = ws.sample_workspace(LIM, 20000, seed=1)
    r = np.linalg.norm(X[:, :3], axis=1) / LIM.max_translation_mm
    assert r.max() <= 1.0 and abs(np.mean(r**3) - 0.5) < 0.02  # r^3 uniform in a ball
    assert np.abs(X[:, 3:]).max() <= LIM.max_rotation_rad
    assert abs(np.mean(np.abs(X[:, 3:])) / LIM.max_rotation_rad - 0.5) < 0.02


def _fk(lengths, seed):
    opts = FkOptions(tolerance_mm=1e-10, max_iterations=50)
    res = ForwardKinematics(TABLE2, opts).solve(lengths, seed=seed)
    assert res.converged
    return res.pose


def test_sensitivity_is_what_fk_does_with_a_length_error():
    """The worst one-count length error (the top right-singular vector of the translation block) moves FK's pose by
    the reported mm per count; no length error inside the +-0.5 count box gives more than eps_q."""
    x = pose(t=(3, -2, 1), deg=(4, -3, 5))
    cpm = LIM.counts_per_mm
    s = ws.sensitivity(TABLE2, x[None], cpm)
    L = lengths_from_pose(x, TABLE2)
    from stringpose.kinematics.ik import inverse_jacobian

    Ji = np.linalg.inv(inverse_jacobian(x, TABLE2))
    _u, sv, vt = np.linalg.svd(Ji[:3])
    step = 1e-3  # small against a count: FK's response is linear here
    dx = _fk(L + step * vt[0], x) - x
    assert np.linalg.norm(dx[:3]) / step / cpm == pytest.approx(s["translation_mm_per_count"][0], rel=1e-3)
    assert s["translation_mm_per_count"][0] == pytest.approx(sv[0] / cpm)
    q = 0.5 / cpm
    worst = 0.0
    rng = np.random.default_rng(0)
    corners = np.array([[(k >> i) & 1 for i in range(6)] for k in range(64)]) * 2.0 - 1.0
    for dl in np.concatenate([corners, rng.uniform(-1, 1, (100, 6))]) * q:
        y = _fk(L + dl, x)
        Rr, Re = matrix_from_euler_zyx(x[3:]), matrix_from_euler_zyx(y[3:])
        e = np.linalg.norm(y[:3] - x[:3]) + 100.0 * math.tan(float(angle_from_matrix(Re @ Rr.T)))
        worst = max(worst, e)
    assert worst <= s["eps_q_mm"][0] * 1.001
    assert worst >= s["eps_q_mm"][0] * 0.99  # the bound is attained at a corner (up to FK's curvature)


def test_sensitivity_grows_towards_the_singular_surface():
    xs = np.array([pose(deg=(0, p, 0)) for p in (0, 8, 12, 13.5)])
    s = ws.sensitivity(TABLE2, xs, LIM.counts_per_mm)
    assert np.all(np.diff(s["translation_mm_per_count"]) > 0) and np.all(np.diff(s["eps_q_mm"]) > 0)
    assert np.all(np.diff(s["sigma_min"]) < 0)


def test_slices():
    sl = ws.slices(TABLE2, LIM, n_grid=9, names=("pitch_roll", "xy"))
    pr, xy = sl
    assert len(pr["region"]) == 9 and len(pr["region"][0]) == 9
    assert pr["x"]["values"][0] == pytest.approx(-15.0) and pr["y"]["values"][-1] == pytest.approx(15.0)
    assert pr["region"][4][4] == ws.VALID  # the nominal pose in the middle
    assert xy["region"][0][0] == ws.OUTSIDE and xy["eps_q_mm"][0][0] is None  # |t| = 21 mm: outside the ball
    # the top row of pitch against roll is at +15 deg pitch, past the singular surface: not valid
    assert ws.VALID not in pr["region"][-1]
    assert sum(pr["fractions"].values()) == pytest.approx(1.0)
    json.dumps(sl, allow_nan=False)


def test_report_text_and_figure():
    from PIL import Image

    from stringpose.kinematics.workspace_plot import plot_png

    r = ws.analyze(TABLE2, LIM, n_poses=60, n_grid=7)
    text = ws.summary_text(r)
    for needle in ("valid", "ambiguous", "singular", "eps_q", "pitch_roll", "0.5 mm"):
        assert needle in text
    png = plot_png(r)
    img = Image.open(io.BytesIO(png))
    assert img.format == "PNG" and img.size[0] > 600
    with pytest.raises(ValueError, match="no slices"):
        plot_png({**r, "slices": None})
