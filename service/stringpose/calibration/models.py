"""Calibration models beyond the paper's 7 parameters per leg, and choosing between them on held-out data.

Models (``CalibrationModel``):

* ``paper``: the paper's per-leg [B_i (3), H_i (3), dL_i] (gauss_newton.py; the default everywhere);
* ``paper+scale``: the same plus a length scale k_i per leg: the geometric length is k_i L_ij + dL_i, L_ij the
  raw reading (mm). k_i = 1 / (1 + s_i) undoes an encoder whose true counts per mm are (1 + s_i) times the 60
  the reading assumes (rig/errors.py ``encoder_scale_error``); string stretch proportional to the extracted length
  looks the same. Residual and Jacobian per leg (n x 8):

      f_ij = k_i L_ij + dL_i - ||R_j H_i + t_j - B_i||,   J row = [u^T, -u^T R_j, 1, L_ij],  u = P / ||P||

  k_i and dL_i are strongly correlated (the readings vary by about +-15 mm around some 40 mm): the report gives
  their correlation and the condition number, and the fit is refused, with the weak direction named, when the
  poses cannot separate them (``max_condition``).

Next to free B_i and H_i a robot-to-ring registration E applied to every pose (||E X H_i - B_i|| =
||X H_i - E^-1 B_i||: moving all six B_i rigidly is the same fit) and a TCP offset C (||X C H_i - B_i|| =
||X H_i' - B_i||, H_i' = C H_i) are exact gauge freedoms: the calibrated geometry absorbs them, and the poses it
reports are in the robot's frames. They are fitted by the fixed-attachment models of registration_models.py
instead (``offsets`` [+registration] [+tcp] [+scale]: B_i and H_i held at the initial geometry's, a previous
calibration's; the gauge is fixed by holding them).

Selection (``select_model``): each model is fitted on the same seeded training split and scored on the held-out
poses by the joint-space residual RMS (mm). Among the models whose held-out squared residuals are not larger
than the best model's by more than ``z`` standard errors of the paired mean difference, the one with the fewest
parameters is chosen (a parameter the held-out data does not ask for is not added; for two nested models this is
"the larger only when it is better by more than z SE"). The training residual is reported but never decides. A
model the poses cannot determine is refused (its reason reported) and the others still compete.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..kinematics.geometry import N_LEGS, Geometry
from . import registration_models as fixed
from .gauss_newton import (
    CalibrationInputError,
    GaussNewtonOptions,
    _checked_arrays,
    _checked_spreads,
    holdout_split,
    leg_residuals_from_params,
)

FREE_ATTACHMENT_MODELS = ("paper", "paper+scale")
FIXED_ATTACHMENT_MODELS = fixed.fixed_attachment_models()
MODELS = FREE_ATTACHMENT_MODELS + FIXED_ATTACHMENT_MODELS
PARAM_NAMES_BY_MODEL = {
    "paper": ("Bx", "By", "Bz", "Hx", "Hy", "Hz", "dL"),
    "paper+scale": ("Bx", "By", "Bz", "Hx", "Hy", "Hz", "dL", "k"),
}


def checked_model(name: str) -> str:
    if name not in MODELS:
        raise CalibrationInputError(
            f"unknown calibration model {name!r}; known: {', '.join(MODELS)} (a registration or TCP offset is "
            "fitted only with the attachment points fixed: the 'offsets+...' models)"
        )
    return name


def is_fixed_attachment(model: str) -> bool:
    """The model holds B_i and H_i at the initial geometry's (registration_models.py)."""
    return fixed.model_terms(model) is not None


def n_parameters(model: str) -> int:
    """Parameters the model fits over all legs."""
    checked_model(model)
    if is_fixed_attachment(model):
        return len(fixed.parameter_names(model))
    return N_LEGS * len(PARAM_NAMES_BY_MODEL[model])


