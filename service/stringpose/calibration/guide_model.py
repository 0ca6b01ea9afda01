"""The string's exit guide as calibration parameters: ``paper+guide``, ``paper+scale+guide`` and
``paper+scale+guide+axis``.

The string leaves its encoder over a guide; when its direction turns by phi_i from the guide's axis a_i the wrap
round the guide changes by r_i phi_i (rig/errors.py ``exit_guide_radius_mm``: the twin's length error). Per leg:

    f_ij = k_i L_ij + dL_i - (||P_ij|| + r_i acos(P_ij . a_i / ||P_ij||)),   P_ij = R_j H_i + t_j - B_i

fitted per leg for [B_i, H_i, dL_i, (k_i,) r_i (, u_i, w_i)] (8 to 11 parameters) by bounded least squares (scipy,
0 <= r_i <= MAX_GUIDE_RADIUS_MM; a finite-difference Jacobian: phi's kink at the axis has no derivative there),
from the paper model's solution. Without ``+axis`` the axis is the string's nominal direction a_i = (H_i - B_i) /
||H_i - B_i|| (kinematics/geometry.py ``guide_axis``), moving with the fitted B_i and H_i; with it the axis is a
parameter of its own: a_i = normalize(n_i + u_i e1_i + w_i e2_i), n_i the nominal direction of the starting
solution and e1_i, e2_i two unit vectors perpendicular to it (u, w in rad: the axis' tilt), stored in the geometry
(``guide_axis_unit``). Whether the poses determine the tilt is in its standard error (docs/accuracy.md). The report
per leg: parameters, standard errors (sigma^2 (J^T J)^-1 at the solution), the condition number of the column-scaled
Jacobian; a fit whose condition exceeds the limit is refused with the weak direction named, as models.py does. The
geometry carries r_i (``Geometry.guide_radius_mm``) and the compiled FK, the core's tick included, applies it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..kinematics.geometry import MAX_GUIDE_RADIUS_MM, N_LEGS, Geometry
from .gauss_newton import CalibrationInputError, GaussNewtonOptions, _checked_arrays, _checked_spreads

GUIDE_MODELS = ("paper+guide", "paper+scale+guide", "paper+scale+guide+axis")
PARAM_NAMES = {
    "paper+guide": ("Bx", "By", "Bz", "Hx", "Hy", "Hz", "dL", "r"),
    "paper+scale+guide": ("Bx", "By", "Bz", "Hx", "Hy", "Hz", "dL", "k", "r"),
    "paper+scale+guide+axis": ("Bx", "By", "Bz", "Hx", "Hy", "Hz", "dL", "k", "r", "u", "w"),
}


def _perpendicular_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to the unit vector n and to each other."""
    e = np.eye(3)[int(np.argmin(np.abs(n)))]
    e1 = np.cross(n, e)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def tilted_axis(n: np.ndarray, u: float, w: float) -> np.ndarray:
    """The unit axis normalize(n + u e1 + w e2) (module docstring)."""
    e1, e2 = _perpendicular_basis(n)
    a = n + u * e1 + w * e2
    return a / np.linalg.norm(a)


def leg_residuals(
    theta: np.ndarray, L: np.ndarray, R: np.ndarray, t: np.ndarray, model: str = "", n0: np.ndarray | None = None
) -> np.ndarray:
    """One leg: theta in PARAM_NAMES[model] order (without a model: 8 values paper+guide, 9 paper+scale+guide), (n,)
    raw readings, (n, 3, 3), (n, 3) poses, n0 the starting nominal direction (``+axis``) -> (n,) f_j (mm)."""
    names = PARAM_NAMES[model] if model else PARAM_NAMES["paper+scale+guide" if theta.size == 9 else "paper+guide"]
    B, H, dL = theta[0:3], theta[3:6], theta[6]
    k = theta[7] if "k" in names else 1.0
    r = theta[names.index("r")]
    P = np.einsum("jab,b->ja", R, H) + t - B
    n = np.linalg.norm(P, axis=1)
    if "u" in names:
        assert n0 is not None
        a = tilted_axis(n0, theta[names.index("u")], theta[names.index("w")])
    else:
        a = (H - B) / np.linalg.norm(H - B)
    phi = np.arccos(np.clip(P @ a / n, -1.0, 1.0))
    return k * L + dL - (n + r * phi)


@dataclass(frozen=True)
class GuideFit:
    """One guide model fitted: params (n, p) in PARAM_NAMES[model] order (n strings), std_errors (n, p), condition (n,),
    residual_rms_mm (n,), converged."""

    model: str
    params: np.ndarray
    std_errors: np.ndarray
    condition_number: np.ndarray
    residual_rms_mm: np.ndarray
    converged: bool
    n_poses: int
    elapsed_ms: float

    axis_start: np.ndarray | None = None  # (6, 3) n_i of ``+axis`` (the starting nominal directions)

    @property
    def guide_axis_unit(self) -> np.ndarray | None:
        """(6, 3) the fitted axes (``+axis``; None: the nominal directions)."""
        if self.axis_start is None:
            return None
        names = PARAM_NAMES[self.model]
        iu, iw = names.index("u"), names.index("w")
        return np.array([tilted_axis(n, p[iu], p[iw]) for n, p in zip(self.axis_start, self.params, strict=True)])

    @property
    def guide_radius_mm(self) -> np.ndarray:
        return self.params[:, PARAM_NAMES[self.model].index("r")].copy()

    @property
    def radius_std_errors_mm(self) -> np.ndarray:
        return self.std_errors[:, PARAM_NAMES[self.model].index("r")].copy()

    @property
    def geometry(self) -> Geometry:
        k = self.params[:, 7] if "k" in PARAM_NAMES[self.model] else None
        g = Geometry.from_params(self.params[:, 0:7], name=f"calibration-{self.model}", length_scale=k)
        return g.with_guide(self.guide_radius_mm, self.guide_axis_unit if self.guide_radius_mm.max() > 0 else None)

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
            "guide_axis_unit": None if self.axis_start is None else self.guide_axis_unit.tolist(),  # type: ignore[union-attr]
        }


