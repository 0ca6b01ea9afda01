"""Workspace analysis of a geometry: where the core can trust a pose, how length errors become pose errors.

The core (``core/kernel.py``) publishes a pose as valid only if it passes two gates that depend on the geometry
and the pose alone, not on the data:

* **singular**: sigma_min of the inverse Jacobian at the pose is below ``min_jacobian_sigma`` (NEAR_SINGULAR):
  near a singular configuration length errors are amplified without bound and a second solution lies close by;
* **ambiguous**: after a search (start, outage, any invalid sample) the pose must be the *one* solution of its
  lengths inside the workspace (widened by the search margins, as the core's search is), or continuity from a
  trusted pose must pick it out (AMBIGUOUS otherwise). A pose with another solution of the same six lengths
  inside the workspace can be tracked into, but the core cannot re-acquire it from scratch: it stays invalid
  until the helmet moves back to where it is the only solution.

Everything else inside the workspace is **valid**. This module classifies poses by exactly those rules (the same
search, :func:`uniqueness.search_solutions`, the same seeds scaled to the same workspace, the same widened box,
the pose itself and the nominal pose as the caller's seeds), over a Monte-Carlo sample of the workspace and over
2-D slices, and computes what the lengths' resolution means for the pose there:

* **sensitivity** -- with J the inverse Jacobian (dL = J dx), a length error dL gives the pose error
  dx = J^-1 dL. For the worst direction of a length error of one count (||dL||_2 = 1/counts_per_mm):
  translation ``||J^-1[:3, :]||_2 / counts_per_mm`` (mm per count) and rotation ``||E J^-1[3:, :]||_2 /
  counts_per_mm`` (deg per count), where E maps Euler-angle changes to the rotation vector: the rotation is
  reported as the angle the helmet really turns by, not as a change of Euler angles (which differ from it by up
  to ~25 % at 15 deg pitch, where the Euler axes are no longer orthogonal);
* **quantization bound** ``eps_q`` -- the worst combined error (the paper's eps = dt + 100 mm * tan(dtheta)) that
  quantization alone can cause: every reading is the centre of its count (``(count + 0.5) / counts_per_mm``), so
  each leg's length error lies in +-q with q = 0.5 / counts_per_mm, and::

      eps_q = max over dL in [-q, q]^6 of  ||J^-1[:3, :] dL|| + 100 mm * tan(||E J^-1[3:, :] dL||)

  The function is convex in dL, so the maximum is at one of the 64 corners of the box, where it is evaluated
  exactly. It bounds the displacement of any point within 100 mm of the helmet origin (the paper's head radius);
  the region where ``eps_q < 0.5 mm`` (the paper's accuracy requirement) is where the encoders' resolution alone
  does not use up the error budget.

Costs: one classification is one search (the core's 18 seeds: ~0.15 ms of Newton, compiled) plus an SVD; a
report of 2000 poses and six 41 x 41 slices takes a few seconds. For workspaces larger than the 15 mm / 15 deg
the core's seed set was validated for (``bench/uniqueness_seeds.py``), :data:`DENSE` seeds the search from the
whole 4^6 grid the core's seeds were picked from (about 200 times the cost; the search stops at the second
solution, which is all a classification needs); the report says which seed set was used.

Pure computation (numpy and numba): no files, no printing; ``workspace_plot.py`` draws the figure.
"""

from __future__ import annotations

import itertools
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numba import njit

from . import redundant as rd
from . import uniqueness as uq
from .geometry import Geometry
from .ik import euler_rate_matrix, inverse_jacobian, lengths_from_pose
from .pose import NOMINAL_POSE

# region codes (per pose / per slice cell)
VALID = 0
AMBIGUOUS = 1
SINGULAR = 2
OUTSIDE = 3
REGION_NAMES = ("valid", "ambiguous", "singular", "outside")

HEAD_RADIUS_MM = 100.0  # the paper's lever for eps (calibration.metrics.HEAD_RADIUS_MM)
EPS_THRESHOLD_MM = 0.5  # the paper's accuracy requirement