@dataclass(frozen=True)
class ModelFit:
    """One model fitted to one dataset.

    model: its name; params (6, p) per leg in PARAM_NAMES_BY_MODEL[model] order (mm; k dimensionless);
    std_errors (6, p); correlation (6, p, p); condition_number (6,) of each leg's J at the solution;
    weakest_direction (6, p); residual_rms_mm (6,) on the poses it was fitted to; converged; iterations (6,)
    """

    model: str
    params: np.ndarray
    std_errors: np.ndarray
    correlation: np.ndarray
    condition_number: np.ndarray
    weakest_direction: np.ndarray
    residual_rms_mm: np.ndarray
    converged: bool
    iterations: np.ndarray
    n_poses: int
    elapsed_ms: float

    @property
    def geometry(self) -> Geometry:
        k = self.length_scale if self.params.shape[1] > 7 else None
        return Geometry.from_params(self.params[:, 0:7], name=f"calibration-{self.model}", length_scale=k)

    @property
    def length_scale(self) -> np.ndarray:
        """(6,) k_i (ones for the paper's model)."""
        return self.params[:, 7].copy() if self.params.shape[1] > 7 else np.ones(N_LEGS)

    def residuals_mm(self, lengths_raw_mm: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(6, n) f_ij on other data (e.g. held out)."""
        from ..kinematics.rotations import matrix_from_euler_zyx

        L = np.asarray(lengths_raw_mm, dtype=float)
        X = np.asarray(poses, dtype=float)
        f, _ = leg_residuals_from_params(
            self.params[:, 0:7], L * self.length_scale[None, :], matrix_from_euler_zyx(X[:, 3:6]), X[:, 0:3]
        )
        return f

    def to_dict(self) -> dict:
        names = PARAM_NAMES_BY_MODEL[self.model]
        return {
            "model": self.model,
            "parameter_names": list(names),
            "params": self.params.tolist(),
            "std_errors": self.std_errors.tolist(),
            "correlation": self.correlation.tolist(),
            "condition_number": self.condition_number.tolist(),
            "weakest_direction": [dict(zip(names, w.tolist(), strict=True)) for w in self.weakest_direction],
            "residual_rms_mm": self.residual_rms_mm.tolist(),
            "converged": self.converged,
            "iterations": self.iterations.tolist(),
            "n_poses": self.n_poses,
            "length_scale": self.length_scale.tolist(),
        }


def _jacobians(P: np.ndarray, rotations: np.ndarray, L: np.ndarray, n_params: int) -> np.ndarray:
    U = P / np.linalg.norm(P, axis=-1, keepdims=True)
    J = np.empty((N_LEGS, P.shape[1], n_params))
    J[..., 0:3] = U
    J[..., 3:6] = -np.einsum("ija,jab->ijb", U, rotations)
    J[..., 6] = 1.0
    if n_params > 7:
        J[..., 7] = L.T
    return J


def _residuals(theta: np.ndarray, L: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k = theta[:, 7] if theta.shape[1] > 7 else np.ones(N_LEGS)
    return leg_residuals_from_params(theta[:, 0:7], L * k[None, :], R, t)


def fit_model(
    model: str,
    lengths_raw_mm: np.ndarray,
    poses: np.ndarray,
    initial: Geometry,
    options: GaussNewtonOptions | None = None,
) -> ModelFit:
    """Gauss-Newton for one model from ``initial`` (dL = 0, k = 1), the paper's stopping rule per leg.

    Raises CalibrationInputError for bad input (as gauss_newton.calibrate) and when a leg's Jacobian at the
    solution has a condition number above ``options.max_condition``: the message names that leg's weakest
    parameter combination. A fixed-attachment model (``offsets+...``) is fitted by registration_models.py
    (a ``FixedAttachmentFit``, the same interface for selection and reports)."""
    checked_model(model)
    if is_fixed_attachment(model):
        return fixed.fit_fixed_attachment_model(model, lengths_raw_mm, poses, initial, options)  # type: ignore[return-value]
    opts = options or GaussNewtonOptions()
    t0 = time.perf_counter()
    L, X = _checked_arrays(lengths_raw_mm, poses, opts)
    R, t, _, _ = _checked_spreads(X, opts)
    names = PARAM_NAMES_BY_MODEL[model]
    p = len(names)
    n = L.shape[0]
    theta = np.zeros((N_LEGS, p))
    theta[:, 0:6] = initial.params[:, 0:6]
    if p > 7:
        theta[:, 7] = 1.0
    f, P = _residuals(theta, L, R, t)
    cost = np.einsum("ij,ij->i", f, f)
    if np.sqrt(cost.max() / n) > opts.max_initial_residual_mm:
        raise CalibrationInputError(
            f"at the initial geometry a leg misses the poses by {np.sqrt(cost.max() / n):.3g} mm RMS (limit "
            f"{opts.max_initial_residual_mm} mm): check units (mm, rad), the homing offsets and the leg order"
        )
    theta, P, cost, iterations, converged = _gauss_newton_legs(theta, f, P, cost, L, R, t, opts)
    se, corr, cond, weak = _uncertainty(_jacobians(P, R, L, p), cost, n)
    _check_determined(model, names, cond, weak, opts)
    return ModelFit(
        model=model,
        params=theta,
        std_errors=se,
        correlation=corr,
        condition_number=cond,
        weakest_direction=weak,
        residual_rms_mm=np.sqrt(cost / n),
        converged=bool(converged.all()),
        iterations=iterations,
        n_poses=n,
        elapsed_ms=(time.perf_counter() - t0) * 1e3,
    )


def _gauss_newton_legs(theta, f, P, cost, L, R, t, opts: GaussNewtonOptions):
    """Gauss-Newton steps for every leg still active, each stopped by the paper's rule (cost below the floor, or
    its relative change below ``rel_cost_tol``) or the iteration limit -> (theta, P, cost, iterations,
    converged)."""
    n, p = L.shape[0], theta.shape[1]
    active = np.ones(N_LEGS, dtype=bool)
    iterations = np.zeros(N_LEGS, dtype=int)
    converged = np.zeros(N_LEGS, dtype=bool)
    floor = n * opts.residual_floor_mm**2
    while active.any():
        J = _jacobians(P, R, L, p)
        # solve through the SVD of the column-scaled J: k's column (~40 mm) and dL's (1) differ in size
        d = np.zeros_like(theta)
        for i in np.flatnonzero(active):
            s = np.linalg.norm(J[i], axis=0)
            step, *_ = np.linalg.lstsq(J[i] / s, -f[i], rcond=None)
            d[i] = step / s
        theta = theta + d
        f_new, P = _residuals(theta, L, R, t)
        cost_new = np.einsum("ij,ij->i", f_new, f_new)
        for i in np.flatnonzero(active):
            iterations[i] += 1
            if cost_new[i] <= floor or abs(cost_new[i] - cost[i]) <= opts.rel_cost_tol * cost[i]:
                active[i] = False
                converged[i] = bool(np.isfinite(cost_new[i]))
            elif iterations[i] >= opts.max_iterations or not np.isfinite(cost_new[i]):
                active[i] = False
        f, cost = f_new, cost_new
    return theta, P, cost, iterations, converged


def _uncertainty(J: np.ndarray, cost: np.ndarray, n: int):
    """Per leg, from the Jacobian at the solution (column-scaled SVD) -> (standard errors, correlation,
    condition number, unit weakest direction with its largest component positive)."""
    p = J.shape[2]
    se = np.empty((N_LEGS, p))
    corr = np.empty((N_LEGS, p, p))
    cond = np.empty(N_LEGS)
    weak = np.empty((N_LEGS, p))
    sigma2 = cost / max(n - p, 1)
    for i in range(N_LEGS):
        s = np.linalg.norm(J[i], axis=0)
        _, sv, vt = np.linalg.svd(J[i] / s, full_matrices=False)
        cond[i] = sv[0] / max(sv[-1], 1e-300)
        w = vt[-1] / s
        w = w / np.linalg.norm(w)
        weak[i] = w * (1.0 if w[np.argmax(np.abs(w))] > 0 else -1.0)
        cov = sigma2[i] * ((vt.T / sv**2) @ vt) / np.outer(s, s)
        se[i] = np.sqrt(np.maximum(np.diag(cov), 0.0))
        dd = np.where(se[i] > 0, se[i], 1.0)
        corr[i] = cov / np.outer(dd, dd)
    return se, corr, cond, weak


def _check_determined(model: str, names, cond: np.ndarray, weak: np.ndarray, opts: GaussNewtonOptions) -> None:
    """CalibrationInputError naming the worst leg's weakest parameter combination when its condition number is
    above ``opts.max_condition``."""
    worst = int(np.argmax(cond))
    if cond[worst] > opts.max_condition:
        top = np.argsort(-np.abs(weak[worst]))[:3]
        combo = " + ".join(f"{weak[worst][j]:+.2f} {names[j]}" for j in top)
        raise CalibrationInputError(
            f"model {model!r}: leg {worst + 1}'s parameters are not determined by these poses (condition number "
            f"{cond[worst]:.3g} > {opts.max_condition:.3g}); the weak direction is {combo}: spread the poses "
            "further in translation and rotation, or use a smaller model"
        )


@dataclass(frozen=True)
class ModelScore:
    """A model's fit on the training split and its held-out residual RMS (mm: per leg and over all legs)."""

    fit: ModelFit
    heldout_rms_mm: float
    heldout_rms_per_leg_mm: np.ndarray
    heldout_sq: np.ndarray = field(repr=False)  # (n_heldout,) sum over legs of f^2 per held-out pose

    def to_dict(self) -> dict:
        return {
            **self.fit.to_dict(),
            "heldout_rms_mm": self.heldout_rms_mm,
            "heldout_rms_per_leg_mm": self.heldout_rms_per_leg_mm.tolist(),
            "training_rms_mm": float(np.sqrt(np.mean(self.fit.residual_rms_mm**2))),
            "geometry": self.fit.geometry.to_dict(),  # what the core would get were this model stored
        }


