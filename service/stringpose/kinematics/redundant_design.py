"""Where to put strings 7 and 8: attachment points on the ring's inner surface and the helmet, chosen by measurement.

What a redundant string has to give (kinematics/redundant.py):

* **identifiability** -- a fault on string k shows as the residual ``P e_k f`` (P the projector on the residual
  space of the Jacobian J of all strings). It is visible at all iff the strings without k still fix the pose, and
  the faults of strings j and k are told apart iff the strings without both still fix it. With eight strings that
  is: *every six of them* must form a non-singular platform. The measure is the worst case, over a sample of the
  workspace and over the six-string subsets that hold the new string, of sigma_min of their inverse Jacobian
  (mm per mm and mm per rad, like the core's NEAR_SINGULAR gate). The six strings of Table 2 on their own have a
  singular surface near +14 deg pitch; no choice of the others changes that subset, so it is left out of the
  measure (it only matters when both new strings fail at once).
* **conditioning** -- the worst-case pose error of a one-count error on every length (the count box
  ``[-q, q]^n``, q = 1/counts_per_mm): ``max_i sum_j |J^+_ij| q`` in translation (mm) and rotation (deg), over the
  sample.
* **separability** -- whether one reading tells a fault on string j from one on string k: the angle between their
  fault lines ``M e_j`` and ``M e_k`` and the smallest fault it is sure to tell apart at the error bound
  (:func:`separability`). Zero exactly where the six strings without j and k are singular, so it is not
  identifiability's conditioning but shares its zeros; with seven strings every pair is inseparable.
* **uniqueness** -- the fraction of the workspace where the quantised lengths have exactly one consistent solution
  (``redundant.all_solutions_n``): valid without continuity.

Constraints on a candidate: its base point on the ring's inner cylinder (radius and half-width of the ring: those
of the geometry's base points unless given), its helmet point on the helmet's cylinder (likewise), its length
inside the encoder's window (with a margin) everywhere in the workspace sample, and at least ``clearance_mm`` from
every other string everywhere (no two strings crossing, nor rubbing), and it may run no deeper into the helmet (the
cylinder of its attachment band, in the helmet frame) than the given strings do, plus 1 mm.

The search is greedy: the best seventh string given the six, then the best eighth given the seven, over a grid of
candidates (angle of the base point, angle of the helmet point relative to it, heights on the ring and on the
helmet), scored by conditioning (the fraction of the sample where all strings together clear the NEAR_SINGULAR
gate), protection and, for an eighth string, separation (:func:`separation_score`), plus half the identifiability
(the mean over the sample of the subsets' worst sigma_min relative to the gate, capped at 1); the best few are
then ranked by the measured valid (unique, well-conditioned) fraction. Pure computation, no files.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import redundant as rd
from . import redundant_parity as rp
from . import uniqueness as uq
from .geometry import MAX_LEGS, Geometry
from .ik import euler_rate_matrix, inverse_jacobian, leg_vectors_from_pose, lengths_from_pose
from .rotations import matrix_from_euler_zyx


@dataclass(frozen=True)
class DesignSpace:
    """Where strings may go and what they must satisfy (mm, deg)."""

    max_translation_mm: float = 15.0
    max_rotation_deg: float = 15.0
    min_length_mm: float = 2.0
    max_length_mm: float = 198.0
    length_margin_mm: float = 5.0
    clearance_mm: float = 5.0
    ring_radius_mm: float | None = None  # default: the mean radius of the geometry's base points
    ring_half_width_mm: float | None = None  # default: the largest |z| of its base points
    helmet_radius_mm: float | None = None  # default: the mean radius of its helmet points
    helmet_half_height_mm: float | None = None  # default: the largest |z| of its helmet points
    angle_step_deg: float = 15.0
    offsets_deg: tuple[float, ...] = (-60.0, -45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0, 60.0)
    heights: tuple[float, ...] = (-1.0, 0.0, 1.0)  # fractions of the half-width / half-height
    counts_per_mm: float = 60.0
    min_sigma: float = 0.15
    noise_mm: float = 0.02
    separable_mm: float = 1.0  # every pair of strings told apart by one reading from this fault size on
    poses: int = 200
    seed: int = 0


@dataclass
class Candidate:
    base_mm: np.ndarray
    helmet_mm: np.ndarray
    identifiability: float  # mean over the poses of min(1, worst sigma_min of the 6-subsets holding it / min_sigma)
    worst_sigma: float  # the worst case over the poses and those subsets of sigma_min
    conditioned: float  # the fraction of the poses where all strings together clear min_sigma (not NEAR_SINGULAR)
    worst_full_sigma: float  # the worst case of that sigma_min
    lengths_mm: tuple[float, float]
    clearance_mm: float
    protected: float = 0.0  # the fraction of the poses where the protection level is below the alert limit
    separation: float = 0.0  # mean over the poses of min(1, separable_mm / the worst pair's fault_mm); 0 below 8

    @property
    def score(self) -> float:
        """Conditioning (it decides the valid fraction), protection (the fraction a hidden fault cannot spoil) and
        separation (the faults one reading names) first, identifiability second."""
        return self.conditioned + self.protected + self.separation + 0.5 * self.identifiability


@dataclass
class DesignResult:
    geometry: Geometry
    added: list[Candidate]
    table: dict[int, dict[str, float]]  # n strings -> fractions (valid, ambiguous, singular) and sensitivity
    seconds: float
    meta: dict[str, Any] = field(default_factory=dict)


def sample_poses(space: DesignSpace, n: int, seed: int) -> np.ndarray:
    """n poses uniform in the workspace (ball in translation, box in angles) plus its 14 extreme corners."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    t = d * space.max_translation_mm * rng.uniform(size=(n, 1)) ** (1.0 / 3.0)
    r = math.radians(space.max_rotation_deg)
    a = rng.uniform(-r, r, size=(n, 3))
    corners = np.array([[0, 0, 0, *c] for c in itertools.product((-r, r), repeat=3)], dtype=float)
    axes = np.array([[s * space.max_translation_mm if i == j else 0.0 for j in range(3)] + [0.0] * 3
                     for i in range(3) for s in (-1, 1)])  # fmt: skip
    return np.vstack([np.hstack([t, a]), corners, axes])


