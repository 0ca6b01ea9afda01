"""The consistency test's bound on each string's length error, measured from a calibration's own readings.

The redundant rule (kinematics/redundant.py) trusts a set of lengths when every residual stays inside what the
length errors may produce: each length off by half a count at most (q / 2, q the quantisation step) plus the
string's calibration and noise error, of scale c_i (redundant.error_model_mm). A bound too loose hides faults
(the protection level grows with it, and
with it the share of the workspace where a consistent pose is UNPROTECTED); a bound too tight raises false
alarms. Neither the robot's ground truth nor a guess should set it: with more strings than six the lengths check
each other, so the residuals of the redundant least squares at the calibration's own poses measure it directly.

At a least-squares pose the residuals are ``r = M e`` (M the residual projector, redundant.py), so for independent
errors of variances ``s_j^2``, ``E[r_i^2] = sum_j M_ij^2 s_j^2``: pooled over the strings, ``E ||r||^2 = s^2
trace M`` (m - 6 per reading), an accurate figure; per string, the non-negative least-squares fit of that linear
model to the observed ``r_i^2`` over many poses (a variance-component estimate, refitted without residuals far out
of it), a much noisier one (the residuals mix the strings), used only where a string is clearly noisier than the
rest (OWN_FACTOR times the pooled figure). What the quantisation explains (``q^2 / 12``, uniform within half a
count) is taken off, the rest is each string's calibration and noise scale ``sigma_i``, and ``c_i = k_sigma *
sigma_i`` (4 by default). The rule adds the quantisation up at its worst and these as a root sum of squares
(redundant.error_model_mm): with the quantisation at its worst, noise alone then fails a string's test less often
than a 4-sigma excursion. Then the bound is checked against
the very readings it came from: where one would fail the consistency test, every ``c_i`` is scaled up until none
does (``scale`` > 1 says so). The readings must be single readings as the core tests them (not averages: an
average of k readings has 1/k of their noise variance) at poses spread over the workspace the rig will see.
Everything here is first order, like the test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Geometry
from .pose import NOMINAL_POSE

K_SIGMA = 4.0
FLOOR_MM = 0.001  # no string's c below this (a string whose residuals the quantisation explains alone)
CHECK_MARGIN = 1.1  # when the check must scale the bound up: in steps of this
OWN_FACTOR = 2.0  # a string's own error scale is used where it is this many times the strings' median
OUTLIER_Z = 5.0  # a residual this many predicted deviations out is left out of the variances' fit
MAX_SCALE = 2.0  # and never beyond this: a reading further out is a fault in the data, not noise


@dataclass(frozen=True)
class LengthErrorBounds:
    """c_mm (n,): each string's calibration and noise bound (mm), the ``noise_mm`` of the redundant rule;
    sigma_mm (n,): the estimated error scale beyond the quantisation; readings: how many solved readings it comes
    from (of ``offered``); scale: how much the check against those readings raised k_sigma * sigma (1: not at all);
    failing_before: readings that failed the consistency test with k_sigma * sigma before that."""

    c_mm: np.ndarray
    sigma_mm: np.ndarray
    readings: int
    offered: int
    scale: float
    failing_before: int
    counts_per_mm: float
    k_sigma: float

    def to_dict(self) -> dict:
        return {
            "c_mm": self.c_mm.tolist(),
            "sigma_mm": self.sigma_mm.tolist(),
            "readings": self.readings,
            "offered": self.offered,
            "scale": self.scale,
            "failing_before": self.failing_before,
            "counts_per_mm": self.counts_per_mm,
            "k_sigma": self.k_sigma,
        }


def _residual_model(geometry: Geometry, lengths_mm: np.ndarray, seeds: np.ndarray):
    """Every reading solved over all strings -> (poses (m, 6), residuals (m, n), projectors M (m, n, n)) of the
    converged ones (the compiled kernels of the rule itself)."""
    from .redundant import CONVERGED, RedundantFk
    from .redundant_parity import projector

    fk = RedundantFk(geometry)
    n = geometry.n_legs
    use = np.ones(n, dtype=np.int64)
    J, Ainv = np.empty((n, 6)), np.empty((6, 6))
    xs, rs, ms = [], [], []
    for lm, seed in zip(lengths_mm, seeds, strict=True):
        st, x, r = fk.lsq(lm, seed)
        M = np.empty((n, n))
        if st != CONVERGED or not np.all(np.isfinite(r)) or not projector(fk._B, fk._H, use, x, J, Ainv, M):
            continue
        xs.append(x)
        rs.append(r)
        ms.append(M)
    return np.array(xs).reshape(-1, 6), np.array(rs).reshape(-1, n), np.array(ms).reshape(-1, n, n)


def _failing(geometry: Geometry, poses: np.ndarray, r: np.ndarray, eb: np.ndarray) -> int:
    """How many of the solved readings fail the rule's consistency test with the error bounds eb (n,)."""
    from .redundant_parity import consistency

    B = np.ascontiguousarray(geometry.fk_base, dtype=np.float64)
    H = np.ascontiguousarray(geometry.helmet_mm, dtype=np.float64)
    use = np.ones(geometry.n_legs, dtype=np.int64)
    tol = np.empty(geometry.n_legs)
    return sum(consistency(B, H, use, x, ri, eb, tol)[0] != 0 for x, ri in zip(poses, r, strict=True))


