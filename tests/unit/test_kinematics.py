"""IK, the analytic inverse Jacobian, FK failure reporting and batch FK (paper geometries)."""

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from stringpose.config import designed_geometry, published_calibration
from stringpose.kinematics import (
    BAD_INPUT,
    CONVERGED,
    NOMINAL_POSE,
    FkOptions,
    ForwardKinematics,
    Geometry,
    geometric_from_raw_lengths,
    inverse_jacobian,
    lengths_from_pose,
    pose_from_lengths,
    poses_from_lengths,
    raw_lengths_from_pose,
)

TRUTH = published_calibration()
DESIGNED = designed_geometry()


def _random_poses(rng, n, t_mm=15.0, a_deg=10.0):
    return np.concatenate(
        [rng.uniform(-t_mm, t_mm, (n, 3)), np.radians(rng.uniform(-a_deg, a_deg, (n, 3)))], axis=1
    )


def test_lengths_at_nominal_are_attachment_distances():
    np.testing.assert_allclose(
        lengths_from_pose(NOMINAL_POSE, DESIGNED),
        np.linalg.norm(DESIGNED.helmet_mm - DESIGNED.base_mm, axis=1),
    )
    # Table 1, leg 1: B = (121.39, 48.35, 73.67), H = (96.99, 66.70, 42.06)
    assert lengths_from_pose(NOMINAL_POSE, DESIGNED)[0] == pytest.approx(
        math.sqrt(24.40**2 + 18.35**2 + 31.61**2)
    )


def test_raw_lengths_are_geometric_minus_dl():
    x = np.array([1.0, -2.0, 3.0, 0.01, 0.02, -0.03])
    raw = raw_lengths_from_pose(x, TRUTH)
    np.testing.assert_allclose(raw, lengths_from_pose(x, TRUTH) - TRUTH.dl_mm)
    np.testing.assert_allclose(geometric_from_raw_lengths(raw, TRUTH), lengths_from_pose(x, TRUTH))


def test_ik_is_vectorized():
    rng = np.random.default_rng(3)
    X = _random_poses(rng, 50).reshape(5, 10, 6)
    L = lengths_from_pose(X, TRUTH)
    assert L.shape == (5, 10, 6)
    np.testing.assert_allclose(L[2, 7], lengths_from_pose(X[2, 7], TRUTH))


def test_inverse_jacobian_matches_finite_differences():
    rng = np.random.default_rng(11)
    X = _random_poses(rng, 200)
    J = inverse_jacobian(X, TRUTH)
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        fd = (lengths_from_pose(X + d, TRUTH) - lengths_from_pose(X - d, TRUTH)) / (2 * h)
        np.testing.assert_allclose(J[:, :, k], fd, atol=1e-7, rtol=1e-7)


def test_fk_jacobian_kernel_matches_the_numpy_one():
    from stringpose.kinematics.fk import jacobian_into

    rng = np.random.default_rng(12)
    for x in _random_poses(rng, 20):
        J = np.empty((6, 6))
        jacobian_into(TRUTH.base_mm.copy(), TRUTH.helmet_mm.copy(), x, J)
        np.testing.assert_allclose(J, inverse_jacobian(x, TRUTH), atol=1e-12)


def _min_residual(lengths, geometry, seeds):
    best = math.inf
    for s in seeds:
        r = least_squares(
            lambda x: lengths_from_pose(x, geometry) - lengths, s, method="lm", xtol=1e-14, ftol=1e-14
        )
        best = min(best, float(np.linalg.norm(r.fun)))
    return best


@pytest.mark.parametrize("leg", range(6))
def test_fk_reports_non_convergence_on_a_shortened_leg(leg):
    # One string 30 mm short of the nominal length: no pose of the rig has these lengths (least squares from
    # many seeds ends millimetres away), and FK must say so instead of returning a pose.
    L = lengths_from_pose(NOMINAL_POSE, TRUTH)
    L[leg] -= 30.0
    r = pose_from_lengths(L, TRUTH)
    assert not r.converged
    assert r.status != CONVERGED and r.residual_mm > 1.0
    assert np.all(np.isfinite(r.pose)) and math.isfinite(r.residual_mm)
    rng = np.random.default_rng(leg)
    assert _min_residual(L, TRUTH, [NOMINAL_POSE, *_random_poses(rng, 4)]) > 0.5


@pytest.mark.parametrize("delta_mm", [60.0, 100.0])
def test_fk_reports_non_convergence_on_a_long_leg(delta_mm):
    for leg in range(6):
        L = lengths_from_pose(NOMINAL_POSE, TRUTH)
        L[leg] += delta_mm
        r = pose_from_lengths(L, TRUTH)
        assert not r.converged, (leg, r)
        assert np.all(np.isfinite(r.pose)) and math.isfinite(r.residual_mm)


def test_one_leg_30mm_longer_is_a_real_pose_and_fk_proves_it():
    # +30 mm on one string is NOT inconsistent: the helmet can sit about 18 mm away with those lengths.
    # A converged FK answer must then reproduce the lengths (never a pose that doesn't).
    for leg in range(6):
        L = lengths_from_pose(NOMINAL_POSE, TRUTH)
        L[leg] += 30.0
        r = pose_from_lengths(L, TRUTH)
        if r.converged:
            np.testing.assert_allclose(lengths_from_pose(r.pose, TRUTH), L, atol=0.01)


