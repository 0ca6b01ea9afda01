"""The calibration plan of a rig of seven or eight strings: its poses checked -- and where needed chosen -- so that
every string, the extra ones too, stays inside its encoder's window along the plan and is exercised by it.

The paper's plan (plans.py: a 5 mm lattice in a 15 mm ball, five more passes with random rotations) was laid out
for the six strings of Table 1. Strings 7 and 8 sit elsewhere (kinematics/redundant_design.py), and a short string
sweeps large angles: along a plan a pose can take one of them out of its encoder's window (the reading then hits a
stop or leaves the usable range, and the per-leg fit is fed readings that are not lengths), or a plan can leave a
string's parameters undetermined. So, per string, at every pose of the plan:

* **inside the window**: its reading (``ik.raw_lengths_from_pose`` on the initial geometry: the length the encoder
  reads, dL and any length scale taken out) lies within the encoder's usable window shrunk by ``margin_mm`` on each
  side (what the initial geometry may be off from the rig's; 5 mm by default, as the design of strings 7 and 8 uses);
  a pose that takes any string outside is left out of the plan (``drop``), or the plan is refused by name;
* **exercised**: over the poses kept, the string's reading varies by at least ``MIN_SWEEP_MM`` and its per-leg
  Gauss-Newton Jacobian (the paper's f_ij = L_ij + dL_i - ||R_j H_i + t_j - B_i|| in [B_i, H_i, dL_i], columns
  scaled) has a condition number at most ``GaussNewtonOptions.max_condition``, the limit the solve itself applies;
  and at least ``GaussNewtonOptions.min_poses`` poses remain.

Otherwise :class:`PlanError` (a ValueError) names the string and what is wrong; nothing is measured. A six-string
geometry is checked the same way (the rule is not the N-string rig's alone), but the control plane applies it to
rigs of seven or eight strings, whose six-string path stays as it was.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kinematics.geometry import Geometry
from ..kinematics.ik import raw_lengths_from_pose
from ..kinematics.rotations import matrix_from_euler_zyx
from .gauss_newton import GaussNewtonOptions
from .plans import CalibrationPlan, calibration_plan

WINDOW_MARGIN_MM = 5.0
MIN_SWEEP_MM = 5.0


class PlanError(ValueError):
    """The plan leaves a string outside its window or unexercised (the message names it)."""


@dataclass(frozen=True)
class PlanCheck:
    """What the check found: the poses kept (indices into the plan's), those left out and per string its
    reading's range over the kept poses and its per-leg condition number."""

    kept: np.ndarray
    dropped: np.ndarray
    reading_min_mm: np.ndarray
    reading_max_mm: np.ndarray
    condition: np.ndarray
    window_mm: tuple[float, float]

    def to_dict(self) -> dict:
        return {
            "poses_kept": int(self.kept.size),
            "poses_dropped": self.dropped.tolist(),
            "window_mm": list(self.window_mm),
            "strings": [
                {"string": i + 1, "reading_min_mm": float(lo), "reading_max_mm": float(hi), "condition": float(c)}
                for i, (lo, hi, c) in enumerate(
                    zip(self.reading_min_mm, self.reading_max_mm, self.condition, strict=True)
                )
            ],  # fmt: skip
        }


def leg_conditions(geometry: Geometry, poses: np.ndarray) -> np.ndarray:
    """(n,) each string's condition number of its column-scaled per-leg Jacobian over the poses (m, 6)."""
    X = np.asarray(poses, dtype=float).reshape(-1, 6)
    R = matrix_from_euler_zyx(X[:, 3:6])
    out = np.empty(geometry.n_legs)
    for i in range(geometry.n_legs):
        P = np.einsum("jab,b->ja", R, geometry.helmet_mm[i]) + X[:, 0:3] - geometry.base_mm[i]
        u = P / np.linalg.norm(P, axis=1, keepdims=True)
        J = np.column_stack([u, -np.einsum("jba,jb->ja", R, u), np.ones(len(X))])  # d f / d [B, H, dL]
        s = np.linalg.norm(J, axis=0)
        sv = np.linalg.svd(J / np.where(s > 0, s, 1.0), compute_uv=False)
        out[i] = sv[0] / max(sv[-1], 1e-300)
    return out


def check_plan(poses, geometry: Geometry, min_length_mm: float = 2.0, max_length_mm: float = 198.0,
               margin_mm: float = WINDOW_MARGIN_MM, drop: bool = True,
               options: GaussNewtonOptions | None = None) -> PlanCheck:  # fmt: skip
    """(m, 6) plan poses on ``geometry`` (the initial one) -> PlanCheck, or PlanError (module docstring)."""
    X = np.asarray(poses, dtype=float)
    if X.ndim != 2 or X.shape[1] != 6 or not np.all(np.isfinite(X)):
        raise PlanError(f"plan poses must be a finite (m, 6) array, got shape {X.shape}")
    lo, hi = min_length_mm + margin_mm, max_length_mm - margin_mm
    if not lo < hi:
        raise PlanError(f"the encoder window [{min_length_mm}, {max_length_mm}] mm less {margin_mm} mm each side "
                        "is empty")  # fmt: skip
    opts = options or GaussNewtonOptions()
    r = raw_lengths_from_pose(X, geometry)
    inside = (r >= lo) & (r <= hi)
    ok = inside.all(axis=1)
    if not drop and not ok.all():
        i = int(np.argmin(inside.all(axis=0)))
        j = int(np.argmin(inside[:, i]))
        raise PlanError(f"string {i + 1} leaves its window [{lo:g}, {hi:g}] mm at {int((~inside[:, i]).sum())} of the "
                        f"plan's {len(X)} poses (pose {j}: {r[j, i]:.2f} mm)")  # fmt: skip
    kept, dropped = np.flatnonzero(ok), np.flatnonzero(~ok)
    if kept.size < opts.min_poses:
        worst = int(np.argmax((~inside).sum(axis=0)))
        raise PlanError(f"only {kept.size} of the plan's {len(X)} poses keep every string inside [{lo:g}, {hi:g}] "
                        f"mm (string {worst + 1} leaves it at {int((~inside[:, worst]).sum())}); at least "
                        f"{opts.min_poses} are needed: move the plan or the string")  # fmt: skip
    rk = r[kept]
    cond = leg_conditions(geometry, X[kept])
    sweep = rk.max(axis=0) - rk.min(axis=0)
    for i in range(geometry.n_legs):
        if sweep[i] < MIN_SWEEP_MM:
            raise PlanError(f"string {i + 1}'s reading varies by only {sweep[i]:.2f} mm over the plan (at least "
                            f"{MIN_SWEEP_MM:g} mm): the plan does not exercise it")  # fmt: skip
        if not cond[i] <= opts.max_condition:
            raise PlanError(f"string {i + 1}'s parameters are not determined by the plan (condition number "
                            f"{cond[i]:.3g} > {opts.max_condition:.3g})")  # fmt: skip
    return PlanCheck(kept, dropped, rk.min(axis=0), rk.max(axis=0), cond, (lo, hi))


def calibration_plan_n(geometry: Geometry, seed: int = 0, *, min_length_mm: float = 2.0,
                       max_length_mm: float = 198.0, margin_mm: float = WINDOW_MARGIN_MM,
                       **plan_options) -> tuple[CalibrationPlan, PlanCheck]:  # fmt: skip
    """The paper's plan (``plans.calibration_plan(seed, **plan_options)``) checked on ``geometry``, the poses that
    take a string out of its window left out -> (the plan of the poses kept, the check); PlanError otherwise."""
    plan = calibration_plan(seed, **plan_options)
    check = check_plan(plan.poses, geometry, min_length_mm, max_length_mm, margin_mm)
    k = check.kept
    kept = CalibrationPlan(plan.poses[k], plan.pass_index[k], plan.waypoints_mm, plan.seed, plan.rotation_sigma_deg,
                           plan.rotation_per)  # fmt: skip
    return kept, check


__all__ = ["MIN_SWEEP_MM", "WINDOW_MARGIN_MM", "PlanCheck", "PlanError", "calibration_plan_n", "check_plan",
           "leg_conditions"]  # fmt: skip
