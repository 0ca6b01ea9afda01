"""Forward kinematics: string lengths -> helmet pose, the paper's Newton iteration made safe.

The paper iterates ``X_{k+1} = X_k + J^+(X_k) (L_m - L_hat_k)`` (J the 6 x 6 inverse Jacobian, its
pseudo-inverse equal to the inverse for a non-singular square matrix, so each step is one 6 x 6 solve),
stopping when ``||L_m - L_hat_k|| < 0.01 mm`` or after 50 iterations. Plain Newton runs away from a poor
seed on inconsistent lengths, so each step here is

1. limited: its translation part to ``max_step_mm`` and its rotation part to ``max_step_rad``;
2. accepted only if it lowers the residual; otherwise halved up to ``max_halvings`` times, and the solve
   ends as STALLED when no fraction helps;
3. kept inside a sanity box (``max_excursion_mm`` / ``max_excursion_rad``, far outside the rig's
   clearance): leaving it ends the solve as DIVERGED.

With an exit guide (B packed as (n, 7), kinematics/geometry.py ``fk_base``) a converged solve takes one more full
Newton step (``_polish``): the guide's r phi has a kink at the nominal seed, and the iterate that first meets the
tolerance there can be micrometres from the root. A geometry without a guide never takes it (bit for bit the old
solve).

A solve ends with a status code; only CONVERGED (residual below tolerance) is a pose. The kernels never
raise and never return NaN: a non-finite input ends as BAD_INPUT with the seed returned.

The kernels are compiled with numba (``cache=True``): the per-sample path of the 1 kHz loop and the
sequentially seeded batch solve both need a few microseconds per sample, which no vectorized numpy
formulation of a *sequentially seeded* solve can give. ``fk_solve.py_func`` is the same code in Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .geometry import Geometry
from .pose import NOMINAL_POSE
from .rotations import matrix_from_euler_zyx_scalar

CONVERGED = 0
MAX_ITERATIONS = 1
SINGULAR = 2
STALLED = 3
DIVERGED = 4
BAD_INPUT = 5
KNOWN = 6  # (fk_solve_avoiding only) the iterate reached a solution already known: not solved again
STATUS_NAMES = {
    CONVERGED: "converged",
    MAX_ITERATIONS: "max_iterations",
    SINGULAR: "singular_jacobian",
    STALLED: "stalled",
    DIVERGED: "diverged",
    BAD_INPUT: "bad_input",
    KNOWN: "known_solution",
}


@dataclass(frozen=True)
class FkOptions:
    """Stopping rule and safety limits of the FK solve (paper: 0.01 mm, 50 iterations)."""

    tolerance_mm: float = 0.01
    max_iterations: int = 50
    max_step_mm: float = 5.0
    max_step_rad: float = math.radians(5.0)
    max_halvings: int = 8
    max_excursion_mm: float = 60.0
    max_excursion_rad: float = math.radians(45.0)

    def as_array(self) -> np.ndarray:
        return np.array(
            [
                self.tolerance_mm,
                self.max_iterations,
                self.max_step_mm,
                self.max_step_rad,
                self.max_halvings,
                self.max_excursion_mm,
                self.max_excursion_rad,
            ],
            dtype=np.float64,
        )


@dataclass(frozen=True)
class FkResult:
    """One FK solve. pose: (6,) [t_mm, euler_zyx_rad]; residual_mm: ||L_m - L_hat|| at that pose."""

    pose: np.ndarray
    iterations: int
    residual_mm: float
    status: int

    @property
    def converged(self) -> bool:
        return self.status == CONVERGED

    @property
    def status_name(self) -> str:
        return STATUS_NAMES[self.status]


# The rotation of a pose in the compiled kernels (these, the uniqueness search, the core's tick kernel): the plain
# Python scalar form (rotations.py) compiled as it is, and inlined into each caller: no call, no tuple at run time.
rotation_zyx = njit(nogil=True, inline="always")(matrix_from_euler_zyx_scalar)


@njit(cache=True, fastmath=False, nogil=True)
def _residual(B, H, Lm, x, r):
    """Fill r = Lm - L_hat(x); return ||r||. Also usable as the IK of one pose.

    B (n, 3), or (n, 7) with an exit guide per leg: [Bx, By, Bz, r_i, a_i] (Geometry.fk_base): where r_i > 0 the
    length is ||P_i|| + r_i acos(P_i . a_i / ||P_i||); a (n, 3) B never enters that branch (the old arithmetic).
    Every string of B (six here; seven or eight for kinematics/redundant.py, which takes its own norm over the
    strings it includes)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation_zyx(x[3], x[4], x[5])
    guided = B.shape[1] > 3
    acc = 0.0
    for i in range(B.shape[0]):
        hx, hy, hz = H[i, 0], H[i, 1], H[i, 2]
        px = r00 * hx + r01 * hy + r02 * hz + x[0] - B[i, 0]
        py = r10 * hx + r11 * hy + r12 * hz + x[1] - B[i, 1]
        pz = r20 * hx + r21 * hy + r22 * hz + x[2] - B[i, 2]
        if guided and B[i, 3] > 0.0:
            n = math.sqrt(px * px + py * py + pz * pz)
            c = min(1.0, max(-1.0, (px * B[i, 4] + py * B[i, 5] + pz * B[i, 6]) / n))
            d = Lm[i] - (n + B[i, 3] * math.acos(c))
        else:
            d = Lm[i] - math.sqrt(px * px + py * py + pz * pz)
        r[i] = d
        acc += d * d
    return math.sqrt(acc)


