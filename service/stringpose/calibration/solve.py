"""The calibration solve of a dataset: fit on all but every ``holdout_every``-th pose, validate on those, and the
report a stored calibration carries (per-leg parameters with their standard errors, the robot-side terms of a
fixed-attachment model, the model selection). Pure computation: the control plane's calibration job runs it off
its event loop and stores the result (api/calibration_jobs.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..kinematics.geometry import Geometry
from .gauss_newton import CalibrationInputError, calibrate, validate
from .guide_model import GUIDE_MODELS, PARAM_NAMES, fit_guide_model
from .models import FREE_ATTACHMENT_MODELS, MODELS, PARAM_NAMES_BY_MODEL, is_fixed_attachment, select_model
from .store import finite

# the models whose fit takes every string of a rig of seven or eight; the others (calibration/models.py) fit six
MODELS_FOR_ANY_STRINGS = ("paper", *GUIDE_MODELS)


def model_strings_error(model: str, n_strings: int) -> str | None:
    """Why ``model`` cannot calibrate a geometry of ``n_strings`` strings, or None when it can."""
    if n_strings > 6 and model not in MODELS_FOR_ANY_STRINGS:
        return f"model {model!r} fits six strings only; use one of {list(MODELS_FOR_ANY_STRINGS)}"
    return None


def measure_string_bounds(
    geometry: Geometry, L: np.ndarray, X: np.ndarray, counts_per_mm: float = 60.0, reading_std_mm=None
) -> tuple[Geometry, dict[str, Any]]:
    """Seven or eight strings: each string's length-error bound measured from the calibration's own readings with the
    calibrated geometry (kinematics/redundant_bounds.py) -> (the geometry carrying them, the report's
    ``string_bounds``). L (m, n) raw readings, X (m, 6) the poses they were taken at (seeds of the solve).

    ``reading_std_mm`` (n,): where each row of L is an average of several readings, the spread of a single reading
    per string; its k-sigma figure is added in quadrature (conservative: the core tests single readings, which an
    average understates). A bound the readings refuse (a reading far outside the others' scatter) or one above
    ``MAX_LENGTH_ERROR_BOUND_MM`` is not stored: the geometry then carries none (the core applies its one configured
    bound) and the report says why."""
    from ..kinematics.geometry import MAX_LENGTH_ERROR_BOUND_MM
    from ..kinematics.redundant_bounds import length_error_bounds

    try:
        b = length_error_bounds(geometry, geometry.lengths_from_raw_mm(L), counts_per_mm, seeds=X)
    except ValueError as exc:
        return geometry, {"stored": False, "refused": str(exc)}
    c = b.c_mm
    if reading_std_mm is not None:
        c = np.sqrt(c**2 + (b.k_sigma * np.asarray(reading_std_mm, dtype=float)) ** 2)
    report = {**b.to_dict(), "c_mm": c.tolist(), "stored": False}
    if not np.all(np.isfinite(c)) or c.max() > MAX_LENGTH_ERROR_BOUND_MM:
        worst = int(np.argmax(np.nan_to_num(c, nan=np.inf)))
        report["refused"] = (
            f"string {worst + 1}'s bound is {c[worst]:.3g} mm, above {MAX_LENGTH_ERROR_BOUND_MM:g} mm: the strings "
            "disagree by more than a VALID pose may be off (a calibration model that does not represent the rig)"
        )
        return geometry, report
    return geometry.with_length_error_bounds(c), {**report, "stored": True}


def solve_calibration(
    L: np.ndarray,
    X: np.ndarray,
    initial: Geometry,
    holdout_every: int,
    model: str = "paper",
    initial_calibrated: bool = False,
    reading_std_mm=None,
) -> tuple[dict[str, Any], Geometry]:
    """Fit on all but every ``holdout_every``-th pose, validate on those -> (report, geometry). Off the loop.
    Seven or eight strings: the geometry carries each string's measured length-error bound
    (:func:`measure_string_bounds`, from every pose; ``reading_std_mm`` as there), the report's ``string_bounds``.

    model: ``paper`` (per-leg Gauss-Newton, the report as it always was), ``paper+scale``, a fixed-attachment
    model ``offsets+...``, an exit-guide model ``paper+guide`` / ``paper+scale+guide`` / ``paper+scale+guide+axis``
    (guide_model.py) or ``select`` (every model that applies fitted on the same poses, the one the held-out poses
    support is stored; calibration/models.py; the guide models are not among them). initial_calibrated: the
    initial geometry is a calibration (not the designed one): only then does ``select`` try the fixed-attachment
    models."""
    report, geometry = _solve_model(L, X, initial, holdout_every, model, initial_calibrated)
    if not geometry.redundant:
        return report, geometry
    geometry, bounds = measure_string_bounds(geometry, np.asarray(L, float), np.asarray(X, float),
                                             reading_std_mm=reading_std_mm)  # fmt: skip
    return {**report, "string_bounds": finite(bounds)}, geometry


def _solve_model(
    L: np.ndarray, X: np.ndarray, initial: Geometry, holdout_every: int, model: str, initial_calibrated: bool
) -> tuple[dict[str, Any], Geometry]:
    """The model's fit and validation (:func:`solve_calibration` without the strings' bounds)."""
    why = model_strings_error(model, initial.n_legs)
    if why is not None:
        raise ValueError(f"{why} (the initial geometry has {initial.n_legs} strings)")
    n = len(L)
    held = np.zeros(n, dtype=bool)
    held[holdout_every - 1 :: holdout_every] = True
    if model in GUIDE_MODELS:
        return _solve_guide(L, X, initial, held, holdout_every, model)
    if model != "paper":
        return _solve_extended(L, X, initial, held, holdout_every, model, initial_calibrated)
    try:
        res = calibrate(L[~held], X[~held], initial)
        v_cal = validate(res.geometry, L[held], X[held])
        v_init = validate(initial.with_name("initial"), L[held], X[held]) if held.any() else None
    except CalibrationInputError as exc:
        raise ValueError(str(exc)) from None
    if not res.converged:
        bad = [leg.leg for leg in res.legs if not leg.converged]
        raise ValueError(f"Gauss-Newton did not converge for leg(s) {bad}; check the dataset")
    d = res.to_dict()
    report = {
        "kind": "per-leg Gauss-Newton",
        "initial": initial.name,
        "n_fit": int((~held).sum()),
        "n_holdout": int(held.sum()),
        "holdout_every": holdout_every,
        "parameters": [
            {
                "leg": leg["leg"],
                "B_mm": leg["B_mm"],
                "H_mm": leg["H_mm"],
                "dL_mm": leg["dL_mm"],
                "std_errors": leg["std_errors"],
            }
            for leg in d["legs"]
        ],  # fmt: skip
        "legs": d["legs"],
        "converged": d["converged"],
        "elapsed_ms": d["elapsed_ms"],
        "rotation_spread_deg": d["rotation_spread_deg"],
        "translation_spread_mm": d["translation_spread_mm"],
        "validation": {"calibrated": v_cal.to_dict(), "initial": None if v_init is None else v_init.to_dict()},
        "model": "paper",
    }
    return finite(report), res.geometry


def _solve_extended(
    L: np.ndarray,
    X: np.ndarray,
    initial: Geometry,
    held: np.ndarray,
    holdout_every: int,
    model: str,
    initial_calibrated: bool = False,
) -> tuple[dict[str, Any], Geometry]:
    """``paper+scale``, ``offsets+...`` or ``select``: calibration/models.py on the same training / held-out poses."""
    left_out: dict[str, str] = {}
    if model == "select":
        models = MODELS if initial_calibrated else FREE_ATTACHMENT_MODELS
        if not initial_calibrated:
            left_out = {
                m: "not tried: the initial geometry is the designed one, whose attachment points are not calibrated"
                for m in MODELS
                if is_fixed_attachment(m)
            }
    else:
        models = (model,)
    try:
        sel = select_model(L, X, initial, models=models, held_out=held)
        chosen = sel.scores[sel.chosen].fit
        geometry = chosen.geometry
        v_cal = validate(geometry, L[held], X[held])
        v_init = validate(initial.with_name("initial"), L[held], X[held])
    except CalibrationInputError as exc:
        raise ValueError(str(exc)) from None
    if not chosen.converged:
        raise ValueError(
            f"Gauss-Newton did not converge for model {sel.chosen} (iterations {np.asarray(chosen.iterations).tolist()}"
            "); check the dataset"
        )
    fixed = is_fixed_attachment(sel.chosen)
    parameters = _leg_parameters(chosen, fixed)
    selection = sel.to_dict()
    selection["refused"] = {**selection["refused"], **left_out}
    report = {
        "kind": ("joint Gauss-Newton, attachment points fixed, model " if fixed else "per-leg Gauss-Newton, model ")
        + sel.chosen,
        "model": sel.chosen,
        "model_asked": model,
        "model_selection": selection,
        "initial": initial.name,
        "n_fit": int((~held).sum()),
        "n_holdout": int(held.sum()),
        "holdout_every": holdout_every,
        "parameters": parameters,
        "converged": chosen.converged,
        "elapsed_ms": sum(s.fit.elapsed_ms for s in sel.scores.values()),
        "validation": {"calibrated": v_cal.to_dict(), "initial": v_init.to_dict()},
    }
    if fixed:
        report["robot"] = _robot_terms(chosen)
    return finite(report), geometry


def _solve_guide(
    L: np.ndarray, X: np.ndarray, initial: Geometry, held: np.ndarray, holdout_every: int, model: str
) -> tuple[dict[str, Any], Geometry]:
    """``paper+guide`` or ``paper+scale+guide``: an exit-guide radius per leg with the rest (guide_model.py),
    fitted on the training poses, validated on the held-out ones (the guide applied there too)."""
    try:
        fit = fit_guide_model(model, L[~held], X[~held], initial)
        geometry = fit.geometry
        v_cal = validate(geometry, L[held], X[held])
        v_init = validate(initial.with_name("initial"), L[held], X[held])
    except CalibrationInputError as exc:
        raise ValueError(str(exc)) from None
    if not fit.converged:
        raise ValueError(f"the bounded least squares of model {model} did not converge; check the dataset")
    names = PARAM_NAMES[model]
    rows = []
    for i in range(geometry.n_legs):
        se = fit.std_errors[i]
        row: dict[str, Any] = {
            "leg": i + 1,
            "B_mm": geometry.base_mm[i].tolist(),
            "H_mm": geometry.helmet_mm[i].tolist(),
            "dL_mm": float(geometry.dl_mm[i]),
            "guide_radius_mm": float(fit.guide_radius_mm[i]),
            "std_errors": {"B_mm": se[0:3].tolist(), "H_mm": se[3:6].tolist(), "dL_mm": float(se[6]),
                           "guide_radius_mm": float(se[names.index("r")])},
        }  # fmt: skip
        if "k" in names:
            row["length_scale"] = float(fit.params[i, 7])
            row["std_errors"]["length_scale"] = float(se[7])
        if fit.guide_axis_unit is not None:
            row["guide_axis"] = fit.guide_axis_unit[i].tolist()
            row["std_errors"]["guide_axis_tilt_rad"] = [float(se[names.index("u")]), float(se[names.index("w")])]
        rows.append(row)
    report = {
        "kind": "per-leg bounded least squares, model " + model,
        "model": model,
        "model_asked": model,
        "initial": initial.name,
        "n_fit": int((~held).sum()),
        "n_holdout": int(held.sum()),
        "holdout_every": holdout_every,
        "parameters": rows,
        "guide": fit.to_dict(),
        "converged": fit.converged,
        "elapsed_ms": fit.elapsed_ms,
        "validation": {"calibrated": v_cal.to_dict(), "initial": v_init.to_dict()},
    }
    return finite(report), geometry


def _leg_parameters(fit: Any, fixed: bool) -> list[dict[str, Any]]:
    """Per-leg rows of the stored geometry (B, H, dL, k) with the standard errors of what was fitted."""
    g = fit.geometry
    rows = []
    for i in range(6):
        row: dict[str, Any] = {
            "leg": i + 1,
            "B_mm": g.base_mm[i].tolist(),
            "H_mm": g.helmet_mm[i].tolist(),
            "dL_mm": float(g.dl_mm[i]),
        }
        if fixed:
            row["std_errors"] = {"dL_mm": fit.std_error(f"dL{i + 1}_mm")}
            if f"k{i + 1}" in fit.parameter_names:
                row["length_scale"] = float(fit.length_scale[i])
                row["std_errors"]["length_scale"] = fit.std_error(f"k{i + 1}")
        else:
            se = fit.std_errors[i]
            row["std_errors"] = {"B_mm": se[0:3].tolist(), "H_mm": se[3:6].tolist(), "dL_mm": float(se[6])}
            if len(PARAM_NAMES_BY_MODEL[fit.model]) > 7:
                row["length_scale"] = float(fit.params[i, 7])
                row["std_errors"]["length_scale"] = float(se[7])
        rows.append(row)
    return rows


def _robot_terms(fit: Any) -> dict[str, Any]:
    """The robot-side terms a fixed-attachment model fitted, and how the stored geometry carries them."""
    names = fit.parameter_names
    e_t, e_deg = fit.registration_mm_deg

    def se(prefix_names: tuple[str, ...]) -> list[float] | None:
        return [fit.std_error(n) for n in prefix_names] if prefix_names[0] in names else None

    return {
        "registration_error": {
            "translation_mm": e_t.tolist(),
            "euler_zyx_deg": e_deg.tolist(),
            "std_errors": {
                "translation_mm": se(("Ex_mm", "Ey_mm", "Ez_mm")),
                "euler_zyx_deg": se(("Eaz_deg", "Eay_deg", "Eax_deg")),
            },
            "fitted": "Ex_mm" in names,
        },
        "tcp_offset": {
            "offset_mm": fit.tcp_offset_mm.tolist(),
            "std_errors_mm": se(("dx_mm", "dy_mm", "dz_mm")),
            "fitted": "dx_mm" in names,
        },
        "attachment_points": f"held at the initial geometry's ({fit.attachment.name})",
        "folded_into_geometry": "the stored B_i = E (B_i0 - d), H_i = H_i0 - d: the core reports poses in the "
        "robot's registered frame, as a 'paper' calibration does",
        "condition_number": fit.condition_number,
    }
