"""The consistency test and the protection level of a redundant set of strings (compiled; used by redundant.py).

At the least-squares pose of the included strings U (m of them, m > 6) the residuals are, to first order,
``r = M (e + f u_k)``: ``M = I - J (J_u^T J_u)^-1 J_u^T`` the residual projector, e the length errors (half a
count of quantisation at most plus each string's calibration and noise error: the error model of
:func:`bound_along`), f a fault on one string k. The residuals live in the m - 6
dimensional *parity space* (the range of M, orthonormal basis Q); a string's error moves them along its row
``Q_j`` (``Q^T M u_j = Q_j``).

* **Consistency** -- can the errors alone explain r? The set they can produce is the zonotope
  ``Z = {sum_j t_j eb_j Q_j : |t_j| <= 1}`` in parity coordinates ``p = Q^T r``. Each string's own test
  ``|r_i| <= tol_i = sum_j |M_ij| eb_j`` is Z's extent along that string's direction; with two parity dimensions
  (eight strings) Z is a polygon whose edges run along the ``Q_j``, so the exact test adds one check per string:
  ``|w_j . p| <= h_j``, ``w_j`` the unit normal of ``Q_j`` and ``h_j = sum_l eb_l |w_j . Q_l|``. Passing every check
  is exactly ``p in Z`` (no false alarm while the bounds hold); one parity dimension (seven strings) needs no more
  than the strings' own tests. With the error model (quantisation bounded, the rest independent, :func:`bound_along`)
  every check keeps its direction and takes that model's bound along it.
* **Protection level** -- how far can the pose be off, given that the test passed with *these* residuals? With a
  fault on string k, ``r - f Q_k`` (in parity coordinates) must lie in Z, which bounds f to an interval
  ``[f_lo, f_hi]`` (every check above, shifted by the observed residual; an empty or unbounded interval means the
  string is not checked by the others here). The pose error is ``G (e + f u_k)`` (G = (J_u^T J_u)^-1 J_u^T), so in
  position at most ``||(|G| eb)[:3]|| + max(|f_lo|, |f_hi|) ||G_k[:3]||``, and the protection level is the worst
  of that over the strings (and the fault-free bound). A bound on the error, noise and hidden fault together:
  a consistent sample is a pose to trust where it is at most the alert limit.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .fk import jacobian_into

TINY = 1e-12  # a coefficient below this carries no information (M's entries are at most 1)
# Scratch: every compiled function here takes an optional float64 workspace ``ws`` (at least WS_INTEGRITY long
# for eight strings) and then allocates nothing; without it, each allocates its small arrays (the Python callers)
WS_INVERSE = 36
WS_PROJECTOR = 56 + WS_INVERSE
WS_PROTECTION = 14
WS_INTEGRITY = 196 + max(WS_PROJECTOR, WS_PROTECTION, 8)


@njit(cache=True, fastmath=False, nogil=True)
def bound_along(a, ebound):
    """The bound on ``sum_l a_l e_l`` for coefficients a (n,) (0 for a string that does not enter): with an (n,)
    ebound every error is bounded and the bound is the worst case ``sum_l |a_l| eb_l``; with a (2n,) error model
    ``[q_l / 2 ..., c_l ...]`` (redundant.error_model_mm) the quantisation is bounded and the rest independent from
    string to string, ``sum_l |a_l| q_l / 2 + sqrt(sum_l (a_l c_l)^2)``."""
    n = a.shape[0]
    lin = 0.0
    for ll in range(n):
        lin += abs(a[ll]) * ebound[ll]
    if ebound.shape[0] == n:
        return lin
    s = 0.0
    for ll in range(n):
        v = a[ll] * ebound[n + ll]
        s += v * v
    return lin + math.sqrt(s)


@njit(cache=True, fastmath=False, nogil=True)
def normal_equations(J, r, use, A, g):
    """A = J_u^T J_u (6, 6), g = J_u^T r_u (6,)."""
    for a in range(6):
        g[a] = 0.0
        for b in range(6):
            A[a, b] = 0.0
    for i in range(J.shape[0]):
        if use[i] == 0:
            continue
        for a in range(6):
            g[a] += J[i, a] * r[i]
            for b in range(a, 6):
                A[a, b] += J[i, a] * J[i, b]
    for a in range(6):
        for b in range(a):
            A[a, b] = A[b, a]


@njit(cache=True, fastmath=False, nogil=True)
def inverse6(A, Ainv, ws=None):
    """Ainv = A^-1 (6 x 6) by Gauss-Jordan elimination with partial pivoting, in a copy (in ws, when given); False
    when a pivot is below 1e-10 of the largest entry (numerically singular: the test of ``fk.solve6``)."""
    if ws is None:
        M = A.copy()
    else:
        M = ws[0:36].reshape((6, 6))
        M[:, :] = A
    scale = 0.0
    for i in range(6):
        for j in range(6):
            Ainv[i, j] = 1.0 if i == j else 0.0
            scale = max(scale, abs(M[i, j]))
    if scale == 0.0 or not math.isfinite(scale):
        return False
    for k in range(6):
        p = k
        for i in range(k + 1, 6):
            if abs(M[i, k]) > abs(M[p, k]):
                p = i
        if abs(M[p, k]) < 1e-10 * scale:
            return False
        if p != k:
            for j in range(6):
                M[k, j], M[p, j] = M[p, j], M[k, j]
                Ainv[k, j], Ainv[p, j] = Ainv[p, j], Ainv[k, j]
        inv = 1.0 / M[k, k]
        for j in range(6):
            M[k, j] *= inv
            Ainv[k, j] *= inv
        for i in range(6):
            f = M[i, k]
            if i != k and f != 0.0:
                for j in range(6):
                    M[i, j] -= f * M[k, j]
                    Ainv[i, j] -= f * Ainv[k, j]
    return True


@njit(cache=True, fastmath=False, nogil=True)
def projector(B, H, use, x, J, Ainv, Mm, ws=None):
    """At pose x: J (n, 6) every string's row, Ainv = (J_u^T J_u)^-1 (6, 6) and Mm (n, n), ``M_ij = delta_ij -
    J_i Ainv J_j^T`` for included j (0 for an excluded j; rows of excluded strings too). False: J_u^T J_u singular."""
    n = B.shape[0]
    if ws is None:
        A = np.empty((6, 6))
        g = np.empty(6)
        col = np.empty(6)
        z = np.zeros(n)
    else:  # A 36, g 6, col 6, z 8, then inverse6's 36
        A = ws[0:36].reshape((6, 6))
        g = ws[36:42]
        col = ws[42:48]
        z = ws[48 : 48 + n]
        z[:] = 0.0
    jacobian_into(B, H, x, J)
    normal_equations(J, z, use, A, g)
    if not (inverse6(A, Ainv) if ws is None else inverse6(A, Ainv, ws[56:])):
        return False
    for i in range(n):
        for a in range(6):
            s = 0.0
            for b in range(6):
                s += J[i, b] * Ainv[b, a]
            col[a] = s
        for j in range(n):
            if use[j] == 0:
                Mm[i, j] = 0.0
                continue
            v = -(col[0] * J[j, 0] + col[1] * J[j, 1] + col[2] * J[j, 2] + col[3] * J[j, 3] + col[4] * J[j, 4]
                  + col[5] * J[j, 5])  # fmt: skip
            Mm[i, j] = v + 1.0 if i == j else v
    return True


@njit(cache=True, fastmath=False, nogil=True)
def _rest_of_column(Mm, use, Q, d, j, v):
    """v = column j of M over the included rows minus its part in Q[:, :d]; returns ||v||^2."""
    n = Mm.shape[0]
    for i in range(n):
        v[i] = Mm[i, j] if use[i] != 0 else 0.0
    for c in range(d):
        dot = 0.0
        for i in range(n):
            dot += Q[i, c] * v[i]
        for i in range(n):
            v[i] -= dot * Q[i, c]
    s = 0.0
    for i in range(n):
        s += v[i] * v[i]
    return s


@njit(cache=True, fastmath=False, nogil=True)
def parity_basis(Mm, use, Q, ws=None):
    """Q (n, 2): an orthonormal basis of the parity space (Gram-Schmidt on M's columns, the largest first; rows of
    excluded strings 0). Returns its dimension: m - 6 for m included strings, at most 2 (eight strings)."""
    n = Mm.shape[0]
    v = np.empty(n) if ws is None else ws[0:n]
    for i in range(n):
        Q[i, 0] = 0.0
        Q[i, 1] = 0.0
    d = 0
    for _t in range(2):
        best = -1
        best_s = 1e-12
        for j in range(n):
            if use[j] != 0:
                s = _rest_of_column(Mm, use, Q, d, j, v)
                if s > best_s:
                    best_s = s
                    best = j
        if best < 0:
            break
        _rest_of_column(Mm, use, Q, d, best, v)
        nv = math.sqrt(best_s)
        for i in range(n):
            Q[i, d] = v[i] / nv
        d += 1
    return d


@njit(cache=True, fastmath=False, nogil=True)
def _edges(Q, use, ebound, E, coef):
    """The edge checks of a 2-dimensional parity space into E (n, 3): per included string j the unit normal of its
    generator Q_j and Z's extent along it, [w0, w1, h]; h = -1 where Q_j is too short to give an edge (and for an
    excluded string). coef (n,): scratch."""
    n = Q.shape[0]
    for j in range(n):
        E[j, 2] = -1.0
        q0, q1 = Q[j, 0], Q[j, 1]
        nq = math.sqrt(q0 * q0 + q1 * q1)
        if use[j] == 0 or nq < 1e-9:
            continue
        w0, w1 = -q1 / nq, q0 / nq
        for ll in range(n):
            coef[ll] = w0 * Q[ll, 0] + w1 * Q[ll, 1] if use[ll] != 0 else 0.0
        E[j, 0] = w0
        E[j, 1] = w1
        E[j, 2] = bound_along(coef, ebound)


@njit(cache=True, fastmath=False, nogil=True)
def _fault_interval(Mm, Q, E, d, use, r, p0, p1, tol, k):
    """The faults f on string k that leave the observed residuals inside the test (module docstring) -> max |f|
    over that interval (inf: unbounded, the string is not checked here)."""
    n = Mm.shape[0]
    lo, hi = -math.inf, math.inf
    for i in range(n):
        m = Mm[i, k]
        if use[i] != 0 and abs(m) > TINY:
            a, b = (r[i] - tol[i]) / m, (r[i] + tol[i]) / m
            lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
    if d == 2:
        for j in range(n):
            w0, w1, h = E[j, 0], E[j, 1], E[j, 2]
            if h < 0.0:
                continue
            m = w0 * Q[k, 0] + w1 * Q[k, 1]
            if abs(m) > TINY:
                pw = w0 * p0 + w1 * p1
                a, b = (pw - h) / m, (pw + h) / m
                lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
    return max(abs(lo), abs(hi))


@njit(cache=True, fastmath=False, nogil=True)
def _protection(J, Ainv, Mm, Q, E, d, use, r, p0, p1, ebound, tol, ws=None):
    """The protection level (mm) from the quantities of :func:`integrity` (module docstring)."""
    n = J.shape[0]
    if ws is None:
        gk = np.empty(6)
        coef = np.empty(n)
    else:
        gk = ws[0:6]
        coef = ws[6 : 6 + n]
    nb = 0.0
    for a in range(3):
        for j in range(n):
            gaj = 0.0
            if use[j] != 0:
                for b in range(6):
                    gaj += Ainv[a, b] * J[j, b]
            coef[j] = gaj
        s = bound_along(coef, ebound)
        nb += s * s
    worst = 0.0
    for k in range(n):
        if use[k] == 0:
            continue
        for a in range(3):
            s = 0.0
            for b in range(6):
                s += Ainv[a, b] * J[k, b]
            gk[a] = s
        dxn = math.sqrt(gk[0] * gk[0] + gk[1] * gk[1] + gk[2] * gk[2])
        pl = _fault_interval(Mm, Q, E, d, use, r, p0, p1, tol, k) * dxn
        if pl > worst:
            worst = pl
    return math.sqrt(nb) + worst


@njit(cache=True, fastmath=False, nogil=True)
def integrity(B, H, use, x, r, ebound, tol, want_pl, ws=None):
    """The consistency test (and, with ``want_pl``, the protection level) at the least-squares pose x of the
    included strings -> (checks failed, a lower bound of sigma_min of J_u, protection level mm or 0).

    r (n,): every string's residual at x; ebound (n,) or (2n,): each length's error bound or error model (mm,
    :func:`bound_along`); tol (n,) receives each
    string's own tolerance (an excluded string's: its residual's bound, for its return). "Checks failed" counts the
    included strings over their tolerance, plus one when the residuals leave the set the errors can produce in a
    direction no single string's test sees (eight strings): 0 is consistent. A singular J_u fails every check."""
    n = B.shape[0]
    if ws is None:
        J = np.empty((n, 6))
        Ainv = np.empty((6, 6))
        Mm = np.empty((n, n))
        Q = np.empty((n, 2))
        coef = np.empty(n)
        E = np.empty((n, 3))
        ok = projector(B, H, use, x, J, Ainv, Mm)
    else:  # J 48, Ainv 36, Mm 64, Q 16, coef 8, E 24: 196, then the callees' scratch
        J = ws[0 : 6 * n].reshape((n, 6))
        Ainv = ws[48:84].reshape((6, 6))
        Mm = ws[84 : 84 + n * n].reshape((n, n))
        Q = ws[148 : 148 + 2 * n].reshape((n, 2))
        coef = ws[164 : 164 + n]
        E = ws[172 : 172 + 3 * n].reshape((n, 3))
        ok = projector(B, H, use, x, J, Ainv, Mm, ws[196:])
    if not ok:
        for i in range(n):
            tol[i] = 0.0
        return n, 0.0, math.inf
    tr = 0.0
    for a in range(6):
        tr += Ainv[a, a]
    sigma_lb = 1.0 / math.sqrt(tr) if tr > 0.0 else 0.0
    bad = 0
    for i in range(n):
        for j in range(n):
            coef[j] = Mm[i, j]  # 0 for an excluded j
        if use[i] == 0:
            coef[i] = 1.0  # an excluded string's residual carries its own error too
        tol[i] = bound_along(coef, ebound)
        if use[i] != 0 and abs(r[i]) > tol[i]:
            bad += 1
    m = 0
    for i in range(n):
        m += use[i] != 0
    # the basis only where the polygon's edges add checks (two parity dimensions); with one, the strings' own
    # tests are the exact test and the protection level needs M alone
    d = max(0, m - 6)
    if d >= 2:
        d = parity_basis(Mm, use, Q) if ws is None else parity_basis(Mm, use, Q, ws[196:])
    p0, p1 = 0.0, 0.0
    for i in range(n):
        if use[i] != 0 and d == 2:
            p0 += Q[i, 0] * r[i]
            p1 += Q[i, 1] * r[i]
    if d == 2:
        _edges(Q, use, ebound, E, coef)
        for j in range(n):
            if E[j, 2] >= 0.0 and abs(E[j, 0] * p0 + E[j, 1] * p1) > E[j, 2]:
                bad += 1
                break
    if not want_pl:
        return bad, sigma_lb, 0.0
    if ws is None:
        return bad, sigma_lb, _protection(J, Ainv, Mm, Q, E, d, use, r, p0, p1, ebound, tol)
    return bad, sigma_lb, _protection(J, Ainv, Mm, Q, E, d, use, r, p0, p1, ebound, tol, ws[196:])


@njit(cache=True, fastmath=False, nogil=True)
def consistency(B, H, use, x, r, ebound, tol, ws=None):
    """:func:`integrity` without the protection level -> (checks failed, lower bound of sigma_min)."""
    bad, slb, _pl = integrity(B, H, use, x, r, ebound, tol, False, ws)
    return bad, slb


@njit(cache=True, fastmath=False, nogil=True)
def protection_level(B, H, use, x, r, ebound):
    """The protection level (mm) at pose x given the residuals r there (zeros: before any reading)."""
    tol = np.empty(B.shape[0])
    _bad, _slb, pl = integrity(B, H, use, x, r, ebound, tol, True)
    return pl


__all__ = [
    "bound_along",
    "consistency",
    "integrity",
    "normal_equations",
    "parity_basis",
    "projector",
    "protection_level",
]
