"""Fit the rig error model (stringpose.rig.errors) to the paper's Tables 3 and 4, shell by shell.

The unknowns are the sources' values: six encoder scale errors (%), the string exit guide radius (mm), the TCP
offset (3, mm), the robot's translation and rotation scale errors (%), and the robot noise (mm, deg). For a
candidate, the paper's experiment runs on the emulated rig (stringpose.calibration.paper_budget: the same plan,
calibration and test poses as ``stringpose reproduce-paper``, seed 0) and the residual vector is ours - paper for
the four columns dt and dtheta, uncalibrated and calibrated, of the 10 shells of both tables, each divided by the
issue's target (0.05 mm, 0.02 deg). scipy's least_squares (trust region, finite differences) minimises it from a
few starts; the best is printed as a RigErrorModel literal to paste into rig/errors.py (PAPER_BUDGET).

``--calibrated-weight`` weighs the calibrated columns against the uncalibrated ones (1: equal). The uncalibrated
columns are dominated by the fixed difference between Table 1 and Table 2, which no error source removes, so
they are hard to match; see docs/accuracy.md.

Figures: the RMS over shells of |ours - paper| per column, for the fitted profile and for the ideal twin fitted
in the same run (the baseline); their ratio. (noise_10um: robot noise in units of 0.01 mm, noise_mdeg in
0.001 deg, so that one step size suits every value.) Prints ONE JSON object as its last line.
Usage: .venv/bin/python bench/fit_paper_budget.py [--starts 3] [--max-evals 400]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "service"))

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

from stringpose.calibration import paper_budget as pb  # noqa: E402
from stringpose.rig.errors import IDEAL, PAPER_BUDGET, RigErrorModel  # noqa: E402

NAMES = (
    "s1_pct",
    "s2_pct",
    "s3_pct",
    "s4_pct",
    "s5_pct",
    "s6_pct",
    "exit_r_mm",
    "tcp_x_mm",
    "tcp_y_mm",
    "tcp_z_mm",
    "robot_kt_pct",
    "robot_kr_pct",
    "noise_10um",
    "noise_mdeg",
)
LOWER = np.array([-8.0] * 6 + [0.0, -40.0, -40.0, -40.0, -10.0, -10.0, 0.0, 0.0])
UPPER = np.array([8.0] * 6 + [15.0, 40.0, 40.0, 40.0, 10.0, 10.0, 40.0, 100.0])
X_SCALE = np.array([1.0] * 6 + [1.0, 5.0, 5.0, 5.0, 1.0, 1.0, 5.0, 10.0])
# --with-registration: the robot-to-ring registration error as 6 more unknowns (mm; centidegrees, ZYX)
REGISTRATION_NAMES = ("reg_x_mm", "reg_y_mm", "reg_z_mm", "reg_az_cdeg", "reg_ay_cdeg", "reg_ax_cdeg")
REGISTRATION_BOUND = np.array([3.0, 3.0, 3.0, 50.0, 50.0, 50.0])
REGISTRATION_X_SCALE = np.array([0.5, 0.5, 0.5, 10.0, 10.0, 10.0])
# --with-rotation-axes: the robot's rotation scale per ring axis about its mean k_r, a_x and a_y (%; a_z = -a_x - a_y)
AXES_NAMES = ("robot_ax_pct", "robot_ay_pct")
AXES_BOUND = np.array([5.0, 5.0])
AXES_X_SCALE = np.array([1.0, 1.0])
WITH_REGISTRATION = False  # set by main: where the vector's optional parts sit


def _optional(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vector's registration (6) and rotation-axis (2) parts, zeros where not fitted."""
    k = 14
    reg = x[k : k + 6] if WITH_REGISTRATION else np.zeros(6)
    k += 6 if WITH_REGISTRATION else 0
    axes = x[k : k + 2] if x.size >= k + 2 else np.zeros(2)
    return reg, axes


def model_from_vector(x: np.ndarray) -> RigErrorModel:
    reg, axes = _optional(x)
    ax, ay = float(axes[0]) / 100.0, float(axes[1]) / 100.0
    return RigErrorModel(
        robot_rotation_axis_scale_error=(ax, ay, -(ax + ay)),
        registration_error_mm=(float(reg[0]), float(reg[1]), float(reg[2])),
        registration_error_deg=(float(reg[3]) / 100.0, float(reg[4]) / 100.0, float(reg[5]) / 100.0),
        encoder_scale_error=tuple(float(v) / 100.0 for v in x[0:6]),
        exit_guide_radius_mm=float(x[6]),
        tcp_offset_mm=(float(x[7]), float(x[8]), float(x[9])),
        robot_translation_scale_error=float(x[10]) / 100.0,
        robot_rotation_scale_error=float(x[11]) / 100.0,
        robot_noise_mm=float(x[12]) / 100.0,
        robot_noise_deg=float(x[13]) / 1000.0,
    )


