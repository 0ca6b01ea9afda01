"""The exit guide in the model (kinematics/geometry.py, kinematics/fk.py, calibration/guide_model.py): bit for bit
the old FK and IK at radius 0 (a digest pinned from main, 92826fb), FK and its Jacobian (compiled and numpy) with a
guide, the uniqueness search with one, and the guide radius recovered by calibration (the core, the store and the
activation with a guide: test_core_exit_guide.py)."""

import hashlib

import numpy as np
import pytest

from stringpose.calibration.guide_model import fit_guide_model
from stringpose.calibration.plans import calibration_plan, rotation_test_set, translation_test_set
from stringpose.config import designed_geometry, published_calibration
from stringpose.kinematics.fk import jacobian_into, poses_from_lengths
from stringpose.kinematics.ik import inverse_jacobian, lengths_from_pose
from stringpose.kinematics.uniqueness import all_solutions
from stringpose.rig.errors import RigErrorModel
from stringpose.rig.model import RigModel

# sha256 of batch FK (unchained and chained), the inverse Jacobian and IK over the test shells and a fifth of the
# calibration plan, for the published and the designed geometry, computed with main's code (92826fb)
MAIN_DIGEST = "addecd6743f0d10c6132a7b3342198efa044624c0c7d66c2ed04d7ab19d4ba2c"


def _poses() -> np.ndarray:
    return np.concatenate([translation_test_set().poses, rotation_test_set().poses, calibration_plan(0).poses[::5]])


def test_without_a_guide_fk_and_ik_are_bit_for_bit_mains():
    h = hashlib.sha256()
    X = _poses()
    for g in (published_calibration(), designed_geometry()):
        assert not g.has_guide and g.fk_base is g.base_mm
        L = np.floor(lengths_from_pose(X, published_calibration()) * 60) / 60 + 1 / 120
        for chain in (False, True):
            fk = poses_from_lengths(L, g, seed=np.zeros(6), chain=chain)
            for a in (fk.poses, fk.iterations, fk.residual_mm, fk.status):
                h.update(np.ascontiguousarray(a).tobytes())
        h.update(np.ascontiguousarray(inverse_jacobian(X, g)).tobytes())
        h.update(np.ascontiguousarray(lengths_from_pose(X, g)).tobytes())
    assert h.hexdigest() == MAIN_DIGEST


def test_a_zero_radius_is_no_guide_in_the_dict_and_digest():
    g = published_calibration()
    z = g.with_guide(np.zeros(6))
    assert not z.has_guide and z.to_dict() == g.to_dict() and z.digest() == g.digest()
    r = g.with_guide(np.full(6, 2.0))
    assert r.has_guide and r.digest() != g.digest()
    assert all(leg["guide_radius_mm"] == 2.0 for leg in r.to_dict()["legs"])
    assert r.fk_base.shape == (6, 7)
    np.testing.assert_allclose(np.linalg.norm(r.guide_axis, axis=1), 1.0)
    for bad in (np.full(6, -0.1), np.full(6, 25.0), np.full(6, np.nan), np.ones(5)):
        with pytest.raises(ValueError, match="guide_radius_mm"):
            g.with_guide(bad)


def test_fk_with_a_guide_recovers_the_poses_and_its_jacobian_is_the_derivative():
    g = published_calibration().with_guide(np.array([3.4, 2.0, 4.0, 3.0, 1.0, 3.7]))
    X = np.concatenate([translation_test_set().poses, rotation_test_set().poses])
    L = lengths_from_pose(X, g)
    plain = lengths_from_pose(X, published_calibration())
    assert np.abs(L - plain).max() > 0.1  # the guide changes the lengths
    fk = poses_from_lengths(L, g, seed=np.zeros(6), chain=False)
    assert fk.converged.all()
    assert np.abs(fk.poses[:, :3] - X[:, :3]).max() < 0.02 and np.abs(fk.poses[:, 3:] - X[:, 3:]).max() < 2e-4
    np.testing.assert_allclose(lengths_from_pose(fk.poses, g), L, atol=0.01)
    h = 1e-6
    for x in X[[3, 30, 150, 279]]:
        numeric = np.stack(
            [(lengths_from_pose(x + h * e, g) - lengths_from_pose(x - h * e, g)) / (2 * h) for e in np.eye(6)], axis=1
        )
        np.testing.assert_allclose(inverse_jacobian(x, g), numeric, atol=1e-6)
        J = np.zeros((6, 6))
        jacobian_into(g.fk_base, g.helmet_mm, x, J)
        np.testing.assert_allclose(J, numeric, atol=1e-6)


