"""Poses next to a singular configuration are never valid (NEAR_SINGULAR)."""

from __future__ import annotations

import numpy as np

from stringpose.core.acquisition import Limits
from stringpose.kinematics import ForwardKinematics
from stringpose.kinematics.ik import lengths_from_pose
from stringpose_client.messages import Flags

from .test_core_acquisition import TRUE, Rig, abs_counts


def _near_singular_pose() -> np.ndarray:
    """A seeded search for a pose inside the workspace (|t| < 14 mm, +-10 deg) whose FK (from nominal) converges
    where sigma_min < 0.1."""
    fk = ForwardKinematics(TRUE)
    rng = np.random.default_rng(7)
    for _ in range(200_000):
        p = np.r_[rng.uniform(-15, 15, 3), np.radians(rng.uniform(-10, 10, 3))]
        if np.linalg.norm(p[:3]) > 14.0 or fk.min_singular_value(p) > 0.1:
            continue
        r = fk.solve(lengths_from_pose(p, TRUE))
        if r.converged and fk.min_singular_value(r.pose) < 0.1:
            return p
    raise AssertionError("no near-singular pose found; the search or the geometry changed")


def test_a_pose_next_to_a_singularity_is_flagged_and_invalid():
    p = _near_singular_pose()
    rig = Rig()
    s = rig.tick(counts=abs_counts(p))
    assert s.flags & Flags.NEAR_SINGULAR and not s.valid
    # the pose is not trusted: the next tick searches the workspace again (SEED_RESET) instead of tracking from it
    s2 = rig.tick(counts=abs_counts(p))
    assert s2.flags & Flags.SEED_RESET and s2.flags & Flags.NEAR_SINGULAR and not s2.valid


def test_the_gate_is_what_flags_it():
    p = _near_singular_pose()
    s = Rig(limits=Limits(min_jacobian_sigma=0.0)).tick(counts=abs_counts(p))
    assert not s.flags & Flags.NEAR_SINGULAR


def test_ordinary_poses_are_not_near_singular():
    rng = np.random.default_rng(3)
    r = Rig()
    for _ in range(50):
        p = np.r_[rng.uniform(-5, 5, 3), np.radians(rng.uniform(-5, 5, 3))]
        s = r.tick(counts=abs_counts(p))
        assert not s.flags & Flags.NEAR_SINGULAR