# seed sets
CORE = "core"
DENSE = "dense"
SEED_SETS = (CORE, DENSE)
CORE_SEEDS_VALIDATED_MM = 15.0  # bench/uniqueness_seeds.py sized SEEDS_UNIT for boxes up to 15 mm / 15 deg
CORE_SEEDS_VALIDATED_DEG = 15.0
DENSE_CHUNK = 256  # seeds per search call of the dense set; the next chunk runs only while one solution is known


def _dense_seeds() -> np.ndarray:
    """The 4^6 grid of {-0.6, -0.2, 0.2, 0.6} (the pool the core's seeds were chosen from), the core's 18 first
    and the rest in a fixed shuffled order: a second solution, when there is one, is usually found in the first
    chunk, so the early stop saves most of the search."""
    grid = np.array(list(itertools.product([-0.6, -0.2, 0.2, 0.6], repeat=6)), dtype=np.float64)
    core = uq.SEEDS_UNIT
    is_core = np.zeros(len(grid), dtype=bool)
    for s in core:
        is_core |= np.all(np.isclose(grid, s), axis=1)
    rest = grid[~is_core]
    rest = rest[np.random.default_rng(0).permutation(len(rest))]
    return np.ascontiguousarray(np.concatenate([core, rest]))


_DENSE_CACHE: list[np.ndarray] = []


def seeds_unit(seed_set: str) -> np.ndarray:
    """(K, 6) unit seeds of a named set: ``core`` (uniqueness.SEEDS_UNIT, what the core runs) or ``dense``."""
    if seed_set == CORE:
        return np.ascontiguousarray(uq.SEEDS_UNIT, dtype=np.float64)
    if seed_set == DENSE:
        if not _DENSE_CACHE:
            _DENSE_CACHE.append(_dense_seeds())
        return _DENSE_CACHE[0]
    raise ValueError(f"seed set must be one of {', '.join(SEED_SETS)}, got {seed_set!r}")


@dataclass(frozen=True)
class WorkspaceLimits:
    """The numbers of the core's ``Limits`` that decide a pose's region (units in the names).

    max_translation_mm / max_rotation_rad: the workspace, |t| <= max_translation_mm (a ball) and every Euler angle
    |a_i| <= max_rotation_rad; min_jacobian_sigma: the NEAR_SINGULAR gate; search_margin_*: how far outside the
    workspace the search still counts a competitor; counts_per_mm: the encoders' resolution.
    """

    max_translation_mm: float = 15.0
    max_rotation_rad: float = math.radians(15.0)
    min_jacobian_sigma: float = 0.15
    search_margin_mm: float = uq.SEARCH_MARGIN_MM
    search_margin_rad: float = uq.SEARCH_MARGIN_RAD
    counts_per_mm: float = 60.0

    def __post_init__(self) -> None:
        for name in ("max_translation_mm", "max_rotation_rad", "counts_per_mm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.max_rotation_rad >= math.radians(80.0):
            raise ValueError(f"max_rotation_rad {self.max_rotation_rad!r} is beyond what the search supports (80 deg)")
        for name in ("min_jacobian_sigma", "search_margin_mm", "search_margin_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {v!r}")

    @classmethod
    def from_limits(cls, limits: Any, **overrides: float) -> WorkspaceLimits:
        """From the core's ``acquisition.Limits`` (or anything with the same attributes), with overrides."""
        d = {k: float(getattr(limits, k)) for k in cls.__dataclass_fields__ if hasattr(limits, k)}
        d.update({k: float(v) for k, v in overrides.items() if v is not None})
        return cls(**d)

    @classmethod
    def from_settings(cls, settings: Any, **overrides: float) -> WorkspaceLimits:
        """The workspace and gate the core runs with under these settings (``core.*``, ``rig.encoder``); the
        search margins are the core's defaults (they are not configurable)."""
        core = settings.core
        d = {
            "max_translation_mm": core.max_translation_mm,
            "max_rotation_rad": math.radians(core.max_rotation_deg),
            "min_jacobian_sigma": core.min_jacobian_sigma,
            "counts_per_mm": settings.rig.encoder.counts_per_mm,
        }
        d.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**{k: float(v) for k, v in d.items()})

    @property
    def max_rotation_deg(self) -> float:
        return math.degrees(self.max_rotation_rad)

    def key(self) -> tuple[float, ...]:
        """Hashable identity (for caches)."""
        return tuple(round(float(v), 12) for v in asdict(self).values())

    def to_dict(self) -> dict[str, float]:
        return {
            "max_translation_mm": self.max_translation_mm,
            "max_rotation_deg": self.max_rotation_deg,
            "min_jacobian_sigma": self.min_jacobian_sigma,
            "search_margin_mm": self.search_margin_mm,
            "search_margin_deg": math.degrees(self.search_margin_rad),
            "counts_per_mm": self.counts_per_mm,
        }