def vector_from_model(m: RigErrorModel, with_registration: bool = False, with_axes: bool = False) -> np.ndarray:
    reg = [*m.registration_error_mm, *(100.0 * v for v in m.registration_error_deg)] if with_registration else []
    axes = [100.0 * v for v in m.robot_rotation_axis_scale_error[:2]] if with_axes else []
    return np.array(
        [100.0 * v for v in m.encoder_scale_error]
        + [m.exit_guide_radius_mm, *m.tcp_offset_mm]
        + [100.0 * m.robot_translation_scale_error, 100.0 * m.robot_rotation_scale_error]
        + [100.0 * m.robot_noise_mm, 1000.0 * m.robot_noise_deg]
        + reg
        + axes
    )


def residual_vector(model: RigErrorModel, calibrated_weight: float) -> np.ndarray:
    res = pb.residuals(pb.simulated_columns(model))
    parts = []
    for kind in ("translation", "rotation"):
        for name, _ in pb.COLUMNS:
            w = calibrated_weight if name.endswith("_cal") else 1.0
            target = pb.TARGET_RMS[name.split("_")[0]]
            r = np.nan_to_num(res[kind][name], nan=10.0 * target)
            parts.append(w * r / target)
    return np.concatenate(parts)


def _parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=3, help="random starts besides the zero start (3)")
    ap.add_argument("--max-evals", type=int, default=400, help="function evaluations per start (400)")
    ap.add_argument("--calibrated-weight", type=float, default=1.0)
    ap.add_argument("--start", default="", help="a JSON list of the 14 values to start from (e.g. the shipped fit)")
    ap.add_argument(
        "--diff-step",
        type=float,
        default=0.05,
        help="relative finite-difference step (0.05): the counts' quantization makes the residuals "
        "step functions of the values, so small steps see only the steps",
    )
    ap.add_argument(
        "--robot-scale-bound-pct",
        type=float,
        default=10.0,
        help="bound on the robot's scale errors, %% (10; 1 is nearer a UR3, and fits the tables worse: with a "
        "loose bound the fit trades a common encoder scale against the robot's, docs/accuracy.md)",
    )
    ap.add_argument("--from-shipped", action="store_true", help="also start from the shipped paper-budget values")
    ap.add_argument("--refine-diff-step", type=float, default=0.1, help="step of the final polish (0.1; 0: none)")
    ap.add_argument("--max-exit-radius-mm", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=0, help="seed of the random starts (0)")
    ap.add_argument(
        "--with-registration",
        action="store_true",
        help="also fit a robot-to-ring registration error (6 values; a calibration absorbs it, so it acts on the "
        "uncalibrated columns only)",
    )
    ap.add_argument(
        "--with-rotation-axes",
        action="store_true",
        help="also fit the robot's rotation scale per ring axis about its mean (2 values; rig/errors.py "
        "robot_rotation_axis_scale_error): the part of the rotation error a calibration cannot absorb",
    )
    return ap.parse_args()


def _configure(args: argparse.Namespace) -> None:
    """The unknowns' names, bounds and scales for the options given (module globals)."""
    global LOWER, UPPER, X_SCALE, NAMES, WITH_REGISTRATION
    WITH_REGISTRATION = args.with_registration
    if args.with_registration:
        LOWER = np.concatenate([LOWER, -REGISTRATION_BOUND])
        UPPER = np.concatenate([UPPER, REGISTRATION_BOUND])
        X_SCALE = np.concatenate([X_SCALE, REGISTRATION_X_SCALE])
        NAMES = NAMES + REGISTRATION_NAMES
    if args.with_rotation_axes:
        LOWER = np.concatenate([LOWER, -AXES_BOUND])
        UPPER = np.concatenate([UPPER, AXES_BOUND])
        X_SCALE = np.concatenate([X_SCALE, AXES_X_SCALE])
        NAMES = NAMES + AXES_NAMES
    LOWER[10:12], UPPER[10:12] = -args.robot_scale_bound_pct, args.robot_scale_bound_pct
    LOWER[6], UPPER[6] = 0.0, args.max_exit_radius_mm


