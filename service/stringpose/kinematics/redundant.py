"""Forward kinematics with more strings than degrees of freedom (7 or 8 strings): least squares, consistency, and
leave-one-out.

Six lengths always have *a* solution, so a string that slips, comes off or moves on its own reads as helmet motion.
With N > 6 strings the pose is over-determined and a wrong length shows as a residual. This module, compiled like
``fk.py`` (numba; a call allocates its small scratch arrays unless given a workspace ``ws``, as the core's tick does),
does the numerics:

* :func:`fk_solve_lsq` -- damped Gauss-Newton on the included strings (``use`` mask): each step solves the 6 x 6
  normal equations ``J_u^T J_u dx = J_u^T r_u`` (``fk.solve6``), step-limited and halved like ``fk.fk_solve`` (the
  same :class:`fk.FkOptions` array: step limits, halvings, sanity box). It ends CONVERGED when the residual is
  below the tolerance or the step becomes negligible (``STEP_TOL_MM`` / ``STEP_TOL_RAD``: the least-squares
  minimum, where a redundant set's residual is not zero), with every string's residual ``L_m - L_hat(x)``
  (included or not) in ``r``.
* :func:`consistency` -- are the included lengths one pose's lengths, given how wrong each may be? Every length
  may be off by at most ``e_j = q / 2 + c_j`` (``q`` the quantisation step 1/counts_per_mm, ``c_j`` the string's
  calibration and noise bound ``noise_mm``: one figure, or one per string as kinematics/redundant_bounds.py measures
  it from a calibration's readings). To first order the residuals at the least-squares pose are ``r = M e`` with
  ``M = I - J (J_u^T J_u)^-1 J_u^T`` (rows: every string; columns: the included ones), so
  ``|r_i| <= tol_i = sum_j |M_ij| e_j`` (+ ``e_i`` for an excluded string); with eight strings in, the residuals
  must moreover lie in the polygon the errors can produce in the two-dimensional parity space
  (kinematics/redundant_parity.py: one more check per string). Failing any check means a length error larger than
  the bounds allow: never a false alarm while the bounds hold. The same pass gives a lower bound on sigma_min of
  ``J_u`` (``1 / sqrt(trace((J_u^T J_u)^-1))``).
* :func:`protection_level` -- a fault smaller than the tolerances passes the test. Given the residuals observed,
  the faults of each string that still pass form an interval, and the pose error is the errors' own (at most
  ``||(|G| e)[:3]||``) plus that fault's; the worst over the strings is the protection level (the idea of a GNSS
  receiver's integrity monitoring): a bound on how far a consistent pose may be off. It is a pose to trust where
  that is at most ``alert_mm`` (ALERT_MM); elsewhere UNPROTECTED. Gated only with every string included. Found by
  the fault campaign: without the gate a string moving on its own at 50 mm/s in a direction the other strings
  cannot see at that pose stayed consistent for 29 readings, the pose 0.85 mm off; and the share of the workspace
  it leaves UNPROTECTED is set by the bounds e -- the calibration's quality is the redundancy's availability.
* :func:`solve_redundant` -- the per-sample step: solve over the included strings; consistent (and protected): done.
  Inconsistent, with at least seven strings included: leave each out in turn and name string k when (1) the set
  without it is consistent (solved from the caller's seed, then from the full set's solution), (2) string k is
  inconsistent with that set's pose, (3) that set is well conditioned (sigma_min >= ``min_sigma``), and (4) every
  *other* set of the same size -- each holds string k -- is inconsistent. The pose is then the one from the other
  strings and string k is
  excluded. Otherwise the sample is INCONSISTENT (invalid) and nothing is excluded. Rule (4) is what makes the
  name safe: a fault can hide in one set's residual space (that set then fits although it holds the faulty
  string, and its left-out string looks wrong); measured before the rule, 1-2 % of single-string faults on an
  8-string rig were pinned on a good string, with the pose up to 1.1 mm off. After a string is excluded the pose is
  not gated on the protection level (the single-fault model: the named string was the fault; seven strings have
  one redundant length and no protection level worth the name) -- a second fault, on another string, is caught
  only where it shows (INCONSISTENT: seven strings detect but never name).

Why eight and not seven for naming a string: leaving one of seven strings out leaves six, which always fit
exactly, so rule (4) never holds. Seven strings detect a fault (INCONSISTENT); eight can name it (two redundant
lengths: a rank-2 residual space in which the faults of different strings point in different directions where
the geometry makes them distinguishable -- the design analysis measures how often).

Statuses are ``fk``'s (CONVERGED, MAX_ITERATIONS, SINGULAR, STALLED, DIVERGED, BAD_INPUT).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .fk import (
    BAD_INPUT,
    CONVERGED,
    DIVERGED,
    MAX_ITERATIONS,
    SINGULAR,
    STALLED,
    BatchFkResult,
    FkOptions,
    FkResult,
    _residual,
    jacobian_into,
    pose_from_lengths,
    poses_from_lengths,
    solve6,
)
from .geometry import Geometry
from .ik import lengths_from_pose
from .pose import NOMINAL_POSE
from .redundant_parity import TINY, WS_INTEGRITY, consistency, integrity, normal_equations, projector
from .uniqueness import SEEDS_UNIT, keep_solution, search_region, search_seed_into
from .uniqueness import inside_workspace as _inside

MAX_STRINGS = 8
# the optional scratch of fk_solve_lsq and solve_redundant (float64, eight strings at most)
WS_LSQ = 110 + 42
WS_SOLVE = max(WS_LSQ, WS_INTEGRITY, 98)

# The protection level a valid pose needs: the bound on its position error -- the length errors' own and that of a
# fault of one string too small for the consistency test, given the residuals seen (protection_level) -- must stay
# below the 0.5 mm a VALID pose promises. The bound is first order, and conservative where it matters more than
# that: the quantisation at its worst, the rest at 4 sigma, the test region the strings' own tests and its edges;
# the fault campaign's worst VALID error is 0.09 mm (docs/redundant-strings.md).
ALERT_MM = 0.5

# Gauss-Newton on a redundant set ends at the least-squares minimum, not at a zero residual: converged when a full
# step is this small (far below a count, 1/60 mm, and 1e-8 rad x 100 mm = 1e-6 mm at the helmet's points).
STEP_TOL_MM = 1e-7
STEP_TOL_RAD = 1e-9

# outcomes of solve_redundant
R_CONSISTENT = 0  # the included strings agree: the pose is theirs
R_EXCLUDED = 1  # one string was named and left out: the pose is the others'
R_INCONSISTENT = 2  # the lengths disagree and no single string could be named (or too few strings to try)
R_NOT_CONVERGED = 3  # the least-squares solve did not converge (status says why)
R_ILL_CONDITIONED = 4  # consistent, but the included strings' Jacobian is near singular (sigma_min < min_sigma)
R_UNPROTECTED = 5  # consistent, but a fault the test cannot see here could move the pose by more than alert_mm
OUTCOME_NAMES = {
    R_CONSISTENT: "consistent",
    R_EXCLUDED: "excluded",
    R_INCONSISTENT: "inconsistent",
    R_NOT_CONVERGED: "not_converged",
    R_ILL_CONDITIONED: "ill_conditioned",
    R_UNPROTECTED: "unprotected",
}


@njit(cache=True, fastmath=False, nogil=True)
def residuals_into(B, H, Lm, use, x, r):
    """r[i] = Lm[i] - L_hat_i(x) for every string (``fk._residual``, the six-string FK's own arithmetic); returns
    ||r|| over the included ones (use[i] != 0)."""
    _residual(B, H, Lm, x, r)
    acc = 0.0
    for i in range(B.shape[0]):
        if use[i] != 0:
            acc += r[i] * r[i]
    return math.sqrt(acc)


@njit(cache=True, fastmath=False, nogil=True)
def fk_solve_lsq(B, H, Lm, use, seed, opts, x_out, r, ws=None):
    """Damped, step-limited Gauss-Newton over the included strings -> (status, iterations, ||r_u|| mm).

    B, H (n, 3); Lm (n,) geometric lengths; use (n,) int64 mask (at least six set); seed (6,); opts:
    ``FkOptions.as_array()``; x_out (6,) receives the pose; r (n,) every string's residual at it. On any status but
    CONVERGED x_out holds the last finite iterate (or the seed) and is not a measurement. ws: optional float64
    scratch of at least ``WS_LSQ`` (then nothing is allocated).
    """
    tol = opts[0]
    max_iter = int(opts[1])
    max_step_mm = opts[2]
    max_step_rad = opts[3]
    max_halvings = int(opts[4])
    max_exc_mm = opts[5]
    max_exc_rad = opts[6]
    n = B.shape[0]
    for i in range(6):
        x_out[i] = seed[i]
    m = 0
    for i in range(n):
        if use[i] != 0:
            m += 1
            if not math.isfinite(Lm[i]):
                return BAD_INPUT, 0, math.inf
    for i in range(6):
        if not math.isfinite(seed[i]):
            return BAD_INPUT, 0, math.inf
    if m < 6:
        return BAD_INPUT, 0, math.inf
    if ws is None:
        r_try = np.empty(n)
        J = np.empty((n, 6))
        A = np.empty((6, 6))
        g = np.empty(6)
        dx = np.empty(6)
        x_try = np.empty(6)
    else:  # r_try 8, J 48, A 36, g, dx, x_try 6 each: 110, then solve6's 42
        r_try = ws[0:n]
        J = ws[8 : 8 + 6 * n].reshape((n, 6))
        A = ws[56:92].reshape((6, 6))
        g = ws[92:98]
        dx = ws[98:104]
        x_try = ws[104:110]
    res = residuals_into(B, H, Lm, use, x_out, r)
    it = 0
    while True:
        if res < tol * 1e-4:
            return CONVERGED, it, res
        if it >= max_iter:
            return MAX_ITERATIONS, it, res
        jacobian_into(B, H, x_out, J)
        normal_equations(J, r, use, A, g)
        if not (solve6(A, g, dx) if ws is None else solve6(A, g, dx, ws[110:])):
            return SINGULAR, it, res
        tn = math.sqrt(dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2])
        rn = math.sqrt(dx[3] * dx[3] + dx[4] * dx[4] + dx[5] * dx[5])
        if not (math.isfinite(tn) and math.isfinite(rn)):
            return SINGULAR, it, res
        if tn < STEP_TOL_MM and rn < STEP_TOL_RAD:
            return CONVERGED, it, res
        s = 1.0
        if tn * s > max_step_mm:
            s = max_step_mm / tn
        if rn * s > max_step_rad:
            s = max_step_rad / rn
        accepted = False
        res_try = res
        for _h in range(max_halvings + 1):
            for i in range(6):
                x_try[i] = x_out[i] + s * dx[i]
            res_try = residuals_into(B, H, Lm, use, x_try, r_try)
            if res_try < res:
                accepted = True
                break
            s *= 0.5
        it += 1
        if not accepted:
            # at the minimum a full step that small cannot lower the residual in floating point: that is the answer
            if tn < 1e3 * STEP_TOL_MM and rn < 1e3 * STEP_TOL_RAD:
                return CONVERGED, it, res
            return STALLED, it, res
        for i in range(6):
            x_out[i] = x_try[i]
        for i in range(n):
            r[i] = r_try[i]
        res = res_try
        tt = math.sqrt(x_out[0] * x_out[0] + x_out[1] * x_out[1] + x_out[2] * x_out[2])
        if tt > max_exc_mm or abs(x_out[3]) > max_exc_rad or abs(x_out[4]) > max_exc_rad or abs(x_out[5]) > max_exc_rad:
            return DIVERGED, it, res


@njit(cache=True, fastmath=False, nogil=True)
def _sigma_min(B, H, use, x):
    """sigma_min of J_u (the included rows of the inverse Jacobian) at x, by SVD."""
    n = B.shape[0]
    J = np.empty((n, 6))
    jacobian_into(B, H, x, J)
    m = 0
    for i in range(n):
        if use[i] != 0:
            m += 1
    Ju = np.empty((m, 6))
    k = 0
    for i in range(n):
        if use[i] != 0:
            for a in range(6):
                Ju[k, a] = J[i, a]
            k += 1
    _u, sv, _vt = np.linalg.svd(Ju)
    return sv[-1]


@njit(cache=True, fastmath=False, nogil=True)
def well_conditioned(B, H, use, x, sigma_lb, min_sigma, ws=None):
    """sigma_min of J_u >= min_sigma: settled by the cheap lower bound where it can, else by whether
    ``J_u^T J_u - min_sigma^2 I`` is positive definite (a 6 x 6 Cholesky factorisation: the same answer as the SVD
    of :func:`_sigma_min` but at the gate itself, where it says no, and a fraction of its cost)."""
    if min_sigma <= 0.0 or sigma_lb >= min_sigma:
        return True
    n = B.shape[0]
    if ws is None:
        J = np.empty((n, 6))
        A = np.empty((6, 6))
        g = np.empty(6)
        z = np.zeros(n)
    else:  # J 48, A 36, g 6, z 8
        J = ws[0 : 6 * n].reshape((n, 6))
        A = ws[48:84].reshape((6, 6))
        g = ws[84:90]
        z = ws[90 : 90 + n]
        z[:] = 0.0
    jacobian_into(B, H, x, J)
    normal_equations(J, z, use, A, g)
    for a in range(6):
        A[a, a] -= min_sigma * min_sigma
    for j in range(6):  # A = L L^T in place (lower triangle)
        d = A[j, j]
        for k in range(j):
            d -= A[j, k] * A[j, k]
        if not d > 0.0:
            return False
        A[j, j] = math.sqrt(d)
        for i in range(j + 1, 6):
            v = A[i, j]
            for k in range(j):
                v -= A[i, k] * A[j, k]
            A[i, j] = v / A[j, j]
    return True


@njit(cache=True, fastmath=False, nogil=True)
def _near(a, b):
    """Two poses within 0.05 mm and 0.05 mrad on every coordinate: starts that close lie in one basin of the least
    squares (its minima are millimetres apart), so both end at the same minimum."""
    for i in range(6):  # noqa: SIM110 (compiled: no generators)
        if abs(a[i] - b[i]) > (0.05 if i < 3 else 5e-5):
            return False
    return True


@njit(cache=True, fastmath=False, nogil=True)
def _leave_one_out(B, H, Lm, use, seed, opts, ebound, min_sigma, x_out, r, tol, out_i):
    """Each included string left out in turn, from the full set's inconsistent solution x_out (residuals r) ->
    (the string named or -1, how many of the sets fit). A set fits when its least squares is consistent; string k
    is a candidate when the set without it fits, k disagrees with that set's pose and the set is well conditioned.
    The candidate's pose, residuals and tolerances are written into x_out, r, tol (only when it is the one set that
    fits; a second fitting set ends the search: nothing can be named).

    Each set is solved first from the caller's seed (the last pose, next to the truth), then -- if it does not fit
    -- from the full set's solution, which a faulty string has pulled off, moved by the set's own first-order step
    (the rank-one downdate of the normal equations: without string k the minimum moves by
    ``-(J^T J)^-1 J_k^T r_k / M_kk``), which starts it next to that minimum: near a singular surface the least
    squares has local minima a few mm apart. (Not the other way round: where M_kk is small that step is long and
    can reach another consistent solution of the set, millimetres from the truth.)"""
    n = B.shape[0]
    J, Ainv, Mm = np.empty((n, 6)), np.empty((6, 6)), np.empty((n, n))
    have_step = projector(B, H, use, x_out, J, Ainv, Mm)
    sub = use.copy()
    x0, xs, rs, ts = np.empty(6), np.empty(6), np.empty(n), np.empty(n)
    xb, rb, tb = np.empty(6), np.empty(n), np.empty(n)
    best = -1
    n_fit = 0
    for k in range(n):
        if use[k] == 0:
            continue
        # the first-order minimum of the set without k
        f = r[k] / Mm[k, k] if have_step and Mm[k, k] > TINY else 0.0
        for a in range(6):
            g = 0.0
            for b in range(6):
                g += Ainv[a, b] * J[k, b]
            x0[a] = x_out[a] - g * f
        sub[k] = 0
        fits = False
        named = False
        for attempt in range(2):
            st2, it2, _r2 = fk_solve_lsq(B, H, Lm, sub, seed if attempt == 0 else x0, opts, xs, rs)
            out_i[3] += it2
            if st2 == CONVERGED:
                bad2, slb2 = consistency(B, H, sub, xs, rs, ebound, ts)
                fits = bad2 == 0
                if fits:
                    named = abs(rs[k]) > ts[k] and well_conditioned(B, H, sub, xs, slb2, min_sigma)
                    break
                if attempt == 0 and _near(xs, x0):
                    break  # the minimum the second start would reach: it does not fit either
        sub[k] = 1
        if fits:
            n_fit += 1
            if n_fit > 1:
                return -1, n_fit
        if named:
            best = k
            xb[:] = xs
            rb[:] = rs
            tb[:] = ts
    if best >= 0 and n_fit == 1:
        x_out[:] = xb
        r[:] = rb
        tol[:] = tb
    return best, n_fit


@njit(cache=True, fastmath=False, nogil=True)
def solve_redundant(B, H, Lm, use, seed, opts, ebound, min_sigma, alert_mm, x_out, r, tol, out_i, ws=None):
    """One sample over N strings: least squares, the consistency test, leave-one-out.

    use (n,) int64: the strings included now (an excluded string has 0); the rest as :func:`fk_solve_lsq` and
    :func:`consistency`. Outputs: x_out (6,) the pose; r (n,) every string's residual at it; tol (n,) the
    tolerances; out_i (4,) int64: [outcome (R_*), the named string (-1: none), FK status, iterations].
    Returns the outcome. For R_EXCLUDED the pose, residuals and tolerances are those of the set without the named
    string (``use`` itself is not changed: the caller keeps the exclusion state). ws: optional float64 scratch of
    at least ``WS_SOLVE``: then a consistent reading allocates nothing (leave-one-out, after an inconsistent one,
    still does).
    """
    n = B.shape[0]
    out_i[1] = -1
    st, it, _res = fk_solve_lsq(B, H, Lm, use, seed, opts, x_out, r, ws)
    out_i[2] = st
    out_i[3] = it
    if st != CONVERGED:
        out_i[0] = R_NOT_CONVERGED
        return R_NOT_CONVERGED
    m_used = 0
    for i in range(n):
        if use[i] != 0:
            m_used += 1
    # the protection level only with every string in: after an exclusion the single-fault model holds (module
    # docstring)
    gate = alert_mm > 0.0 and m_used == n
    bad, slb, pl = integrity(B, H, use, x_out, r, ebound, tol, gate, ws)
    if bad == 0:
        if not well_conditioned(B, H, use, x_out, slb, min_sigma, ws):
            out_i[0] = R_ILL_CONDITIONED
            return R_ILL_CONDITIONED
        if gate and pl > alert_mm:
            out_i[0] = R_UNPROTECTED
            return R_UNPROTECTED
        out_i[0] = R_CONSISTENT
        return R_CONSISTENT
    if m_used < 7:
        out_i[0] = R_INCONSISTENT
        return R_INCONSISTENT
    best, n_fit = _leave_one_out(B, H, Lm, use, seed, opts, ebound, min_sigma, x_out, r, tol, out_i)
    # string k is named only when the others agree without it, it disagrees with them, and every other set of the
    # same size (string k in it) disagrees: a fault that hides in some set's residual space cannot be pinned on one
    # string (and with seven strings every six fit exactly, so seven detect but never name)
    if best < 0 or n_fit != 1:
        out_i[0] = R_INCONSISTENT
        return R_INCONSISTENT
    out_i[1] = best
    out_i[0] = R_EXCLUDED
    return R_EXCLUDED


@njit(cache=True, fastmath=False, nogil=True)
def search_solutions_n(B, H, Lm, use, seeds_unit, scale, extra, n_extra, opts, max_t2, max_rot, ebound, sols, res):
    """Every distinct *consistent* least-squares solution of the included strings inside the workspace that the
    seeds reach (the N-string form of ``uniqueness.search_solutions``): a converged minimum counts only when the
    consistency test passes there -- with more strings than six, the platform's other solutions of six lengths
    do not fit the others, and a local minimum of the least squares is not a solution.

    Same arguments as ``uniqueness.search_solutions`` plus use (n,) and ebound (n,); returns (count, iterations).
    """
    n_str = B.shape[0]
    n = 0
    total = 0
    seed = np.empty(6)
    x = np.empty(6)
    r = np.empty(n_str)
    tol = np.empty(n_str)
    for k in range(n_extra + seeds_unit.shape[0]):
        search_seed_into(k, extra, n_extra, seeds_unit, scale, seed)
        st, it, rr = fk_solve_lsq(B, H, Lm, use, seed, opts, x, r)
        total += it
        if st != CONVERGED or not _inside(x, max_t2, max_rot):
            continue
        bad, _slb = consistency(B, H, use, x, r, ebound, tol)
        if bad == 0:
            n = keep_solution(x, rr, sols, res, n)
    return n, total


# ---------------------------------------------------------------- Python side
def error_bounds_mm(n: int, counts_per_mm: float, noise_mm: float | np.ndarray) -> np.ndarray:
    """(n,) the bound on each length's error: half a count (quantisation) plus the calibration and noise bound, every
    error at its worst at once (the tests add them up: ``redundant_parity.bound_along``)."""
    c = np.broadcast_to(np.asarray(noise_mm, dtype=float), (n,))
    return np.ascontiguousarray(0.5 / counts_per_mm + c, dtype=np.float64)


def error_model_mm(n: int, counts_per_mm: float, noise_mm: float | np.ndarray) -> np.ndarray:
    """(2n,) the error model the rule runs on: ``[q/2] * n`` (the quantisation, bounded: it adds up at its worst)
    then each string's calibration and noise bound ``c_i`` (a k-sigma figure of errors independent from string to
    string: they add up as a root sum of squares; kinematics/redundant_bounds.py measures them). Any kernel that
    takes an (n,) ``ebound`` takes this too (``redundant_parity.bound_along``)."""
    c = np.broadcast_to(np.asarray(noise_mm, dtype=float), (n,))
    return np.ascontiguousarray(np.r_[np.full(n, 0.5 / counts_per_mm), c], dtype=np.float64)


@dataclass(frozen=True)
class RedundantResult:
    """One sample over N strings.

    pose (6,); outcome: ``R_*`` (name: :attr:`outcome_name`); excluded: the named string (0-based) or -1;
    residual_mm (n,) every string's residual at the pose; tolerance_mm (n,) its tolerance; status, iterations: the
    (first) least-squares solve's."""

    pose: np.ndarray
    outcome: int
    excluded: int
    residual_mm: np.ndarray
    tolerance_mm: np.ndarray
    status: int
    iterations: int

    @property
    def outcome_name(self) -> str:
        return OUTCOME_NAMES[self.outcome]

    @property
    def has_pose(self) -> bool:
        return self.outcome in (R_CONSISTENT, R_EXCLUDED)


