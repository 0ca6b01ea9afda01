"""Fit the rig error model (stringpose.rig.errors) to the paper's Tables 3 and 4, shell by shell.

The unknowns are the sources' values: six encoder scale errors (%), the string exit guide radius (mm), the TCP
offset (3, mm), the robot's translation and rotation scale errors (%), and the robot noise (mm, deg). For a
candidate, the paper's experiment runs on the emulated rig (stringpose.calibration.paper_budget: the same plan,
calibration and test poses as ``stringpose reproduce-paper``) once per seed of ``--seeds`` (default 0), and the
residual vector is ours - paper for the four columns dt and dtheta, uncalibrated and calibrated, of the 10 shells
of both tables, each divided by the issue's target (0.05 mm, 0.02 deg), "ours" the MEAN over the seeds of each
shell's column. The mean, not the median: the fit stands for what the experiment gives in expectation, and the mean
over seeds of a shell's squared residual is (mean - paper)^2 plus the seeds' spread, so fitting the mean fits the
per-seed figures on average; the median of a few seeds jumps from one seed's draw to another's as the values move,
a second step function on top of the counts' quantization. ``--max-wall-s`` caps the fit's wall time (the best
evaluation so far is reported). scipy's least_squares (trust region, finite differences) minimises it from a
few starts; the best is printed as a RigErrorModel literal to paste into rig/errors.py (PAPER_BUDGET).

``--calibrated-weight`` weighs the calibrated columns against the uncalibrated ones (1: equal). The uncalibrated
columns are dominated by the fixed difference between Table 1 and Table 2, which no error source removes, so
they are hard to match; see docs/accuracy.md.

Figures: the RMS over the 20 shells of |ours - paper| per column, per seed and over the seeds (mean, worst), the
RMS of the mean column, and the largest spread of one shell across the seeds (standard deviation), for the fitted
profile, the shipped one and the ideal twin evaluated in the same run (the baseline); the ratio fitted / ideal.
(noise_10um: robot noise in units of 0.01 mm, noise_mdeg in 0.001 deg, so that one step size suits every value.)
Prints ONE JSON object as its last line.
Usage: .venv/bin/python bench/fit_paper_budget.py [--starts 3] [--max-evals 400] [--seeds 0,1,2,3,4]
       [--max-wall-s 1200]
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


SEEDS: tuple[int, ...] = (0,)  # set by main (--seeds): the experiment runs once per seed, its columns averaged


def mean_columns(model: RigErrorModel, seeds: tuple[int, ...] | None = None) -> dict[str, dict]:
    """The experiment's columns per shell averaged over ``seeds`` (the mean: see the module docstring). A shell
    whose value is NaN on a seed (every pose's FK failed) is NaN in the mean, so the fit sees it as a miss."""
    runs = [pb.simulated_columns(model, seed=s) for s in (SEEDS if seeds is None else seeds)]
    out: dict[str, dict] = {}
    for kind in runs[0]:
        out[kind] = {}
        for name in runs[0][kind]:
            stacked = np.stack([np.asarray(r[kind][name], dtype=float) for r in runs])
            out[kind][name] = stacked.mean(axis=0)
    return out


class WallTimeExceeded(Exception):
    """Raised from the residual once the fit's wall-time cap has passed; the best evaluation so far is kept."""


class _Tracker:
    """The best (lowest cost) evaluation seen, and the wall-time cap every evaluation checks first."""

    def __init__(self, deadline_s: float) -> None:
        self.deadline = time.perf_counter() + deadline_s if deadline_s > 0 else float("inf")
        self.best_x: np.ndarray | None = None
        self.best_cost = float("inf")
        self.evaluations = 0

    def residual(self, x: np.ndarray, calibrated_weight: float) -> np.ndarray:
        if time.perf_counter() > self.deadline:
            raise WallTimeExceeded
        r = residual_vector(model_from_vector(x), calibrated_weight)
        self.evaluations += 1
        cost = 0.5 * float(r @ r)
        if cost < self.best_cost:
            self.best_cost, self.best_x = cost, np.array(x, dtype=float)
        return r


TRACKER = _Tracker(0.0)


def residual_vector(model: RigErrorModel, calibrated_weight: float) -> np.ndarray:
    res = pb.residuals(mean_columns(model))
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
        "--seeds",
        default="0",
        help="the experiment's seeds, comma-separated (0): the residual is the mean over them of each shell's "
        "column minus the paper's; each evaluation runs the experiment once per seed",
    )
    ap.add_argument(
        "--max-wall-s",
        type=float,
        default=0.0,
        help="wall-time cap of the fit in seconds (0: none); once passed, the best evaluation so far is reported",
    )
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


class _Fit:
    """What a fit ends with: its values and cost (least_squares' result, or the best evaluation when the wall-time
    cap stopped it)."""

    def __init__(self, x: np.ndarray, cost: float, nfev: int, evaluations: int, capped: bool = False) -> None:
        # nfev: least_squares' own count (its steps, without the finite differences); evaluations: all of them
        self.x, self.cost, self.nfev, self.evaluations, self.capped = x, cost, nfev, evaluations, capped


def _least_squares(args: argparse.Namespace, x0: np.ndarray, diff_step: float) -> _Fit:
    """One least_squares run from ``x0``; stopped by the wall-time cap, the best evaluation seen so far."""
    before = TRACKER.evaluations
    try:
        fit = least_squares(
            lambda x: TRACKER.residual(x, args.calibrated_weight),
            x0,
            bounds=(LOWER, UPPER),
            x_scale=X_SCALE,
            diff_step=diff_step,
            max_nfev=args.max_evals,
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-12,
        )
    except WallTimeExceeded:
        assert TRACKER.best_x is not None
        return _Fit(TRACKER.best_x, TRACKER.best_cost, 0, TRACKER.evaluations - before, capped=True)
    return _Fit(fit.x, float(fit.cost), int(fit.nfev), TRACKER.evaluations - before)