@dataclass(frozen=True)
class ModelSelection:
    """The scores of every model tried, the ones refused (model -> why) and the one the held-out data supports."""

    scores: dict[str, ModelScore]
    chosen: str
    reason: str
    n_train: int
    n_heldout: int
    refused: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "chosen": self.chosen,
            "reason": self.reason,
            "rule": "the fewest parameters among the models whose held-out squared residuals are within z standard "
            "errors of the best model's",
            "n_train": self.n_train,
            "n_heldout": self.n_heldout,
            "models": {k: v.to_dict() for k, v in self.scores.items()},
            "refused": dict(self.refused),
        }


def select_model(
    lengths_raw_mm: np.ndarray,
    poses: np.ndarray,
    initial: Geometry,
    models: tuple[str, ...] = FREE_ATTACHMENT_MODELS,
    holdout_fraction: float = 0.2,
    seed: int = 0,
    z: float = 3.0,
    options: GaussNewtonOptions | None = None,
    held_out: np.ndarray | None = None,
) -> ModelSelection:
    """Fit each model on a seeded training split, score it on the held-out rest (module docstring).

    models: the candidates; by default the free-attachment ones (the fixed-attachment models are meaningful only
    when ``initial`` holds calibrated attachment points: ask for them). held_out: (n,) bool, the poses to hold out
    (instead of the seeded random split). A model the training poses cannot determine is refused (``refused``);
    when only one model is asked for, or every model is refused, the CalibrationInputError is raised."""
    for m in models:
        checked_model(m)
    if not models:
        raise CalibrationInputError("no calibration model to fit: ask for at least one of " + ", ".join(MODELS))
    L = np.asarray(lengths_raw_mm, dtype=float)
    X = np.asarray(poses, dtype=float)
    train, held = _training_split(L, X, held_out, holdout_fraction, seed)
    scores: dict[str, ModelScore] = {}
    refused: dict[str, str] = {}
    for m in dict.fromkeys(models):
        try:
            fit = fit_model(m, L[train], X[train], initial, options)
        except CalibrationInputError as exc:
            if len(models) == 1:
                raise
            refused[m] = str(exc)
            continue
        f = fit.residuals_mm(L[held], X[held])
        scores[m] = ModelScore(
            fit=fit,
            heldout_rms_mm=float(np.sqrt(np.mean(f**2))),
            heldout_rms_per_leg_mm=np.sqrt(np.mean(f**2, axis=1)),
            heldout_sq=np.sum(f**2, axis=0),
        )
    if not scores:
        raise CalibrationInputError(
            "no model asked for is determined by these poses: " + "; ".join(f"{k}: {v}" for k, v in refused.items())
        )
    chosen, reason = _parsimonious_choice(scores, z)
    return ModelSelection(
        scores=scores,
        chosen=chosen,
        reason=reason,
        n_train=int(train.size),
        n_heldout=int(held.size),
        refused=refused,
    )