class RedundantFk:
    """FK over the N strings of one geometry with the consistency test and leave-one-out (not thread-safe)."""

    def __init__(self, geometry: Geometry, counts_per_mm: float = 60.0, noise_mm: float = 0.02,
                 min_sigma: float = 0.15, alert_mm: float = ALERT_MM,
                 options: FkOptions | None = None) -> None:  # fmt: skip
        self.geometry = geometry
        self.n = geometry.n_legs
        self._B = np.ascontiguousarray(geometry.fk_base, dtype=np.float64)  # with its exit guides, if any
        self._H = np.ascontiguousarray(geometry.helmet_mm, dtype=np.float64)
        self._opts = (options or FkOptions()).as_array()
        self.ebound = error_model_mm(self.n, counts_per_mm, noise_mm)
        self.min_sigma = float(min_sigma)
        self.alert_mm = float(alert_mm)

    def mask(self, excluded=()) -> np.ndarray:
        use = np.ones(self.n, dtype=np.int64)
        for k in excluded:
            use[int(k)] = 0
        return use

    def solve(self, lengths_mm, seed=None, excluded=()) -> RedundantResult:
        """(n,) geometric lengths (mm), a seed pose (nominal by default), strings excluded already -> result."""
        lm = np.ascontiguousarray(lengths_mm, dtype=np.float64).reshape(self.n)
        s = NOMINAL_POSE if seed is None else np.ascontiguousarray(seed, dtype=np.float64).reshape(6)
        x = np.empty(6)
        r = np.empty(self.n)
        tol = np.empty(self.n)
        oi = np.zeros(4, dtype=np.int64)
        solve_redundant(self._B, self._H, lm, self.mask(excluded), s, self._opts, self.ebound, self.min_sigma,
                        self.alert_mm, x, r, tol, oi)  # fmt: skip
        return RedundantResult(x, int(oi[0]), int(oi[1]), r, tol, int(oi[2]), int(oi[3]))

    def lsq(self, lengths_mm, seed=None, excluded=()) -> tuple[int, np.ndarray, np.ndarray]:
        """The least-squares solve alone -> (status, pose (6,), residuals (n,))."""
        lm = np.ascontiguousarray(lengths_mm, dtype=np.float64).reshape(self.n)
        s = NOMINAL_POSE if seed is None else np.ascontiguousarray(seed, dtype=np.float64).reshape(6)
        x = np.empty(6)
        r = np.empty(self.n)
        st, _it, _res = fk_solve_lsq(self._B, self._H, lm, self.mask(excluded), s, self._opts, x, r)
        return int(st), x, r


