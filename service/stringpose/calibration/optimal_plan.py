"""A calibration plan chosen for observability: greedy D-optimal selection from a candidate lattice.

The paper's plan (plans.py: 123 lattice points x 6 passes = 738 poses, rotations ~ N(0, 3 deg)) spends most of its
poses where they teach the fit little: the weakest direction of every leg is B_i and H_i moving together, which only
rotation separates, and +-3 deg rotations separate it weakly. Here the poses are picked one at a time from a
candidate set -- the same 5 mm lattice in the 15 mm ball, each point with 27 orientations (identity and the 26
directions of {-1, 0, 1}^3 in Euler-angle space, scaled to ``rotation_deg``) -- so that each added pose raises
sum_i log det(J_i^T J_i) the most, J_i the leg's Jacobian of the chosen model (models.py, 7 or 8 columns) at the
designed geometry. With the matrix determinant lemma the gain of a candidate row j for leg i is
log(1 + j^T M_i^-1 j), and M_i^-1 is updated by Sherman-Morrison: a 150-pose plan from 3321 candidates takes a
fraction of a second. D-optimality does not depend on the units of the parameters (column scaling multiplies the
determinant by a constant).

``predicted_std_errors``: the standard errors a plan gives, sigma * sqrt(diag((J^T J)^-1)) per leg, for a length
noise sigma (the same for every plan, so ratios between plans do not depend on it). The selection is checked
against the 738-pose plan by these, and by fitting simulated data (tests/unit/test_optimal_plan.py).

``plan_duration_s``: how long a plan takes on a positioner: per pose, the minimum-jerk move at the linear and
angular speed limits (duration 1.875 x distance / speed, as the emulated UR3 moves), the settling time and the
sampling time. The poses are ordered greedily by nearest neighbour to keep the travel short.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from ..kinematics.geometry import N_LEGS, Geometry
from ..kinematics.ik import lengths_from_pose
from ..kinematics.rotations import matrix_from_euler_zyx
from .models import PARAM_NAMES_BY_MODEL, _jacobians, checked_model
from .plans import CALIBRATION_RADIUS_MM, CALIBRATION_SPACING_MM, lattice_points_in_ball

DEFAULT_OPTIMAL_POSES = 150
DEFAULT_ROTATION_DEG = 10.0
MIN_JERK_PEAK = 1.875  # peak speed of the minimum-jerk profile, x the mean speed (emulator/robot.py)


def candidate_poses(
    rotation_deg: float = DEFAULT_ROTATION_DEG,
    spacing_mm: float = CALIBRATION_SPACING_MM,
    radius_mm: float = CALIBRATION_RADIUS_MM,
) -> np.ndarray:
    """(M * 27, 6) candidates: every lattice point with the identity and 26 rotations of ``rotation_deg``."""
    if not 0.0 < rotation_deg <= 15.0:
        raise ValueError(f"rotation_deg must be in (0, 15] (the workspace), got {rotation_deg}")
    pts = lattice_points_in_ball(spacing_mm, radius_mm)
    dirs = [np.zeros(3)]
    for v in itertools.product((-1.0, 0.0, 1.0), repeat=3):
        a = np.array(v)
        if a.any():
            dirs.append(a / np.linalg.norm(a))
    rots = np.radians(rotation_deg) * np.array(dirs)
    return np.array([np.concatenate([p, r]) for r in rots for p in pts])


def pose_jacobians(geometry: Geometry, poses: np.ndarray, model: str = "paper") -> np.ndarray:
    """(n, 6) poses -> (6, n, p) rows of each leg's calibration Jacobian at ``geometry`` (models.py)."""
    checked_model(model)
    X = np.asarray(poses, dtype=float)
    R = matrix_from_euler_zyx(X[:, 3:6])
    P = np.einsum("jab,ib->ija", R, geometry.helmet_mm) + X[None, :, 0:3] - geometry.base_mm[:, None, :]
    raw = lengths_from_pose(X, geometry) - geometry.dl_mm
    return _jacobians(P, R, raw, len(PARAM_NAMES_BY_MODEL[model]))


def predicted_std_errors(geometry: Geometry, poses: np.ndarray, model: str = "paper", sigma_mm: float = 1.0):
    """(6, p) standard errors a plan gives for length noise ``sigma_mm`` (module docstring)."""
    J = pose_jacobians(geometry, poses, model)
    M = np.einsum("inp,inq->ipq", J, J)
    return sigma_mm * np.sqrt(np.diagonal(np.linalg.inv(M), axis1=1, axis2=2))


@dataclass(frozen=True)
class OptimalPlan:
    """poses (n, 6) in travel order; model; log_det (6,) per leg; candidates: how many were offered."""

    poses: np.ndarray
    model: str
    log_det: np.ndarray
    candidates: int
    rotation_deg: float

    @property
    def n_poses(self) -> int:
        return int(self.poses.shape[0])