def _fit_leg(model: str, x0: np.ndarray, L: np.ndarray, R: np.ndarray, t: np.ndarray, n0, opts, leg: int):
    """One leg's bounded least squares from x0 -> (params, std errors, condition, residual RMS, converged)."""
    from scipy.optimize import least_squares

    names = PARAM_NAMES[model]
    p = len(names)
    lo = np.full(p, -np.inf)
    hi = np.full(p, np.inf)
    ir = names.index("r")
    lo[ir], hi[ir] = 0.0, MAX_GUIDE_RADIUS_MM
    x_scale = np.array([0.01 if n in ("k", "u", "w") else 1.0 for n in names])
    res = least_squares(
        leg_residuals, x0, args=(L, R, t, model, n0), bounds=(lo, hi), x_scale=x_scale, xtol=1e-12, ftol=1e-12
    )
    f = res.fun
    J = res.jac
    s = np.linalg.norm(J, axis=0)
    s = np.where(s > 0, s, 1.0)
    _, sv, vt = np.linalg.svd(J / s, full_matrices=False)
    cond = sv[0] / max(sv[-1], 1e-300)
    if cond > opts.max_condition:
        w = vt[-1] / s
        w = w / np.linalg.norm(w)
        top = np.argsort(-np.abs(w))[:3]
        combo = " + ".join(f"{w[j]:+.2f} {names[j]}" for j in top)
        raise CalibrationInputError(
            f"model {model!r}: leg {leg + 1}'s parameters are not determined by these poses (condition number "
            f"{cond:.3g} > {opts.max_condition:.3g}); the weak direction is {combo}"
        )
    sigma2 = float(f @ f) / max(L.shape[0] - p, 1)
    cov = sigma2 * ((vt.T / sv**2) @ vt) / np.outer(s, s)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return res.x, se, cond, float(np.sqrt(np.mean(f**2))), bool(res.success)


def _start_params(names, L: np.ndarray, X: np.ndarray, initial: Geometry, opts) -> np.ndarray:
    """(n, 7 or 8) the per-leg start [B, H, dL(, k)]: the paper (or paper+scale) model's solution on six strings;
    on seven or eight (calibration/models.py fits six) the paper model's per-leg Gauss-Newton, k starting at 1."""
    from .models import fit_model

    if initial.n_legs == N_LEGS:
        return fit_model("paper+scale" if "k" in names else "paper", L, X, initial, opts).params
    from .gauss_newton import calibrate

    paper = calibrate(L, X, initial, opts).geometry.params
    return np.column_stack([paper, np.ones(len(paper))]) if "k" in names else paper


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
    from ..kinematics.rotations import matrix_from_euler_zyx

    if model not in GUIDE_MODELS:
        raise CalibrationInputError(f"unknown guide model {model!r}; known: {', '.join(GUIDE_MODELS)}")
    opts = options or GaussNewtonOptions()
    t0 = time.perf_counter()
    L, X = _checked_arrays(lengths_raw_mm, poses, opts, initial.n_legs)
    _checked_spreads(X, opts)
    names = PARAM_NAMES[model]
    start_params = _start_params(names, L, X, initial, opts)
    R, t = matrix_from_euler_zyx(X[:, 3:6]), X[:, 0:3]
    p = len(names)
    n_legs = initial.n_legs
    params, se = np.zeros((n_legs, p)), np.zeros((n_legs, p))
    cond, rms = np.zeros(n_legs), np.zeros(n_legs)
    converged = True
    axis_start = None
    if "u" in names:
        d = start_params[:, 3:6] - start_params[:, 0:3]
        axis_start = d / np.linalg.norm(d, axis=1, keepdims=True)
    n_start = 8 if "k" in names else 7
    for i in range(n_legs):
        x0 = np.zeros(p)
        x0[:n_start] = start_params[i, :n_start]
        x0[names.index("r")] = 1.0  # inside the bounds: the search starts off the r = 0 kink
        n0 = None if axis_start is None else axis_start[i]
        params[i], se[i], cond[i], rms[i], ok = _fit_leg(model, x0, L[:, i], R, t, n0, opts, i)
        converged = converged and ok
    return GuideFit(
        model=model,
        params=params,
        std_errors=se,
        condition_number=cond,
        residual_rms_mm=rms,
        converged=converged,
        n_poses=L.shape[0],
        elapsed_ms=(time.perf_counter() - t0) * 1e3,
        axis_start=axis_start,
    )


__all__ = ["GUIDE_MODELS", "GuideFit", "fit_guide_model", "leg_residuals", "tilted_axis"]
