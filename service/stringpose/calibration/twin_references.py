"""The twin's own reference measurements (references.py): the lab's four procedures played on the rig model.

Each procedure sets the helmet's true poses the way its fixture constrains them, with the fixture's own
imperfections drawn from ``rng``, and the robot reports them through its own error model and noise
(rig/errors.py ``reported_poses``: the same chain that makes the calibration's ground truth). What the fit gets is
what a lab would have: the robot's reports and each reference's certified value, never the true poses, the
robot's errors or the fixtures' actual deviations.

* pivot: the cup's true position drawn within +-1 mm of the nominal centre (unknown to the fit); ``n_pivot``
  orientations with each rotation-vector component uniform in +-``pivot_max_deg``; the centre held to
  ``pivot_tolerance_mm``;
* seat: a kinematic mount at the nominal pose (the pose its inspection certifies); its true pose off that by the
  inspection's uncertainty (drawn once), each of ``n_seatings`` seatings repeatable to 0.002 mm and 0.001 deg;
* length standard: a gauge block of certified ``gauge_length_mm`` (its true length off by its tolerance), the
  centre moved across it along x, y and z, ``n_per_axis`` times each, touching each face to 0.001 mm;
* angle standard: an angle gauge of certified ``gauge_angle_deg`` (true angle off by its tolerance), the helmet
  turned across it about x, y and z, ``n_per_axis`` times each, each stop to 0.001 deg.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..kinematics.pose import pose_from_transform
from ..kinematics.rotations import matrix_from_rotvec
from ..rig.errors import RigErrorModel
from .references import ReferenceMeasurements

SEAT_REPEAT_MM = 0.002
SEAT_REPEAT_DEG = 0.001
CONTACT_MM = 0.001
STOP_DEG = 0.001


@dataclass(frozen=True)
class LabPlan:
    """How many measurements of each procedure, and the references' certified values and tolerances."""

    n_pivot: int = 24
    pivot_max_deg: float = 10.0
    pivot_tolerance_mm: float = 0.005
    n_seatings: int = 10
    seat_tolerance_mm: float = 0.01
    seat_tolerance_deg: float = 0.005
    gauge_length_mm: float = 20.0
    length_tolerance_mm: float = 0.001
    gauge_angle_deg: float = 20.0
    angle_tolerance_deg: float = 0.002
    n_per_axis: int = 5
    procedures: tuple[str, ...] = ("pivot", "seat", "length_standard", "angle_standard")


def _poses(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return pose_from_transform(T)


def _pivot(errors: RigErrorModel, plan: LabPlan, rng: np.random.Generator) -> np.ndarray:
    q = rng.uniform(-1.0, 1.0, 3)
    rv = np.radians(rng.uniform(-plan.pivot_max_deg, plan.pivot_max_deg, (plan.n_pivot, 3)))
    t = q + rng.normal(0.0, plan.pivot_tolerance_mm / math.sqrt(3.0), (plan.n_pivot, 3))
    return errors.reported_poses(_poses(matrix_from_rotvec(rv), t), rng)


def _seat(errors: RigErrorModel, plan: LabPlan, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """-> (reports, the certified pose): the mount's true pose is the certified one off by its inspection."""
    certified = np.zeros(6)
    t0 = rng.normal(0.0, plan.seat_tolerance_mm / math.sqrt(3.0), 3)
    r0 = np.radians(rng.normal(0.0, plan.seat_tolerance_deg / math.sqrt(3.0), 3))
    n = plan.n_seatings
    t = t0 + rng.normal(0.0, SEAT_REPEAT_MM / math.sqrt(3.0), (n, 3))
    rv = r0 + np.radians(rng.normal(0.0, SEAT_REPEAT_DEG / math.sqrt(3.0), (n, 3)))
    return errors.reported_poses(_poses(matrix_from_rotvec(rv), t), rng), certified


def _pairs(errors: RigErrorModel, plan: LabPlan, rng: np.random.Generator, angle: bool) -> np.ndarray:
    """The moves across the length (angle=False) or angle gauge -> (3 n, 2, 6) reports."""
    tol = math.radians(plan.angle_tolerance_deg) if angle else plan.length_tolerance_mm
    size = (math.radians(plan.gauge_angle_deg) if angle else plan.gauge_length_mm) + rng.normal(0.0, tol)
    stop = math.radians(STOP_DEG) if angle else CONTACT_MM
    axes = np.repeat(np.eye(3), plan.n_per_axis, axis=0)
    m = axes.shape[0]
    ends = np.stack([-0.5 * size * axes, 0.5 * size * axes], axis=1) + rng.normal(0.0, stop / math.sqrt(3), (m, 2, 3))
    if angle:
        true = _poses(matrix_from_rotvec(ends), np.zeros((m, 2, 3)))
    else:
        true = _poses(np.broadcast_to(np.eye(3), (m, 2, 3, 3)).copy(), ends)
    return errors.reported_poses(true, rng)


def measure_references(
    errors: RigErrorModel, rng: np.random.Generator, plan: LabPlan | None = None
) -> ReferenceMeasurements:
    """The procedures of ``plan`` on the twin (module docstring) -> what the lab records; weighted with the robot's
    stated noise (the profile's, as the robot's data sheet would give it)."""
    p = plan or LabPlan()
    kw: dict = {}
    if "pivot" in p.procedures:
        kw.update(pivot_reports=_pivot(errors, p, rng), pivot_tolerance_mm=p.pivot_tolerance_mm)
    if "seat" in p.procedures:
        reports, certified = _seat(errors, p, rng)
        kw.update(seat_reports=reports, seat_pose=certified, seat_tolerance_mm=p.seat_tolerance_mm,
                  seat_tolerance_deg=p.seat_tolerance_deg)  # fmt: skip
    m = 3 * p.n_per_axis
    if "length_standard" in p.procedures:
        kw.update(length_reports=_pairs(errors, p, rng, angle=False), length_mm=np.full(m, p.gauge_length_mm),
                  length_tolerance_mm=p.length_tolerance_mm)  # fmt: skip
    if "angle_standard" in p.procedures:
        kw.update(angle_reports=_pairs(errors, p, rng, angle=True), angle_deg=np.full(m, p.gauge_angle_deg),
                  angle_tolerance_deg=p.angle_tolerance_deg)  # fmt: skip
    # a robot without noise still has a stated repeatability: at least 1 um and 0.001 deg weight the residuals
    noise_mm, noise_deg = max(errors.robot_noise_mm, 1e-3), max(errors.robot_noise_deg, 1e-3)
    return ReferenceMeasurements(robot_noise_mm=noise_mm, robot_noise_deg=noise_deg, **kw)


__all__ = ["LabPlan", "measure_references"]