def d_optimal_plan(
    geometry: Geometry,
    n_poses: int = DEFAULT_OPTIMAL_POSES,
    model: str = "paper",
    rotation_deg: float = DEFAULT_ROTATION_DEG,
    candidates: np.ndarray | None = None,
    criterion: str = "A",
    reference_poses: np.ndarray | None = None,
) -> OptimalPlan:
    """Greedy selection of ``n_poses`` distinct candidates (module docstring) -> OptimalPlan.

    criterion "D": maximise sum_i log det M_i; "A" (default): minimise sum_i trace(W_i M_i^-1), W_i = diag of
    1 / the reference plan's squared standard errors (the paper's 738 poses unless ``reference_poses``), i.e.
    the sum of squared SE ratios to that plan: it aims at every parameter, where D-optimality lets the one or two
    worst-determined (dL and k, which only the translation spread pins) fall behind."""
    checked_model(model)
    if criterion not in ("A", "D"):
        raise ValueError(f"criterion must be 'A' or 'D', got {criterion!r}")
    C = candidate_poses(rotation_deg) if candidates is None else np.asarray(candidates, dtype=float)
    p = len(PARAM_NAMES_BY_MODEL[model])
    if not (3 * p <= n_poses <= C.shape[0]):
        raise ValueError(f"n_poses must be between {3 * p} (3 per parameter) and {C.shape[0]} (the candidates)")
    J = pose_jacobians(geometry, C, model)  # (6, m, p)
    scale = np.linalg.norm(J, axis=1, keepdims=True) / math.sqrt(J.shape[1])  # column scaling: conditioning only
    Js = J / scale
    if criterion == "A":
        from .plans import calibration_plan

        ref = calibration_plan(0).poses if reference_poses is None else reference_poses
        w = 1.0 / (predicted_std_errors(geometry, ref, model) * scale[:, 0, :]) ** 2  # in the scaled columns
    Minv = np.stack([np.eye(p) * 1e6 for _ in range(N_LEGS)])  # a vague start: M = 1e-6 I
    chosen = np.zeros(C.shape[0], dtype=bool)
    order = []
    for _ in range(n_poses):
        U = np.einsum("ipq,imq->imp", Minv, Js)  # M^-1 j per leg and candidate
        q = np.einsum("imp,imp->im", Js, U)  # j^T M^-1 j
        if criterion == "D":
            gain = np.log1p(q).sum(axis=0)
        else:  # the drop of trace(W M^-1) when j is added (Sherman-Morrison)
            gain = (np.einsum("imp,ip->im", U * U, w) / (1.0 + q)).sum(axis=0)
        gain[chosen] = -np.inf
        k = int(np.argmax(gain))
        chosen[k] = True
        order.append(k)
        for i in range(N_LEGS):
            u = Minv[i] @ Js[i, k]
            Minv[i] -= np.outer(u, u) / (1.0 + Js[i, k] @ u)
    poses = travel_order(C[order])
    Jp = pose_jacobians(geometry, poses, model)
    log_det = np.linalg.slogdet(np.einsum("inp,inq->ipq", Jp, Jp))[1]
    return OptimalPlan(poses=poses, model=model, log_det=log_det, candidates=int(C.shape[0]), rotation_deg=rotation_deg)


def travel_order(poses: np.ndarray) -> np.ndarray:
    """Poses reordered by nearest neighbour from the nominal pose (mm, with 1 deg counted as 1 mm)."""
    X = np.asarray(poses, dtype=float)
    w = np.concatenate([X[:, 0:3], np.degrees(X[:, 3:6])], axis=1)
    left = list(range(X.shape[0]))
    cur = np.zeros(6)
    out = []
    while left:
        d = np.linalg.norm(w[left] - cur, axis=1)
        j = left.pop(int(np.argmin(d)))
        out.append(j)
        cur = w[j]
    return X[out]


def plan_duration_s(
    poses: np.ndarray,
    speed_mm_s: float,
    speed_deg_s: float,
    settle_s: float,
    sample_s: float = 0.0,
) -> float:
    """Seconds to visit ``poses`` from the nominal pose and back (module docstring)."""
    if min(speed_mm_s, speed_deg_s) <= 0 or min(settle_s, sample_s) < 0:
        raise ValueError("speeds must be > 0 and settle / sample times >= 0")
    X = np.concatenate([np.zeros((1, 6)), np.asarray(poses, dtype=float), np.zeros((1, 6))], axis=0)
    d = np.diff(X, axis=0)
    t_lin = np.linalg.norm(d[:, 0:3], axis=1) / speed_mm_s
    t_ang = np.degrees(np.linalg.norm(d[:, 3:6], axis=1)) / speed_deg_s
    moves = MIN_JERK_PEAK * np.maximum(t_lin, t_ang)
    n = X.shape[0] - 2
    return float(moves.sum() + (n + 1) * settle_s + n * sample_s)