def test_fk_far_out_lengths_diverge_without_nan():
    r = pose_from_lengths(lengths_from_pose(NOMINAL_POSE, TRUTH) + 100.0, TRUTH)
    assert not r.converged and r.status_name in ("diverged", "stalled", "max_iterations")
    assert np.all(np.isfinite(r.pose))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_fk_non_finite_lengths_are_bad_input(bad):
    L = lengths_from_pose(NOMINAL_POSE, TRUTH)
    L[2] = bad
    r = pose_from_lengths(L, TRUTH)
    assert r.status == BAD_INPUT and not r.converged
    assert np.all(np.isfinite(r.pose))
    b = poses_from_lengths(np.stack([lengths_from_pose(NOMINAL_POSE, TRUTH), L]), TRUTH)
    assert list(b.status) == [CONVERGED, BAD_INPUT]
    assert np.all(np.isfinite(b.poses))


def test_fk_never_returns_nan_on_garbage():
    rng = np.random.default_rng(5)
    fk = ForwardKinematics(TRUTH)
    out = np.empty(6)
    for L in rng.uniform(-50, 300, (300, 6)):
        st, it, res = fk.solve_into(L, NOMINAL_POSE, out)
        assert np.all(np.isfinite(out)) and it <= fk.options.max_iterations
        if st == CONVERGED:
            assert res < fk.options.tolerance_mm
            np.testing.assert_allclose(lengths_from_pose(out, TRUTH), L, atol=fk.options.tolerance_mm)


def test_fk_converged_means_residual_below_tolerance_with_the_wrong_geometry():
    # Table 2 lengths solved with Table 1 (the uncalibrated case): whatever converges reproduces the lengths.
    rng = np.random.default_rng(8)
    X = _random_poses(rng, 500, 10.0, 10.0)
    L = lengths_from_pose(X, TRUTH) - TRUTH.dl_mm
    b = poses_from_lengths(L, DESIGNED, chain=False)
    ok = b.converged
    assert ok.any() and (~ok).any()  # some of these lengths have no pose under Table 1
    np.testing.assert_allclose(lengths_from_pose(b.poses[ok], DESIGNED), L[ok], atol=0.01)
    assert np.all(b.residual_mm[ok] < 0.01) and np.all(b.residual_mm[~ok] >= 0.01)
    assert np.all(np.isfinite(b.poses)) and np.all(np.isfinite(b.residual_mm))


def _trajectory(n=400, dt_s=1e-3):
    t = np.arange(n) * dt_s
    return np.stack(
        [
            8 * np.sin(2 * np.pi * 1.1 * t),
            5 * np.sin(2 * np.pi * 0.7 * t + 1),
            4 * np.sin(2 * np.pi * 1.9 * t),
            np.radians(6) * np.sin(2 * np.pi * 0.5 * t),
            np.radians(4) * np.sin(2 * np.pi * 1.3 * t + 0.3),
            np.radians(5) * np.sin(2 * np.pi * 0.9 * t + 2),
        ],
        axis=1,
    )


def test_batch_fk_equals_per_sample_fk_chained():
    X = _trajectory()
    L = lengths_from_pose(X, TRUTH)
    L[150] += 60.0  # one failing sample in the middle: the next one restarts from the seed
    b = poses_from_lengths(L, TRUTH, chain=True)
    fk = ForwardKinematics(TRUTH)
    seed = NOMINAL_POSE.copy()
    for k in range(len(L)):
        r = fk.solve(L[k], seed)
        np.testing.assert_array_equal(b.poses[k], r.pose)
        assert b.status[k] == r.status and b.iterations[k] == r.iterations
        assert b.residual_mm[k] == r.residual_mm
        seed = r.pose if r.converged else NOMINAL_POSE.copy()
    assert b.status[150] != CONVERGED and b.converged.sum() == len(L) - 1
    np.testing.assert_allclose(b.poses[b.converged], X[b.converged], atol=1e-3)


def test_batch_fk_unchained_uses_the_given_seed():
    X = _trajectory(50)
    L = lengths_from_pose(X, TRUTH)
    seed = np.array([1.0, 0, 0, 0, 0, 0])
    b = poses_from_lengths(L, TRUTH, seed=seed, chain=False)
    for k in (0, 17, 49):
        r = pose_from_lengths(L[k], TRUTH, seed=seed)
        np.testing.assert_array_equal(b.poses[k], r.pose)


def test_batch_fk_rejects_wrong_shape():
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        poses_from_lengths(np.zeros((4, 5)), TRUTH)


def test_tracked_fk_takes_few_iterations():
    X = _trajectory(1000)
    b = poses_from_lengths(lengths_from_pose(X, TRUTH), TRUTH, seed=X[0], chain=True)
    assert b.converged.all()
    assert np.median(b.iterations) <= 2  # seeded 1 ms back: one Newton step usually suffices


def test_fk_options_change_the_stopping_rule():
    x = np.array([3.0, -2.0, 1.0, 0.05, -0.02, 0.03])
    L = lengths_from_pose(x, TRUTH)
    loose = pose_from_lengths(L, TRUTH, options=FkOptions(tolerance_mm=1.0))
    tight = pose_from_lengths(L, TRUTH, options=FkOptions(tolerance_mm=1e-10))
    assert loose.converged and tight.converged and loose.iterations < tight.iterations
    one = pose_from_lengths(L, TRUTH, options=FkOptions(max_iterations=1))
    assert one.status_name == "max_iterations"


def test_geometry_checks_shapes_and_values():
    with pytest.raises(ValueError, match="base_mm"):
        Geometry(np.zeros((5, 3)), np.zeros((6, 3)), np.zeros(6))
    with pytest.raises(ValueError, match="non-finite"):
        Geometry(np.full((6, 3), np.nan), np.zeros((6, 3)), np.zeros(6))
    g = Geometry.from_params(TRUTH.params, name="x")
    np.testing.assert_array_equal(g.params, TRUTH.params)
    assert g.digest() == TRUTH.digest()
