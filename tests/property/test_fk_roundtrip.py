"""Property tests (hypothesis, derandomized): IK -> FK round trip over the +-15 mm / +-10 deg workspace.

Two facts of this geometry shape the assertions (measured, see the numerical-core report):
- near z = +10..15 mm with large combined rotations the platform approaches singular configurations, where a
  second FK solution lies within a millimetre of the true pose. There the lengths cannot tell the two apart:
  exact pose recovery is asserted only where the smallest singular value of the inverse Jacobian exceeds
  0.05 (98.5 % of the box); everywhere else FK must still return a pose that reproduces the lengths.
- a cold start from the nominal pose can land on such another solution far out in the box; the tracking case
  (seeded within 0.1 mm / 0.1 deg, i.e. the previous sample at 1 kHz) is the one the system relies on.
"""

import math

import numpy as np
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from stringpose.config import designed_geometry, published_calibration
from stringpose.kinematics import FkOptions, ForwardKinematics, inverse_jacobian, lengths_from_pose

TRUTH = published_calibration()
TIGHT = FkOptions(tolerance_mm=1e-10)

mm15 = st.floats(-15.0, 15.0, allow_nan=False)
rad10 = st.floats(-math.radians(10), math.radians(10), allow_nan=False)
poses = st.tuples(mm15, mm15, mm15, rad10, rad10, rad10).map(np.array)
small_mm = st.floats(-0.1, 0.1)
small_rad = st.floats(-math.radians(0.1), math.radians(0.1))
offsets = st.tuples(small_mm, small_mm, small_mm, small_rad, small_rad, small_rad).map(np.array)

SETTINGS = settings(
    max_examples=200,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.filter_too_much],
)


def _smin(x, geometry=TRUTH):
    return float(np.linalg.svd(inverse_jacobian(x, geometry), compute_uv=False)[-1])


@SETTINGS
@given(x=poses, d=offsets)
def test_tracking_fk_recovers_the_pose(x, d):
    assume(_smin(x) > 0.05)
    fk = ForwardKinematics(TRUTH, TIGHT)
    r = fk.solve(lengths_from_pose(x, TRUTH), x + d)
    assert r.converged, r
    np.testing.assert_allclose(r.pose, x, atol=1e-6)


@SETTINGS
@given(x=poses, d=offsets)
def test_tracking_fk_with_paper_tolerance_reproduces_the_lengths(x, d):
    L = lengths_from_pose(x, TRUTH)
    r = ForwardKinematics(TRUTH).solve(L, x + d)
    assert r.converged and r.residual_mm < 0.01
    np.testing.assert_allclose(lengths_from_pose(r.pose, TRUTH), L, atol=0.01)


@SETTINGS
@given(x=poses)
def test_cold_start_fk_always_converges_to_a_consistent_pose(x):
    L = lengths_from_pose(x, TRUTH)
    r = ForwardKinematics(TRUTH, TIGHT).solve(L)
    assert r.converged, r
    np.testing.assert_allclose(lengths_from_pose(r.pose, TRUTH), L, atol=1e-9)


@SETTINGS
@given(
    x=st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0), st.floats(-5.0, 5.0), rad10, rad10, rad10).map(
        np.array
    )
)
def test_cold_start_fk_recovers_poses_near_nominal(x):
    for geometry in (TRUTH, designed_geometry()):
        r = ForwardKinematics(geometry, TIGHT).solve(lengths_from_pose(x, geometry))
        assert r.converged
        np.testing.assert_allclose(r.pose, x, atol=1e-6)


@SETTINGS
@given(x=poses)
def test_inverse_jacobian_matches_central_differences(x):
    J = inverse_jacobian(x, TRUTH)
    h = 1e-6
    E = np.eye(6) * h
    fd = np.stack(
        [
            (lengths_from_pose(x + E[k], TRUTH) - lengths_from_pose(x - E[k], TRUTH)) / (2 * h)
            for k in range(6)
        ],
        1,
    )
    np.testing.assert_allclose(J, fd, atol=2e-7, rtol=1e-6)
