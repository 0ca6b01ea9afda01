"""Pose math and Stewart-platform kinematics of the string-encoder rig (numpy, numba for the FK kernels)."""

from .fk import (
    BAD_INPUT,
    CONVERGED,
    DIVERGED,
    MAX_ITERATIONS,
    SINGULAR,
    STALLED,
    STATUS_NAMES,
    BatchFkResult,
    FkOptions,
    FkResult,
    ForwardKinematics,
    pose_from_lengths,
    poses_from_lengths,
)
from .geometry import N_LEGS, Geometry
from .ik import (
    geometric_from_raw_lengths,
    inverse_jacobian,
    leg_vectors_from_pose,
    lengths_from_pose,
    raw_lengths_from_pose,
)
from .pose import NOMINAL_POSE, invert_transform, pose_from_transform, transform_from_pose
from .rotations import (
    angle_from_matrix,
    euler_zyx_from_matrix,
    euler_zyx_from_quat_wxyz,
    matrix_from_euler_zyx,
    matrix_from_quat_wxyz,
    matrix_from_rotvec,
    quat_wxyz_from_euler_zyx,
    quat_wxyz_from_matrix,
    rotvec_from_matrix,
)

__all__ = [name for name in dir() if not name.startswith("_")]