@njit(cache=True, fastmath=False, nogil=True)
def jacobian_into(B, H, x, J):
    """Fill J (n, 6) with the inverse Jacobian dL/dx at x, a row per string of B (n = 6; 7 or 8 in redundant.py)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = rotation_zyx(x[3], x[4], x[5])
    cz, sz = math.cos(x[3]), math.sin(x[3])
    cy, sy = math.cos(x[4]), math.sin(x[4])
    # columns of E (Euler-rate -> angular velocity): e_z, e_y, e_x
    e0x, e0y, e0z = 0.0, 0.0, 1.0
    e1x, e1y, e1z = -sz, cz, 0.0
    e2x, e2y, e2z = cz * cy, sz * cy, -sy
    guided = B.shape[1] > 3
    for i in range(B.shape[0]):
        hx, hy, hz = H[i, 0], H[i, 1], H[i, 2]
        qx = r00 * hx + r01 * hy + r02 * hz
        qy = r10 * hx + r11 * hy + r12 * hz
        qz = r20 * hx + r21 * hy + r22 * hz
        px = qx + x[0] - B[i, 0]
        py = qy + x[1] - B[i, 1]
        pz = qz + x[2] - B[i, 2]
        n = math.sqrt(px * px + py * py + pz * pz)
        ux, uy, uz = px / n, py / n, pz / n
        if guided and B[i, 3] > 0.0:
            # d(r phi)/dP = -r g / (n ||g||), g = a - (a . u) u: the row's direction u becomes u + that (phi = 0,
            # where the cone has no derivative, adds nothing)
            ax, ay, az = B[i, 4], B[i, 5], B[i, 6]
            c = ux * ax + uy * ay + uz * az
            gx, gy, gz = ax - c * ux, ay - c * uy, az - c * uz
            gn = math.sqrt(gx * gx + gy * gy + gz * gz)
            if gn > 1e-12:
                f = B[i, 3] / (n * gn)
                ux, uy, uz = ux - f * gx, uy - f * gy, uz - f * gz
        # w = (R H) x u
        wx = qy * uz - qz * uy
        wy = qz * ux - qx * uz
        wz = qx * uy - qy * ux
        J[i, 0] = ux
        J[i, 1] = uy
        J[i, 2] = uz
        J[i, 3] = wx * e0x + wy * e0y + wz * e0z
        J[i, 4] = wx * e1x + wy * e1y + wz * e1z
        J[i, 5] = wx * e2x + wy * e2y + wz * e2z


@njit(cache=True, fastmath=False, nogil=True)
def solve6(A, b, out, ws=None):
    """Solve A out = b (6 x 6) by Gaussian elimination with partial pivoting, in a copy (in ws (42,), when given:
    then nothing is allocated).

    Returns False when a pivot is below 1e-10 of the largest entry (numerically singular).
    """
    if ws is None:
        M = A.copy()
        v = b.copy()
    else:
        M = ws[0:36].reshape((6, 6))
        v = ws[36:42]
        M[:, :] = A
        v[:] = b
    scale = 0.0
    for i in range(6):
        for j in range(6):
            a = abs(M[i, j])
            if a > scale:
                scale = a
    if scale == 0.0 or not math.isfinite(scale):
        return False
    tiny = 1e-10 * scale
    for k in range(6):
        p = k
        best = abs(M[k, k])
        for i in range(k + 1, 6):
            a = abs(M[i, k])
            if a > best:
                best = a
                p = i
        if best < tiny:
            return False
        if p != k:
            for j in range(6):
                t = M[k, j]
                M[k, j] = M[p, j]
                M[p, j] = t
            t = v[k]
            v[k] = v[p]
            v[p] = t
        inv = 1.0 / M[k, k]
        for i in range(k + 1, 6):
            f = M[i, k] * inv
            if f != 0.0:
                for j in range(k, 6):
                    M[i, j] -= f * M[k, j]
                v[i] -= f * v[k]
    for k in range(5, -1, -1):
        s = v[k]
        for j in range(k + 1, 6):
            s -= M[k, j] * out[j]
        out[k] = s / M[k, k]
    return True


@njit(cache=True, fastmath=False, nogil=True)
def _polish(B, H, Lm, x, r, J, dx, x_try, r_try, res, max_step_mm, max_step_rad):
    """One more full Newton step from x (residuals r, norm res), kept only where it lowers the residual and stays
    within the solve's step limits -> (the steps taken, 0 or 1; the residual at x), x and r updated; J, dx, x_try,
    r_try are scratch.

    For a geometry with an exit guide: its length r_i phi_i has a kink where a string lies along its guide's axis (at
    the nominal pose, the usual seed), so the first step from there follows a Jacobian without the guide's term and
    the iterate that first meets the tolerance can still be several micrometres from the root; Newton's next step,
    inside the quadratic basin, ends far below it. A geometry without a guide never comes here."""
    jacobian_into(B, H, x, J)
    if not solve6(J, r, dx):
        return 0, res
    tn = math.sqrt(dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2])
    rn = math.sqrt(dx[3] * dx[3] + dx[4] * dx[4] + dx[5] * dx[5])
    if not (tn <= max_step_mm and rn <= max_step_rad):  # also false for a non-finite step
        return 0, res
    for i in range(6):
        x_try[i] = x[i] + dx[i]
    res_try = _residual(B, H, Lm, x_try, r_try)
    if not res_try < res:
        return 0, res
    for i in range(6):
        x[i] = x_try[i]
        r[i] = r_try[i]
    return 1, res_try


@njit(cache=True, fastmath=False, nogil=True)
def fk_solve_avoiding(B, H, Lm, seed, opts, x_out, known, n_known, near_mm, near_rad):
    """:func:`fk_solve` that gives up on an iterate heading for a solution it was told of (the uniqueness search).

    known (M, 6): solutions found already, the first n_known used. When an iterate with a residual below
    ``near_mm`` lies within near_mm (translation, each axis) and near_rad (each angle) of one of them, the solve
    ends as KNOWN with iterations so far: Newton that close to a regular root converges to it, so solving on would
    only find it again. ``n_known = 0`` is exactly :func:`fk_solve`.

    Damped, step-limited Newton FK for one sample.

    B, H: (6, 3) attachment points (mm); Lm: (6,) geometric lengths (mm, raw + dL);
    seed: (6,) starting pose; opts: FkOptions.as_array(); x_out: (6,) receives the pose.
    Returns (status, iterations, residual_mm). On any status but CONVERGED x_out holds the last
    finite iterate (or the seed) and must not be used as a measurement.

    Long on purpose: it is one compiled call per solve; split into helpers it would cost calls in numba's nopython
    mode (or, inlined, gain nothing), and the straight line is its documentation.
    """
    tol = opts[0]
    max_iter = int(opts[1])
    max_step_mm = opts[2]
    max_step_rad = opts[3]
    max_halvings = int(opts[4])
    max_exc_mm = opts[5]
    max_exc_rad = opts[6]
    for i in range(6):
        x_out[i] = seed[i]
    for i in range(6):
        if not math.isfinite(Lm[i]) or not math.isfinite(seed[i]):
            return BAD_INPUT, 0, math.inf
    r = np.empty(6)
    r_try = np.empty(6)
    J = np.empty((6, 6))
    dx = np.empty(6)
    x_try = np.empty(6)
    res = _residual(B, H, Lm, x_out, r)
    it = 0
    guided = B.shape[1] > 3
    while True:
        if res < tol:
            if guided and it > 0:
                steps, res = _polish(B, H, Lm, x_out, r, J, dx, x_try, r_try, res, max_step_mm, max_step_rad)
                it += steps
            return CONVERGED, it, res
        if it >= max_iter:
            return MAX_ITERATIONS, it, res
        jacobian_into(B, H, x_out, J)
        if not solve6(J, r, dx):
            return SINGULAR, it, res
        tn = math.sqrt(dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2])
        rn = math.sqrt(dx[3] * dx[3] + dx[4] * dx[4] + dx[5] * dx[5])
        if not (math.isfinite(tn) and math.isfinite(rn)):
            return SINGULAR, it, res
        s = 1.0
        if tn * s > max_step_mm:
            s = max_step_mm / tn
        if rn * s > max_step_rad:
            s = max_step_rad / rn
        accepted = False
        for _h in range(max_halvings + 1):
            for i in range(6):
                x_try[i] = x_out[i] + s * dx[i]
            res_try = _residual(B, H, Lm, x_try, r_try)
            if res_try < res:
                accepted = True
                break
            s *= 0.5
        it += 1
        if not accepted:
            return STALLED, it, res
        for i in range(6):
            x_out[i] = x_try[i]
            r[i] = r_try[i]
        res = res_try
        tt = math.sqrt(x_out[0] * x_out[0] + x_out[1] * x_out[1] + x_out[2] * x_out[2])
        if tt > max_exc_mm or abs(x_out[3]) > max_exc_rad or abs(x_out[4]) > max_exc_rad or abs(x_out[5]) > max_exc_rad:
            return DIVERGED, it, res
        if res < near_mm and res >= tol:
            for j in range(n_known):
                close = True
                for i in range(6):
                    lim = near_mm if i < 3 else near_rad
                    if abs(x_out[i] - known[j, i]) > lim:
                        close = False
                        break
                if close:
                    return KNOWN, it, res


_NO_KNOWN = np.zeros((0, 6))


@njit(cache=True, fastmath=False, nogil=True)
def fk_solve(B, H, Lm, seed, opts, x_out):
    """Damped, step-limited Newton FK for one sample.

    B, H: (6, 3) attachment points (mm); Lm: (6,) geometric lengths (mm, raw + dL);
    seed: (6,) starting pose; opts: FkOptions.as_array(); x_out: (6,) receives the pose.
    Returns (status, iterations, residual_mm). On any status but CONVERGED x_out holds the last
    finite iterate (or the seed) and must not be used as a measurement.
    """
    return fk_solve_avoiding(B, H, Lm, seed, opts, x_out, _NO_KNOWN, 0, 0.0, 0.0)


@njit(cache=True, fastmath=False, nogil=True)
def jacobian_min_singular_value(B, H, x):
    """Smallest singular value of the inverse Jacobian at pose x (6,).

    FK is unreliable near a singular configuration: the length-to-pose map amplifies length errors by
    about 1 / sigma_min there, and a second exact solution can lie on the other side of the singular
    surface (a seeded solve may converge to it). Callers gate validity on this value.
    """
    J = np.empty((6, 6))
    jacobian_into(B, H, x, J)
    _u, sv, _vt = np.linalg.svd(J)
    return sv[-1]


@njit(cache=True, fastmath=False, nogil=True)
def fk_solve_batch(B, H, Lm, seed, reseed, opts, poses, iterations, residuals, status):
    """Sequentially seeded FK over a stream: sample k starts from sample k-1's result.

    Lm: (N, 6) geometric lengths; seed: (6,) seed of the first sample and of every sample after a
    failure (``reseed`` True) -- or, with ``reseed`` False, every sample starts from ``seed``.
    Outputs: poses (N, 6), iterations (N,), residuals (N,), status (N,).
    """
    n = Lm.shape[0]
    cur = seed.copy()
    x = np.empty(6)
    for k in range(n):
        st, it, res = fk_solve(B, H, Lm[k], cur, opts, x)
        for i in range(6):
            poses[k, i] = x[i]
        iterations[k] = it
        residuals[k] = res
        status[k] = st
        if reseed and st == CONVERGED:
            for i in range(6):
                cur[i] = x[i]
        else:
            for i in range(6):
                cur[i] = seed[i]


def _six_strings(geometry: Geometry) -> None:
    """The square Newton FK here solves six strings; a redundant geometry needs kinematics/redundant.py (which would
    otherwise be solved on its first six strings only, the others silently ignored)."""
    if geometry.n_legs != 6:
        raise ValueError(
            f"geometry {geometry.name!r} has {geometry.n_legs} strings: the six-string FK cannot solve it "
            "(kinematics/redundant.py solves 7 or 8)"
        )


class ForwardKinematics:
    """FK bound to one geometry, with preallocated buffers for the per-sample hot path.

    ``solve(lengths_mm, seed)`` takes *geometric* lengths (raw + dL). Not thread-safe (shared buffers).
    """

    def __init__(self, geometry: Geometry, options: FkOptions | None = None) -> None:
        _six_strings(geometry)
        self.geometry = geometry
        self.options = options or FkOptions()
        self._B = np.ascontiguousarray(geometry.fk_base, dtype=np.float64)
        self._H = np.ascontiguousarray(geometry.helmet_mm, dtype=np.float64)
        self._opts = self.options.as_array()
        self._x = np.empty(6)

    def solve_into(self, lengths_mm: np.ndarray, seed: np.ndarray, out_pose: np.ndarray) -> tuple[int, int, float]:
        """Hot-path form: writes the pose into out_pose (6,), returns (status, iterations, residual_mm)."""
        return fk_solve(self._B, self._H, lengths_mm, seed, self._opts, out_pose)

    def min_singular_value(self, pose: np.ndarray) -> float:
        """sigma_min of the inverse Jacobian at pose (6,): small means near a singular configuration."""
        return float(jacobian_min_singular_value(self._B, self._H, pose))

    def solve(self, lengths_mm: np.ndarray, seed: np.ndarray | None = None) -> FkResult:
        """(6,) geometric lengths (mm) and a (6,) seed pose (nominal by default) -> FkResult."""
        lm = np.ascontiguousarray(lengths_mm, dtype=np.float64).reshape(6)
        s = NOMINAL_POSE if seed is None else np.ascontiguousarray(seed, dtype=np.float64).reshape(6)
        x = np.empty(6)
        st, it, res = fk_solve(self._B, self._H, lm, s, self._opts, x)
        return FkResult(pose=x, iterations=int(it), residual_mm=float(res), status=int(st))


def pose_from_lengths(
    lengths_mm: np.ndarray, geometry: Geometry, seed: np.ndarray | None = None, options: FkOptions | None = None
) -> FkResult:
    """(6,) geometric lengths (mm) -> FkResult (pose (6,), iterations, residual_mm, status)."""
    return ForwardKinematics(geometry, options).solve(lengths_mm, seed)


@dataclass(frozen=True)
class BatchFkResult:
    """poses (N, 6), iterations (N,), residual_mm (N,), status (N,) -- one row per input sample."""

    poses: np.ndarray
    iterations: np.ndarray
    residual_mm: np.ndarray
    status: np.ndarray

    @property
    def converged(self) -> np.ndarray:
        return self.status == CONVERGED


def poses_from_lengths(
    lengths_mm: np.ndarray,
    geometry: Geometry,
    seed: np.ndarray | None = None,
    chain: bool = True,
    options: FkOptions | None = None,
) -> BatchFkResult:
    """Batch FK over a recorded stream: (N, 6) geometric lengths (mm) -> BatchFkResult.

    chain=True: each sample is seeded with its predecessor's converged result (the first sample, and any
    after a failure, with ``seed``); chain=False: every sample is seeded with ``seed`` (nominal default).
    """
    _six_strings(geometry)
    lm = np.ascontiguousarray(lengths_mm, dtype=np.float64)
    if lm.ndim != 2 or lm.shape[1] != 6:
        raise ValueError(f"lengths_mm must have shape (N, 6), got {lm.shape}")
    s = np.array(NOMINAL_POSE if seed is None else seed, dtype=np.float64).reshape(6)
    n = lm.shape[0]
    poses = np.empty((n, 6))
    iterations = np.empty(n, dtype=np.int64)
    residuals = np.empty(n)
    status = np.empty(n, dtype=np.int64)
    opts = (options or FkOptions()).as_array()
    B = np.ascontiguousarray(geometry.fk_base, dtype=np.float64)
    H = np.ascontiguousarray(geometry.helmet_mm, dtype=np.float64)
    fk_solve_batch(B, H, lm, s, chain, opts, poses, iterations, residuals, status)
    return BatchFkResult(poses=poses, iterations=iterations, residual_mm=residuals, status=status)