def _scale_to_pass(geometry: Geometry, poses, r, half_count_mm: float, c: np.ndarray) -> tuple[float, int]:
    """The factor s >= 1 (in steps of CHECK_MARGIN, at most MAX_SCALE) with every reading consistent under the
    error model ``[q/2, s c]`` (redundant.error_model_mm), and how many readings failed at s = 1. Beyond MAX_SCALE
    a reading disagrees with the others far
    more than their own scatter: a faulty string or reading in the data, which must not widen the bound (a wide
    bound hides faults) -- ValueError."""
    qh = np.full(len(c), half_count_mm)
    fails = _failing(geometry, poses, r, np.r_[qh, c])
    s = 1.0
    left = fails
    while left:
        s *= CHECK_MARGIN
        if s > MAX_SCALE:
            raise ValueError(
                f"{left} of {len(r)} readings disagree with the others beyond {MAX_SCALE:g} times the strings' own "
                "error scale: a faulty string or reading in these data (remove it and measure again)"
            )
        left = _failing(geometry, poses, r, np.r_[qh, s * c])
    return s, fails


def _fit_variances(W: np.ndarray, y: np.ndarray, rounds: int = 3) -> np.ndarray:
    """The non-negative least squares of ``y ~ W v`` (rows: one residual of one reading; y its square), refitted
    without the residuals more than OUTLIER_Z of their predicted deviations out (a faulty reading must not widen
    the bound it is then checked against)."""
    from scipy.optimize import nnls

    keep = np.ones(y.shape[0], dtype=bool)
    v = np.zeros(W.shape[1])
    for _ in range(rounds):
        v, _res = nnls(W[keep], y[keep])
        keep = y <= OUTLIER_Z**2 * np.maximum(W @ v, 1e-300)
    return v


def _error_scales(M: np.ndarray, r: np.ndarray, q: float) -> np.ndarray:
    """(n,) each string's error scale beyond the quantisation (mm) from the residuals r (m, n) and projectors M
    (m, n, n): ``E[r_i^2] = sum_j M_ij^2 s_j^2``. Pooled over the strings (one s for all: ``E ||r||^2 = s^2 trace
    M``) the figure is accurate; each string's own is much noisier, the residuals mixing the strings. So a string
    whose own figure is over OWN_FACTOR times the strings' median (squared: variances) is fitted on its own, the
    others share one figure fitted beside it."""
    n = M.shape[-1]
    M2 = (M**2).reshape(-1, n)
    y = (r**2).reshape(-1)
    own = _fit_variances(M2, y)
    flagged = own > OWN_FACTOR**2 * np.median(own)  # the median: one noisy string does not move it
    W = np.column_stack([M2[:, ~flagged].sum(axis=1)] + [M2[:, j] for j in np.flatnonzero(flagged)])
    v = _fit_variances(W, y)
    var = np.full(n, v[0])
    var[flagged] = v[1:]
    return np.sqrt(np.maximum(var - q * q / 12.0, 0.0))


def length_error_bounds(geometry: Geometry, lengths_mm, counts_per_mm: float = 60.0, seeds=None,
                        k_sigma: float = K_SIGMA) -> LengthErrorBounds:  # fmt: skip
    """(m, n) geometric lengths (raw + dL, one reading per pose, m >= 10 n) of a 7- or 8-string ``geometry`` ->
    the bound per string (module docstring). ``seeds`` (m, 6): a pose near each reading (e.g. the robot's);
    default the nominal pose."""
    n = geometry.n_legs
    if n <= 6:
        raise ValueError("the lengths check each other only with more than six strings")
    L = np.asarray(lengths_mm, dtype=float)
    if L.ndim != 2 or L.shape[1] != n:
        raise ValueError(f"lengths_mm must have shape (m, {n}), got {L.shape}")
    S = np.broadcast_to(NOMINAL_POSE if seeds is None else np.asarray(seeds, dtype=float), (L.shape[0], 6))
    x, r, M = _residual_model(geometry, L, S)
    if r.shape[0] < 10 * n:
        raise ValueError(f"{r.shape[0]} readings solved (of {L.shape[0]}): at least {10 * n} are needed")
    q = 1.0 / counts_per_mm
    sigma = _error_scales(M, r, q)
    c = np.maximum(k_sigma * sigma, FLOOR_MM)
    scale, fails = _scale_to_pass(geometry, x, r, q / 2.0, c)
    return LengthErrorBounds(c * scale, sigma, int(r.shape[0]), int(L.shape[0]), scale, fails, counts_per_mm, k_sigma)


__all__ = ["LengthErrorBounds", "length_error_bounds", "K_SIGMA"]
