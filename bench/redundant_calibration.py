"""The eight-string rig's calibration on the twin's ``paper-budget`` profile: how far the strings agree, and whether
their measured bounds are accepted, for each calibration model -- and what that gives the redundant rule.

The rig of ``stringpose reproduce-paper --geometry config/geometry-table2-plus-2.yaml`` (seed 0: strings 1-6 the
paper's, 7-8 the proposal's with a simulated truth; the profile's exit guide, encoder scale errors, TCP offset,
robot scale and noise). The paper's calibration plan (738 poses, one quantised reading each) is calibrated with
every model (``paper`` the baseline; the guide models; each also ``+refs``: against the poses the lab's reference
procedures corrected, calibration/references.py). Per model: each string's residual RMS at the calibration's poses
(the least squares over all eight), the measured bounds (calibration/solve.py ``measure_string_bounds``) or why
they were refused; then on seeded random poses of the 15 mm / 15 deg workspace, measured by the twin, the rule from a
cold start (``RedundantTracker``, one reading, no continuity) with those bounds (refused: the core's default
0.02 mm): the unique fraction (VALID without continuity), the outcomes, the VALID poses' error against the truth
and how many are more than 0.5 mm off. Figures as ratios to the baseline model's, measured in the same run.

    .venv/bin/python bench/redundant_calibration.py [--poses 200] [--seed 0] [--max-rotation-deg 15]
                                                    [--plan-rotation-deg D]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from stringpose.calibration.gauss_newton import calibrate
from stringpose.calibration.guide_model import fit_guide_model
from stringpose.calibration.plan_n import calibration_plan_n
from stringpose.calibration.references import corrected_poses, fit_robot_errors
from stringpose.calibration.reproduce import REFERENCE_SEED_OFFSET, redundant_rig, rig_errors
from stringpose.calibration.solve import measure_string_bounds
from stringpose.calibration.twin_references import LabPlan, measure_references
from stringpose.config import REPO_ROOT
from stringpose.kinematics.redundant import RedundantFk, RedundantTracker
from stringpose.kinematics.workspace import WorkspaceLimits, sample_workspace
from stringpose.rig.model import RigModel

MODELS = ("paper", "paper+guide", "paper+scale+guide", "paper+scale+guide+axis")
DEFAULT_NOISE_MM = 0.02


def _fit(model: str, L: np.ndarray, X: np.ndarray, nominal):
    if model == "paper":
        return calibrate(L, X, nominal).geometry
    return fit_guide_model(model, L, X, nominal).geometry


def _agreement(g, L: np.ndarray, X: np.ndarray) -> list[float]:
    """Each string's residual RMS (mm) of the least squares over all strings at the calibration's poses."""
    fk = RedundantFk(g)
    r = np.array([fk.lsq(lm, x)[2] for lm, x in zip(g.lengths_from_raw_mm(L), X, strict=True)])
    return np.sqrt(np.mean(r**2, axis=0)).tolist()


def _cold_start(g, rig: RigModel, poses: np.ndarray, reported: np.ndarray, noise_mm) -> dict:
    """One reading at each pose through the rule from a cold start -> the unique fraction and the VALID poses'
    position errors against the truth and against the robot's report of the same pose (a geometry calibrated
    against the robot's reports without references is in the robot's frame: docs/accuracy.md)."""
    raw = rig.measured_raw_lengths_mm(poses)
    outcomes: dict[str, int] = {}
    errs, errs_robot = [], []
    for lm, truth, rep in zip(g.lengths_from_raw_mm(raw), poses, reported, strict=True):
        s = RedundantTracker(g, noise_mm=noise_mm).step(lm)
        outcomes[s.outcome] = outcomes.get(s.outcome, 0) + 1
        if s.valid:
            errs.append(float(np.linalg.norm(s.pose[:3] - truth[:3])))
            errs_robot.append(float(np.linalg.norm(s.pose[:3] - rep[:3])))
    e, er = np.array(errs), np.array(errs_robot)
    return {
        "unique_fraction": len(e) / len(poses),
        "outcomes": outcomes,
        "valid_error_median_mm": float(np.median(e)) if len(e) else None,
        "valid_error_max_mm": float(e.max()) if len(e) else None,
        "valid_over_0_5_mm": int((e > 0.5).sum()),
        "valid_error_vs_robot_median_mm": float(np.median(er)) if len(er) else None,
        "valid_error_vs_robot_max_mm": float(er.max()) if len(er) else None,
    }


def _one(model: str, L, X, nominal, rig, test, test_reported) -> dict:
    t0 = time.perf_counter()
    g = _fit(model, L, X, nominal)
    g_b, bounds = measure_string_bounds(g, L, X)
    noise = g_b.length_error_bound_mm if bounds["stored"] else DEFAULT_NOISE_MM
    out = {"string_residual_rms_mm": _agreement(g, L, X), "bounds": bounds, "bounds_applied_mm": noise}
    out["bounds_applied_mm"] = np.broadcast_to(noise, (g.n_legs,)).tolist()
    out.update(_cold_start(g, rig, test, test_reported, noise))
    out["elapsed_s"] = time.perf_counter() - t0
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--poses", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--max-rotation-deg",
        type=float,
        default=15.0,
        help="the test poses' angles (the calibration plan's rotations are N(0, 3 deg))",
    )
    p.add_argument(
        "--plan-rotation-deg",
        type=float,
        default=None,
        help="draw the plan's rotations per pose from N(0, this) instead of the paper's once per pass",
    )
    args = p.parse_args()
    truth, nominal = redundant_rig(str(REPO_ROOT / "config" / "geometry-table2-plus-2.yaml"), args.seed)
    errors = rig_errors("paper-budget", None, None).for_strings(truth.n_legs, args.seed)
    rig = RigModel(truth, noise_mm=0.0, errors=errors, seed=args.seed)
    opts = {} if args.plan_rotation_deg is None else {"rotation_sigma_deg": args.plan_rotation_deg,
                                                        "rotation_per": "pose"}  # fmt: skip
    plan, plan_check = calibration_plan_n(nominal, args.seed, **opts)
    L = rig.measured_raw_lengths_mm(plan.poses)
    X = rig.robot_measured_pose(plan.poses)
    rng = np.random.default_rng(args.seed + REFERENCE_SEED_OFFSET)
    X_refs = corrected_poses(X, fit_robot_errors(measure_references(errors, rng, LabPlan())))
    limits = WorkspaceLimits(max_rotation_rad=math.radians(args.max_rotation_deg))
    test = sample_workspace(limits, args.poses, seed=args.seed + 1)
    test_reported = rig.robot_measured_pose(test)
    results = {}
    for model in MODELS:
        for suffix, poses in (("", X), ("+refs", X_refs)):
            results[model + suffix] = r = _one(model, L, poses, nominal, rig, test, test_reported)
            bound = "stored " + str(np.round(r["bounds"]["c_mm"], 4).tolist()) if r["bounds"]["stored"] else "refused"
            print(f"{model + suffix:28s} strings' RMS {np.round(r['string_residual_rms_mm'], 4).tolist()} mm; bound "
                  f"{bound}"
                  f"; unique {r['unique_fraction']:.3f}; VALID error median {r['valid_error_median_mm']} mm, max "
                  f"{r['valid_error_max_mm']} mm, {r['valid_over_0_5_mm']} over 0.5 mm; against the robot's report "
                  f"median {r['valid_error_vs_robot_median_mm']} max {r['valid_error_vs_robot_max_mm']} mm",
                  flush=True)  # fmt: skip
    base = results["paper"]
    summary = {
        "poses": args.poses,
        "max_rotation_deg": args.max_rotation_deg,
        "plan": {
            "rotation_sigma_deg": plan.rotation_sigma_deg,
            "rotation_per": plan.rotation_per,
            "poses": plan.n_poses,
            "dropped": len(plan_check.dropped),
        },  # fmt: skip
        "seed": args.seed,
        "models": results,
        "ratios_to_paper": {
            m: {
                "worst_string_rms": max(r["string_residual_rms_mm"]) / max(base["string_residual_rms_mm"]),
                "unique_fraction": r["unique_fraction"] / base["unique_fraction"] if base["unique_fraction"] else None,
            }
            for m, r in results.items()
        },
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