def _surfaces(geometry: Geometry, space: DesignSpace) -> tuple[float, float, float, float]:
    b, h = geometry.base_mm, geometry.helmet_mm
    rr = space.ring_radius_mm or float(np.mean(np.hypot(b[:, 0], b[:, 1])))
    rw = space.ring_half_width_mm or float(np.max(np.abs(b[:, 2])))
    hr = space.helmet_radius_mm or float(np.mean(np.hypot(h[:, 0], h[:, 1])))
    hh = space.helmet_half_height_mm or float(np.max(np.abs(h[:, 2])))
    return rr, rw, hr, hh


def candidates(geometry: Geometry, space: DesignSpace) -> tuple[np.ndarray, np.ndarray]:
    """The grid of candidate strings -> base points (m, 3), helmet points (m, 3)."""
    rr, rw, hr, hh = _surfaces(geometry, space)
    bs, hs = [], []
    for th in np.arange(0.0, 360.0, space.angle_step_deg):
        for off in space.offsets_deg:
            for zb in space.heights:
                for zh in space.heights:
                    t, p = math.radians(th), math.radians(th + off)
                    bs.append([rr * math.cos(t), rr * math.sin(t), zb * rw])
                    hs.append([hr * math.cos(p), hr * math.sin(p), zh * hh])
    return np.array(bs), np.array(hs)


