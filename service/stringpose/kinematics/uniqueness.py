"""Which solution of the six lengths is the helmet? The uniqueness search and the continuity rule.

A Stewart platform's forward kinematics has several real solutions for one set of six lengths. On this rig
another solution lies inside the workspace for many poses: past the singular surface near +14 deg pitch
(Table 2) the nominal-seeded Newton solve lands on a solution 2-15 mm from the truth, and even near the nominal
pose a second solution 15-25 mm / 8-15 deg away is common. Lengths alone cannot tell them apart: only the
workspace (the helmet cannot be outside it) and continuity (the head moves continuously) can. So:

* **Tracking** -- the previous tick gave a trusted (valid) pose: the seeded solve from it is taken if it lies
  within reach of it (:func:`within_reach`). The fast path, one solve.
* **Search** -- any other tick (start, after an outage, after an FK failure, after any invalid sample, or a
  tracking solve that jumped): Newton from a fixed set of seeds covering the workspace (:data:`SEEDS_UNIT`,
  scaled to the configured workspace) plus the caller's seeds (the last trusted pose, the nominal pose). The
  converged solutions inside the workspace are polished to ``tolerance_mm`` and deduplicated
  (:func:`search_solutions`), then :func:`choose` applies the **resolution rule**:

  1. exactly one solution in the workspace: it is the pose (UNIQUE);
  2. several, and a last trusted pose exists: the pose is the one solution within reach of it for the time
     elapsed since, provided every other solution is more than ``margin`` times that reach away (CONTINUITY);
  3. otherwise AMBIGUOUS: the sample is invalid, and so is every later one until rule 1 or 2 holds.

  Reach after ``dt_s``: ``max_speed_mm_s * dt + reach_margin_mm`` in translation and
  ``max_angular_speed_rad_s * dt + reach_margin_rad`` on every Euler angle. After a 1 ms gap that is ~1 mm, far
  less than the distance to another solution; after a long outage it takes in everything and only rule 1 can
  resolve.

The seed set was sized by measurement (``bench/uniqueness_seeds.py``): over uniformly random poses of the
workspace, for paper Table 1 and Table 2, it finds every solution inside the workspace that a dense grid of
15 625 seeds finds. Seeds are fractions of the workspace bounds, so the set scales with a configured workspace;
a much larger workspace than the one it was sized for needs that study run again.

Compiled (numba), like the rest of the tick; no allocation.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .fk import CONVERGED, fk_solve_avoiding

# resolution outcomes
NO_SOLUTION = 0  # nothing converged inside the workspace
UNIQUE = 1
CONTINUITY = 2
AMBIGUOUS = 3
RESOLUTION_NAMES = {NO_SOLUTION: "no_solution", UNIQUE: "unique", CONTINUITY: "continuity", AMBIGUOUS: "ambiguous"}

# two converged solutions closer than this are the same one (after polishing to 1e-6 mm they agree to ~1e-5)
SAME_TRANSLATION_MM = 0.05
SAME_ROTATION_RAD = 1e-3

# a search iterate this close to a solution found already (and with a residual below NEAR_KNOWN_MM) is heading for
# it: the search moves on to the next seed (fk.fk_solve_avoiding). Far inside Newton's quadratic basin of a
# regular root, yet smaller than any gap between two solutions at which sigma_min clears the NEAR_SINGULAR gate.
NEAR_KNOWN_MM = 0.2
NEAR_KNOWN_RAD = math.radians(0.2)

# The search counts solutions this far outside the workspace too (core.acquisition.Limits.search_margin_* explains
# the figures): the solution next to a true pose on the edge can lie just outside, and a helmet turned past the
# rotation limit has its other solution inside. Sized together with search_options' sanity box (1.5 x the bounds).
SEARCH_MARGIN_MM = 0.5
SEARCH_MARGIN_RAD = math.radians(5.0)

# Fixed seeds, as fractions of the search region's bounds (search_region: the workspace widened by the margins)
# [t_x, t_y, t_z] / R_t and [a_z, a_y, a_x] / R_r. Chosen by a greedy cover (bench/uniqueness_seeds.py --derive
# --train 1000 --cover 3) from the 4^6 grid of {-0.6, -0.2, 0.2, 0.6}; checked over the search region of the
# 15 mm / 15 deg workspace against a dense grid (the figures are in docs/reliability.md). A set derived for that
# region directly (--derive with the widened bounds) missed solutions this one finds: 50 of 800 poses.
SEEDS_UNIT = np.array(
    [
        [-0.6, -0.6, -0.2, 0.2, -0.6, 0.2],
        [-0.6, -0.6, 0.6, 0.6, 0.6, 0.6],
        [0.6, -0.6, 0.6, 0.2, 0.6, 0.2],
        [-0.6, -0.2, 0.6, -0.2, -0.6, 0.6],
        [-0.2, -0.6, 0.6, 0.6, -0.6, -0.6],
        [0.6, -0.2, 0.6, 0.6, 0.6, -0.2],
        [-0.2, -0.6, 0.6, -0.2, -0.6, 0.6],
        [-0.2, -0.2, 0.6, 0.2, -0.6, -0.6],
        [0.6, 0.6, 0.6, -0.6, 0.6, 0.2],
        [-0.6, -0.6, 0.6, 0.6, -0.2, 0.6],
        [-0.2, -0.2, 0.6, 0.6, -0.6, -0.6],
        [0.6, -0.6, 0.6, 0.6, 0.6, -0.2],
        [0.6, 0.6, 0.6, -0.6, 0.2, 0.6],
        [0.6, 0.2, 0.6, -0.6, 0.6, 0.2],
        [0.2, -0.6, 0.6, 0.6, 0.6, -0.6],
        [-0.6, -0.6, 0.2, -0.6, -0.6, 0.6],
        [0.2, -0.6, 0.6, 0.6, 0.6, -0.2],
        [-0.6, -0.6, -0.6, -0.6, -0.6, -0.6],
    ],
    dtype=np.float64,
)


# The search's Newton: converged when the residual is below SEARCH_TOLERANCE_MM (copies of one solution then agree to
# ~1e-3 mm where sigma_min >= 0.15, far inside SAME_*), at most SEARCH_MAX_ITERATIONS (a seed that converges at all
# does so in 5-13 here; the rest is a seed heading out of the workspace).
SEARCH_TOLERANCE_MM = 1e-4
SEARCH_MAX_ITERATIONS = 15


def search_options(tolerance_mm: float, max_iterations: int, max_translation_mm: float, max_rotation_rad: float):
    """The FK options of the search: a tight tolerance (so that copies of one solution agree), and a sanity box
    just outside the workspace (a seed that wanders out ends early as DIVERGED instead of costing 50 iterations).
    Same layout as ``FkOptions.as_array``."""
    return np.array(
        [
            tolerance_mm,
            max_iterations,
            5.0,
            math.radians(5.0),
            8,
            1.5 * max_translation_mm + 5.0,
            min(1.5 * max_rotation_rad, math.radians(80.0)),
        ],
        dtype=np.float64,
    )


def search_region(max_translation_mm: float, max_rotation_rad: float, margin_mm: float = SEARCH_MARGIN_MM,
                  margin_rad: float = SEARCH_MARGIN_RAD):  # fmt: skip
    """The search of a workspace -> (scale (6,), opts (7,), box_t2, box_rot).

    The search covers the workspace widened by the margins, R = (max_translation_mm + margin_mm,
    max_rotation_rad + margin_rad): the seeds are scaled to R, the sanity box is 1.5 x R, and every solution inside
    R counts (box_t2 = R_t^2, box_rot = R_r). One definition for the core's tick, ``all_solutions`` and the
    workspace analysis, so they search alike."""
    r_t = max_translation_mm + margin_mm
    r_r = max_rotation_rad + margin_rad
    scale = np.array([r_t] * 3 + [r_r] * 3, dtype=np.float64)
    opts = search_options(SEARCH_TOLERANCE_MM, SEARCH_MAX_ITERATIONS, r_t, r_r)
    return scale, opts, r_t * r_t, r_r


@njit(cache=True, nogil=True)
def inside_workspace(x, max_t2, max_rot):
    """Pose x (6,) inside the workspace: |t|^2 <= max_t2 and every Euler angle within max_rot."""
    return (
        x[0] * x[0] + x[1] * x[1] + x[2] * x[2] <= max_t2
        and abs(x[3]) <= max_rot
        and abs(x[4]) <= max_rot
        and abs(x[5]) <= max_rot
    )


@njit(cache=True, nogil=True)
def _add_unique(x, sols, n):
    """Append x to sols[:n] unless a copy is there; returns the new count."""
    for j in range(n):
        same = True
        for i in range(3):
            if abs(sols[j, i] - x[i]) > SAME_TRANSLATION_MM:
                same = False
                break
        if same:
            for i in range(3, 6):
                if abs(sols[j, i] - x[i]) > SAME_ROTATION_RAD:
                    same = False
                    break
        if same:
            return n
    for i in range(6):
        sols[n, i] = x[i]
    return n + 1


@njit(nogil=True, inline="always")
def search_seed_into(k, extra, n_extra, seeds_unit, scale, seed):
    """The search's k-th seed into seed (6,): the caller's seeds first (extra[:n_extra]), then the fixed ones
    scaled to the search region. Shared with the redundant strings' search (redundant.search_solutions_n)."""
    if k < n_extra:
        for i in range(6):
            seed[i] = extra[k, i]
    else:
        for i in range(6):
            seed[i] = seeds_unit[k - n_extra, i] * scale[i]