def all_solutions_n(geometry: Geometry, lengths_mm, max_translation_mm: float, max_rotation_rad: float,
                    counts_per_mm: float = 60.0, noise_mm: float = 0.02, excluded=(), extra_seeds=None,
                    margin_mm: float = 0.0, margin_rad: float = 0.0) -> np.ndarray:  # fmt: skip
    """(n,) geometric lengths -> (k, 6) the distinct consistent solutions inside the workspace (``search_solutions_n``
    from the core's seeds scaled to the workspace widened by the margins, plus ``extra_seeds``, default nominal)."""
    n_str = geometry.n_legs
    ex = np.zeros((1, 6)) if extra_seeds is None else np.ascontiguousarray(extra_seeds, dtype=np.float64).reshape(-1, 6)
    scale, opts, box_t2, box_rot = search_region(max_translation_mm, max_rotation_rad, margin_mm, margin_rad)
    # the least squares needs a few more iterations than the square solve's search allows at the step limit
    opts = opts.copy()
    opts[1] = max(opts[1], 25)
    k = SEEDS_UNIT.shape[0] + ex.shape[0]
    sols = np.empty((k, 6))
    res = np.empty(k)
    use = np.ones(n_str, dtype=np.int64)
    for j in excluded:
        use[int(j)] = 0
    B = np.ascontiguousarray(geometry.fk_base, dtype=np.float64)  # with its exit guides, if any
    H = np.ascontiguousarray(geometry.helmet_mm, dtype=np.float64)
    L = np.ascontiguousarray(lengths_mm, dtype=np.float64).reshape(n_str)
    eb = error_model_mm(n_str, counts_per_mm, noise_mm)
    m, _it = search_solutions_n(B, H, L, use, SEEDS_UNIT, scale, ex, ex.shape[0], opts, box_t2, box_rot, eb, sols, res)
    return sols[:m].copy()


