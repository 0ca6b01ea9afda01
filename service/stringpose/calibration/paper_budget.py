"""The paper's experiment reduced to its published columns, for fitting a rig error model to Tables 3 and 4.

``simulated_columns(errors)`` runs the same experiment as ``stringpose reproduce-paper`` (calibration plan,
per-leg Gauss-Newton from Table 1, the 140 + 140 test poses, the uncalibrated columns tared at the nominal
reading) on a rig with the given ``RigErrorModel`` and returns, per table, the four columns the fit compares:
dt (mm) and dtheta (deg), uncalibrated and calibrated, one value per shell. No workspace classification and no
least-squares evidence for FK failures (reproduce.py adds those): it is what a fit evaluates hundreds of times.

``residuals(columns)``: ours - paper per shell; ``rms_differences``: the RMS over the 10 shells of each column
and over the 20 shells of both tables (the issue's targets: <= 0.05 mm for dt, <= 0.02 deg for dtheta).
"""

from __future__ import annotations

import numpy as np

from ..config import designed_geometry, published_calibration
from ..kinematics.fk import pose_from_lengths, poses_from_lengths
from ..kinematics.pose import NOMINAL_POSE
from ..rig.errors import RigErrorModel
from ..rig.model import RigModel
from .gauss_newton import calibrate
from .metrics import accuracy_table, poses_relative_to
from .plans import calibration_plan, rotation_test_set, translation_test_set

# columns of the paper's tables compared by the fit: (name, column index in PAPER_TABLE3/4)
COLUMNS = (("dt_unc", 0), ("dth_unc", 1), ("dt_cal", 3), ("dth_cal", 4))
TARGET_RMS = {"dt": 0.05, "dth": 0.02}  # mm, deg (the targets over the 20 shells)


def paper_tables() -> dict[str, np.ndarray]:
    from .reproduce import PAPER_TABLE3, PAPER_TABLE4

    return {"translation": PAPER_TABLE3[:10], "rotation": PAPER_TABLE4[:10]}


def simulated_columns(errors: RigErrorModel, seed: int = 0, noise_mm: float = 0.0) -> dict[str, dict]:
    """The experiment on a rig with ``errors`` -> {"translation"|"rotation": {column: (10,) per shell,
    "fk_not_converged_unc"/"_cal": int}}. Poses where FK does not converge are left out of their shell's RMS."""
    rig = RigModel(published_calibration(), noise_mm=noise_mm, errors=errors, seed=seed)
    nominal = designed_geometry()
    plan = calibration_plan(seed)
    lengths = rig.measured_raw_lengths_mm(plan.poses)
    reported = rig.robot_measured_pose(plan.poses)
    result = calibrate(lengths, reported, nominal, name="paper-budget-fit")
    out: dict[str, dict] = {}
    for test in (translation_test_set(), rotation_test_set()):
        out[test.kind] = {}
    for tag, geometry, tare in (("unc", nominal, True), ("cal", result.geometry, False)):
        for test in (translation_test_set(), rotation_test_set()):
            raw = rig.measured_raw_lengths_mm(test.poses)
            truth = rig.robot_measured_pose(test.poses)
            nominal_reading = pose_from_lengths(rig.measured_raw_lengths_mm(NOMINAL_POSE) + geometry.dl_mm, geometry)
            seed_pose = nominal_reading.pose
            fk = poses_from_lengths(raw + geometry.dl_mm, geometry, seed=seed_pose, chain=False)
            poses = poses_relative_to(fk.poses, seed_pose) if tare else fk.poses
            table = accuracy_table(poses, truth, test.displacement, fk.converged)
            sec = out[test.kind]
            sec[f"dt_{tag}"] = np.array([r.dt_mm for r in table.rows])
            sec[f"dth_{tag}"] = np.array([r.dtheta_deg for r in table.rows])
            sec[f"fk_not_converged_{tag}"] = int((~fk.converged).sum())
    return out


def residuals(columns: dict[str, dict]) -> dict[str, dict[str, np.ndarray]]:
    """ours - paper, per table and column, (10,) per shell."""
    paper = paper_tables()
    return {kind: {name: columns[kind][name] - paper[kind][:, idx] for name, idx in COLUMNS} for kind in paper}


def rms_differences(columns: dict[str, dict]) -> dict:
    """RMS over shells of |ours - paper|: per table and column, and per column over both tables (20 shells)."""
    res = residuals(columns)
    per_table = {kind: {k: float(np.sqrt(np.mean(v**2))) for k, v in cols.items()} for kind, cols in res.items()}
    both = {name: float(np.sqrt(np.mean(np.concatenate([res[k][name] for k in res]) ** 2))) for name, _ in COLUMNS}
    meets = {name: both[name] <= TARGET_RMS[name.split("_")[0]] for name in both}
    return {"per_table": per_table, "both_tables": both, "meets_target": meets, "target": TARGET_RMS}