@njit(nogil=True, inline="always")
def keep_solution(x, r, sols, res, n):
    """A converged solution inside the workspace into sols[:n] (res its residual) unless a copy is there -> count."""
    m = _add_unique(x, sols, n)
    if m > n:
        res[n] = r
    return m


@njit(cache=True, nogil=True)
def search_solutions(B, H, L, seeds_unit, scale, extra, n_extra, opts, max_t2, max_rot, sols, res, x):
    """Every distinct solution of lengths L inside the workspace that the seeds reach.

    seeds_unit (K, 6) scaled by scale (6,); extra (M, 6): the caller's seeds, the first n_extra used (tried first,
    so a solution they reach keeps their copy); opts: :func:`search_options`; sols (K + M, 6) receives the
    solutions, res (K + M,) their residuals; x (6,) scratch. Returns (number of solutions, Newton iterations).
    """
    n = 0
    total = 0
    seed = np.empty(6)
    for k in range(n_extra + seeds_unit.shape[0]):
        search_seed_into(k, extra, n_extra, seeds_unit, scale, seed)
        st, it, r = fk_solve_avoiding(B, H, L, seed, opts, x, sols, n, NEAR_KNOWN_MM, NEAR_KNOWN_RAD)
        total += it
        if st != CONVERGED or not inside_workspace(x, max_t2, max_rot):
            continue
        n = keep_solution(x, r, sols, res, n)
    return n, total


