"""``stringpose reproduce-paper``: the paper's calibration and accuracy experiment, simulated.

The rig model (stringpose.rig.model) plays the real rig: its true geometry is the paper's Table 2
(attachment points and string offsets dL), the nominal (designed) one is Table 1. Encoder readings are
quantized at 60 counts/mm (optionally with Gaussian length noise); the robot that provides ground truth
reports every pose with robot-level error. Its further error sources are a named profile (rig/errors.py,
``--profile``): ``paper-budget`` (the default: encoder scale errors, a string exit guide, a TCP offset, robot
absolute error and noise, fitted to the paper's Tables 3 and 4 by bench/fit_paper_budget.py; a hypothesis,
docs/accuracy.md) or ``ideal`` (quantization and 0.1 mm / 0.02 deg robot noise only). Everything is seeded.

1. Calibration: the helmet visits the plan (123 lattice points x 6 passes = 738 poses, where the paper
   reports 732; see plans.py); raw lengths are measured at the true poses, the robot-reported poses are
   the ground truth; per-leg Gauss-Newton from Table 1 with dL = 0 (gauss_newton.py).
2. Accuracy: the 140 translational and 140 rotational test poses (plans.py), measured the same way.
   * UNCALIBRATED columns: FK with Table 1 and dL = 0, and a TARE: every pose is taken relative to the
     FK reading at the nominal position (the raw uncalibrated FK puts the helmet about 9 mm off there,
     which would swamp the paper's magnitude-difference errors). These are the only tared columns.
   * CALIBRATED columns: FK with the recovered geometry and dL, no tare.
   FK is seeded, for every test pose, with its geometry's FK reading at the nominal position (the
   tracking state a system homed there starts from). Poses where FK does not converge are counted and
   left out of the RMS, never scored silently; with Table 1 some rotational test poses have no pose at
   all that reproduces the lengths (least squares from many seeds also ends above 0.01 mm).
3. Printed: Table 2 (recovered parameters +- standard error beside the truth), Tables 3 and 4 in the
   paper's layout with the paper's printed values in brackets, the full errors the paper's magnitude
   differences hide, and the shell-by-shell differences from the paper (ours - paper) with their RMS over
   the 20 shells beside the targets (0.05 mm for dt, 0.02 deg for dtheta). ``--json`` prints one JSON
   object instead.
4. Calibration models (``_models_section``): paper, paper+scale and paper+scale+k_r (the robot's rotation scale
   fitted, robot_errors.py) on the same measurements, each judged against the robot's report and against the
   truth (judges.py); the choice by eps per held-out shell for each judge; what the plan determines of the
   robot's systematic errors and which of them are gauge freedoms (docs/accuracy.md, "Two judges").
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
import time

import numpy as np

from ..config import designed_geometry, published_calibration
from ..kinematics.geometry import N_LEGS, Geometry
from ..kinematics.pose import NOMINAL_POSE
from ..rig.errors import PROFILE_DESCRIPTIONS, PROFILES, RigErrorModel, error_profile
from ..rig.model import RigModel
from .evaluation import PAPER_TABLE3, PAPER_TABLE4, evaluate_geometry
from .gauss_newton import CalibrationResult, calibrate
from .metrics import AccuracyTable
from .plans import (
    PAPER_REPORTED_CALIBRATION_POSES,
    AccuracyTestSet,
    CalibrationPlan,
    calibration_plan,
    rotation_test_set,
    translation_test_set,
)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")
    parser.add_argument("--seed", type=int, default=0, help="seed of the plan's rotations and of all noise (0)")
    parser.add_argument("--noise-mm", type=float, default=0.0, help="Gaussian string-length noise, mm (0)")
    parser.add_argument(
        "--profile",
        choices=sorted(PROFILES),
        default="paper-budget",
        help="the simulated rig's error sources (rig/errors.py): paper-budget (fitted to Tables 3 and 4, the "
        "default) or ideal (quantization and robot noise only)",
    )
    parser.add_argument(
        "--robot-error-mm", type=float, default=None, help="robot position noise, mm RMS (the profile's)"
    )
    parser.add_argument(
        "--robot-error-deg", type=float, default=None, help="robot rotation noise, deg RMS (the profile's)"
    )
    parser.add_argument(
        "--geometry",
        default=None,
        help="a 7- or 8-string geometry file whose first six strings are Table 2 (e.g. "
        "config/geometry-table2-plus-2.yaml): the experiment on that rig (redundant_rig)",
    )
    parser.add_argument(
        "--rotation-per",
        choices=("pass", "pose"),
        default="pass",
        help="draw the calibration rotations once per pass (the paper's wording, default) or per pose",
    )


# ---------------------------------------------------------------- the experiment
def _evaluate(rig: RigModel, test: AccuracyTestSet, geometry: Geometry, tare: bool) -> tuple[AccuracyTable, dict]:
    """Measure a test set on the rig, score ``geometry`` on it (calibration/evaluation.py) -> (table, facts about
    the FK run)."""
    raw = rig.measured_raw_lengths_mm(test.poses)
    truth_reported = rig.robot_measured_pose(test.poses)
    nominal_raw = rig.measured_raw_lengths_mm(NOMINAL_POSE)
    run = evaluate_geometry(geometry, raw, truth_reported, test.displacement, nominal_raw, tare)
    seed = run.nominal.pose
    fk = run.fk
    ok = run.converged
    failures = run.failures(test.displacement)
    facts = {
        "tare": {
            "applied": tare,
            "nominal_reading_pose": seed.tolist(),
            "nominal_reading_translation_norm_mm": float(np.linalg.norm(seed[:3])),
        },
        "fk_not_converged": len(failures),
        "fk_failures": [
            {
                "index": f["index"],
                "displacement": f["displacement"],
                "commanded": (
                    test.poses[k, 0:3] if test.kind == "translation" else np.degrees(test.poses[k, 3:6])
                ).tolist(),
                "status": f["status"],
                "residual_mm": f["residual_mm"],
                "least_squares_residual_mm": _least_squares_residual_mm(
                    geometry.lengths_from_raw_mm(raw[k]), geometry, fk.poses[k], seed
                ),
            }
            for f in failures
            for k in (f["index"],)
        ],
        "fk_iterations_max": int(fk.iterations[ok].max()) if ok.any() else None,
    }
    return run.table, facts


def _least_squares_residual_mm(lengths_mm: np.ndarray, geometry: Geometry, *starts: np.ndarray) -> float:
    """Smallest ||L - IK(x)|| scipy's least_squares finds from the given starts: evidence that a pose FK
    did not converge on has no exact solution (a value well above the 0.01 mm tolerance)."""
    from scipy.optimize import least_squares

    from ..kinematics.ik import inverse_jacobian, lengths_from_pose

    best = math.inf
    for x0 in starts:
        r = least_squares(
            lambda x: lengths_from_pose(x, geometry) - lengths_mm,
            x0,
            jac=lambda x: inverse_jacobian(x, geometry),
            method="lm",
            xtol=1e-12,
            ftol=1e-12,
        )
        best = min(best, float(np.linalg.norm(r.fun)))
    return best


EXTRA_SEED_OFFSET = 3000  # the simulated truth of the extra strings: seed + this


def redundant_rig(path: str, seed: int = 0) -> tuple[Geometry, Geometry]:
    """The paper's rig with the extra strings of a 7- or 8-string geometry file -> (truth, nominal).

    Strings 1-6 are the paper's (truth Table 2, nominal Table 1). The file's extra strings are their *design*
    (the nominal, dL = 0); their truth is that design moved the way Table 2 differs from Table 1: every coordinate
    by a seeded normal error of the RMS of the paper's own differences, dL uniform within the range of Table 2's.
    A calibration that recovered them recovers something it did not start from."""
    from ..config import load_geometry

    design, t2, t1 = load_geometry(path), published_calibration(), designed_geometry()
    if not design.redundant or design.subset(range(N_LEGS)).digest() != t2.digest():
        raise ValueError(f"{path}: a 7- or 8-string geometry whose first six strings are Table 2 is needed")
    extra = design.params[N_LEGS:].copy()
    extra[:, 6] = 0.0
    d = t2.params - t1.params
    rng = np.random.default_rng(seed + EXTRA_SEED_OFFSET)
    true_extra = extra.copy()
    true_extra[:, :6] += rng.normal(0.0, float(np.sqrt(np.mean(d[:, :6] ** 2))), (len(extra), 6))
    true_extra[:, 6] = rng.uniform(t2.dl_mm.min(), t2.dl_mm.max(), len(extra))
    truth = Geometry.from_params(np.vstack([t2.params, true_extra]), name=f"{design.name} (simulated truth)")
    nominal = Geometry.from_params(np.vstack([t1.params, extra]), name=f"designed + {len(extra)} (design)")
    return truth, nominal


def rig_errors(profile: str, robot_error_mm: float | None, robot_error_deg: float | None) -> RigErrorModel:
    """The named profile, with its robot noise replaced where given."""
    errors = error_profile(profile)
    if robot_error_mm is not None:
        errors = errors.replace(robot_noise_mm=float(robot_error_mm))
    if robot_error_deg is not None:
        errors = errors.replace(robot_noise_deg=float(robot_error_deg))
    return errors


def run(
    seed: int = 0,
    noise_mm: float = 0.0,
    robot_error_mm: float | None = None,
    robot_error_deg: float | None = None,
    rotation_per: str = "pass",
    profile: str = "paper-budget",
    geometry: str | None = None,
) -> dict:
    """The whole experiment -> a dict (also what ``--json`` prints; the tables are formatted from it).

    profile: the rig's error sources (rig/errors.py); robot_error_mm / _deg replace its robot noise. geometry: a 7-
    or 8-string file (:func:`redundant_rig`); the comparison of calibration models is then not run (it is the
    six-string rig's)."""
    t0 = time.perf_counter()
    truth, nominal = (
        (published_calibration(), designed_geometry()) if geometry is None else redundant_rig(geometry, seed)
    )
    errors = rig_errors(profile, robot_error_mm, robot_error_deg).for_strings(truth.n_legs, seed)
    rig = RigModel(truth, noise_mm=noise_mm, errors=errors, seed=seed)
    plan = calibration_plan(seed, rotation_per=rotation_per)
    if truth.redundant:  # every string, the extra ones too, inside its window along the plan and exercised
        from .plan_n import calibration_plan_n

        plan, _check = calibration_plan_n(nominal, seed, rotation_per=rotation_per)
    lengths = rig.measured_raw_lengths_mm(plan.poses)
    reported = rig.robot_measured_pose(plan.poses)
    result = calibrate(lengths, reported, nominal, name=f"reproduce-paper-seed{seed}")

    out = _setup(seed, noise_mm, errors.robot_noise_mm, errors.robot_noise_deg, rotation_per, rig, plan, result)
    out["simulation"]["profile"] = profile
    out["simulation"]["profile_description"] = PROFILE_DESCRIPTIONS[profile]
    out["simulation"]["errors"] = errors.to_dict()
    for label, geometry, tare in (("uncalibrated", nominal, True), ("calibrated", result.geometry, False)):
        out[label] = _accuracy_section(rig, geometry, tare)
    out["paper_differences"] = paper_differences(out)
    if truth.redundant:
        out["simulation"]["truth"] = truth.name
        out["simulation"]["nominal"] = nominal.name
    else:
        out["models"] = _models_section(rig, lengths, reported, nominal, result.geometry, seed)
    out["regions"] = _regions(truth)
    out["parameters"] = _parameters(result, truth)
    out["paper"] = {"table3": PAPER_TABLE3.tolist(), "table4": PAPER_TABLE4.tolist()}
    out["elapsed_s"] = time.perf_counter() - t0
    return out


def _setup(
    seed: int,
    noise_mm: float,
    robot_error_mm: float,
    robot_error_deg: float,
    rotation_per: str,
    rig: RigModel,
    plan: CalibrationPlan,
    result: CalibrationResult,
) -> dict:
    """The experiment's settings, plan and calibration outcome: the first sections of ``run``'s dict."""
    return {
        "seed": seed,
        "simulation": {
            "truth": "paper Table 2 (config/geometry-published-calibration.yaml)",
            "nominal": "paper Table 1 (config/geometry-designed.yaml), dL = 0",
            "counts_per_mm": rig.encoder.counts_per_mm,
            "length_noise_mm": noise_mm,
            "robot_error_mm_rms": robot_error_mm,
            "robot_error_deg_rms": robot_error_deg,
        },
        "plan": {
            "n_poses": plan.n_poses,
            "lattice_points": int(plan.waypoints_mm.shape[0]),
            "passes": int(plan.pass_index.max()) + 1,
            "rotation_per": rotation_per,
            "paper_reported_n_poses": PAPER_REPORTED_CALIBRATION_POSES,
        },
        "calibration": {
            "converged": result.converged,
            "elapsed_ms": result.elapsed_ms,
            "rotation_spread_deg": result.rotation_spread_deg,
        },
    }


def _accuracy_section(rig: RigModel, geometry: Geometry, tare: bool) -> dict:
    """One geometry's errors on both test sets (the Table 3 and Table 4 columns) and its tare facts."""
    section: dict = {"geometry": geometry.name}
    for test in (translation_test_set(), rotation_test_set()):
        table, facts = _evaluate(rig, test, geometry, tare)
        o = table.overall
        section[test.kind] = {
            "dt_mm": o.dt_mm,
            "dtheta_deg": o.dtheta_deg,
            "epsilon_mm": o.epsilon_mm,
            "n": o.n,
            "fk_not_converged": facts["fk_not_converged"],
            "full": {"et_mm": o.et_mm, "etheta_deg": o.etheta_deg, "epsilon_full_mm": o.epsilon_full_mm},
            "rows": [r.to_dict() for r in table.rows],
            "fk_failures": facts["fk_failures"],
        }
        section["tare"] = facts["tare"]
    return section


EDGE_SHELLS = tuple(float(r) for r in range(1, 16))  # out to the workspace edge (15 mm, 15 deg)


SELECTION_SEED_OFFSET = 1000  # the held-out shells' directions: seed + this (the test shells' are fixed)
ROTATION_SCALE_MODEL = "paper+scale+k_r"  # paper+scale fitted with the robot's rotation scale error (robot_errors.py)


def _judged_runs(rig: RigModel, tests, geometries: dict[str, Geometry], robot_fit=None) -> tuple[dict, dict]:
    """Measure each test set once on the rig (lengths, the robot's reports, the truth) and solve it with every
    geometry -> (runs[model][kind] = GeometryRun against the robot, references[kind] = {judge: poses}); with
    ``robot_fit`` (references.RobotErrorFit) also the judge REFERENCED_JUDGE: the reports it corrects."""
    from .references import corrected_poses

    nominal_raw = rig.measured_raw_lengths_mm(NOMINAL_POSE)
    runs: dict = {name: {} for name in geometries}
    refs: dict = {}
    for test in tests:
        raw = rig.measured_raw_lengths_mm(test.poses)
        refs[test.kind] = {"robot": rig.robot_measured_pose(test.poses), "truth": test.poses}
        if robot_fit is not None:
            refs[test.kind][REFERENCED_JUDGE] = corrected_poses(refs[test.kind]["robot"], robot_fit)
        for name, geometry in geometries.items():
            runs[name][test.kind] = evaluate_geometry(
                geometry, raw, refs[test.kind]["robot"], test.displacement, nominal_raw, tare=False
            )
    return runs, refs


REFERENCE_SEED_OFFSET = 2000  # the reference procedures' draws: seed + this (the calibration's draws unchanged)


def _references(rig: RigModel, lengths, reported, nominal: Geometry, seed: int):
    """The lab's reference procedures on the twin (twin_references.py), the robot's errors fitted from them
    (references.py) and the models fitted to the corrected poses -> (geometries, report with the profile beside,
    the fit)."""
    from .references import fit_robot_errors, referenced_geometries
    from .robot_errors import ROBOT_PARAMETERS, robot_parameters_of
    from .twin_references import LabPlan, measure_references

    assert rig.errors is not None
    plan = LabPlan()
    fit = fit_robot_errors(measure_references(rig.errors, np.random.default_rng(seed + REFERENCE_SEED_OFFSET), plan))
    profile = robot_parameters_of(rig.errors)
    report = {
        **fit.to_dict(),
        "profile": {n: float(v) for n, v in zip(ROBOT_PARAMETERS, profile, strict=True)},
        "lab_plan": {k: (list(v) if isinstance(v, tuple) else v) for k, v in plan.__dict__.items()},
    }
    return referenced_geometries(lengths, reported, nominal, fit), report, fit


def _guide_fits(lengths, reported, nominal: Geometry) -> tuple[dict, dict]:
    """Every guide model fitted -> (fits, refused: model -> why): a model whose parameters these poses do not
    determine (e.g. the guide's axis on a rig without a guide, its radius at 0) is left out and named."""
    from .gauss_newton import CalibrationInputError
    from .guide_model import GUIDE_MODELS, fit_guide_model

    fits, refused = {}, {}
    for m in GUIDE_MODELS:
        try:
            fits[m] = fit_guide_model(m, lengths, reported, nominal)
        except CalibrationInputError as exc:
            refused[m] = str(exc)
    return fits, refused


def _guide_report(f) -> dict:
    """A guide model's radii (and, with ``+axis``, the axes' tilts from the nominal directions) with their SEs."""
    d = {
        "guide_radius_mm": f.guide_radius_mm.tolist(),
        "guide_radius_std_errors_mm": f.radius_std_errors_mm.tolist(),
        "condition_number": f.condition_number.tolist(),
        "residual_rms_mm": f.residual_rms_mm.tolist(),
    }
    if f.axis_start is not None:
        names = list(f.to_dict()["parameter_names"])
        iu, iw = names.index("u"), names.index("w")
        d["axis_tilt_deg"] = np.degrees(f.params[:, [iu, iw]]).tolist()
        d["axis_tilt_std_errors_deg"] = np.degrees(f.std_errors[:, [iu, iw]]).tolist()
    return d


REFERENCED_JUDGE = "robot+refs"  # the robot's report with the errors the lab's references fixed taken out


def _shell_tables(runs: dict, refs: dict, tests, names, judges) -> dict:
    """-> shells[judge][model][kind] = eps, dt, dtheta, excluded per shell."""
    from .metrics import accuracy_table

    shells: dict = {judge: {} for judge in judges}
    for judge in judges:
        for name in names:
            shells[judge][name] = {}
            for test in tests:
                run = runs[name][test.kind]
                table = accuracy_table(run.poses, refs[test.kind][judge], test.displacement, run.converged)
                shells[judge][name][test.kind] = {
                    "epsilon_mm": [r.epsilon_mm for r in table.rows],
                    "dt_mm": [r.dt_mm for r in table.rows],
                    "dtheta_deg": [r.dtheta_deg for r in table.rows],
                    "n_excluded": [r.n_excluded for r in table.rows],
                }
    return shells


def _ratios(shells: dict, names, judges) -> dict:
    """-> ratio[judge][model][kind]: eps per shell over the paper model's (same judge, same poses)."""

    def r(judge: str, name: str, kind: str) -> list[float]:
        pairs = zip(shells[judge]["paper"][kind]["epsilon_mm"], shells[judge][name][kind]["epsilon_mm"], strict=True)
        return [b / a if a > 0 else math.nan for a, b in pairs]

    kinds = ("translation", "rotation")
    return {j: {n: {k: r(j, n, k) for k in kinds} for n in names if n != "paper"} for j in judges}


def _models_section(rig: RigModel, lengths, reported, nominal: Geometry, paper_geometry: Geometry, seed: int) -> dict:
    """The paper's model against the extended ones on the same rig and plan, judged against the robot's report and
    against the truth (judges.py): held-out length selection on the plan (models.py), then every model fitted on
    all of it and scored, calibrated (no tare), on shells 1..15 mm and 1..15 deg, every model on the same
    measurements (one draw of the rig's noise per test set); the choice by eps per shell on held-out shell poses
    (plans.held_out_test_set, other directions, measured apart); and what the plan determines of the robot's
    systematic errors (robot_errors.py). The paper's own columns above stay the paper model's."""
    from .judges import JUDGE_DESCRIPTIONS, JUDGES
    from .models import fit_model, select_model
    from .robot_errors import fit_rotation_scale

    sel = select_model(lengths, reported, nominal, seed=seed)
    scale_fit = fit_model("paper+scale", lengths, reported, nominal)
    rot_fit = fit_rotation_scale(lengths, reported, nominal, model="paper+scale")
    guide_fits, guide_refused = _guide_fits(lengths, reported, nominal)
    geometries = {
        "paper": paper_geometry,
        "paper+scale": scale_fit.geometry,
        ROTATION_SCALE_MODEL: rot_fit.fit.geometry.with_name(f"calibration-{ROTATION_SCALE_MODEL}"),
        **{m: f.geometry for m, f in guide_fits.items()},
    }
    referenced, references, robot_fit = _references(rig, lengths, reported, nominal, seed)
    geometries.update(referenced)
    judges = (*JUDGES, REFERENCED_JUDGE)
    tests = (translation_test_set(EDGE_SHELLS), rotation_test_set(EDGE_SHELLS))
    runs, refs = _judged_runs(rig, tests, geometries, robot_fit)
    shells = _shell_tables(runs, refs, tests, geometries, judges)
    ratio = _ratios(shells, geometries, judges)
    shell_selection = _shell_selection(rig, geometries, robot_fit, judges, seed)
    sel_d = sel.to_dict()
    return {
        "selection": {
            "chosen": sel_d["chosen"],
            "reason": sel_d["reason"],
            "heldout_rms_mm": {k: v["heldout_rms_mm"] for k, v in sel_d["models"].items()},
        },
        "shell_selection": shell_selection,
        "chosen": shell_selection["truth"]["chosen"],
        "chosen_by": "eps per held-out shell against the truth (the twin's); shell_selection.robot is what a rig, "
        "which has only the robot's report, would choose; shell_selection['robot+refs'] what a rig with the lab's "
        "references would (the robot's report with the errors they fixed taken out)",
        "judges": dict(JUDGE_DESCRIPTIONS),
        "length_scale": scale_fit.length_scale.tolist(),
        "length_scale_std_errors": scale_fit.std_errors[:, 7].tolist(),
        "guide": {m: _guide_report(f) for m, f in guide_fits.items()},
        "guide_refused": guide_refused,
        "shells": list(EDGE_SHELLS),
        "models": list(geometries),
        "calibrated": shells["robot"],
        "calibrated_truth": shells["truth"],
        "calibrated_robot_referenced": shells[REFERENCED_JUDGE],
        "epsilon_ratio_over_paper": ratio,
        "epsilon_ratio_extended_over_paper": ratio["robot"]["paper+scale"],
        "references": references,
        "robot_errors": _robot_errors_report(rig, lengths, reported, scale_fit, paper_geometry, rot_fit),
    }


def _shell_selection(rig: RigModel, geometries: dict, robot_fit, judges, seed: int) -> dict:
    """The choice by eps per shell on held-out shell poses (plans.held_out_test_set: other directions, measured
    apart), one per judge."""
    from .judges import select_by_shells
    from .plans import held_out_test_set

    held = (
        held_out_test_set("translation", seed + SELECTION_SEED_OFFSET),
        held_out_test_set("rotation", seed + SELECTION_SEED_OFFSET),
    )
    held_runs, held_refs = _judged_runs(rig, held, geometries, robot_fit)
    measured = {name: {k: (r.poses, r.converged) for k, r in per.items()} for name, per in held_runs.items()}
    disp = {t.kind: t.displacement for t in held}
    shell_selection = {
        judge: select_by_shells(
            measured, {k: v[judge] for k, v in held_refs.items()}, disp, baseline="paper", judge=judge, seed=seed
        ).to_dict()
        for judge in judges
    }
    return shell_selection


def _robot_errors_report(rig: RigModel, lengths, reported, scale_fit, paper_geometry: Geometry, rot_fit) -> dict:
    """What the plan determines of the robot's systematic errors (robot_errors.py), beside the profile's own."""
    from .robot_errors import identifiability

    return {
        "identifiability": {
            "paper+scale": identifiability(lengths, reported, scale_fit.geometry, with_length_scale=True).to_dict(),
            "paper": identifiability(lengths, reported, paper_geometry, with_length_scale=False).to_dict(),
        },
        "rotation_scale_fit": rot_fit.to_dict(),
        "profile": {
            "k_t": rig.errors.robot_translation_scale_error if rig.errors else 0.0,
            "k_r": rig.errors.robot_rotation_scale_error if rig.errors else 0.0,
        },
    }


def _models_lines(m: dict | None) -> list[str]:
    if not m:
        return []
    sel = m["selection"]
    L = [
        "Calibration models on this rig (calibrated, no tare; eps per shell out to the workspace edge, 1..15 mm and "
        "1..15 deg), each judged against the robot's report and against the truth: the paper's 7 per leg, "
        "paper+scale (a length scale per leg; calibration/models.py), paper+scale+k_r (with the robot's rotation "
        "scale error fitted; calibration/robot_errors.py), paper+guide and paper+scale+guide (an exit-guide radius "
        "per leg; calibration/guide_model.py)",
        textwrap.fill(
            f"  held-out length residual on the plan: {sel['reason']}. Recovered scales k = "
            f"{np.round(m['length_scale'], 4).tolist()} (SE {np.round(m['length_scale_std_errors'], 4).tolist()}).",
            width=118,
            subsequent_indent="    ",
        ),
    ]
    L += _guide_lines(m)
    paper = {"translation": PAPER_TABLE3[:10, 5], "rotation": PAPER_TABLE4[:10, 5]}
    names = m.get("models", ["paper", "paper+scale"])
    w = max(len(n) for n in names) + 6
    for kind, unit in (("translation", "mm"), ("rotation", "deg")):
        L.append(f"  {kind + ' (' + unit + ')':<{w + 11}}" + " ".join(f"{r:>6g}" for r in m["shells"]))
        for judge, key in (("robot", "calibrated"), ("truth", "calibrated_truth"),
                           (REFERENCED_JUDGE, "calibrated_robot_referenced")):  # fmt: skip
            if key not in m:
                continue
            for name in names:
                v = m[key][name][kind]["epsilon_mm"]
                L.append(f"  {judge:<10} {name:<{w}}" + " ".join(f"{x:6.3f}" for x in v))
            for name in names[1:]:
                r = m["epsilon_ratio_over_paper"][judge][name][kind]
                L.append(f"  {judge:<10} {'ratio ' + name:<{w}}" + " ".join(f"{x:6.2f}" for x in r))
        L.append(f"  {'paper, printed':<{w + 11}}" + " ".join(f"{x:6.2f}" for x in paper[kind]))
    for judge in ("truth", "robot", REFERENCED_JUDGE):
        ss = m.get("shell_selection", {}).get(judge)
        if ss:
            L += textwrap.wrap(
                f"Choice by eps per held-out shell ({ss['judge_description']}): {ss['reason']}",
                width=118,
                initial_indent="  ",
                subsequent_indent="    ",
            )
    L += _robot_errors_lines(m.get("robot_errors"))
    return L + _references_lines(m.get("references"))


def _guide_lines(m: dict) -> list[str]:
    """The fitted exit guides (radius and axis tilt per leg) and the guide models not fitted, with why."""
    L: list[str] = []
    for gm, g in m.get("guide", {}).items():
        L.append(
            f"  {gm}: guide radius r = {np.round(g['guide_radius_mm'], 3).tolist()} mm (SE "
            f"{np.round(g['guide_radius_std_errors_mm'], 3).tolist()})"
        )
        if "axis_tilt_deg" in g:
            L.append(
                f"    axis tilt (u, w) = {np.round(g['axis_tilt_deg'], 2).tolist()} deg (SE "
                f"{np.round(g['axis_tilt_std_errors_deg'], 2).tolist()})"
            )
    for gm, why in m.get("guide_refused", {}).items():
        L += textwrap.wrap(f"{gm}: not fitted: {why}", width=118, initial_indent="  ", subsequent_indent="    ")
    return L


def _robot_errors_lines(rob: dict | None) -> list[str]:
    """What the calibration data alone determine of the robot's systematic errors, and the gauge freedoms."""
    L: list[str] = []
    if rob:
        ident = rob["identifiability"]
        parts = []
        for model, d in ident.items():
            det = ", ".join(
                f"{n} (SE {d['std_errors'][n]:.4f})" for n in d["determined"] if d["std_errors"][n] is not None
            )
            parts.append(
                f"with {model} ({d['gauge_dimension']} gauge directions) determined: {det or 'none'}; gauge freedoms: "
                + ", ".join(d["gauge_parameters"])
            )
        fit = rob["rotation_scale_fit"]
        prof = rob["profile"]
        L += textwrap.wrap(
            "The robot's systematic errors from the calibration data alone (robot_errors.py): "
            + "; ".join(parts)
            + f". Fitted k_r {fit['k_r']:+.4f} (the profile's {prof['k_r']:+.4f}; cost {fit['cost_mm2']:.5f} "
            f"against {fit['cost_at_zero_mm2']:.5f} mm^2 at 0).",
            width=118,
            initial_indent="  ",
            subsequent_indent="    ",
        )
    return L


def _references_lines(refs: dict | None) -> list[str]:
    """The robot's errors as the lab's references give them, beside the profile's (the twin's truth)."""
    if not refs:
        return []
    vals, se, prof = refs["values"], refs["std_errors"], refs["profile"]
    parts = [
        f"{n} {vals[n]:+.4f}"
        + (f" (SE {se[n]:.4f})" if se[n] is not None else " (not determined)")
        + f" [{prof[n]:+.4f}]"
        for n in refs["parameters"]
    ]
    return textwrap.wrap(
        f"The robot's errors from the lab's references ({', '.join(refs['procedures'])}; calibration/references.py; "
        f"[the profile's]): " + ", ".join(parts) + f"; chi^2/dof {refs['chi2_per_dof']:.2f}. The '+refs' models are "
        "fitted to the robot's reports with these taken out.",
        width=118,
        initial_indent="  ",
        subsequent_indent="    ",
    )


DIFFERENCE_TARGETS = {"dt_mm": 0.05, "dtheta_deg": 0.02}  # RMS over the 20 shells of |ours - paper|


def paper_differences(out: dict) -> dict:
    """ours - paper per shell for dt and dtheta, uncalibrated and calibrated, of both tables; the RMS over each
    table's 10 shells and over the 20 shells of both, beside the targets. A shell with no converged pose is nan
    (and so is every RMS it enters): never scored as a match."""
    paper = {"translation": PAPER_TABLE3, "rotation": PAPER_TABLE4}
    cols = {"dt_mm": 0, "dtheta_deg": 1}
    per_shell: dict = {}
    for label, offset in (("uncalibrated", 0), ("calibrated", 3)):
        per_shell[label] = {}
        for kind in ("translation", "rotation"):
            rows = out[label][kind]["rows"]
            per_shell[label][kind] = {
                c: [float(r[c]) - float(paper[kind][k, offset + j]) for k, r in enumerate(rows)]
                for c, j in cols.items()
            }
    rms_both = {
        label: {
            c: float(np.sqrt(np.mean(np.square(per_shell[label]["translation"][c] + per_shell[label]["rotation"][c]))))
            for c in cols
        }
        for label in per_shell
    }
    rms_table = {
        label: {kind: {c: float(np.sqrt(np.mean(np.square(v[c])))) for c in cols} for kind, v in per.items()}
        for label, per in per_shell.items()
    }
    meets = {label: {c: bool(v[c] <= DIFFERENCE_TARGETS[c]) for c in cols} for label, v in rms_both.items()}
    return {
        "per_shell": per_shell,
        "rms_per_table": rms_table,
        "rms_20_shells": rms_both,
        "targets": DIFFERENCE_TARGETS,
        "meets_targets": meets,
    }


def _difference_lines(d: dict | None) -> list[str]:
    """The shell-by-shell differences from the paper, one line per column, and their RMS against the targets."""
    if not d:
        return []
    L = [
        "Differences from the paper, ours - paper per shell (r = 1 .. 10), and the RMS over the 20 shells of both "
        "tables (target: dt <= 0.05 mm, dth <= 0.02 deg)"
    ]
    for kind, tab in (("translation", "Table 3"), ("rotation", "Table 4")):
        for label in ("uncalibrated", "calibrated"):
            for c, name in (("dt_mm", "dt (mm) "), ("dtheta_deg", "dth (deg)")):
                v = d["per_shell"][label][kind][c]
                rms_t = d["rms_per_table"][label][kind][c]
                L.append(f"  {tab} {label:<12} {name} " + " ".join(f"{x:+6.3f}" for x in v) + f" | RMS {rms_t:.3f}")
    for label in ("uncalibrated", "calibrated"):
        parts = []
        for c, unit in (("dt_mm", "mm"), ("dtheta_deg", "deg")):
            v, ok = d["rms_20_shells"][label][c], d["meets_targets"][label][c]
            parts.append(f"{c.split('_')[0]} {v:.3f} {unit} ({'meets' if ok else 'misses'} {d['targets'][c]:g})")
        L.append(f"  RMS over the 20 shells, {label}: " + ", ".join(parts))
    return L


def _regions(truth: Geometry) -> dict:
    """The test poses by region of the true geometry's workspace (kinematics/workspace.py, the core's default
    workspace and gate): an ambiguous one is valid on the rig only by continuity, a singular one not at all."""
    from ..kinematics import workspace as ws

    lim = ws.WorkspaceLimits()
    name = "paper Table 2" if not truth.redundant else truth.name
    out: dict = {"geometry": f"{name} (the simulated rig's truth)", "workspace": lim.to_dict()}
    for test in (translation_test_set(), rotation_test_set()):
        c = ws.classify(truth, test.poses, lim, workers=1)
        out[test.kind] = {
            "counts": ws.region_counts(c.region),
            "by_shell": {
                f"{r:g}": ws.region_counts(c.region[test.displacement == r]) for r in np.unique(test.displacement)
            },
        }
    return out


def _regions_lines(regions: dict | None) -> list[str]:
    if not regions:
        return []
    w = regions["workspace"]
    parts = []
    for kind, unit in (("translation", "mm"), ("rotation", "deg")):
        c = regions[kind]["counts"]
        shells = [k for k, v in regions[kind]["by_shell"].items() if v["ambiguous"] or v["singular"]]
        where = f" (at {', '.join(shells)} {unit})" if shells else ""
        parts.append(f"{kind}al {c['valid']} valid, {c['ambiguous']} ambiguous, {c['singular']} singular{where}")
    text = (
        f"Test poses by region of the true geometry's workspace ({w['max_translation_mm']:g} mm / "
        f"{w['max_rotation_deg']:g} deg, gate {w['min_jacobian_sigma']:g}; stringpose workspace): "
        + "; ".join(parts)
        + ". An ambiguous pose has another solution of its lengths inside the workspace: the core publishes it "
        "as valid only by continuity from the previous pose."
    )
    return textwrap.wrap(text, width=118)


def _parameters(result: CalibrationResult, truth: Geometry) -> list[dict]:
    rows = []
    for i, leg in enumerate(result.legs):
        d = leg.to_dict()
        tp = truth.params[i]
        z = (leg.params - tp) / np.where(leg.std_errors > 0, leg.std_errors, np.nan)
        rows.append(
            {
                "leg": leg.leg,
                "B_mm": d["B_mm"],
                "H_mm": d["H_mm"],
                "dL_mm": d["dL_mm"],
                "std_errors": d["std_errors"],
                "truth": {"B_mm": tp[0:3].tolist(), "H_mm": tp[3:6].tolist(), "dL_mm": float(tp[6])},
                "error_over_se": z.tolist(),
                "iterations": leg.iterations,
                "stop_reason": leg.stop_reason,
                "converged": leg.converged,
                "residual_rms_mm": leg.residual_rms_mm,
                "condition_number": leg.condition_number,
            }
        )
    return rows


# ---------------------------------------------------------------- text output
def _fmt_table(title: str, unit: str, sym: str, unc: dict, cal: dict, paper: np.ndarray) -> list[str]:
    """Rows in the paper's layout; each cell "reproduced [paper]"."""
    w = 13 * 3 + 2 * 2  # three cells "xxx.xx [x.xx]" two spaces apart
    lines = [
        title,
        "  each cell: reproduced [paper]. UNCALIBRATED = Table 1, dL = 0, TARED at the nominal reading; "
        "CALIBRATED = recovered geometry, no tare.",
    ]
    names = (f"dt_{sym} (mm)", f"dth_{sym} (deg)", f"eps_{sym} (mm)")
    lines.append(f"  {'Displ.':>11} | {'Uncalibrated':^{w}} | {'Calibrated':^{w}} |")
    sub = "  ".join(f"{c:^13}" for c in names)
    lines.append(f"  {'(' + unit + ')':>11} | {sub} | {sub} | FK not converged (unc / cal)")
    rule = "  " + "-" * (11 + 2 * w + 8)
    lines.append(rule)
    rows_u = unc["rows"] + [{"label": "Overall RMS", **_overall(unc)}]
    rows_c = cal["rows"] + [{"label": "Overall RMS", **_overall(cal)}]
    for k, (ru, rc) in enumerate(zip(rows_u, rows_c, strict=True)):
        if k == len(rows_u) - 1:
            lines.append(rule)
        cells = []
        for r, off in ((ru, 0), (rc, 3)):
            vals = (r["dt_mm"], r["dtheta_deg"], r["epsilon_mm"])
            cells.append("  ".join(f"{v:6.2f} [{p:4.2f}]" for v, p in zip(vals, paper[k, off : off + 3], strict=True)))
        excl = [r.get("n_excluded", 0) for r in (ru, rc)]
        note = f" {excl[0]} / {excl[1]}" if any(excl) else ""
        lines.append(f"  {ru['label']:>11} | {cells[0]} | {cells[1]} |{note}")
    lines.append("")
    lines.append("  Full errors (not in the paper): RMS ||t_e - t_r|| (mm), RMS angle(R_e^T R_r) (deg), eps from them")
    hdr = "  ".join(f"{c:>8}" for c in ("et", "eth", "eps"))
    lines.append(f"  {'':>11} | {hdr} | {hdr}")
    for ru, rc in zip(rows_u, rows_c, strict=True):
        a = (ru["et_mm"], ru["etheta_deg"], ru["epsilon_full_mm"])
        b = (rc["et_mm"], rc["etheta_deg"], rc["epsilon_full_mm"])
        lines.append(
            f"  {ru['label']:>11} | " + "  ".join(f"{v:8.3f}" for v in a) + " | " + "  ".join(f"{v:8.3f}" for v in b)
        )
    for label, sec in (("uncalibrated", unc), ("calibrated", cal)):
        n_bad = sec["fk_not_converged"]
        if not n_bad:
            lines.append(f"  FK not converged, {label}: none of {sec['n']} poses")
            continue
        items = "; ".join(
            f"{f['displacement']:g} {unit} {np.round(f['commanded'], 2).tolist()} {f['status']} "
            f"{f['residual_mm']:.2f} ({f['least_squares_residual_mm']:.2f}) mm"
            for f in sec["fk_failures"]
        )
        text = (
            f"FK not converged, {label}: {n_bad} of {sec['n'] + n_bad} poses, left out of every RMS "
            f"(commanded, status, FK length residual (least-squares minimum from the FK end point and the seed: "
            f"no pose of that geometry has these lengths when it is above 0.01 mm)): {items}"
        )
        lines += textwrap.wrap(text, width=118, initial_indent="  ", subsequent_indent="    ")
    return lines


def _overall(sec: dict) -> dict:
    return {
        "dt_mm": sec["dt_mm"],
        "dtheta_deg": sec["dtheta_deg"],
        "epsilon_mm": sec["epsilon_mm"],
        "et_mm": sec["full"]["et_mm"],
        "etheta_deg": sec["full"]["etheta_deg"],
        "epsilon_full_mm": sec["full"]["epsilon_full_mm"],
        "n_excluded": sec["fk_not_converged"],
    }


def format_report(out: dict) -> str:
    L = _setup_lines(out)
    L.append("")
    L += _parameter_lines(out)
    L.append("")
    L += _tare_lines(out)
    unc, calib = out["uncalibrated"], out["calibrated"]
    L.append("")
    L += _fmt_table(
        "Table 3 - RMS errors, translational displacements",
        "mm",
        "T",
        unc["translation"],
        calib["translation"],
        PAPER_TABLE3,
    )
    L.append("")
    L += _fmt_table(
        "Table 4 - RMS errors, rotational displacements",
        "deg",
        "R",
        unc["rotation"],
        calib["rotation"],
        PAPER_TABLE4,
    )
    L.append("")
    L += _difference_lines(out.get("paper_differences"))
    L.append("")
    L += _models_lines(out.get("models"))
    L.append("")
    L += _regions_lines(out.get("regions"))
    sim = out["simulation"]
    if sim.get("profile", "ideal") == "ideal":
        rig_note = (
            "The simulated rig (profile ideal) has only quantization and robot noise, so the calibrated "
            "errors fall below the paper's measured ones."
        )
    else:
        rig_note = (
            f"The simulated rig is profile {sim['profile']}: {sim['profile_description']}; its values are "
            "a hypothesis fitted to the paper's numbers, not a measurement of a rig."
        )
    L.append(
        "Notes: dt = ||t_e|| - ||t_r||, dth = ||log R_e|| - ||log R_r|| (the paper's magnitude differences); "
        "eps = RMS(dt) + 100 tan(RMS(dth)) per row, as in the paper. " + rig_note
    )
    L.append(f"Done in {out['elapsed_s']:.2f} s.")
    return "\n".join(L)


def _setup_lines(out: dict) -> list[str]:
    """The report's title, simulated rig and calibration plan."""
    sim, plan = out["simulation"], out["plan"]
    L: list[str] = []
    L.append(f"stringpose reproduce-paper (seed {out['seed']})")
    L.append(
        f"Simulated rig: truth = {sim['truth']}; nominal = {sim['nominal']}; encoders quantized at "
        f"{sim['counts_per_mm']:g} counts/mm, length noise {sim['length_noise_mm']:g} mm; robot noise "
        f"{sim['robot_error_mm_rms']:g} mm / {sim['robot_error_deg_rms']:g} deg RMS."
    )
    if "errors" in sim:
        e = sim["errors"]
        text = (
            f"Error profile {sim['profile']} ({sim['profile_description']}): encoder scale errors "
            f"{[round(100 * v, 2) for v in e['encoder_scale_error']]} %, exit guide radius "
            f"{e['exit_guide_radius_mm']:g} mm, TCP offset {e['tcp_offset_mm']} mm, robot scale errors "
            f"{100 * e['robot_translation_scale_error']:.2f} % (translation) / "
            f"{100 * e['robot_rotation_scale_error']:.2f} % (rotation; by ring axis "
            f"{[round(100 * v, 2) for v in e['robot_rotation_axis_scale_error']]} % about it), registration error "
            f"{e['registration_error_mm']} mm / {e['registration_error_deg']} deg."
        )
        L += textwrap.wrap(text, width=118)
    L.append(
        f"Calibration plan: {plan['lattice_points']} lattice points x {plan['passes']} passes = {plan['n_poses']} "
        f"poses (the paper reports {plan['paper_reported_n_poses']}: a 5 mm lattice in the closed 15 mm ball "
        f"holds 123 points); rotations drawn per {plan['rotation_per']}."
    )
    return L


def _parameter_lines(out: dict) -> list[str]:
    """Table 2: each leg's recovered parameters, standard errors and truth, and the fit's summary."""
    plan = out["plan"]
    L: list[str] = []
    truth = "paper Table 2" if len(out["parameters"]) == 6 else "the simulated rig's (paper Table 2 for strings 1-6)"
    L.append(f"Table 2 - calibrated parameters (mm): recovered +- standard error, truth = {truth}")
    L.append(f"  {'Leg':<4}{'':<10}" + "".join(f"{n:>10}" for n in ("Bx", "By", "Bz", "Hx", "Hy", "Hz", "dL")))
    for p in out["parameters"]:
        rec = p["B_mm"] + p["H_mm"] + [p["dL_mm"]]
        se = p["std_errors"]["B_mm"] + p["std_errors"]["H_mm"] + [p["std_errors"]["dL_mm"]]
        tr = p["truth"]["B_mm"] + p["truth"]["H_mm"] + [p["truth"]["dL_mm"]]
        L.append(f"  {p['leg']:<4}{'recovered':<10}" + "".join(f"{v:10.2f}" for v in rec))
        L.append(f"  {'':<4}{'+- SE':<10}" + "".join(f"{v:10.2f}" for v in se))
        L.append(f"  {'':<4}{'truth':<10}" + "".join(f"{v:10.2f}" for v in tr))
        L.append(
            f"  {'':<4}{'':<10}  {p['iterations']} iterations ({p['stop_reason']}), residual RMS "
            f"{p['residual_rms_mm']:.4f} mm, cond(J) {p['condition_number']:.0f}, "
            f"max |error|/SE {np.nanmax(np.abs(p['error_over_se'])):.2f}"
        )
    cal = out["calibration"]
    L.append(
        f"  converged: {cal['converged']}; {cal['elapsed_ms']:.1f} ms for {plan['n_poses']} poses x "
        f"{len(out['parameters'])} legs. "
        "The weakest direction of every leg is B_i and H_i moving together (see gauss_newton.py)."
    )
    return L


def _tare_lines(out: dict) -> list[str]:
    """What the uncalibrated columns' tare is, and what calibrated FK reads at the nominal position."""
    unc, calib = out["uncalibrated"], out["calibrated"]
    t = unc["tare"]
    t_mm = np.round(t["nominal_reading_pose"][:3], 2).tolist()
    a_deg = np.round(np.degrees(t["nominal_reading_pose"][3:]), 3).tolist()
    text = (
        f"Tare (UNCALIBRATED columns only): uncalibrated FK at the nominal position reads t = {t_mm} mm "
        f"(|t| = {t['nominal_reading_translation_norm_mm']:.2f} mm), ZYX angles {a_deg} deg; the uncalibrated "
        "poses are reported relative to that reading. Calibrated FK at the nominal position reads |t| = "
        f"{calib['tare']['nominal_reading_translation_norm_mm']:.3f} mm (no tare)."
    )
    return textwrap.wrap(text, width=118)


def main(args: argparse.Namespace) -> int:
    out = run(
        seed=args.seed,
        noise_mm=args.noise_mm,
        robot_error_mm=args.robot_error_mm,
        robot_error_deg=args.robot_error_deg,
        rotation_per=args.rotation_per,
        profile=args.profile,
        geometry=args.geometry,
    )
    if args.json:
        sys.stdout.write(json.dumps(out) + "\n")
    else:
        sys.stdout.write(format_report(out) + "\n")
    return 0 if out["calibration"]["converged"] else 1


__all__ = [
    "run",
    "format_report",
    "configure",
    "main",
    "paper_differences",
    "rig_errors",
    "PAPER_TABLE3",
    "PAPER_TABLE4",
    "N_LEGS",
]