def solution_counts_n(geometry: Geometry, poses, limits, noise_mm: float = 0.02) -> np.ndarray:
    """(m, 6) poses -> (m,) int: the consistent solutions of each pose's own exact lengths inside the workspace
    widened by the search margins (``limits``: a ``workspace.WorkspaceLimits``), searched from the core's seeds, the
    pose itself and the nominal pose -- what ``workspace.classify`` counts for seven or eight strings."""
    x = np.ascontiguousarray(np.asarray(poses, dtype=float).reshape(-1, 6))
    out = np.zeros(len(x), dtype=np.int64)
    for k, pose in enumerate(x):
        sols = all_solutions_n(geometry, lengths_from_pose(pose, geometry), limits.max_translation_mm,
                               limits.max_rotation_rad, limits.counts_per_mm, noise_mm,
                               extra_seeds=np.vstack([pose, NOMINAL_POSE]), margin_mm=limits.search_margin_mm,
                               margin_rad=limits.search_margin_rad)  # fmt: skip
        out[k] = len(sols)
    return out


def poses_from_lengths_n(lengths_mm, geometry: Geometry, seed=None, chain: bool = True,
                         options: FkOptions | None = None):  # fmt: skip
    """Batch least-squares FK over all strings of a 7- or 8-string geometry: (m, n) geometric lengths ->
    ``fk.BatchFkResult`` (residual_mm: the norm over the strings at the minimum). ``chain`` as
    ``fk.poses_from_lengths``: each sample seeded with its predecessor's converged pose, else all with ``seed``."""
    n_str = geometry.n_legs
    lm = np.ascontiguousarray(lengths_mm, dtype=np.float64)
    if lm.ndim != 2 or lm.shape[1] != n_str:
        raise ValueError(f"lengths_mm must have shape (N, {n_str}), got {lm.shape}")
    s0 = np.array(NOMINAL_POSE if seed is None else seed, dtype=np.float64).reshape(6)
    m = lm.shape[0]
    poses = np.empty((m, 6))
    iterations = np.empty(m, dtype=np.int64)
    residuals = np.empty(m)
    status = np.empty(m, dtype=np.int64)
    opts = (options or FkOptions()).as_array()
    B = np.ascontiguousarray(geometry.fk_base, dtype=np.float64)  # with its exit guides, if any
    H = np.ascontiguousarray(geometry.helmet_mm, dtype=np.float64)
    use = np.ones(n_str, dtype=np.int64)
    cur = s0.copy()
    x = np.empty(6)
    r = np.empty(n_str)
    for k in range(m):
        st, it, res = fk_solve_lsq(B, H, lm[k], use, cur, opts, x, r)
        poses[k] = x
        iterations[k] = it
        residuals[k] = res
        status[k] = st
        cur = x.copy() if (chain and st == CONVERGED) else s0.copy()
    return BatchFkResult(poses=poses, iterations=iterations, residual_mm=residuals, status=status)