@njit(cache=True, nogil=True)
def reach_distance(x, ref, reach_t, reach_r):
    """How far x is from ref in units of the reach: max(|dt| / reach_t, max |da_i| / reach_r)."""
    dt = math.sqrt((x[0] - ref[0]) ** 2 + (x[1] - ref[1]) ** 2 + (x[2] - ref[2]) ** 2) / reach_t
    for i in range(3, 6):
        d = abs(x[i] - ref[i]) / reach_r
        if d > dt:
            dt = d
    return dt


@njit(cache=True, nogil=True)
def within_reach(x, ref, reach_t, reach_r):
    return reach_distance(x, ref, reach_t, reach_r) <= 1.0


@njit(cache=True, nogil=True)
def choose(sols, n, trust, have_trust, reach_t, reach_r, margin):
    """The resolution rule over sols[:n] -> (outcome, index of the pose or -1).

    For AMBIGUOUS the index is the solution nearest the trusted pose (the first without one): what the invalid
    sample shows, never a pose to act on.
    """
    if n == 0:
        return NO_SOLUTION, -1
    if n == 1:
        return UNIQUE, 0
    if not have_trust:
        return AMBIGUOUS, 0
    best = -1
    best_d = math.inf
    second_d = math.inf
    for j in range(n):
        d = reach_distance(sols[j], trust, reach_t, reach_r)
        if d < best_d:
            second_d = best_d
            best_d = d
            best = j
        elif d < second_d:
            second_d = d
    if best_d <= 1.0 and second_d > margin:
        return CONTINUITY, best
    return AMBIGUOUS, best


def all_solutions(geometry, lengths_mm, max_translation_mm, max_rotation_rad, seeds_unit=None,
                  extra_seeds=None, margin_mm=0.0, margin_rad=0.0) -> np.ndarray:  # fmt: skip
    """(6,) geometric lengths -> (n, 6) the distinct solutions the search of a tick finds inside the workspace
    (widened by margin_mm / margin_rad, as the core's search is by ``Limits.search_margin_*``).

    extra_seeds: the caller's seeds, tried first; default the nominal pose, which the core's search always has
    (the seed set was sized with it)."""
    if geometry.n_legs != 6:
        raise ValueError(
            f"all_solutions solves six strings; geometry {geometry.name!r} has {geometry.n_legs} "
            "(kinematics/redundant.py: all_solutions_n)"
        )
    su = SEEDS_UNIT if seeds_unit is None else np.ascontiguousarray(seeds_unit, dtype=np.float64)
    ex = np.zeros((1, 6)) if extra_seeds is None else np.ascontiguousarray(extra_seeds, dtype=np.float64).reshape(-1, 6)
    scale, opts, box_t2, box_rot = search_region(max_translation_mm, max_rotation_rad, margin_mm, margin_rad)
    sols = np.empty((su.shape[0] + ex.shape[0], 6))
    res = np.empty(su.shape[0] + ex.shape[0])
    B = np.ascontiguousarray(geometry.fk_base, dtype=np.float64)  # with its exit guides, if any
    H = np.ascontiguousarray(geometry.helmet_mm, dtype=np.float64)
    L = np.ascontiguousarray(lengths_mm, dtype=np.float64).reshape(6)
    n, _it = search_solutions(B, H, L, su, scale, ex, ex.shape[0], opts, box_t2, box_rot, sols, res, np.empty(6))
    return sols[:n].copy()