def _best_fit(args: argparse.Namespace, x0s: list[np.ndarray]) -> _Fit:
    """least_squares from every start, the best polished with the coarser step -> the best result. The wall-time
    cap (--max-wall-s) ends the run early with the best evaluation so far."""
    best: _Fit | None = None
    for k, x0 in enumerate(x0s):
        fit = _least_squares(args, x0, args.diff_step)
        steps = "the wall-time cap: the best evaluation so far" if fit.capped else f"{fit.nfev} steps"
        print(f"start {k}: cost {fit.cost:.3f} after {fit.evaluations} evaluations ({steps})", flush=True)
        if best is None or fit.cost < best.cost:
            best = fit
        if fit.capped:
            return best
    assert best is not None
    if args.refine_diff_step > 0:  # polish the best start with a coarser step (the quantization steps)
        fit = _least_squares(args, best.x, args.refine_diff_step)
        print(f"refined: cost {fit.cost:.3f} after {fit.evaluations} evaluations ({fit.nfev} steps)", flush=True)
        if fit.cost < best.cost:
            best = fit
    return best


def seed_figures(model: RigErrorModel) -> dict:
    """The four RMS figures over the 20 shells per seed of SEEDS, their mean and worst over the seeds, the RMS of
    the mean column (what the fit minimises) and the spread of each shell across the seeds (standard deviation
    per shell and column, its largest over the shells)."""
    runs = {s: pb.simulated_columns(model, seed=s) for s in SEEDS}
    per_seed = {s: pb.rms_differences(c)["both_tables"] for s, c in runs.items()}
    names = [name for name, _ in pb.COLUMNS]
    spread = {}
    for name in names:
        stacked = np.stack([np.concatenate([runs[s][k][name] for k in ("translation", "rotation")]) for s in SEEDS])
        spread[name] = float(np.nanmax(stacked.std(axis=0, ddof=1))) if len(SEEDS) > 1 else 0.0
    return {
        "per_seed": {str(s): v for s, v in per_seed.items()},
        "mean_over_seeds": {n: float(np.mean([per_seed[s][n] for s in SEEDS])) for n in names},
        "worst_over_seeds": {n: float(np.max([per_seed[s][n] for s in SEEDS])) for n in names},
        "rms_of_mean_column": pb.rms_differences(mean_columns(model))["both_tables"],
        "largest_shell_spread_over_seeds": spread,
    }


def _print_figures(label: str, fig: dict) -> None:
    for s, v in fig["per_seed"].items():
        print(f"  {label:>8} seed {s}: " + " ".join(f"{k} {x:.4f}" for k, x in v.items()))
    for key in ("mean_over_seeds", "worst_over_seeds", "rms_of_mean_column", "largest_shell_spread_over_seeds"):
        print(f"  {label:>8} {key}: " + " ".join(f"{k} {x:.4f}" for k, x in fig[key].items()))


def _report(best: _Fit, x0s: list[np.ndarray], t0: float) -> dict:
    """Print the fitted values and residuals; the JSON summary of the fit against the ideal and shipped profiles,
    per seed and over the seeds."""
    model = model_from_vector(best.x)
    figures = {"fitted": seed_figures(model), "shipped": seed_figures(PAPER_BUDGET), "ideal": seed_figures(IDEAL)}
    res = pb.residuals(mean_columns(model))
    print("fitted values:")
    for n, v in zip(NAMES, best.x, strict=True):
        print(f"  {n:>14} {v:9.4f}")
    print("RigErrorModel literal:", repr(model))
    print(f"per shell, ours (mean over seeds {list(SEEDS)}) - paper (fitted):")
    for kind in res:
        for name, v in res[kind].items():
            print(f"  {kind:>11} {name:>8} " + " ".join(f"{x:+6.3f}" for x in v))
    print("RMS over the 20 shells |ours - paper|:")
    for label, fig in figures.items():
        _print_figures(label, fig)
    fitted, ideal = figures["fitted"]["mean_over_seeds"], figures["ideal"]["mean_over_seeds"]
    return {
        "seeds": list(SEEDS),
        "fitted_values": dict(zip(NAMES, best.x.tolist(), strict=True)),
        "cost": best.cost,
        "stopped_by_wall_time_cap": best.capped,
        "figures": figures,
        "ratio_fitted_over_ideal_mean_over_seeds": {k: fitted[k] / ideal[k] for k in ideal},
        "residuals_per_shell_of_mean": {k: {n: v.tolist() for n, v in cols.items()} for k, cols in res.items()},
        "meets_target_on_mean_over_seeds": {k: v <= pb.TARGET_RMS[k.split("_")[0]] for k, v in fitted.items()},
        "starts": len(x0s),
        "evaluations": TRACKER.evaluations,
        "elapsed_s": time.perf_counter() - t0,
    }


def main() -> int:
    global SEEDS, TRACKER
    args = _parse_args()
    _configure(args)
    SEEDS = tuple(int(v) for v in args.seeds.split(",") if v.strip())
    if not SEEDS:
        raise SystemExit("--seeds: give at least one seed, e.g. 0,1,2,3,4")
    TRACKER = _Tracker(args.max_wall_s)
    t0 = time.perf_counter()
    x0s = _starts(args)
    best = _best_fit(args, x0s)
    print(json.dumps(_report(best, x0s, t0)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
