"""The string's exit guide as calibration parameters: ``paper+guide`` and ``paper+scale+guide``.

The string leaves its encoder over a guide; when its direction turns by phi_i from the guide's axis a_i the wrap
round the guide changes by r_i phi_i (rig/errors.py ``exit_guide_radius_mm``: the twin's length error). Per leg,
with the axis taken as the string's nominal direction a_i = (H_i - B_i) / ||H_i - B_i|| (kinematics/geometry.py
``guide_axis``; so it moves with the fitted B_i and H_i and is not a parameter of its own):

    f_ij = k_i L_ij + dL_i - (||P_ij|| + r_i acos(P_ij . a_i / ||P_ij||)),   P_ij = R_j H_i + t_j - B_i

fitted per leg for [B_i, H_i, dL_i, (k_i,) r_i] (8 or 9 parameters) by bounded least squares (scipy, 0 <= r_i <=
MAX_GUIDE_RADIUS_MM; a finite-difference Jacobian: phi's kink at the nominal direction has no derivative there),
from the paper model's solution. The report per leg: parameters, standard errors (sigma^2 (J^T J)^-1 at the
solution), the condition number of the column-scaled Jacobian; a fit whose condition exceeds the limit is refused
with the weak direction named, as models.py does. The geometry carries r_i (``Geometry.guide_radius_mm``) and the
compiled FK applies it (kinematics/fk.py); the core does not yet, so such a geometry cannot be stored or activated
(the store refuses it): these models are offered in ``stringpose reproduce-paper`` only (docs/accuracy.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..kinematics.geometry import MAX_GUIDE_RADIUS_MM, N_LEGS, Geometry
from .gauss_newton import CalibrationInputError, GaussNewtonOptions, _checked_arrays, _checked_spreads

GUIDE_MODELS = ("paper+guide", "paper+scale+guide")
PARAM_NAMES = {
    "paper+guide": ("Bx", "By", "Bz", "Hx", "Hy", "Hz", "dL", "r"),
    "paper+scale+guide": ("Bx", "By", "Bz", "Hx", "Hy", "Hz", "dL", "k", "r"),
}


def leg_residuals(theta: np.ndarray, L: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """One leg: theta [B (3), H (3), dL, (k,) r], (n,) raw readings, (n, 3, 3), (n, 3) poses -> (n,) f_j (mm)."""
    B, H, dL = theta[0:3], theta[3:6], theta[6]
    k = theta[7] if theta.size == 9 else 1.0
    r = theta[-1]
    P = np.einsum("jab,b->ja", R, H) + t - B
    n = np.linalg.norm(P, axis=1)
    a = (H - B) / np.linalg.norm(H - B)
    phi = np.arccos(np.clip(P @ a / n, -1.0, 1.0))
    return k * L + dL - (n + r * phi)


@dataclass(frozen=True)
class GuideFit:
    """One guide model fitted: params (6, p) in PARAM_NAMES[model] order, std_errors (6, p), condition (6,),
    residual_rms_mm (6,), converged."""

    model: str
    params: np.ndarray
    std_errors: np.ndarray
    condition_number: np.ndarray
    residual_rms_mm: np.ndarray
    converged: bool
    n_poses: int
    elapsed_ms: float

    @property
    def guide_radius_mm(self) -> np.ndarray:
        return self.params[:, -1].copy()

    @property
    def geometry(self) -> Geometry:
        k = self.params[:, 7] if self.model == "paper+scale+guide" else None
        return Geometry.from_params(self.params[:, 0:7], name=f"calibration-{self.model}", length_scale=k).with_guide(
            self.guide_radius_mm
        )

    def to_dict(self) -> dict:
        return {
            "model": self.model,
            "parameter_names": list(PARAM_NAMES[self.model]),
            "params": self.params.tolist(),
            "std_errors": self.std_errors.tolist(),
            "condition_number": self.condition_number.tolist(),
            "residual_rms_mm": self.residual_rms_mm.tolist(),
            "converged": self.converged,
            "n_poses": self.n_poses,
            "guide_radius_mm": self.guide_radius_mm.tolist(),
        }


def fit_guide_model(
    model: str,
    lengths_raw_mm: np.ndarray,
    poses: np.ndarray,
    initial: Geometry,
    options: GaussNewtonOptions | None = None,
) -> GuideFit:
    """Fit ``model`` (GUIDE_MODELS) per leg from the paper model's solution (module docstring).

    Raises CalibrationInputError for bad input (as gauss_newton.calibrate) and when a leg's parameters are not
    determined by the poses (condition number above ``options.max_condition``; the weak direction named)."""
    from scipy.optimize import least_squares

    from ..kinematics.rotations import matrix_from_euler_zyx
    from .models import fit_model

    if model not in GUIDE_MODELS:
        raise CalibrationInputError(f"unknown guide model {model!r}; known: {', '.join(GUIDE_MODELS)}")
    opts = options or GaussNewtonOptions()
    t0 = time.perf_counter()
    L, X = _checked_arrays(lengths_raw_mm, poses, opts)
    _checked_spreads(X, opts)
    start = fit_model("paper+scale" if model == "paper+scale+guide" else "paper", L, X, initial, opts)
    R, t = matrix_from_euler_zyx(X[:, 3:6]), X[:, 0:3]
    names = PARAM_NAMES[model]
    p = len(names)
    n = L.shape[0]
    params = np.zeros((N_LEGS, p))
    se = np.zeros((N_LEGS, p))
    cond = np.zeros(N_LEGS)
    rms = np.zeros(N_LEGS)
    converged = True
    lo = np.full(p, -np.inf)
    hi = np.full(p, np.inf)
    lo[-1], hi[-1] = 0.0, MAX_GUIDE_RADIUS_MM
    x_scale = np.ones(p)
    if model == "paper+scale+guide":
        x_scale[7] = 0.01
    for i in range(N_LEGS):
        x0 = np.zeros(p)
        x0[: p - 1] = start.params[i, : p - 1]
        x0[-1] = 1.0  # inside the bounds: the search starts off the r = 0 kink
        res = least_squares(
            leg_residuals, x0, args=(L[:, i], R, t), bounds=(lo, hi), x_scale=x_scale, xtol=1e-12, ftol=1e-12
        )
        converged = converged and bool(res.success)
        params[i] = res.x
        f = res.fun
        rms[i] = float(np.sqrt(np.mean(f**2)))
        J = res.jac
        s = np.linalg.norm(J, axis=0)
        s = np.where(s > 0, s, 1.0)
        _, sv, vt = np.linalg.svd(J / s, full_matrices=False)
        cond[i] = sv[0] / max(sv[-1], 1e-300)
        if cond[i] > opts.max_condition:
            w = vt[-1] / s
            w = w / np.linalg.norm(w)
            top = np.argsort(-np.abs(w))[:3]
            combo = " + ".join(f"{w[j]:+.2f} {names[j]}" for j in top)
            raise CalibrationInputError(
                f"model {model!r}: leg {i + 1}'s parameters are not determined by these poses (condition number "
                f"{cond[i]:.3g} > {opts.max_condition:.3g}); the weak direction is {combo}"
            )
        sigma2 = float(f @ f) / max(n - p, 1)
        cov = sigma2 * ((vt.T / sv**2) @ vt) / np.outer(s, s)
        se[i] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return GuideFit(
        model=model,
        params=params,
        std_errors=se,
        condition_number=cond,
        residual_rms_mm=rms,
        converged=converged,
        n_poses=n,
        elapsed_ms=(time.perf_counter() - t0) * 1e3,
    )


__all__ = ["GUIDE_MODELS", "GuideFit", "fit_guide_model", "leg_residuals"]