def _training_split(L: np.ndarray, X: np.ndarray, held_out, holdout_fraction: float, seed: int):
    """(training indices, held-out indices): the poses ``held_out`` marks, else a seeded random split."""
    if L.ndim != 2 or X.ndim != 2 or L.shape[0] != X.shape[0]:
        raise CalibrationInputError(f"lengths {L.shape} and poses {X.shape} must be (n, 6) with the same n")
    if held_out is None:
        return holdout_split(L.shape[0], holdout_fraction, seed)
    mask = np.asarray(held_out, dtype=bool)
    if mask.shape != (L.shape[0],) or not mask.any() or mask.all():
        raise CalibrationInputError("held_out must mark some, not all, of the poses")
    return np.flatnonzero(~mask), np.flatnonzero(mask)


def _parsimonious_choice(scores: dict[str, ModelScore], z: float) -> tuple[str, str]:
    """The fewest-parameter model among those not worse than the best held-out one by more than z SE."""
    best = min(scores, key=lambda m: (float(scores[m].heldout_sq.mean()), n_parameters(m)))
    excess: dict[str, float] = {}
    for m, sc in scores.items():
        d = sc.heldout_sq - scores[best].heldout_sq
        se = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else math.inf
        excess[m] = float(d.mean()) / se if se > 0 else (0.0 if float(d.mean()) == 0 else math.inf)
    within = [m for m in scores if excess[m] <= z]
    chosen = min(within, key=lambda m: (n_parameters(m), float(scores[m].heldout_sq.mean())))
    rest = ", ".join(
        f"{m} {scores[m].heldout_rms_mm:.4f} mm ({excess[m]:+.1f} SE)" for m in sorted(scores, key=n_parameters)
    )
    if chosen == best:
        reason = f"{chosen}: the best held-out residual ({scores[chosen].heldout_rms_mm:.4f} mm)"
    else:
        reason = (
            f"{chosen}: its held-out residual {scores[chosen].heldout_rms_mm:.4f} mm is within {z:g} standard "
            f"errors of the best ({best}, {scores[best].heldout_rms_mm:.4f} mm) with fewer parameters"
        )
    if len(scores) > 1:
        reason += f"; held-out residuals and their excess over the best: {rest}"
    return chosen, reason