def test_guided_fk_near_nominal_ends_at_the_root_not_at_the_tolerance():
    """From the nominal seed (every string along its guide's axis, where r phi has a kink) the first step follows a
    Jacobian without the guide's term; at the production tolerance (0.01 mm) the solve stopped up to ~0.004 mm short
    of the pose (0.0036 mm at the activation's probe). The extra Newton step for guided geometries ends at the root,
    closer than the six-string FK without a guide gets on the same poses."""
    plain_g = published_calibration()
    g = plain_g.with_guide(np.full(6, 3.369))
    rng = np.random.default_rng(30)
    s = rng.uniform(0.0, 1.0, (200, 1))
    X = np.concatenate([rng.normal(0.0, 3.0, (200, 3)) * s, np.radians(rng.normal(0.0, 1.5, (200, 3))) * s], axis=1)
    X[0] = [2.0, -1.5, 1.0, 0.02, -0.015, 0.01]  # the activation's round-trip probe
    err = {}
    for geo in (plain_g, g):
        fk = poses_from_lengths(lengths_from_pose(X, geo), geo, seed=np.zeros(6), chain=False)
        assert fk.converged.all()
        err[geo.has_guide] = np.abs(fk.poses[:, :3] - X[:, :3]).max(axis=1)
    assert err[True][0] < 1e-5
    assert err[True].max() < 1e-4 and err[True].max() <= err[False].max()


def test_the_uniqueness_search_solves_with_the_guide():
    g = published_calibration().with_guide(np.full(6, 3.4))
    x = np.array([4.0, -3.0, 2.0, np.radians(3.0), np.radians(-2.0), np.radians(1.0)])
    sols = all_solutions(g, lengths_from_pose(x, g), 15.0, np.radians(15.0))
    assert sols.shape[0] >= 1
    assert np.min(np.linalg.norm(sols[:, :3] - x[:3], axis=1)) < 0.02
    # without the guide in the geometry the same lengths put the pose elsewhere
    plain = all_solutions(published_calibration(), lengths_from_pose(x, g), 15.0, np.radians(15.0))
    assert plain.shape[0] == 0 or np.min(np.linalg.norm(plain[:, :3] - x[:3], axis=1)) > 0.1


def test_calibration_recovers_the_guide_radius():
    """A twin with an exit guide of 3 mm and otherwise the ideal profile: paper+guide finds it within 3 SE on every
    leg, and paper+scale+guide finds scales of 1."""
    rig = RigModel(published_calibration(), errors=RigErrorModel(exit_guide_radius_mm=3.0, robot_noise_mm=0.02), seed=1)
    plan = calibration_plan(0)
    L = rig.measured_raw_lengths_mm(plan.poses)
    Y = rig.robot_measured_pose(plan.poses)
    fit = fit_guide_model("paper+guide", L, Y, designed_geometry())
    assert fit.converged
    r, se = fit.guide_radius_mm, fit.std_errors[:, -1]
    assert np.all(np.abs(r - 3.0) < 3 * se + 0.05), (r, se)
    assert fit.geometry.has_guide and fit.geometry.length_scale.tolist() == [1.0] * 6
    both = fit_guide_model("paper+scale+guide", L, Y, designed_geometry())
    np.testing.assert_allclose(both.params[:, 7], 1.0, atol=5 * both.std_errors[:, 7].max() + 1e-3)
    with pytest.raises(Exception, match="unknown guide model"):
        fit_guide_model("paper", L, Y, designed_geometry())