def _jacobian_rows(base: np.ndarray, helmet: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(m, 3), (m, 3), (P, 6) -> (P, m, 6) inverse-Jacobian rows of those strings at each pose (as ik.inverse_jacobian:
    [u, (R H x u) . E])."""
    R = matrix_from_euler_zyx(poses[:, 3:6])
    q = np.einsum("pab,mb->pma", R, helmet)
    p = q + poses[:, None, :3] - base[None]
    u = p / np.linalg.norm(p, axis=-1, keepdims=True)
    w = np.cross(q, u)
    E = euler_rate_matrix(poses[:, 3:6])  # (P, 3, 3)
    return np.concatenate([u, np.einsum("pma,pab->pmb", w, E)], axis=-1)


def _segments(base: np.ndarray, helmet: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """String end points in the ring frame: B (m, 3) and R H + t (P, m, 3)."""
    R = matrix_from_euler_zyx(poses[:, 3:6])
    return base, np.einsum("pab,mb->pma", R, helmet) + poses[:, None, :3]


def _segment_distance(p0, p1, q0, q1) -> np.ndarray:
    """Closest distance between segments p0-p1 and q0-q1 (broadcast over leading axes), sampled finely."""
    s = np.linspace(0.0, 1.0, 21)
    a = p0[..., None, :] + (p1 - p0)[..., None, :] * s[:, None]  # (..., 21, 3)
    b = q0[..., None, :] + (q1 - q0)[..., None, :] * s[:, None]
    d = np.linalg.norm(a[..., :, None, :] - b[..., None, :, :], axis=-1)
    return d.min(axis=(-1, -2))


def helmet_depth_mm(b: np.ndarray, h: np.ndarray, poses: np.ndarray, radius_mm: float, half_height_mm: float) -> float:
    """How deep the string runs into the helmet at worst over the sample: the helmet is the cylinder of its attachment
    band (radius, |z| <= half-height; helmet frame), and the depth is how far a point of the string inside the band
    lies inside the cylinder, or inside its own helmet point's radius if that is smaller (0: never inside)."""
    R = matrix_from_euler_zyx(poses[:, 3:6])  # (P, 3, 3)
    b_h = np.einsum("pba,pb->pa", R, b[None, :] - poses[:, :3])  # the ring point in the helmet frame
    s = np.linspace(0.05, 1.0, 20)
    pts = h[None, None, :] + (b_h - h)[:, None, :] * s[None, :, None]
    inner = min(radius_mm, float(np.hypot(h[0], h[1])))
    band = np.abs(pts[..., 2]) <= half_height_mm
    depth = np.where(band, inner - np.hypot(pts[..., 0], pts[..., 1]), 0.0)
    return float(max(0.0, depth.max()))


def protected_fraction(geometry: Geometry, poses: np.ndarray, space: DesignSpace) -> float:
    """The fraction of the poses where every string included, the protection level (redundant_parity.protection_level,
    with the design's noise bound) is at most redundant.ALERT_MM: where a VALID pose is guarded against any fault of
    one string the consistency test cannot see."""
    B = np.ascontiguousarray(geometry.base_mm, dtype=np.float64)
    H = np.ascontiguousarray(geometry.helmet_mm, dtype=np.float64)
    n = geometry.n_legs
    use = np.ones(n, dtype=np.int64)
    eb = rd.error_model_mm(n, space.counts_per_mm, space.noise_mm)
    r = np.zeros(n)  # before any reading: the fault the test cannot see on residuals of zero
    ok = 0
    for x in poses:
        x = np.ascontiguousarray(x, dtype=np.float64)
        ok += rp.protection_level(B, H, use, x, r, eb) <= rd.ALERT_MM
    return ok / max(1, len(poses))


def separation_score(geometry: Geometry, poses: np.ndarray, space: DesignSpace) -> float:
    """The design's separation term: the mean over the poses of ``min(1, separable_mm / f)``, f the fault size
    from which one reading tells every pair of strings apart there (:func:`separability`); 0 below eight strings."""
    if geometry.n_legs - 6 != 2:
        return 0.0
    M = residual_projectors(geometry, poses)
    f = _pair_faults_mm(M, rd.error_model_mm(geometry.n_legs, space.counts_per_mm, space.noise_mm))
    worst = f.reshape(len(poses), -1).max(axis=1)
    return float(np.mean(np.minimum(1.0, space.separable_mm / np.maximum(worst, 1e-12))))


def separability_summary(geometry: Geometry, poses: np.ndarray, space: DesignSpace) -> dict[str, Any]:
    """:func:`separability` as JSON-able figures: the fraction of the poses where one reading tells every pair apart
    from ``separable_mm`` on, the median over the poses of the worst pair's fault size (None: never, seven strings),
    the worst pair (1-based; None with seven strings, where every pair is alike) and its sine."""
    s = separability(geometry, poses, space)
    med = s.median_fault_mm
    return {
        "separable": s.separable,
        "separable_mm": space.separable_mm,
        "pair_fault_mm_median": med if math.isfinite(med) else None,
        "worst_pair": [s.worst_sine_pair[0] + 1, s.worst_sine_pair[1] + 1] if geometry.n_legs > 7 else None,
        "worst_sine": s.worst_sine,
    }


def residual_projectors(geometry: Geometry, poses: np.ndarray) -> np.ndarray:
    """(P, 6) poses -> (P, n, n) the residual projector ``M = I - J (J^T J)^-1 J^T`` of all strings at each pose: a
    fault f on string k leaves the residuals ``f M e_k`` (its *fault line*; ``M e_j . M e_k = M_jk``)."""
    J = inverse_jacobian(poses, geometry)
    G = np.linalg.solve(np.einsum("pia,pib->pab", J, J), np.swapaxes(J, 1, 2))  # (P, 6, n)
    return np.eye(geometry.n_legs)[None] - np.einsum("pia,paj->pij", J, G)


@dataclass(frozen=True)
class Separability:
    """How well one reading tells the faults of two strings apart, over a sample of poses (strings 0-based).

    ``sine`` (n, n): the worst over the poses of the sine of the angle between the fault lines of strings j and k
    (0: parallel, one reading cannot tell them apart at any size; 1 on the diagonal). ``fault_mm`` (n, n): the worst
    over the poses of the smallest fault on either string that one reading is sure to tell from any fault of the
    other at the error bound (inf: never, as with seven strings, whose residual space is a line)."""

    sine: np.ndarray
    fault_mm: np.ndarray
    worst_sine: float
    worst_sine_pair: tuple[int, int]
    worst_sine_pose: np.ndarray
    worst_fault_mm: float
    worst_fault_pair: tuple[int, int]
    worst_fault_pose: np.ndarray
    separable: float  # the fraction of the poses where every pair is told apart at or above separable_mm
    median_fault_mm: float  # the median over the poses of the worst pair's fault_mm there


def _pair_sines(M: np.ndarray) -> np.ndarray:
    """(P, n, n) projectors -> (P, n, n) sine of the angle between fault lines j and k (0 where one is 0)."""
    d = np.sqrt(np.maximum(np.einsum("pii->pi", M), 0.0))
    den = d[:, :, None] * d[:, None, :]
    cos = np.divide(M, den, out=np.ones_like(M), where=den > 1e-9)
    return np.sqrt(np.maximum(0.0, 1.0 - np.minimum(cos * cos, 1.0)))


def _bound_along_rows(A: np.ndarray, ebound: np.ndarray) -> np.ndarray:
    """``redundant_parity.bound_along`` of every row of A (..., n) at once (the compiled one takes one row)."""
    n = A.shape[-1]
    lin = np.abs(A) @ ebound[:n]
    if ebound.shape[0] == n:
        return lin
    return lin + np.sqrt(np.sum((A * ebound[n:]) ** 2, axis=-1))


def _pair_faults_mm(M: np.ndarray, ebound: np.ndarray) -> np.ndarray:
    """(P, n, n) projectors -> (P, n, n) the smallest fault on j or k that one reading is sure to tell apart.

    In parity coordinates (orthonormal basis of M's range, string j's row Q_j) a fault f on j gives ``f Q_j + e``;
    a fault on k can explain it only if its component along the unit normal w_k of Q_k is within the errors'
    extent h_k there (``redundant_parity.bound_along`` of ``w_k . Q_l``), so it is sure to be refused once
    ``|f| |w_k . Q_j| > 2 h_k``. The pair's figure is the larger of the two directions; inf with one parity
    dimension (seven strings: every fault line is the same line)."""
    P, n, _ = M.shape
    if n - 6 != 2:
        return np.where(np.eye(n, dtype=bool)[None], 0.0, np.full((P, n, n), np.inf))
    Q = np.linalg.eigh(M)[1][:, :, -2:]  # (P, n, 2): the eigenvectors of eigenvalue 1
    nq = np.linalg.norm(Q, axis=2, keepdims=True)
    W = np.stack([-Q[..., 1], Q[..., 0]], axis=-1) / np.maximum(nq, 1e-300)  # (P, n, 2) w_k
    A = np.einsum("pkc,plc->pkl", W, Q)  # A[p, k, l] = w_k . Q_l
    h = _bound_along_rows(A, ebound)  # (P, n) h_k
    a = np.abs(A)
    f = np.divide(2.0 * h[:, :, None], a, out=np.full_like(a, np.inf), where=a > 1e-12)  # f[p, k, j]: j told from k
    f[nq[..., 0] < 1e-9] = np.inf
    out = np.maximum(f, np.swapaxes(f, 1, 2))
    np.einsum("pii->pi", out)[:] = 0.0
    return out


def separability(geometry: Geometry, poses: np.ndarray, space: DesignSpace) -> Separability:
    """The pairwise separability of single-string faults over the poses (:class:`Separability`), with the error
    model the rule runs on (quantisation at ``counts_per_mm``, ``noise_mm`` on every string)."""
    M = residual_projectors(geometry, poses)
    n = geometry.n_legs
    sine = _pair_sines(M)
    fault = _pair_faults_mm(M, rd.error_model_mm(n, space.counts_per_mm, space.noise_mm))
    iu = np.triu_indices(n, 1)
    s_pairs, f_pairs = sine[:, iu[0], iu[1]], fault[:, iu[0], iu[1]]  # (P, pairs)
    ps, qs = np.unravel_index(np.argmin(s_pairs), s_pairs.shape)
    pf, qf = np.unravel_index(np.argmax(f_pairs), f_pairs.shape)
    return Separability(
        sine=sine.min(axis=0), fault_mm=fault.max(axis=0),
        worst_sine=float(s_pairs[ps, qs]), worst_sine_pair=(int(iu[0][qs]), int(iu[1][qs])),
        worst_sine_pose=poses[ps].copy(),
        worst_fault_mm=float(f_pairs[pf, qf]), worst_fault_pair=(int(iu[0][qf]), int(iu[1][qf])),
        worst_fault_pose=poses[pf].copy(),
        separable=float(np.mean(f_pairs.max(axis=1) <= space.separable_mm)),
        median_fault_mm=float(np.median(f_pairs.max(axis=1))),
    )  # fmt: skip


def _sigma_min(M: np.ndarray) -> np.ndarray:
    """(..., k, 6) -> (...,) sigma_min, from the eigenvalues of M^T M."""
    w = np.linalg.eigvalsh(np.einsum("...ka,...kb->...ab", M, M))
    return np.sqrt(np.maximum(w[..., 0], 0.0))


def evaluate_candidate(J_cur: np.ndarray, J_new: np.ndarray) -> np.ndarray:
    """(P, n, 6) current rows, (P, 6) the candidate's -> (P,) min sigma_min over the 6-subsets holding it."""
    n = J_cur.shape[1]
    worst = np.full(J_cur.shape[0], np.inf)
    for rest in itertools.combinations(range(n), 5):
        M = np.concatenate([J_cur[:, list(rest), :], J_new[:, None, :]], axis=1)
        worst = np.minimum(worst, _sigma_min(M))
    return worst


def best_candidates(geometry: Geometry, space: DesignSpace, poses: np.ndarray, keep: int = 5) -> list[Candidate]:
    """The ``keep`` best next strings for ``geometry`` by worst-case identifiability, feasible ones only."""
    bs, hs = candidates(geometry, space)
    _rr, _rw, hr, hh = _surfaces(geometry, space)
    # a new string may run no deeper into the helmet's band than the given strings do (+ 1 mm)
    max_depth = 1.0 + max(helmet_depth_mm(geometry.base_mm[i], geometry.helmet_mm[i], poses, hr, hh)
                          for i in range(geometry.n_legs))  # fmt: skip
    J_cur = inverse_jacobian(poses, geometry)  # (P, n, 6)
    B_cur, E_cur = _segments(geometry.base_mm, geometry.helmet_mm, poses)
    lo = space.min_length_mm + space.length_margin_mm
    hi = space.max_length_mm - space.length_margin_mm
    out: list[Candidate] = []
    for b, h in zip(bs, hs, strict=True):
        _, e = _segments(b[None], h[None], poses)  # (P, 1, 3)
        lengths = np.linalg.norm(e[:, 0, :] - b, axis=1)
        if lengths.min() < lo or lengths.max() > hi:
            continue
        if helmet_depth_mm(b, h, poses, hr, hh) > max_depth:
            continue
        # the distance to every other string at every pose (P, n)
        d = _segment_distance(np.broadcast_to(b, E_cur.shape), np.broadcast_to(e, E_cur.shape),
                              np.broadcast_to(B_cur, E_cur.shape), E_cur)  # fmt: skip
        clear = float(d.min())
        if clear < space.clearance_mm:
            continue
        J_new = _jacobian_rows(b[None], h[None], poses)[:, 0, :]
        sig = evaluate_candidate(J_cur, J_new)
        full = _sigma_min(np.concatenate([J_cur, J_new[:, None, :]], axis=1))
        ident = float(np.mean(np.minimum(sig / space.min_sigma, 1.0)))
        conditioned = float(np.mean(full >= space.min_sigma))
        gc = add_string(geometry, Candidate(b, h, 0, 0, 0, 0, (0, 0), 0))
        protected = protected_fraction(gc, poses, space)
        out.append(Candidate(b, h, ident, float(sig.min()), conditioned, float(full.min()),
                             (float(lengths.min()), float(lengths.max())), clear, protected,
                             separation_score(gc, poses, space)))  # fmt: skip
    out.sort(key=lambda c: -c.score)
    return out[:keep]


def add_string(geometry: Geometry, c: Candidate, name: str | None = None) -> Geometry:
    return Geometry(np.vstack([geometry.base_mm, c.base_mm]), np.vstack([geometry.helmet_mm, c.helmet_mm]),
                    np.r_[geometry.dl_mm, 0.0], name=name or geometry.name)  # fmt: skip


def sensitivity_per_count(geometry: Geometry, poses: np.ndarray, counts_per_mm: float) -> tuple[float, float]:
    """Worst case over the poses of the pose error from one count on every length (the count box, any signs):
    (mm, deg) -- ``max_i sum_j |J^+_ij| / counts_per_mm``."""
    J = inverse_jacobian(poses, geometry)
    Jp = np.linalg.pinv(J)  # (P, 6, n)
    per = np.abs(Jp).sum(axis=2) / counts_per_mm
    return float(per[:, :3].max()), float(np.degrees(per[:, 3:].max()))


def classify(geometry: Geometry, poses: np.ndarray, space: DesignSpace) -> dict[str, float]:
    """Fractions of the poses that are valid without continuity (one consistent solution, not near singular),
    ambiguous (another consistent solution inside the workspace) and singular (sigma_min < min_sigma), from the
    quantised lengths; with the worst-case sensitivity."""
    n_str = geometry.n_legs
    rmax = math.radians(space.max_rotation_deg)
    tmax = space.max_translation_mm
    inside = (np.sum(poses[:, :3] ** 2, axis=1) <= tmax * tmax + 1e-9) & np.all(np.abs(poses[:, 3:]) <= rmax + 1e-12,
                                                                              axis=1)  # fmt: skip
    x_in = poses[inside]
    J = inverse_jacobian(x_in, geometry)
    sing = _sigma_min(J) < space.min_sigma
    amb = np.zeros(len(x_in), bool)
    none = np.zeros(len(x_in), bool)
    for i, x in enumerate(x_in):
        if sing[i]:
            continue
        raw = lengths_from_pose(x, geometry) - geometry.dl_mm
        L = (np.floor(raw * space.counts_per_mm) + 0.5) / space.counts_per_mm + geometry.dl_mm
        seeds = np.vstack([x, np.zeros(6)])
        margin_mm, margin_rad = uq.SEARCH_MARGIN_MM, uq.SEARCH_MARGIN_RAD
        if n_str == 6:
            s = uq.all_solutions(geometry, L, tmax, rmax, extra_seeds=seeds, margin_mm=margin_mm, margin_rad=margin_rad)
        else:
            s = rd.all_solutions_n(geometry, L, tmax, rmax, space.counts_per_mm, space.noise_mm, extra_seeds=seeds,
                                   margin_mm=margin_mm, margin_rad=margin_rad)  # fmt: skip
        amb[i] = len(s) > 1
        none[i] = len(s) == 0
    n = max(1, len(x_in))
    t_mm, r_deg = sensitivity_per_count(geometry, x_in[~sing] if np.any(~sing) else x_in, space.counts_per_mm)
    return {
        "valid": float(np.sum(~sing & ~amb & ~none) / n),
        "protected": protected_fraction(geometry, x_in, space) if n_str > 6 else None,
        "separability": separability_summary(geometry, x_in, space) if n_str > 6 else None,
        "ambiguous": float(np.sum(amb) / n),
        "singular": float(np.sum(sing) / n),
        "no_solution": float(np.sum(none) / n),
        "worst_mm_per_count": t_mm,
        "worst_deg_per_count": r_deg,
        "poses": int(len(x_in)),
    }


def design(geometry: Geometry, space: DesignSpace | None = None, n_total: int = MAX_LEGS, keep: int = 4,
           rank_poses: int = 60) -> DesignResult:  # fmt: skip
    """Propose strings up to ``n_total`` on top of ``geometry`` (6 strings): greedy by identifiability, the best
    ``keep`` at each step ranked by the valid (unique) fraction over ``rank_poses`` poses; then the table for 6..n."""
    sp = space or DesignSpace()
    t0 = time.perf_counter()
    poses = sample_poses(sp, sp.poses, sp.seed)
    rank = sample_poses(sp, rank_poses, sp.seed + 1)[:rank_poses]
    g = geometry
    added: list[Candidate] = []
    steps: list[list[dict[str, Any]]] = []
    while g.n_legs < n_total:
        best = best_candidates(g, sp, poses, keep)
        if not best:
            raise ValueError(f"no feasible place for string {g.n_legs + 1} in this design space")
        scored = []
        for c in best:
            gc = add_string(g, c)
            cl = classify(gc, rank, sp)
            scored.append((cl["valid"], c.score, c, cl))
        scored.sort(key=lambda s: (-s[0], -s[1]))
        steps.append([{"valid": s[0], "score": s[1], "identifiability": s[2].identifiability,
                       "conditioned": s[2].conditioned, "protected": s[2].protected,
                       "base_mm": s[2].base_mm.round(2).tolist(),
                       "helmet_mm": s[2].helmet_mm.round(2).tolist()} for s in scored])  # fmt: skip
        c = scored[0][2]
        added.append(c)
        g = add_string(g, c)
    final = g.with_name(f"{geometry.name}+{n_total - geometry.n_legs}")
    table = {n: classify(final.subset(range(n)), poses, sp) for n in range(geometry.n_legs, n_total + 1)}
    return DesignResult(final, added, table, time.perf_counter() - t0, {"candidates_ranked": steps})


def design_report(result: DesignResult, base: Geometry, space: DesignSpace) -> dict[str, Any]:
    """The design as a JSON-able dict: the proposed points, their figures, the table for 6..n (what the CLI prints
    and the figure draws)."""
    g = result.geometry
    table = {str(n): v for n, v in result.table.items()}
    n_max = max(result.table)
    summary = ", ".join(f"{n} strings {100 * v['valid']:.1f} % valid" for n, v in sorted(result.table.items()))
    return {
        "geometry": {
            "name": g.name,
            "digest": g.digest(),
            "base_mm": g.base_mm.tolist(),
            "helmet_mm": g.helmet_mm.tolist(),
        },  # fmt: skip
        "base_geometry": {"name": base.name, "digest": base.digest()},
        "base_strings": base.n_legs,
        "added": [
            {
                "string": base.n_legs + 1 + i,
                "B_mm": c.base_mm.round(2).tolist(),
                "H_mm": c.helmet_mm.round(2).tolist(),
                "length_range_mm": [round(v, 1) for v in c.lengths_mm],
                "clearance_mm": round(c.clearance_mm, 1),
                "identifiability": round(c.identifiability, 3),
                "conditioned": round(c.conditioned, 3),
                "worst_sigma_min_all": round(c.worst_full_sigma, 3),
                "protected": round(c.protected, 3),
            }
            for i, c in enumerate(result.added)
        ],  # fmt: skip
        "table": table,
        "space": dataclasses.asdict(space),
        "seconds": round(result.seconds, 1),
        "summary": summary,
        "strings": n_max,
    }


def summary_text(report: dict[str, Any]) -> str:
    lines = [
        f"redundant strings on {report['base_geometry']['name']} ({report['base_strings']} strings), "
        f"workspace {report['space']['max_translation_mm']:g} mm / {report['space']['max_rotation_deg']:g} deg"
    ]
    for a in report["added"]:
        lines.append(
            f"  string {a['string']}: ring B {a['B_mm']} mm, helmet H {a['H_mm']} mm; length "
            f"{a['length_range_mm'][0]}-{a['length_range_mm'][1]} mm; >= {a['clearance_mm']} mm from the "
            f"others; conditioned {100 * a['conditioned']:.0f} % of the sample"
        )
    lines.append("  strings   valid  ambiguous  singular  worst mm/count  worst deg/count  poses  protected"
                 "  separable  pair fault mm (median)")  # fmt: skip
    for n, v in sorted(report["table"].items(), key=lambda kv: int(kv[0])):
        lines.append(
            f"  {int(n):7d}  {100 * v['valid']:5.1f} %  {100 * v['ambiguous']:6.1f} %  "
            f"{100 * v['singular']:6.1f} %  {v['worst_mm_per_count']:14.3f}  {v['worst_deg_per_count']:15.3f}"
            f"  {v['poses']:5d}  "
            + ("-" if v.get("protected") is None else f"{100 * v['protected']:.1f} %")
            + _separability_cells(v.get("separability"))
        )
    lines.append(
        f"  ({report['seconds']} s; valid: one consistent solution inside the workspace, not near singular; "
        f"protected: a hidden single-string fault moves the pose by at most {rd.ALERT_MM} mm; separable: one "
        f"reading tells every pair of strings' faults apart from {report['space']['separable_mm']:g} mm on)"
    )
    return "\n".join(lines)


def _separability_cells(sep: dict[str, Any] | None) -> str:
    if sep is None:
        return "  -  -"
    med = sep["pair_fault_mm_median"]
    return f"  {100 * sep['separable']:.1f} %  " + ("never (one fault line)" if med is None else f"{med:.1f}")


def geometry_yaml(report: dict[str, Any], base: Geometry, name: str) -> str:
    """The proposed geometry as a geometry file: the base geometry's legs as they are, the new ones with dL 0."""
    lines = [
        f"# {base.name} plus {len(report['added'])} redundant strings proposed by stringpose workspace --design",
        f"name: {name}",
        f'source: "{base.name} + stringpose workspace --design"',
        "legs:",
    ]
    for i in range(base.n_legs):
        b, h = base.base_mm[i], base.helmet_mm[i]
        lines.append(
            f"  - {{B_mm: [{b[0]:.2f}, {b[1]:.2f}, {b[2]:.2f}], H_mm: [{h[0]:.2f}, {h[1]:.2f}, {h[2]:.2f}], "
            f"dL_mm: {base.dl_mm[i]:.2f}}}"
        )
    for a in report["added"]:
        b, h = a["B_mm"], a["H_mm"]
        lines.append(
            f"  - {{B_mm: [{b[0]:.2f}, {b[1]:.2f}, {b[2]:.2f}], H_mm: [{h[0]:.2f}, {h[1]:.2f}, {h[2]:.2f}], "
            "dL_mm: 0.0}"
        )
    return "\n".join(lines) + "\n"


__all__ = [
    "design_report",
    "geometry_yaml",
    "summary_text","Candidate", "DesignResult", "DesignSpace", "classify", "design", "sensitivity_per_count",
           "leg_vectors_from_pose"]  # fmt: skip