# ---------------------------------------------------------------------------------------------------- sampling
def inside(poses: np.ndarray, limits: WorkspaceLimits) -> np.ndarray:
    """(n, 6) -> (n,) bool: inside the workspace by the core's own test (ball in translation, box in angles)."""
    x = np.asarray(poses, dtype=float).reshape(-1, 6)
    return (np.sum(x[:, :3] ** 2, axis=1) <= limits.max_translation_mm**2) & np.all(
        np.abs(x[:, 3:]) <= limits.max_rotation_rad, axis=1
    )


def sample_workspace(limits: WorkspaceLimits, n: int, seed: int = 0) -> np.ndarray:
    """(n, 6) poses uniform in the workspace: translation uniform in the ball, each angle uniform in +-max."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    r = limits.max_translation_mm * rng.uniform(size=(n, 1)) ** (1.0 / 3.0)
    a = rng.uniform(-limits.max_rotation_rad, limits.max_rotation_rad, size=(n, 3))
    return np.concatenate([d * r, a], axis=1)


# ---------------------------------------------------------------------------------------------------- sensitivity
def _box_corners(q_mm: float, n: int = 6) -> np.ndarray:
    return q_mm * np.array(list(itertools.product([-1.0, 1.0], repeat=n)))


def sensitivity(geometry: Geometry, poses: np.ndarray, counts_per_mm: float) -> dict[str, np.ndarray]:
    """(n, 6) poses -> per pose (n,) arrays (see the module docstring for the definitions):

    sigma_min (of the inverse Jacobian, the NEAR_SINGULAR measure), translation_mm_per_count,
    rotation_deg_per_count (worst direction of a one-count length error), eps_q_mm (the quantization bound).
    A numerically singular pose gets inf.
    """
    x = np.asarray(poses, dtype=float).reshape(-1, 6)
    n = len(x)
    out = {k: np.full(n, np.inf) for k in ("translation_mm_per_count", "rotation_deg_per_count", "eps_q_mm")}
    out["sigma_min"] = np.zeros(n)
    if n == 0:
        return out
    corners = _box_corners(0.5 / counts_per_mm, geometry.n_legs).T  # (n, 2^n): every string's half count
    for s in range(0, n, 4096):  # bounded memory: (chunk, 3, 64) per block
        xs = x[s : s + 4096]
        J = inverse_jacobian(xs, geometry)
        out["sigma_min"][s : s + len(xs)] = np.linalg.svd(J, compute_uv=False)[:, -1]  # as the core's gate: SVD
        ok = out["sigma_min"][s : s + len(xs)] > 1e-12
        if not ok.any():
            continue
        # six strings: the inverse; seven or eight: the least squares' pseudo-inverse (6, n)
        Ji = np.linalg.inv(J[ok]) if geometry.n_legs == 6 else np.linalg.pinv(J[ok])
        T = Ji[:, :3, :]
        W = euler_rate_matrix(xs[ok, 3:]) @ Ji[:, 3:, :]  # rotation vector per length error
        idx = np.flatnonzero(ok) + s
        # spectral norms of the 3 x 6 blocks: the largest eigenvalue of the 3 x 3 Gram matrix (cheaper than an SVD)
        t_norm = np.sqrt(np.linalg.eigvalsh(T @ np.swapaxes(T, 1, 2))[:, -1])
        w_norm = np.sqrt(np.linalg.eigvalsh(W @ np.swapaxes(W, 1, 2))[:, -1])
        out["translation_mm_per_count"][idx] = t_norm / counts_per_mm
        out["rotation_deg_per_count"][idx] = np.degrees(w_norm / counts_per_mm)
        dt = np.linalg.norm(T @ corners, axis=1)
        dth = np.linalg.norm(W @ corners, axis=1)
        eps = dt + HEAD_RADIUS_MM * np.tan(np.minimum(dth, 0.5 * math.pi - 1e-9))
        out["eps_q_mm"][idx] = eps.max(axis=1)
    return out


# ---------------------------------------------------------------------------------------------------- the search
@njit(cache=True, nogil=True)
def _solution_counts(B, H, lengths, poses, nominal, seeds, chunk, scale, opts, box_t2, box_rot, stop_at, counts):
    """counts[p] = the distinct solutions of lengths[p] inside the widened box that the search finds, from the
    pose itself and the nominal pose (the caller's seeds, tried first) and ``seeds`` (unit, scaled by ``scale``)
    taken ``chunk`` at a time; the next chunk runs only while fewer than ``stop_at`` solutions are known (its
    own seeds then include the solutions found so far). With one chunk for all seeds this is exactly
    ``uniqueness.all_solutions``."""
    K = seeds.shape[0]
    cap = max(2, stop_at)
    extra = np.empty((cap, 6))
    sols = np.empty((cap + chunk, 6))
    res = np.empty(cap + chunk)
    x = np.empty(6)
    for p in range(poses.shape[0]):
        for i in range(6):
            extra[0, i] = poses[p, i]
            extra[1, i] = nominal[i]
        n_extra = 2
        n = 0
        c0 = 0
        while c0 < K:
            c1 = min(K, c0 + chunk)
            n, _it = uq.search_solutions(
                B, H, lengths[p], seeds[c0:c1], scale, extra, n_extra, opts, box_t2, box_rot, sols, res, x
            )
            if n >= stop_at:
                break
            for j in range(n):
                for i in range(6):
                    extra[j, i] = sols[j, i]
            n_extra = n
            c0 = c1
        counts[p] = n


def solution_counts(
    geometry: Geometry, poses: np.ndarray, limits: WorkspaceLimits, seed_set: str = CORE, stop_at: int = 2,
    workers: int | None = None,
) -> np.ndarray:  # fmt: skip
    """(n, 6) poses -> (n,) int: solutions of each pose's own exact lengths inside the widened workspace that the
    core's search finds (capped at ``stop_at``: the search ends once that many are known; 0: never, every one).

    Threads share the work (the compiled search releases the GIL); the result does not depend on their number.
    """
    x = np.ascontiguousarray(np.asarray(poses, dtype=float).reshape(-1, 6))
    n = len(x)
    counts = np.zeros(n, dtype=np.int64)
    if n == 0:
        return counts
    seeds = seeds_unit(seed_set)
    chunk = seeds.shape[0] if (seed_set == CORE or stop_at <= 0) else DENSE_CHUNK
    stop = stop_at if stop_at > 0 else seeds.shape[0] + 3
    lim = limits
    scale, opts, box_t2, box_rot = uq.search_region(
        lim.max_translation_mm, lim.max_rotation_rad, lim.search_margin_mm, lim.search_margin_rad
    )
    B = np.ascontiguousarray(geometry.fk_base, dtype=np.float64)  # with its exit guides, if any
    H = np.ascontiguousarray(geometry.helmet_mm, dtype=np.float64)
    L = np.ascontiguousarray(lengths_from_pose(x, geometry))
    nominal = np.ascontiguousarray(NOMINAL_POSE, dtype=np.float64)

    def run(a: int, b: int) -> None:
        _solution_counts(B, H, L[a:b], x[a:b], nominal, seeds, chunk, scale, opts, box_t2, box_rot, stop, counts[a:b])

    workers = workers or min(8, os.cpu_count() or 1)
    per = max(1, -(-n // (4 * workers)))
    spans = [(a, min(n, a + per)) for a in range(0, n, per)]
    if workers <= 1 or len(spans) <= 1:
        for a, b in spans:
            run(a, b)
    else:
        with ThreadPoolExecutor(workers) as pool:
            list(pool.map(lambda ab: run(*ab), spans))
    return counts


# ---------------------------------------------------------------------------------------------------- classification
@dataclass(frozen=True)
class Classified:
    """Per pose (n,): region code (VALID ... OUTSIDE), solutions found (every one with the core's seeds, at most 2
    with the dense set, which stops there; 0 where no search ran: outside or singular) and the sensitivity arrays
    of :func:`sensitivity`."""

    region: np.ndarray
    n_solutions: np.ndarray
    sigma_min: np.ndarray
    translation_mm_per_count: np.ndarray
    rotation_deg_per_count: np.ndarray
    eps_q_mm: np.ndarray


def classify(
    geometry: Geometry, poses: np.ndarray, limits: WorkspaceLimits, seed_set: str = CORE, workers: int | None = None
) -> Classified:
    """(n, 6) poses -> their regions by the core's rules, in this order:

    outside (the core flags OUT_OF_WORKSPACE); singular (sigma_min < min_jacobian_sigma: NEAR_SINGULAR, whatever
    the search would find); ambiguous (the search from the pose and the nominal pose finds another solution of the
    pose's exact lengths inside the widened workspace -- or, never seen, not even the pose: the core flags that
    AMBIGUOUS too); valid otherwise. With seven or eight strings the search is the redundant one (every
    *consistent* least-squares solution, ``redundant.solution_counts_n``) and sigma_min that of all the strings.
    """
    x = np.asarray(poses, dtype=float).reshape(-1, 6)
    sens = sensitivity(geometry, x, limits.counts_per_mm)
    region = np.full(len(x), VALID, dtype=np.int64)
    ins = inside(x, limits)
    region[~ins] = OUTSIDE
    sing = ins & (sens["sigma_min"] < limits.min_jacobian_sigma)
    region[sing] = SINGULAR
    todo = np.flatnonzero(region == VALID)
    n_sol = np.zeros(len(x), dtype=np.int64)
    if geometry.redundant:  # 7 or 8 strings: the consistent solutions of the least squares (redundant.py)
        n_sol[todo] = rd.solution_counts_n(geometry, x[todo], limits)
    else:
        n_sol[todo] = solution_counts(geometry, x[todo], limits, seed_set, stop_at=2, workers=workers)
    region[todo[n_sol[todo] != 1]] = AMBIGUOUS
    return Classified(region, n_sol, sens["sigma_min"], sens["translation_mm_per_count"],
                      sens["rotation_deg_per_count"], sens["eps_q_mm"])  # fmt: skip


def classify_pose(geometry: Geometry, pose: np.ndarray, limits: WorkspaceLimits | None = None,
                  seed_set: str = CORE) -> str:  # fmt: skip
    """One pose -> "valid", "ambiguous", "singular" or "outside"."""
    c = classify(geometry, np.asarray(pose, dtype=float).reshape(1, 6), limits or WorkspaceLimits(), seed_set, 1)
    return REGION_NAMES[int(c.region[0])]


def region_counts(region: np.ndarray) -> dict[str, int]:
    r = np.asarray(region)
    return {name: int(np.sum(r == k)) for k, name in enumerate(REGION_NAMES)}


# ---------------------------------------------------------------------------------------------------- slices
# name -> (x axis index, y axis index, label x, label y); angles in the pose vector [t_x, t_y, t_z, a_z, a_y, a_x]
SLICES: dict[str, tuple[int, int, str, str]] = {
    "pitch_roll": (3, 4, "roll a_z (deg)", "pitch a_y (deg)"),
    "yaw_pitch": (4, 5, "pitch a_y (deg)", "yaw a_x (deg)"),
    "roll_yaw": (5, 3, "yaw a_x (deg)", "roll a_z (deg)"),
    "xy": (0, 1, "x (mm)", "y (mm)"),
    "xz": (0, 2, "x (mm)", "z (mm)"),
    "yz": (1, 2, "y (mm)", "z (mm)"),
}
SLICE_FIXED = {
    "pitch_roll": "t = 0, yaw = 0",
    "yaw_pitch": "t = 0, roll = 0",
    "roll_yaw": "t = 0, pitch = 0",
    "xy": "z = 0, no rotation",
    "xz": "y = 0, no rotation",
    "yz": "x = 0, no rotation",
}


def slice_poses(name: str, limits: WorkspaceLimits, n_grid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(axis values x (n_grid,), y (n_grid,), poses (n_grid * n_grid, 6), row-major over y then x).

    Rotation slices span +-max_rotation on both axes at zero translation (the whole square is inside); translation
    slices span +-max_translation at zero rotation (the corners outside the ball are OUTSIDE). Axis values are in
    the plotted units (deg, mm)."""
    ix, iy, _lx, _ly = SLICES[name]
    rot = ix >= 3
    bound = limits.max_rotation_rad if rot else limits.max_translation_mm
    v = np.linspace(-bound, bound, n_grid)
    gx, gy = np.meshgrid(v, v)
    poses = np.zeros((n_grid * n_grid, 6))
    poses[:, ix] = gx.ravel()
    poses[:, iy] = gy.ravel()
    axis = np.degrees(v) if rot else v
    return axis, axis.copy(), poses


def _stats(a: np.ndarray) -> dict[str, float | None]:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"min": None, "median": None, "p95": None, "max": None}
    return {
        "min": float(a.min()),
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
    }