def pose_from_lengths_any(lengths_mm, geometry: Geometry, seed=None) -> FkResult:
    """(n,) geometric lengths -> ``fk.FkResult``: six strings ``fk.pose_from_lengths`` (the square solve, bit for bit);
    seven or eight the least squares over all of them (residual_mm: its norm at the minimum). What an accuracy
    evaluation scores: the pose a consistent sample of that rig publishes."""
    if not geometry.redundant:
        return pose_from_lengths(lengths_mm, geometry, seed)
    fk = RedundantFk(geometry)
    lm = np.ascontiguousarray(lengths_mm, dtype=np.float64).reshape(fk.n)
    s = NOMINAL_POSE if seed is None else np.ascontiguousarray(seed, dtype=np.float64).reshape(6)
    x, r = np.empty(6), np.empty(fk.n)
    st, it, res = fk_solve_lsq(fk._B, fk._H, lm, fk.mask(), s, fk._opts, x, r)
    return FkResult(pose=x, iterations=int(it), residual_mm=float(res), status=int(st))


def poses_from_lengths_any(lengths_mm, geometry: Geometry, seed=None, chain: bool = True) -> BatchFkResult:
    """(m, n) geometric lengths -> ``fk.BatchFkResult``: ``fk.poses_from_lengths`` for six strings, the least
    squares over all strings (:func:`poses_from_lengths_n`) for seven or eight."""
    if not geometry.redundant:
        return poses_from_lengths(lengths_mm, geometry, seed=seed, chain=chain)
    return poses_from_lengths_n(lengths_mm, geometry, seed=seed, chain=chain)


