"""One tick of the core on a rig of seven or eight strings, compiled (numba): counts -> lengths -> the redundant rule
(least squares, consistency, leave-one-out, exclusion) -> the encoded sample.

The six-string tick (``kernel.tick_kernel``) is not touched: a rig of six strings runs it exactly as before. This
tick shares its int and float workspaces for the state the Python side reads (counters, the trust chain, the pose
in ``F_X``, the seed, the tare) and keeps what only N strings need in two more arrays (``wn`` int64, ``fn``
float64: offsets, the exclusion state, each string's residual and tolerance, the template's slots).

The per-reading rule is ``kinematics/redundant.py``'s (``RedundantTracker`` is its reference in Python):

* tracked from the last valid pose, also after failed reads, a stall or invalid samples (with seven or more
  strings a consistent solution is the only one: docs/redundant-strings.md, "Tracking after a gap"):
  ``solve_redundant`` over the strings in use, taken when it is consistent (or names one string, left out)
  inside the workspace and within reach of that pose; on the reading after a valid one, INCONSISTENT (no string
  could be named) or UNPROTECTED (a hidden fault could move it by more than the alert limit) are invalid samples;
* where the lengths disagree and leave-one-out named nobody (two strings whose faults look alike at the pose),
  the one string whose length left its own trajectory (:func:`jumped_string`, the six-string jump check's
  acceleration bound) is named when the others agree without it; a string leave-one-out names is refused when
  the jump points at another;
* otherwise the search (SEED_RESET): every consistent solution inside the workspace (``search_solutions_n``);
  one, or one picked by continuity (``uniqueness.choose``): the pose; several: AMBIGUOUS; none: each string in use
  left out in turn, and a string is named only when leaving it -- and only it -- out gives exactly one solution;
* a named string stays excluded until it has agreed with the pose for ``reinclude_readings`` readings in a row, or
  re-homing.

What the six-string tick adds for want of redundancy is not applied here, by a condition of its own
(:func:`redundancy_replaces_holds`): with seven or more strings in use a wrong length shows as a residual at the
first reading that carries it, so the length-jump check (LENGTH_JUMP) and the hold after a blind gap (AFTER_GAP)
-- which exist because six lengths always fit *some* pose -- are not needed: time between readings does not enter
the consistency test, a fault that started in a gap is judged at the first reading after it as at onset.
A reading outside the encoder window invalidates the sample only on a string in use (an excluded, detached string
reaches its stop without costing the others' pose).

A reading whose lengths agree allocates nothing: the least squares, the consistency test, the protection level
and the conditioning gate take their scratch from ``fn`` (``RF_WS``). Leave-one-out and the search (a fault, the
fallback after a gap) still allocate their small arrays per call.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
from numba import njit

from stringpose_client.messages import WIRE_VERSION, Flags, pose_fields

from ..kinematics import redundant as rd
from ..kinematics import uniqueness as uq
from . import kernel as k

MAX_N = 8
F_INCONSISTENT = int(Flags.INCONSISTENT)
F_STRING_EXCLUDED = int(Flags.STRING_EXCLUDED)
F_UNPROTECTED = int(Flags.UNPROTECTED)

# ---------------------------------------------------------------- int64 state (wn)
RI_N = 0  # the number of strings
RI_OFFSETS = 1  # (8,) homing offsets (counts)
RI_EXCLUDED = RI_OFFSETS + MAX_N  # (8,) 1: left out of the pose
RI_RUN = RI_EXCLUDED + MAX_N  # (8,) readings in a row an excluded string agreed with the pose
RI_USE = RI_RUN + MAX_N  # (8,) scratch: the mask of the strings in use
RI_OUT = RI_USE + MAX_N  # (4,) solve_redundant's outputs
RI_COUNTERS = RI_OUT + 4  # (4,) inconsistent, unprotected, string_exclusions, string_reinclusions
RI_LOO_WAIT = RI_COUNTERS + 4  # searches left before the leave-one-out search is tried again (see _pose_n)
N_SLOTS_N = k.N_SLOTS + 4 * MAX_N
RI_SLOTS = RI_LOO_WAIT + 1  # (56,) byte offsets of the value slots: kernel's 24, then 4 x n per-string values
RI_SIZE = RI_SLOTS + N_SLOTS_N
COUNTER_NAMES_N = ("inconsistent", "unprotected", "string_exclusions", "string_reinclusions")
# An unnamed inconsistency (the lengths disagree, no one string explains it) can last until re-homing (a slip seen
# by seven strings, two faults): the leave-one-out search costs about n searches (milliseconds), so after one that
# named nothing it is tried again only every LOO_RETRY_READINGS searches -- those samples are invalid anyway
# (INCONSISTENT); a valid sample resets it, so a new fault's first reading always gets the full search.
LOO_RETRY_READINGS = 16

# ---------------------------------------------------------------- float64 state (fn)
RF_EBOUND = 0  # (16,) the error model (mm, redundant.error_model_mm): n half counts, then n calibration/noise bounds
RF_R = RF_EBOUND + 2 * MAX_N  # (8,) each string's residual at the pose
RF_TOL = RF_R + MAX_N  # (8,) its tolerance
RF_LENGTHS = RF_TOL + MAX_N  # (8,) geometric lengths
RF_READINGS = RF_LENGTHS + MAX_N  # (8,) homed readings (mm, before dL)
RF_X2 = RF_READINGS + MAX_N  # (6,) scratch pose
RF_ALERT = RF_X2 + 6  # the protection level's alert limit (mm)
RF_REINCLUDE = RF_ALERT + 1  # readings an excluded string must agree for to come back
RF_SEARCH_OPTS = RF_REINCLUDE + 1  # (7,) the search's FK options (a few more iterations than six strings need)
RF_HIST_L = RF_SEARCH_OPTS + 7  # (2, 8) the geometric lengths of the last two valid readings, older first
RF_HIST_T = RF_HIST_L + 2 * MAX_N  # (2,) their times (host monotonic clock, ns); 0: no such reading
RF_X3 = RF_HIST_T + 2  # (6,) scratch pose of the jump test's set
RF_R3 = RF_X3 + 6  # (8,) its residuals
RF_TOL3 = RF_R3 + MAX_N  # (8,) its tolerances
RF_TRACK_AFTER_GAP = RF_TOL3 + MAX_N  # 1: tracked from the last trusted pose after failed reads (0: the search, as
# before; bench/redundant_tick.py measures both)
RF_WS = RF_TRACK_AFTER_GAP + 1  # the compiled solve's scratch (redundant.WS_SOLVE): a tracked reading allocates nothing
RF_SIZE = RF_WS + rd.WS_SOLVE

# ---------------------------------------------------------------- calibration pack (float64)
CALN_B = 0  # (n, 3) at most 8 rows
CALN_H = CALN_B + 3 * MAX_N
CALN_DL = CALN_H + 3 * MAX_N
CALN_OPTS = CALN_DL + MAX_N
CALN_SCALE = CALN_OPTS + 7
# 1.0 when an exit guide is applied: B is then read from CALN_FKB, FK's (n, 7) rows [B_i, r_i, a_i]
# (Geometry.fk_base); 0.0 without one, and CALN_FKB is never read (the old arithmetic, bit for bit)
CALN_GUIDED = CALN_SCALE + MAX_N
CALN_FKB = CALN_GUIDED + 1
CALN_SIZE = CALN_FKB + 7 * MAX_N


def calibration_pack_n(base_mm, helmet_mm, dl_mm, fk_opts, length_scale=None, guided_base=None) -> np.ndarray:
    """(n, 3), (n, 3), (n,), (7,), (n,) or None, (n, 7) or None (no exit guide) -> the float64 pack this tick reads
    (n = 7 or 8). ``guided_base`` is ``Geometry.fk_base`` of a geometry with a guide (first columns ``base_mm``)."""
    n = np.asarray(dl_mm).shape[0]
    p = np.zeros(CALN_SIZE)
    p[CALN_B : CALN_B + 3 * n] = np.asarray(base_mm, float).ravel()
    p[CALN_H : CALN_H + 3 * n] = np.asarray(helmet_mm, float).ravel()
    p[CALN_DL : CALN_DL + n] = np.asarray(dl_mm, float)
    p[CALN_OPTS:CALN_SCALE] = np.asarray(fk_opts, float)
    p[CALN_SCALE : CALN_SCALE + n] = 1.0 if length_scale is None else np.asarray(length_scale, float)
    if guided_base is not None:
        g = np.asarray(guided_base, float)
        if g.shape != (n, 7) or not np.array_equal(g[:, :3], np.asarray(base_mm, float)):
            raise ValueError(f"guided_base must be ({n}, 7) rows [B_i, r_i, a_i] with B_i = base_mm, got {g.shape}")
        p[CALN_GUIDED] = 1.0
        p[CALN_FKB : CALN_FKB + 7 * n] = g.ravel()
    return p


def build_template_n(n: int) -> tuple[bytes, np.ndarray]:
    """The pose map of an n-string rig up to the calibration value -> (template bytes, (56,) slot offsets): the
    six-string slots (``kernel.build_template``'s order), then string_lengths_mm, string_residual_mm (float64),
    string_excluded, string_inconsistent (one byte each)."""
    out = bytearray()
    slots: list[int] = []
    fields = pose_fields(n)
    out += bytes([0xDE, 0, len(fields)])  # map16: more keys than a fixmap's 15

    def slot(marker: int | None, width: int) -> None:
        if marker is not None:
            out.append(marker)
        slots.append(len(out))
        out.extend(bytes(width) if marker is not None else b"\xc2")

    for key in fields[:-1]:
        out.extend(msgpack.packb(key))
        if key == "v":
            out.extend(msgpack.packb(WIRE_VERSION))
        elif key == "n_strings":
            out.extend(msgpack.packb(n))
        elif key in ("seq", "t_ns", "t_mono_ns", "board_ticks", "iterations", "flags"):
            slot(0xCF, 8)
        elif key in ("pos_mm", "euler_zyx_rad", "quat_wxyz", "lengths_mm", "string_lengths_mm",
                     "string_residual_mm"):  # fmt: skip
            m = {"pos_mm": 3, "euler_zyx_rad": 3, "quat_wxyz": 4, "lengths_mm": 6}.get(key, n)
            out.append(0x90 | m)
            for _ in range(m):
                slot(0xCB, 8)
        elif key == "residual_mm":
            slot(0xCB, 8)
        elif key in ("valid",):
            slot(None, 1)
        elif key in ("string_excluded", "string_inconsistent"):
            out.append(0x90 | n)
            for _ in range(n):
                slot(None, 1)
        else:  # pragma: no cover - a new pose field needs a slot here
            raise AssertionError(f"pose field {key!r} has no slot in the N-string template")
    out.extend(msgpack.packb("calibration"))
    assert len(slots) == k.N_SLOTS + 4 * n
    s = np.full(N_SLOTS_N, -1, dtype=np.int64)
    s[: len(slots)] = slots
    return bytes(out), s


@njit(cache=True, nogil=True)
def redundancy_replaces_holds(n_in_use):
    """With seven or more strings in use a wrong length shows as a residual at the first reading that carries it,
    whatever the time since the reading before: the length-jump check and the hold after a blind gap, which stand
    in for that on six strings, are not applied."""
    return n_in_use >= 7


@njit(cache=True, nogil=True)
def _use_mask(n, wn):
    use = wn[RI_USE : RI_USE + n]
    m = 0
    for i in range(n):
        use[i] = 0 if wn[RI_EXCLUDED + i] != 0 else 1
        m += use[i]
    return use, m


@njit(cache=True, nogil=True)
def _leave_one_out_search(B, H, L, use, seeds, scale, extra, n_extra, sopts, box_t2, box_rot, eb, sols, sres, x):
    """No consistent solution with every string in use: leave each out in turn; a string is named only when
    leaving it, and it alone, out gives exactly one consistent solution (then in x) -> (named or -1, iterations)."""
    found = 0
    found_n = 0
    named = -1
    its = 0
    for j in range(use.shape[0]):
        if use[j] == 0:
            continue
        use[j] = 0
        kj, itj = rd.search_solutions_n(B, H, L, use, seeds, scale, extra, n_extra, sopts, box_t2, box_rot, eb,
                                        sols, sres)  # fmt: skip
        use[j] = 1
        its += itj
        if kj > 0:
            found += 1
            if found == 1:
                named = j
                found_n = kj
                for i in range(6):
                    x[i] = sols[0, i]
    if found != 1 or found_n != 1:
        return -1, its
    return named, its


@njit(cache=True, nogil=True)
def jumped_string(L, use, th, wi, wf, fn, eb):
    """The one string in use whose length left its own trajectory at this reading -> its index, -1 (none, or no
    history to judge by) or -2 (more than one).

    Each length is extrapolated on the straight line through its values at the last two valid readings (t0, t1);
    a length whose second derivative is at most ``a`` (the six-string jump check's ``max_length_accel_m_s2``) is
    then within ``a/2 (t - t1)(t - t0)`` of it, and each of the three readings is off by at most ``q/2 + c_i``
    (the error model), which the extrapolation multiplies by ``2 + 2 (t - t1) / (t1 - t0)`` at most. A string
    beyond that bound moved in a way no helmet motion explains: under the single-fault model, it is the faulty
    one (a good string cannot)."""
    n = L.shape[0]
    t0 = fn[RF_HIST_T]
    t1 = fn[RF_HIST_T + 1]
    if wi[k.I_HAVE_TRUST] == 0 or t0 <= 0.0 or t1 != wf[k.F_TRUST_T] or not t1 > t0 or not th > t1:
        return -1
    dt = th - t1
    tau = dt / (t1 - t0)
    accel = wf[k.F_PARAMS + 6] * wf[k.F_LIMITS + 0]  # counts/ns^2 -> mm/ns^2
    motion = 0.5 * accel * dt * (th - t0)
    found = -1
    for i in range(n):
        if use[i] == 0:
            continue
        l0 = fn[RF_HIST_L + i]
        l1 = fn[RF_HIST_L + MAX_N + i]
        if abs(L[i] - (l1 + (l1 - l0) * tau)) > motion + (eb[i] + eb[n + i]) * (2.0 + 2.0 * tau):
            if found >= 0:
                return -2
            found = i
    return found


@njit(cache=True, nogil=True)
def _push_history(L, th, wi, wf, fn):
    """A valid reading: its lengths become the newest of the two the jump test extrapolates from (the older one
    is kept only when it is the previous trusted reading: after re-homing or a new calibration it is not)."""
    n = L.shape[0]
    chain = wi[k.I_HAVE_TRUST] != 0 and fn[RF_HIST_T + 1] == wf[k.F_TRUST_T] and fn[RF_HIST_T + 1] > 0.0
    for i in range(n):
        fn[RF_HIST_L + i] = fn[RF_HIST_L + MAX_N + i]
        fn[RF_HIST_L + MAX_N + i] = L[i]
    fn[RF_HIST_T] = fn[RF_HIST_T + 1] if chain else 0.0
    fn[RF_HIST_T + 1] = th


@njit(cache=True, nogil=True)
def _name_by_jump(B, H, L, opts, th, use, trust, reach_t, reach_r, wi, wf, fn, x, r, tol, oi):
    """The lengths disagree and leave-one-out could not name a string (two sets fit: the faults of two strings
    look alike at this pose): the one string whose length jumped (:func:`jumped_string`) is named when the others
    agree without it, it disagrees with their pose, and that pose is inside the workspace and within reach of the
    last trusted one -> (named or -1, iterations)."""
    n = L.shape[0]
    eb = fn[RF_EBOUND : RF_EBOUND + 2 * n]
    j = jumped_string(L, use, th, wi, wf, fn, eb)
    if j < 0:
        return -1, 0
    x3 = fn[RF_X3 : RF_X3 + 6]
    r3 = fn[RF_R3 : RF_R3 + n]
    t3 = fn[RF_TOL3 : RF_TOL3 + n]
    use[j] = 0
    out = rd.solve_redundant(B, H, L, use, trust, opts, eb, wf[k.F_LIMITS + 5], fn[RF_ALERT], x3, r3, t3, oi,
                             fn[RF_WS:])  # fmt: skip
    use[j] = 1
    if out != rd.R_CONSISTENT or not abs(r3[j]) > t3[j]:
        return -1, oi[3]
    if not (uq.inside_workspace(x3, wf[k.F_LIMITS + 3], wf[k.F_LIMITS + 4])
            and uq.within_reach(x3, trust, reach_t, reach_r)):  # fmt: skip
        return -1, oi[3]
    x[:] = x3
    r[:] = r3
    tol[:] = t3
    return j, oi[3]


@njit(cache=True, nogil=True)
def _unconfirmed_flags(out, x, max_t2, max_rot):
    """No consistent solution found by the search and no string named: the flags of the pose the solve from the last
    pose gives, as the six-string tick's production solve: converged outside the workspace -> none here
    (the caller flags OUT_OF_WORKSPACE); inside but not confirmed by the search -> AMBIGUOUS; the lengths disagree
    -> INCONSISTENT; not converged -> none (the caller flags FK_NOT_CONVERGED)."""
    if out == rd.R_NOT_CONVERGED:
        return 0
    if out == rd.R_INCONSISTENT:
        return F_INCONSISTENT
    if not uq.inside_workspace(x, max_t2, max_rot):
        return 0
    return k.F_AMBIGUOUS


@njit(cache=True, nogil=True)
def _pose_n(B, H, L, opts, th, n, wi, wf, wn, fn, seeds, sols, sres):
    """The redundant rule (module docstring) -> (has_pose, iterations, flags, named string or -1); pose in F_X.

    Long on purpose: compiled, inside the one compiled call per tick, like ``kernel._pose``.
    """
    x = wf[k.F_X : k.F_X + 6]
    trust = wf[k.F_TRUST : k.F_TRUST + 6]
    have_trust = wi[k.I_HAVE_TRUST] != 0
    reach_t = 0.0
    reach_r = 0.0
    if have_trust:
        dt = th - wf[k.F_TRUST_T]
        if dt < 0.0:
            dt = 0.0
        reach_t = wf[k.F_REACH + 0] * dt + wf[k.F_REACH + 2]
        reach_r = wf[k.F_REACH + 1] * dt + wf[k.F_REACH + 3]
    max_t2 = wf[k.F_LIMITS + 3]
    max_rot = wf[k.F_LIMITS + 4]
    min_sigma = wf[k.F_LIMITS + 5]
    use, m = _use_mask(n, wn)
    eb = fn[RF_EBOUND : RF_EBOUND + 2 * n]
    r = fn[RF_R : RF_R + n]
    tol = fn[RF_TOL : RF_TOL + n]
    oi = wn[RI_OUT : RI_OUT + 4]
    alert = fn[RF_ALERT]
    wi[k.I_SEARCH_N] = 0
    its = 0
    if have_trust and (wi[k.I_RESEED] == 0 or fn[RF_TRACK_AFTER_GAP] != 0.0):
        # tracked from the last trusted pose, also after failed reads or invalid samples: a consistent solution
        # within reach of it is the pose (docs/redundant-strings.md, "Tracking after a gap"); the search below is
        # the fallback where it is not
        out = rd.solve_redundant(B, H, L, use, trust, opts, eb, min_sigma, alert, x, r, tol, oi, fn[RF_WS:])
        its = oi[3]
        if out == rd.R_EXCLUDED and m >= 8:
            # leave-one-out named a string: the jump test must not point at another one
            jj = jumped_string(L, use, th, wi, wf, fn, eb)
            if jj >= 0 and jj != oi[1]:
                out = rd.R_INCONSISTENT
        if (out == rd.R_CONSISTENT or out == rd.R_EXCLUDED) and uq.inside_workspace(x, max_t2, max_rot) \
                and uq.within_reach(x, trust, reach_t, reach_r):  # fmt: skip
            return True, its, 0, oi[1]
        if out == rd.R_INCONSISTENT and m >= 8:
            named, it2 = _name_by_jump(B, H, L, opts, th, use, trust, reach_t, reach_r, wi, wf, fn, x, r, tol, oi)
            its += it2
            if named >= 0:
                return True, its, 0, named
        if wi[k.I_RESEED] == 0:
            if out == rd.R_INCONSISTENT:
                return True, its, F_INCONSISTENT, -1  # x: the least squares of the strings in use, not a measurement
            if out == rd.R_UNPROTECTED:
                return True, its, F_UNPROTECTED, -1
    # ---- the search
    extra = wf[k.F_EXTRA : k.F_EXTRA + 3 * 6].reshape((3, 6))
    n_extra = 0
    for i in range(6):
        extra[n_extra, i] = wf[k.F_SEED + i]
    n_extra += 1
    if have_trust:
        for i in range(6):
            extra[n_extra, i] = trust[i]
        n_extra += 1
    for i in range(6):
        extra[n_extra, i] = wf[k.F_NOMINAL + i]
    n_extra += 1
    wi[k.I_COUNTERS + k.C_SEARCHES] += 1
    scale = wf[k.F_SEARCH_SCALE : k.F_SEARCH_SCALE + 6]
    sopts = fn[RF_SEARCH_OPTS : RF_SEARCH_OPTS + 7]
    box_t2 = wf[k.F_SEARCH_BOX]
    box_rot = wf[k.F_SEARCH_BOX + 1]
    ns, it2 = rd.search_solutions_n(B, H, L, use, seeds, scale, extra, n_extra, sopts, box_t2, box_rot, eb, sols,
                                    sres)  # fmt: skip
    its += it2
    wi[k.I_SEARCH_N] = ns
    named = -1
    x2 = fn[RF_X2 : RF_X2 + 6]
    if ns == 0:
        # leaving one of seven out leaves six, which always fit: only eight or more in use can name a string
        # and only from a rig that has been consistent since its homing and calibration (a trusted pose): from a
        # cold start an inconsistency may be the calibration's own, and leaving a string out is then a guess
        # (docs/redundant-strings.md, "Naming needs a trusted pose")
        if m >= 8 and have_trust and wn[RI_LOO_WAIT] == 0:
            named, it3 = _leave_one_out_search(B, H, L, use, seeds, scale, extra, n_extra, sopts, box_t2, box_rot,
                                               eb, sols, sres, x2)  # fmt: skip
            its += it3
            if named < 0:
                wn[RI_LOO_WAIT] = LOO_RETRY_READINGS - 1
        elif wn[RI_LOO_WAIT] > 0:
            wn[RI_LOO_WAIT] -= 1
        if named < 0:
            out = rd.solve_redundant(B, H, L, use, wf[k.F_SEED : k.F_SEED + 6], opts, eb, min_sigma, alert, x, r, tol,
                                     oi)  # fmt: skip
            has = out != rd.R_NOT_CONVERGED
            return has, its + oi[3], k.F_SEED_RESET | _unconfirmed_flags(out, x, max_t2, max_rot), -1
        use[named] = 0
    else:
        outcome, j = uq.choose(sols, ns, trust, have_trust, reach_t, reach_r, wf[k.F_REACH + 4])
        for i in range(6):
            x[i] = sols[j, i]
            x2[i] = sols[j, i]
        if outcome == uq.CONTINUITY:
            wi[k.I_COUNTERS + k.C_CONTINUITY] += 1
        if outcome == uq.AMBIGUOUS:
            return True, its, k.F_SEED_RESET | k.F_AMBIGUOUS, -1
    # polish from the found pose over the strings in use: residuals, tolerances, conditioning, protection
    out = rd.solve_redundant(B, H, L, use, x2, opts, eb, min_sigma, alert, x, r, tol, oi, fn[RF_WS:])
    its += oi[3]
    if named >= 0:
        use[named] = 1
    if out == rd.R_NOT_CONVERGED:
        return False, its, k.F_SEED_RESET, -1
    if out == rd.R_INCONSISTENT:
        return True, its, k.F_SEED_RESET | F_INCONSISTENT, -1
    if out == rd.R_UNPROTECTED:
        return True, its, k.F_SEED_RESET | F_UNPROTECTED, -1
    if out == rd.R_ILL_CONDITIONED:
        return True, its, k.F_SEED_RESET | k.F_NEAR_SINGULAR, -1
    if out == rd.R_EXCLUDED:
        if named >= 0:  # a second string named with the first left out: no single fault explains it
            return True, its, k.F_SEED_RESET | F_INCONSISTENT, -1
        if not have_trust:  # the polish named a string from a cold start: see the leave-one-out search above
            return True, its, k.F_SEED_RESET | F_INCONSISTENT, -1
        named = oi[1]
    return True, its, k.F_SEED_RESET, named


@njit(cache=True, nogil=True)
def _after_pose(B, H, L, n, named, valid_so_far, wn, fn, x):
    """The exclusion state after a reading with a pose: the named string out; an excluded string that agrees with
    the pose counts towards its return (``RF_REINCLUDE`` readings in a row, only on a sample valid so far); every
    string's residual and tolerance at the pose for the wire."""
    if named >= 0:
        wn[RI_EXCLUDED + named] = 1
        wn[RI_RUN + named] = 0
        wn[RI_COUNTERS + 2] += 1
    use, _m = _use_mask(n, wn)
    r = fn[RF_R : RF_R + n]
    tol = fn[RF_TOL : RF_TOL + n]
    rd.residuals_into(B, H, L, use, x, r)
    rd.consistency(B, H, use, x, r, fn[RF_EBOUND : RF_EBOUND + 2 * n], tol, fn[RF_WS:])
    if not valid_so_far:
        return
    need = int(fn[RF_REINCLUDE])
    for j in range(n):
        if wn[RI_EXCLUDED + j] == 0 or j == named:
            continue
        if abs(r[j]) <= tol[j]:
            wn[RI_RUN + j] += 1
        else:
            wn[RI_RUN + j] = 0
        if wn[RI_RUN + j] >= need:
            wn[RI_EXCLUDED + j] = 0
            wn[RI_RUN + j] = 0
            wn[RI_COUNTERS + 3] += 1


@njit(cache=True, nogil=True)
def _encode_n(buf, wi, wn, fn, n, seq, t_ns, t_mono_ns, board_ticks, out, quat, readings, residual, iterations,
              valid, flags, has_pose, scratch):  # fmt: skip
    s = wn[RI_SLOTS : RI_SLOTS + N_SLOTS_N]
    k._u64(buf, s[0], seq)
    k._u64(buf, s[1], t_ns)
    k._u64(buf, s[2], t_mono_ns)
    k._u64(buf, s[3], board_ticks)
    for i in range(3):
        k._f64(buf, s[4 + i], out[i], scratch)
    for i in range(4):
        k._f64(buf, s[7 + i], quat[i], scratch)
    for i in range(3):
        k._f64(buf, s[11 + i], out[3 + i], scratch)
    for i in range(6):
        k._f64(buf, s[14 + i], readings[i], scratch)
    k._f64(buf, s[20], residual, scratch)
    k._u64(buf, s[21], iterations)
    buf[s[22]] = 0xC3 if valid else 0xC2
    k._u64(buf, s[23], flags)
    b = k.N_SLOTS
    for i in range(n):
        ri = fn[RF_R + i] if has_pose else 0.0
        bad = has_pose and abs(fn[RF_R + i]) > fn[RF_TOL + i]
        k._f64(buf, s[b + i], readings[i], scratch)
        k._f64(buf, s[b + n + i], ri, scratch)
        buf[s[b + 2 * n + i]] = 0xC3 if wn[RI_EXCLUDED + i] != 0 else 0xC2
        buf[s[b + 3 * n + i]] = 0xC3 if bad else 0xC2


@njit(cache=True, nogil=True)
def tick_kernel_n(counts, seq, missed, t_ns, t_mono_ns, board_ticks, flags, mode, wi, wf, cal, buf, scratch, seeds,
                  sols, sres, wn, fn):  # fmt: skip
    """One tick of an n-string rig (n = wn[RI_N], 7 or 8) -> its flags; the encoded sample is in ``buf``.

    Arguments as ``kernel.tick_kernel`` (counts (n,)), plus wn/fn, this tick's own state. Long on purpose, like
    ``kernel.tick_kernel``: the one compiled call per tick.
    """
    n = wn[RI_N]
    c = wi[k.I_COUNTERS : k.I_COUNTERS + k.N_COUNTERS]
    readings = fn[RF_READINGS : RF_READINGS + n]
    lengths = fn[RF_LENGTHS : RF_LENGTHS + n]
    out = wf[k.F_OUT : k.F_OUT + 6]
    quat = wf[k.F_QUAT : k.F_QUAT + 4]
    x = wf[k.F_X : k.F_X + 6]
    iterations = 0
    residual = -1.0
    has_pose = False
    for i in range(6):
        out[i] = 0.0
    quat[0] = 1.0
    quat[1] = 0.0
    quat[2] = 0.0
    quat[3] = 0.0
    for i in range(n):
        readings[i] = 0.0
    if mode & k.M_HOMED == 0 or mode & k.M_HOMING_MODE:
        flags |= k.F_NOT_HOMED
    if mode & k.M_OK == 0:
        flags |= k.F_BOARD_TIMEOUT if mode & k.M_TIMEOUT else k.F_BOARD_ERROR
        c[k.C_TIMEOUTS if mode & k.M_TIMEOUT else k.C_ERRORS] += 1
        wi[k.I_RESEED] = 1
    elif mode & k.M_HOMED != 0:
        inv_cpm = wf[k.F_LIMITS + 0]
        dl = cal[CALN_DL : CALN_DL + n]
        ks = cal[CALN_SCALE : CALN_SCALE + n]
        for i in range(n):
            rr = (counts[i] + wn[RI_OFFSETS + i] + 0.5) * inv_cpm
            readings[i] = rr
            lengths[i] = rr * ks[i] + dl[i]
        if mode & k.M_HOMING_MODE == 0:
            # with exit guides the least squares, its Jacobian and the search take B as (n, 7) [B_i, r_i, a_i]
            if cal[CALN_GUIDED] != 0.0:
                B = cal[CALN_FKB : CALN_FKB + 7 * n].reshape((n, 7))
            else:
                B = cal[CALN_B : CALN_B + 3 * n].reshape((n, 3))
            H = cal[CALN_H : CALN_H + 3 * n].reshape((n, 3))
            opts = cal[CALN_OPTS:CALN_SCALE]
            has_pose, iterations, pflags, named = _pose_n(B, H, lengths, opts, float(t_mono_ns), n, wi, wf, wn, fn,
                                                          seeds, sols, sres)  # fmt: skip
            flags |= pflags
            if flags & k.F_SEED_RESET:
                c[k.C_SEED_RESETS] += 1
            if not has_pose:
                if not flags & F_INCONSISTENT:
                    flags |= k.F_FK_NOT_CONVERGED
                    c[k.C_FK_FAILURES] += 1
            else:
                if not uq.inside_workspace(x, wf[k.F_LIMITS + 3], wf[k.F_LIMITS + 4]):
                    flags |= k.F_OUT_OF_WORKSPACE
                    c[k.C_OUT_OF_WORKSPACE] += 1
                if flags & k.F_AMBIGUOUS:
                    c[k.C_AMBIGUOUS] += 1
                if flags & k.F_NEAR_SINGULAR:
                    c[k.C_NEAR_SINGULAR] += 1
                _after_pose(B, H, lengths, n, named, (flags & k.INVALIDATING) == 0, wn, fn, x)
                # residual_mm: the norm over the strings in use
                acc = 0.0
                for i in range(n):
                    if wn[RI_EXCLUDED + i] == 0:
                        acc += fn[RF_R + i] * fn[RF_R + i]
                residual = math.sqrt(acc)
                if mode & k.M_TARED:
                    flags |= k.F_TARED
                    k._tare(x, wf[k.F_TARE : k.F_TARE + 9].reshape((3, 3)), wf[k.F_TARE + 9 : k.F_TARE + 12], out)
                else:
                    for i in range(6):
                        out[i] = x[i]
                k._quat(out, quat)
        # a reading outside the encoder window counts on a string in use only
        lo = wf[k.F_LIMITS + 1]
        hi = wf[k.F_LIMITS + 2]
        n_use = 0
        for i in range(n):
            if wn[RI_EXCLUDED + i] == 0:
                n_use += 1
                if readings[i] < lo or readings[i] > hi:
                    flags |= k.F_LENGTH_OUT_OF_RANGE
        if flags & k.F_LENGTH_OUT_OF_RANGE:
            c[k.C_OUT_OF_RANGE] += 1
        if not redundancy_replaces_holds(n_use):  # pragma: no cover - the rule never leaves fewer than seven
            flags |= F_INCONSISTENT
        if n_use < n:
            flags |= F_STRING_EXCLUDED
    if flags & F_INCONSISTENT:
        wn[RI_COUNTERS + 0] += 1
    if flags & F_UNPROTECTED:
        wn[RI_COUNTERS + 1] += 1
    wi[k.I_HAS_POSE] = 1 if has_pose else 0
    if flags & k.F_NOT_HOMED:
        c[k.C_NOT_HOMED] += 1
    if flags & k.F_LATE:
        c[k.C_LATE] += 1
    c[k.C_MISSED] += missed
    c[k.C_SAMPLES] += 1
    valid = (flags & k.INVALIDATING) == 0
    if valid:
        c[k.C_VALID] += 1
    if valid and has_pose:
        wn[RI_LOO_WAIT] = 0
        _push_history(lengths, float(t_mono_ns), wi, wf, fn)
        for i in range(6):
            wf[k.F_TRUST + i] = x[i]
        wf[k.F_TRUST_T] = float(t_mono_ns)
        wi[k.I_HAVE_TRUST] = 1
        wi[k.I_RESEED] = 0
    else:
        wi[k.I_RESEED] = 1
    if has_pose:
        for i in range(6):
            wf[k.F_SEED + i] = x[i]
    _encode_n(buf, wi, wn, fn, n, seq, t_ns, t_mono_ns, board_ticks, out, quat, readings, residual, iterations,
              valid, flags, has_pose, scratch)  # fmt: skip
    return flags


class RedundantState:
    """The Python side of the n-string tick: its arrays, template, offsets and exclusion state (the core's loop
    thread owns it, through ``acquisition.Acquisition``)."""

    def __init__(self, n: int, counts_per_mm: float, noise_mm: float, alert_mm: float, reinclude_readings: int,
                 search_opts: np.ndarray) -> None:  # fmt: skip
        if not 7 <= n <= MAX_N:
            raise ValueError(f"the redundant tick takes 7 or 8 strings, not {n}")
        self.n = n
        self.wn = np.zeros(RI_SIZE, dtype=np.int64)
        self.fn = np.zeros(RF_SIZE, dtype=np.float64)
        self.wn[RI_N] = n
        self._counts_per_mm = float(counts_per_mm)
        self._default_noise_mm = float(noise_mm)
        self.set_string_bounds(None)
        self.fn[RF_ALERT] = alert_mm
        self.fn[RF_REINCLUDE] = reinclude_readings
        self.fn[RF_TRACK_AFTER_GAP] = 1.0
        opts = np.array(search_opts, dtype=np.float64)
        opts[1] = max(opts[1], 25.0)  # the least squares takes a few more steps than the square solve
        self.fn[RF_SEARCH_OPTS : RF_SEARCH_OPTS + 7] = opts
        self.template, slots = build_template_n(n)
        self.wn[RI_SLOTS : RI_SLOTS + N_SLOTS_N] = slots
        self.zero_counts = np.zeros(n, dtype=np.int64)

    def set_string_bounds(self, bounds_mm: np.ndarray | None) -> None:
        """Each string's calibration and noise bound c_i (mm) in the consistency test: a calibration's measured
        ones (``Geometry.length_error_bound_mm``, (n,)), or None for ``noise_mm`` on every string. Bad input
        (wrong length, NaN, not positive) raises ValueError and changes nothing."""
        if bounds_mm is None:
            c = np.full(self.n, self._default_noise_mm)
        else:
            c = np.array(bounds_mm, dtype=np.float64)
            if c.shape != (self.n,) or not np.all(np.isfinite(c)) or c.min() <= 0.0:
                raise ValueError(f"string bounds need {self.n} finite values above 0 mm, got {c.tolist()}")
        self.fn[RF_EBOUND : RF_EBOUND + 2 * self.n] = rd.error_model_mm(self.n, self._counts_per_mm, c)

    @property
    def string_bounds_mm(self) -> list[float]:
        """The c_i (mm) the tick applies now, one per string."""
        return self.fn[RF_EBOUND + self.n : RF_EBOUND + 2 * self.n].tolist()

    def set_offsets(self, offsets: np.ndarray) -> None:
        self.wn[RI_OFFSETS : RI_OFFSETS + self.n] = offsets
        self.reset_exclusions()

    def reset_exclusions(self) -> None:
        """Re-homing: every string back in use."""
        self.wn[RI_EXCLUDED : RI_EXCLUDED + MAX_N] = 0
        self.wn[RI_RUN : RI_RUN + MAX_N] = 0
        self.wn[RI_LOO_WAIT] = 0
        self.fn[RF_HIST_T : RF_HIST_T + 2] = 0.0

    @property
    def excluded(self) -> list[int]:
        """The strings left out now (0-based)."""
        return [i for i in range(self.n) if self.wn[RI_EXCLUDED + i]]

    def counters(self) -> dict[str, int]:
        return {name: int(self.wn[RI_COUNTERS + i]) for i, name in enumerate(COUNTER_NAMES_N)}