def _starts(args: argparse.Namespace) -> list[np.ndarray]:
    """The start vectors: the given one, the shipped values, the zero start and the random ones."""
    rng = np.random.default_rng(args.seed)
    x0s = [np.array([0.0] * 6 + [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 20.0] + [0.0] * (len(NAMES) - 14))]
    if args.from_shipped:
        shipped = vector_from_model(PAPER_BUDGET, args.with_registration, args.with_rotation_axes)
        x0s.insert(0, np.clip(shipped, LOWER, UPPER))
    if args.start:
        x0s.insert(0, np.clip(np.array(json.loads(args.start), dtype=float), LOWER, UPPER))
    for _ in range(args.starts):
        x = np.concatenate(
            [
                rng.normal(0, 3, 6),
                [rng.uniform(0, 5)],
                rng.normal(0, 10, 3),
                rng.uniform(-1, 1, 2) * args.robot_scale_bound_pct,
                rng.uniform(5, 15, 1),
                rng.uniform(10, 40, 1),
                rng.uniform(-0.5, 0.5, len(NAMES) - 14) * UPPER[14:],
            ]
        )
        x0s.append(np.clip(x, LOWER + 1e-6, UPPER - 1e-6))
    return x0s


def _best_fit(args: argparse.Namespace, x0s: list[np.ndarray]):
    """least_squares from every start, the best polished with the coarser step -> the best result."""
    best = None
    for k, x0 in enumerate(x0s):
        fit = least_squares(
            lambda x: residual_vector(model_from_vector(x), args.calibrated_weight),
            x0,
            bounds=(LOWER, UPPER),
            x_scale=X_SCALE,
            diff_step=args.diff_step,
            max_nfev=args.max_evals,
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-12,
        )
        print(f"start {k}: cost {fit.cost:.3f} after {fit.nfev} evaluations", flush=True)
        if best is None or fit.cost < best.cost:
            best = fit
    assert best is not None
    if args.refine_diff_step > 0:  # polish the best start with a coarser step (the quantization steps)
        fit = least_squares(
            lambda x: residual_vector(model_from_vector(x), args.calibrated_weight),
            best.x,
            bounds=(LOWER, UPPER),
            x_scale=X_SCALE,
            diff_step=args.refine_diff_step,
            max_nfev=args.max_evals,
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-12,
        )
        print(f"refined: cost {fit.cost:.3f} after {fit.nfev} evaluations", flush=True)
        if fit.cost < best.cost:
            best = fit
    return best


def _report(best, x0s: list[np.ndarray], t0: float) -> dict:
    """Print the fitted values and residuals; the JSON summary of the fit against the ideal and shipped profiles."""
    model = model_from_vector(best.x)
    fitted = pb.rms_differences(pb.simulated_columns(model))
    ideal = pb.rms_differences(pb.simulated_columns(IDEAL))
    shipped = pb.rms_differences(pb.simulated_columns(PAPER_BUDGET))
    res = pb.residuals(pb.simulated_columns(model))
    print("fitted values:")
    for n, v in zip(NAMES, best.x, strict=True):
        print(f"  {n:>14} {v:9.4f}")
    print("RigErrorModel literal:", repr(model))
    print("per shell, ours - paper (fitted):")
    for kind in res:
        for name, v in res[kind].items():
            print(f"  {kind:>11} {name:>8} " + " ".join(f"{x:+6.3f}" for x in v))
    print(
        "RMS over the 20 shells |ours - paper|: fitted",
        {k: round(v, 4) for k, v in fitted["both_tables"].items()},
        "ideal",
        {k: round(v, 4) for k, v in ideal["both_tables"].items()},
    )
    out = {
        "fitted_values": dict(zip(NAMES, best.x.tolist(), strict=True)),
        "fitted_rms_over_shells": fitted,
        "ideal_rms_over_shells": ideal,
        "shipped_paper_budget_rms_over_shells": shipped,
        "ratio_fitted_over_ideal": {
            k: fitted["both_tables"][k] / ideal["both_tables"][k] for k in ideal["both_tables"]
        },
        "residuals_per_shell": {k: {n: v.tolist() for n, v in cols.items()} for k, cols in res.items()},
        "starts": len(x0s),
        "elapsed_s": time.perf_counter() - t0,
    }
    return out


def main() -> int:
    args = _parse_args()
    _configure(args)
    t0 = time.perf_counter()
    x0s = _starts(args)
    best = _best_fit(args, x0s)
    print(json.dumps(_report(best, x0s, t0)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