# sample outcomes of the tracker (what a core sample would say)
T_VALID = "valid"  # consistent (or one string named and left out), well conditioned, the one solution / in reach
T_INCONSISTENT = "inconsistent"  # the lengths disagree and no string could be named: invalid
T_AMBIGUOUS = "ambiguous"  # consistent, but not unique and not picked out by continuity: invalid
T_FAILED = "failed"  # no pose (not converged, ill-conditioned, nothing consistent found): invalid
T_UNPROTECTED = "unprotected"  # consistent, but a fault the test cannot see could move it by more than alert_mm


@dataclass(frozen=True)
class TrackedSample:
    """One reading through :class:`RedundantTracker`: ``valid`` only for T_VALID; ``excluded`` the strings left out
    after it (0-based, sorted); ``named`` the string this reading named (-1: none)."""

    outcome: str
    pose: np.ndarray
    excluded: tuple[int, ...]
    named: int
    residual_mm: np.ndarray

    @property
    def valid(self) -> bool:
        return self.outcome == T_VALID


class RedundantTracker:
    """The per-reading rule for N > 6 strings, as the core's tick would apply it (reference, in Python).

    * Tracking -- the last sample was valid: :func:`solve_redundant` seeded with its pose over the included
      strings; taken when the pose is within reach of it (``reach_mm`` / ``reach_rad`` per reading: the helmet's
      top speed over the time since, plus a margin).
    * Search -- otherwise (start, after an invalid sample, a jump out of reach): every consistent solution inside
      the workspace (:func:`search_solutions_n`); one: valid; none: each string left out in turn, and a string is
      named only when leaving it out, and it alone, gives exactly one consistent solution.
    * Exclusion -- a named string stays excluded (its reading ignored) until it has been consistent with the pose
      for ``reinclude_readings`` readings in a row, or :meth:`rehome`. Time between readings does not enter the
      test: a fault that started in a gap of any length is judged at the first reading after it exactly as at
      onset.
    """

    def __init__(self, geometry: Geometry, counts_per_mm: float = 60.0, noise_mm: float = 0.02,
                 min_sigma: float = 0.15, max_translation_mm: float = 15.0, max_rotation_rad: float = math.radians(15),
                 reach_mm: float = 1.0, reach_rad: float = math.radians(0.7), reinclude_readings: int = 3,
                 margin_mm: float = 0.5, margin_rad: float = math.radians(5.0),
                 alert_mm: float = ALERT_MM) -> None:  # fmt: skip
        if geometry.n_legs < 7:
            raise ValueError("RedundantTracker needs 7 or 8 strings")
        self.fk = RedundantFk(geometry, counts_per_mm, noise_mm, min_sigma, alert_mm)
        self.geometry = geometry
        self.n = geometry.n_legs
        self.limits = (max_translation_mm, max_rotation_rad, margin_mm, margin_rad)
        self.reach = (reach_mm, reach_rad)
        self.reinclude_readings = int(reinclude_readings)
        self.counts_per_mm = counts_per_mm
        self.noise_mm = noise_mm
        self.excluded: set[int] = set()
        self._run = [0] * self.n
        self.trust: np.ndarray | None = None
        self._last_valid = False

    def rehome(self) -> None:
        self.excluded.clear()
        self._run = [0] * self.n
        self.trust = None
        self._last_valid = False

    def _within_reach(self, x: np.ndarray, gap_readings: int) -> bool:
        assert self.trust is not None
        k = 1 + max(0, gap_readings)
        return bool(np.linalg.norm(x[:3] - self.trust[:3]) <= k * self.reach[0]
                    and np.abs(x[3:] - self.trust[3:]).max() <= k * self.reach[1])  # fmt: skip

    def _inside(self, x: np.ndarray) -> bool:
        return bool(np.dot(x[:3], x[:3]) <= self.limits[0] ** 2 and np.abs(x[3:]).max() <= self.limits[1])

    def _solutions(self, lengths: np.ndarray, excluded) -> np.ndarray:
        seeds = [np.zeros(6)] if self.trust is None else [self.trust, np.zeros(6)]
        t, r, mm, mr = self.limits
        return all_solutions_n(self.geometry, lengths, t, r, self.counts_per_mm, self.noise_mm, tuple(excluded),
                               np.vstack(seeds), mm, mr)  # fmt: skip

    def _search(self, lengths: np.ndarray) -> tuple[str, np.ndarray, int]:
        sols = self._solutions(lengths, self.excluded)
        if len(sols) == 1:
            return T_VALID, sols[0], -1
        if len(sols) > 1:
            return T_AMBIGUOUS, sols[0], -1
        if self.n - len(self.excluded) < 7:
            return T_FAILED, np.zeros(6), -1
        if self.trust is None:  # a cold start: the inconsistency may be the calibration's own; naming would guess
            return T_INCONSISTENT, np.zeros(6), -1
        found = []
        for k in range(self.n):
            if k in self.excluded:
                continue
            s = self._solutions(lengths, self.excluded | {k})
            if len(s) >= 1:
                found.append((k, s))
        if len(found) == 1 and len(found[0][1]) == 1:
            return T_VALID, found[0][1][0], found[0][0]
        return T_INCONSISTENT, np.zeros(6), -1

    def step(self, lengths_mm, gap_readings: int = 0) -> TrackedSample:
        """One reading of the N geometric lengths; ``gap_readings``: readings lost since the previous one (they widen
        the continuity reach only)."""
        lm = np.ascontiguousarray(lengths_mm, dtype=np.float64).reshape(self.n)
        named = -1
        outcome = T_FAILED
        pose = np.zeros(6)
        r = np.zeros(self.n)
        tracked = False
        if self._last_valid and self.trust is not None:
            res = self.fk.solve(lm, self.trust, sorted(self.excluded))
            r = res.residual_mm
            if res.has_pose and self._inside(res.pose) and self._within_reach(res.pose, gap_readings):
                tracked = True
                outcome, pose, named = T_VALID, res.pose, res.excluded
            elif res.outcome == R_INCONSISTENT:
                tracked = True
                outcome = T_INCONSISTENT
            elif res.outcome == R_UNPROTECTED:
                tracked = True
                outcome = T_UNPROTECTED
                pose = res.pose
        if not tracked:
            outcome, pose, named = self._search(lm)
            if outcome == T_VALID:
                res = self.fk.solve(lm, pose, sorted(self.excluded | ({named} if named >= 0 else set())))
                r = res.residual_mm
                if res.outcome == R_UNPROTECTED:
                    outcome = T_UNPROTECTED
                elif not res.has_pose:
                    outcome = T_FAILED
                else:
                    pose = res.pose
                    if res.outcome == R_EXCLUDED and self.trust is None:  # a cold start: as in _search
                        outcome, named = T_INCONSISTENT, -1
                    elif res.outcome == R_EXCLUDED:  # the polish named a string the search did not: keep its state
                        named = res.excluded
        if outcome == T_VALID:
            if named >= 0:
                self.excluded.add(named)
                self._run[named] = 0
            # an excluded string consistent with the pose counts towards its return
            x = np.empty(6)
            rr = np.empty(self.n)
            tol = np.empty(self.n)
            use = self.fk.mask(sorted(self.excluded))
            residuals_into(self.fk._B, self.fk._H, lm, use, pose, rr)
            consistency(self.fk._B, self.fk._H, use, pose, rr, self.fk.ebound, tol)
            del x
            for j in sorted(self.excluded):
                if j == named:
                    continue
                self._run[j] = self._run[j] + 1 if abs(rr[j]) <= tol[j] else 0
                if self._run[j] >= self.reinclude_readings:
                    self.excluded.discard(j)
                    self._run[j] = 0
            self.trust = pose.copy()
        self._last_valid = outcome == T_VALID
        return TrackedSample(outcome, pose, tuple(sorted(self.excluded)), named, r)


__all__ = [
    "poses_from_lengths_n",
    "RedundantTracker",
    "TrackedSample",
    "all_solutions_n",
    "search_solutions_n",
    "CONVERGED",
    "DIVERGED",
    "MAX_ITERATIONS",
    "SINGULAR",
    "STALLED",
    "RedundantFk",
    "RedundantResult",
    "consistency",
    "error_bounds_mm",
    "error_model_mm",
    "fk_solve_lsq",
    "solve_redundant",
]