def _grid_list(a: np.ndarray, n: int, digits: int = 4) -> list[list[float | None]]:
    """(n*n,) -> n rows of n values, significant digits kept, NaN/inf as None (valid JSON)."""
    rows = a.reshape(n, n)
    return [[float(f"{v:.{digits}g}") if math.isfinite(v) else None for v in row] for row in rows]


def _fractions(region: np.ndarray) -> dict[str, float]:
    """Fractions of the poses inside the workspace (outside cells of a slice do not count)."""
    r = np.asarray(region)
    n_in = int(np.sum(r != OUTSIDE))
    return {REGION_NAMES[k]: (float(np.sum(r == k)) / n_in if n_in else 0.0) for k in (VALID, AMBIGUOUS, SINGULAR)}


def slices(geometry: Geometry, limits: WorkspaceLimits, n_grid: int = 41, seed_set: str = CORE,
           names: tuple[str, ...] | None = None, workers: int | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """The 2-D slices (:data:`SLICES`), each cell classified, with its sensitivity (JSON-able dicts; grids are
    lists of ``n_grid`` rows of ``n_grid`` values, row k at y[k]; outside cells hold None but for ``region``)."""
    out = []
    for name in names or tuple(SLICES):
        ax, ay, poses = slice_poses(name, limits, n_grid)
        c = classify(geometry, poses, limits, seed_set, workers)
        off = c.region == OUTSIDE
        ix, iy, lx, ly = SLICES[name]

        def masked(a: np.ndarray, off=off) -> np.ndarray:
            return np.where(off, np.nan, a)

        out.append(
            {
                "name": name,
                "fixed": SLICE_FIXED[name],
                "x": {"label": lx, "values": [float(v) for v in ax]},
                "y": {"label": ly, "values": [float(v) for v in ay]},
                "region": c.region.reshape(n_grid, n_grid).tolist(),
                "fractions": _fractions(c.region),
                "sigma_min": _grid_list(masked(c.sigma_min), n_grid),
                "translation_mm_per_count": _grid_list(masked(c.translation_mm_per_count), n_grid),
                "rotation_deg_per_count": _grid_list(masked(c.rotation_deg_per_count), n_grid),
                "eps_q_mm": _grid_list(masked(c.eps_q_mm), n_grid),
            }
        )
    return out


# ---------------------------------------------------------------------------------------------------- the report
def seed_set_info(seed_set: str, limits: WorkspaceLimits) -> dict[str, Any]:
    beyond = (
        limits.max_translation_mm > CORE_SEEDS_VALIDATED_MM + 1e-9
        or limits.max_rotation_deg > CORE_SEEDS_VALIDATED_DEG + 1e-9
    )
    info: dict[str, Any] = {"name": seed_set, "n_seeds": int(len(seeds_unit(seed_set)))}
    if seed_set == CORE:
        info["description"] = (
            "the core's own search seeds (uniqueness.SEEDS_UNIT), scaled to the workspace, plus the pose itself and "
            f"the nominal pose; validated for workspaces up to {CORE_SEEDS_VALIDATED_MM:g} mm / "
            f"{CORE_SEEDS_VALIDATED_DEG:g} deg"
        )
    else:
        info["description"] = (
            "the 4^6 grid of {-0.6, -0.2, 0.2, 0.6} x the workspace bounds (the pool the core's seeds were chosen "
            "from) plus the pose itself and the nominal pose; the search stops at the second solution"
        )
    info["beyond_validated_workspace"] = bool(beyond)
    return info


def analyze(
    geometry: Geometry,
    limits: WorkspaceLimits,
    *,
    n_poses: int = 2000,
    seed: int = 0,
    seed_set: str = CORE,
    n_grid: int = 41,
    with_slices: bool = True,
    workers: int | None = None,
) -> dict[str, Any]:
    """The whole analysis -> one JSON-able report (what ``stringpose workspace --json`` prints and the REST
    endpoint returns): fractions over ``n_poses`` uniform poses of the workspace (seeded), sensitivity and
    quantization statistics, the slices (``with_slices``), the seed set used, run times."""
    if n_poses < 1:
        raise ValueError(f"n_poses must be >= 1, got {n_poses}")
    if n_grid < 3:
        raise ValueError(f"n_grid must be >= 3, got {n_grid}")
    t0 = time.perf_counter()
    poses = sample_workspace(limits, n_poses, seed)
    c = classify(geometry, poses, limits, seed_set, workers)
    t1 = time.perf_counter()
    valid = c.region == VALID
    counts = region_counts(c.region)
    counts.pop("outside")
    info = seed_set_info(seed_set, limits)
    report: dict[str, Any] = {
        "geometry": {"name": geometry.name, "digest": geometry.digest()},
        "workspace": {**limits.to_dict(), "shape": "|t| <= max_translation_mm (ball), every |a_i| <= max_rotation"},
        "seed_set": info,
        "monte_carlo": {"poses": int(n_poses), "seed": int(seed)},
        "counts": counts,
        "fractions": _fractions(c.region),
        "sensitivity": _sensitivity_section(c, valid),
        "quantization": _quantization_section(c, valid),
        "regions": list(REGION_NAMES),
        "warnings": _seed_set_warnings(info, seed_set, limits),
        "slices": None,
        "timing_s": {"poses": t1 - t0},
    }
    if with_slices:
        report["slices"] = slices(geometry, limits, n_grid, seed_set, workers=workers)
        report["slice_grid"] = int(n_grid)
    t2 = time.perf_counter()
    report["timing_s"]["slices"] = t2 - t1
    report["timing_s"]["total"] = t2 - t0
    return report


def _seed_set_warnings(info: dict[str, Any], seed_set: str, limits: WorkspaceLimits) -> list[str]:
    """A warning when the core's seeds are used beyond the workspace they were validated for."""
    warnings = []
    if info["beyond_validated_workspace"] and seed_set == CORE:
        warnings.append(
            f"the workspace ({limits.max_translation_mm:g} mm / {limits.max_rotation_deg:g} deg) is larger than the "
            f"{CORE_SEEDS_VALIDATED_MM:g} mm / {CORE_SEEDS_VALIDATED_DEG:g} deg the core's seeds were validated for: "
            "the search may miss solutions, so 'ambiguous' is a lower bound (the core's own search is the same); "
            "run with the dense seed set for the platform's real figure"
        )
    return warnings


def _sensitivity_section(c: Classified, valid: np.ndarray) -> dict[str, Any]:
    """The report's "sensitivity": pose error per count, over all poses and over the valid ones."""
    return {
        "definition": (
            "pose error per count of length error in its worst direction: ||J^-1[:3,:]||_2 / counts_per_mm "
            "(mm) and ||E J^-1[3:,:]||_2 / counts_per_mm (deg, the angle turned), J = dL/dx"
        ),
        "all": {
            "translation_mm_per_count": _stats(c.translation_mm_per_count),
            "rotation_deg_per_count": _stats(c.rotation_deg_per_count),
            "sigma_min": _stats(c.sigma_min),
        },
        "valid": {
            "translation_mm_per_count": _stats(c.translation_mm_per_count[valid]),
            "rotation_deg_per_count": _stats(c.rotation_deg_per_count[valid]),
            "sigma_min": _stats(c.sigma_min[valid]),
        },
    }


def _quantization_section(c: Classified, valid: np.ndarray) -> dict[str, Any]:
    """The report's "quantization": the worst combined error +-0.5 count can cause, and how often it is small."""
    below = c.eps_q_mm < EPS_THRESHOLD_MM
    return {
        "definition": (
            "eps_q = max over length errors within +-0.5 count on every leg of |dt| + 100 mm * tan(|dtheta|) "
            "(the 64 corners of the box, exact): the worst combined error quantization alone can cause"
        ),
        "threshold_mm": EPS_THRESHOLD_MM,
        "eps_q_mm": {"all": _stats(c.eps_q_mm), "valid": _stats(c.eps_q_mm[valid])},
        "fraction_below": float(np.mean(below)),
        "fraction_valid_and_below": float(np.mean(valid & below)),
    }


def summary_text(report: dict[str, Any]) -> str:
    """A short table a person reads (the CLI's output)."""
    w, g = report["workspace"], report["geometry"]
    f, c, s, q = report["fractions"], report["counts"], report["sensitivity"], report["quantization"]
    n = report["monte_carlo"]["poses"]
    lines = [
        f"workspace analysis: geometry {g['name']} ({g['digest']}), workspace |t| <= {w['max_translation_mm']:g} mm, "
        f"angles <= {w['max_rotation_deg']:g} deg, gate sigma_min >= {w['min_jacobian_sigma']:g}",
        f"  {n} uniform poses (seed {report['monte_carlo']['seed']}), seed set {report['seed_set']['name']} "
        f"({report['seed_set']['n_seeds']} seeds)",
        "",
        f"  {'region':<11}{'fraction':>10}{'poses':>8}",
    ]
    for name in ("valid", "ambiguous", "singular"):
        lines.append(f"  {name:<11}{100 * f[name]:>9.1f}%{c[name]:>8d}")
    lines.append("")

    def cells(st: dict, fmt: str) -> str:
        return "".join(f"{'-':>10}" if st[k] is None else f"{st[k]:>10{fmt}}" for k in ("min", "median", "p95", "max"))

    lines.append(f"  {'per count of length error':<34}" + "".join(f"{h:>10}" for h in ("min", "median", "p95", "max")))
    for label, key, sub in (
        ("translation (mm), all poses", "translation_mm_per_count", "all"),
        ("translation (mm), valid poses", "translation_mm_per_count", "valid"),
        ("rotation (deg), all poses", "rotation_deg_per_count", "all"),
        ("rotation (deg), valid poses", "rotation_deg_per_count", "valid"),
    ):
        lines.append(f"  {label:<34}{cells(s[sub][key], '.4f')}")
    lines.append(f"  {'eps_q (mm), all poses':<34}{cells(q['eps_q_mm']['all'], '.3f')}")
    lines.append(f"  {'eps_q (mm), valid poses':<34}{cells(q['eps_q_mm']['valid'], '.3f')}")
    lines.append(
        f"  quantization alone keeps eps below {q['threshold_mm']:g} mm on {100 * q['fraction_below']:.1f}% of the "
        f"workspace ({100 * q['fraction_valid_and_below']:.1f}% valid and below)"
    )
    if report.get("slices"):
        lines.append("")
        lines.append(f"  slices ({report['slice_grid']} x {report['slice_grid']}): valid / ambiguous / singular")
        for sl in report["slices"]:
            fr = sl["fractions"]
            lines.append(
                f"  {sl['name']:<11} ({sl['fixed']:<19}) {100 * fr['valid']:5.1f}% / {100 * fr['ambiguous']:5.1f}% / "
                f"{100 * fr['singular']:5.1f}%"
            )
    for wtext in report.get("warnings", []):
        lines.append(f"  warning: {wtext}")
    t = report["timing_s"]
    lines.append(f"  computed in {t['total']:.1f} s (poses {t['poses']:.1f} s, slices {t['slices']:.1f} s)")
    return "\n".join(lines)
