"""One tick of the core, compiled (numba): counts -> checks -> readings -> lengths -> FK -> the encoded sample.

Interpreted Python around the hot path costs more than the arithmetic (caches are cold between ticks, so every
line is slow), and each array handed to a numba function costs its own dispatch. So a tick is ONE call,
:func:`tick_kernel`, over four preallocated arrays (an int64 and a float64 workspace, the calibration pack and
the output buffer) that the Python side (``acquisition.Acquisition``) owns and reads through named views.
The semantics of every step are documented in ``acquisition.py``; this module only does them, never raises and
never allocates.

The sample is written straight into msgpack bytes: a template built once (:func:`build_template`) holds the
map header, the keys and the type markers; the kernel fills the value slots at fixed offsets (unsigned ints as
uint64 ``0xcf``, floats as float64 ``0xcb``; valid msgpack that ``messages.decode_pose`` reads exactly like
``messages.encode_pose_fields``' output). The calibration id is the last entry and is rewritten only when the
calibration changes.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
from numba import njit

from stringpose_client.messages import INVALIDATING_FLAGS, POSE_FIELDS, WIRE_VERSION, Flags

from ..kinematics import uniqueness as uq
from ..kinematics.fk import CONVERGED, fk_solve, jacobian_into, jacobian_min_singular_value, rotation_zyx, solve6

N = 6

# ---------------------------------------------------------------- flags (ints for numba)
F_NOT_HOMED = int(Flags.NOT_HOMED)
F_FK_NOT_CONVERGED = int(Flags.FK_NOT_CONVERGED)
F_LENGTH_OUT_OF_RANGE = int(Flags.LENGTH_OUT_OF_RANGE)
F_BOARD_TIMEOUT = int(Flags.BOARD_TIMEOUT)
F_BOARD_ERROR = int(Flags.BOARD_ERROR)
F_LATE = int(Flags.LATE)
F_SEED_RESET = int(Flags.SEED_RESET)
F_LENGTH_JUMP = int(Flags.LENGTH_JUMP)
F_TARED = int(Flags.TARED)
F_OUT_OF_WORKSPACE = int(Flags.OUT_OF_WORKSPACE)
F_NEAR_SINGULAR = int(Flags.NEAR_SINGULAR)
F_AMBIGUOUS = int(Flags.AMBIGUOUS)
F_AFTER_GAP = int(Flags.AFTER_GAP)
INVALIDATING = int(INVALIDATING_FLAGS)

# ---------------------------------------------------------------- mode bits (inputs of a tick)
M_OK = 1  # the board answered this tick
M_TIMEOUT = 2  # (not ok) the failure was a timeout; else an error
M_HOMED = 4  # homing offsets are set
M_HOMING_MODE = 8
M_TARED = 16

# ---------------------------------------------------------------- counters (int64 workspace)
C_SAMPLES, C_VALID, C_TIMEOUTS, C_ERRORS, C_FK_FAILURES, C_SEED_RESETS = 0, 1, 2, 3, 4, 5
C_OUT_OF_RANGE, C_JUMPS, C_OUT_OF_WORKSPACE, C_NOT_HOMED, C_LATE, C_MISSED = 6, 7, 8, 9, 10, 11
C_NEAR_SINGULAR, C_AMBIGUOUS, C_SEARCHES, C_CONTINUITY, C_AFTER_GAP, C_GAP_HOLDS = 12, 13, 14, 15, 16, 17
COUNTER_NAMES = (
    "samples", "valid", "board_timeouts", "board_errors", "fk_failures", "seed_resets",
    "out_of_range", "length_jumps", "out_of_workspace", "not_homed", "late", "missed_ticks", "near_singular",
    "ambiguous", "searches", "resolved_by_continuity", "after_gap", "gap_holds",
)  # fmt: skip
N_COUNTERS = 18

# ---------------------------------------------------------------- int64 workspace layout
I_COUNTERS = 0
I_OFFSETS = I_COUNTERS + N_COUNTERS  # (6,) homing offsets
I_J_LATCHED = I_OFFSETS + N
I_J_HAVE_LAST = I_J_LATCHED + 1
I_J_EVENTS = I_J_LATCHED + 2
I_RESEED = I_J_LATCHED + 3
I_HAS_POSE = I_J_LATCHED + 4  # FK converged this tick (the untared pose is in F_X)
I_J_GAP = I_J_LATCHED + 5  # failed reads since the last accepted reading (the board clock may have skipped them)
I_HAVE_TRUST = I_J_LATCHED + 6  # a trusted pose exists (F_TRUST, F_TRUST_T)
I_SEARCH_N = I_J_LATCHED + 7  # solutions the last search found inside the workspace (0: no search this tick)
I_J_LAST = I_J_LATCHED + 8  # (6,) last accepted counts
I_H_STATE = I_J_LAST + N  # the hold after a blind gap: 0 none, 1 holding, 2 start at the next reading
I_H_HAVE_READ = I_H_STATE + 1  # a reading (flagged or not) exists: F_H_READ_T/TH
I_H_MAX = I_H_STATE + 2  # (6,) the largest counts of each leg since the hold started; outside a hold the last reading
I_SLOTS = I_H_MAX + N  # (24,) byte offsets of the value slots in the output buffer
N_SLOTS = 24
I_J_IDX = I_SLOTS + N_SLOTS  # (size,) tick index of each history row; then (size, 6) history rows


def int_workspace_size(hist_size: int) -> int:
    return I_J_IDX + hist_size + hist_size * N


# ---------------------------------------------------------------- float64 workspace layout
# jump parameters: rate (counts/ns), rate margin (counts), release window (ns), W: the trajectory span (ns),
# trajectory noise margin (counts), history size, accel (counts/ns^2), (unused), period (ns)
F_PARAMS = 0
F_LIMITS = 9  # inv_cpm, lo_mm, hi_mm, max_t2, max_rot, min_sigma
F_SEED = 15
F_NOMINAL = F_SEED + N
F_READINGS = F_NOMINAL + N
F_LENGTHS = F_READINGS + N
F_X = F_LENGTHS + N  # untared pose of this tick
F_OUT = F_X + N  # pose as published (tared or not)
F_QUAT = F_OUT + N
F_FK = F_QUAT + 4  # iterations, residual
F_TARE = F_FK + 2  # R (9, row-major) then t (3)
F_J_LAST_T = F_TARE + 12  # time of the last accepted reading (board clock, ns)
F_J_EVENT_T = F_J_LAST_T + 1  # time of the reading that latched (board clock)
F_J_LAST_TH = F_J_EVENT_T + 1  # the same two on the host's monotonic clock
F_J_EVENT_TH = F_J_LAST_TH + 1
F_JAC = F_J_EVENT_TH + 1  # (36,) the inverse Jacobian at this tick's pose (near-singularity gate)
F_UNIT = F_JAC + 36  # (6,) scratch: a unit vector
F_COL = F_UNIT + N  # (6,) scratch: a column of the inverse of J
F_TRUST = F_COL + N  # (6,) the last trusted pose: the pose of the last valid sample (untared)
F_TRUST_T = F_TRUST + N  # its time (host monotonic clock, ns)
F_REACH = F_TRUST_T + 1  # max speed (mm/ns), max angular speed (rad/ns), reach margins (mm, rad), ambiguity margin
F_SEARCH_OPTS = F_REACH + 5  # (7,) FK options of the uniqueness search (uniqueness.search_options)
F_SEARCH_SCALE = F_SEARCH_OPTS + 7  # (6,) the workspace bounds that scale the unit seeds
F_EXTRA = F_SEARCH_SCALE + N  # (3, 6) the search's own seeds: this tick's tracking result, the trusted pose, nominal
F_SEARCH_BOX = F_EXTRA + 3 * N  # the region whose solutions count: (max_translation_mm + margin)^2, max_rot + margin
F_SCRATCH6 = F_SEARCH_BOX + 2  # (6,) scratch
F_H_READ_T = F_SCRATCH6 + N  # time of the last reading of any kind (board clock, ns); then the host's
F_H_READ_TH = F_H_READ_T + 1
F_H_T0 = F_H_READ_T + 2  # the hold's start: its first reading (board clock, ns); then the host's
F_H_T0H = F_H_READ_T + 3
F_H_UNTIL = F_H_READ_T + 4  # the hold's longest duration from its start (ns): a detached string would be at its stop
# hold parameters: blind gap (ns), least observation (ns), release shortening rate (counts/ns), release margin
# (counts), reel-in speed (counts/ns), stop margin (ns), the longest gap a hold is carried across from the reading
# before it (ns), the acceleration bound of the release test after a gap (counts/ns^2)
F_H_PARAMS = F_H_READ_T + 5
F_SIZE = F_H_PARAMS + 8
F_J_T = F_SIZE  # (size,) times of the history rows (board clock, ns); the workspace is F_SIZE + size long
BOARD_NS_PER_TICK = 1e9 / 49.152e6


def float_workspace_size(hist_size: int) -> int:
    return F_SIZE + hist_size


# ---------------------------------------------------------------- calibration pack (float64)
CAL_B = 0
CAL_H = 18
CAL_DL = 36
CAL_OPTS = 42
CAL_SCALE = 49  # (6,) length scale k_i per leg: length = k_i * reading + dL_i (1.0 exactly without one)
# 1.0 when an exit guide is applied, else 0.0: the kernel then takes B from CAL_FKB (FK's (6, 7) form,
# kinematics/fk.py: [Bx, By, Bz, r_i, a_i]) instead of CAL_B (6, 3), and FK adds r_i phi_i to each length
CAL_GUIDED = 55
CAL_FKB = 56  # (6, 7) Geometry.fk_base with a guide; zeros without one (never read then)
CAL_SIZE = CAL_FKB + 7 * N


def calibration_pack(
    base_mm: np.ndarray,
    helmet_mm: np.ndarray,
    dl_mm: np.ndarray,
    fk_opts: np.ndarray,
    length_scale: np.ndarray | None = None,
    guided_base: np.ndarray | None = None,
) -> np.ndarray:
    """(6, 3), (6, 3), (6,), (7,), (6,) or None (all 1), (6, 7) or None (no exit guide) -> the (98,) float64 pack
    the kernel reads. ``guided_base`` is ``Geometry.fk_base`` of a geometry with a guide (its first three columns
    must be ``base_mm``)."""
    p = np.zeros(CAL_SIZE)
    p[CAL_B:CAL_H] = np.asarray(base_mm, float).ravel()
    p[CAL_H:CAL_DL] = np.asarray(helmet_mm, float).ravel()
    p[CAL_DL:CAL_OPTS] = np.asarray(dl_mm, float)
    p[CAL_OPTS:CAL_SCALE] = np.asarray(fk_opts, float)
    p[CAL_SCALE:CAL_GUIDED] = 1.0 if length_scale is None else np.asarray(length_scale, float)
    if guided_base is not None:
        g = np.asarray(guided_base, float)
        if g.shape != (N, 7) or not np.array_equal(g[:, 0:3], p[CAL_B:CAL_H].reshape((N, 3))):
            raise ValueError(f"guided_base must be ({N}, 7) rows [B_i, r_i, a_i] with B_i = base_mm, got {g.shape}")
        p[CAL_GUIDED] = 1.0
        p[CAL_FKB:CAL_SIZE] = g.ravel()
    return p


# ---------------------------------------------------------------- the msgpack template
def build_template() -> tuple[bytes, np.ndarray]:
    """The pose map up to (not including) the calibration value -> (template bytes, (24,) slot offsets).

    Slots: seq, t_ns, t_mono_ns, board_ticks (uint64), pos (3), quat (4), euler (3), lengths (6), residual
    (float64), iterations (uint64), valid (one byte), flags (uint64).
    """
    out = bytearray()
    slots: list[int] = []
    fields = list(POSE_FIELDS)
    assert fields[-1] == "calibration"
    out += bytes([0x80 | len(fields)])

    def key(k: str) -> None:
        out.extend(msgpack.packb(k))

    def u64() -> None:
        out.append(0xCF)
        slots.append(len(out))
        out.extend(bytes(8))

    def f64() -> None:
        out.append(0xCB)
        slots.append(len(out))
        out.extend(bytes(8))

    for k in fields[:-1]:
        key(k)
        if k == "v":
            out.extend(msgpack.packb(WIRE_VERSION))
        elif k in ("seq", "t_ns", "t_mono_ns", "board_ticks", "iterations", "flags"):
            u64()
        elif k in ("pos_mm", "euler_zyx_rad"):
            out.append(0x93)
            for _ in range(3):
                f64()
        elif k == "quat_wxyz":
            out.append(0x94)
            for _ in range(4):
                f64()
        elif k == "lengths_mm":
            out.append(0x96)
            for _ in range(6):
                f64()
        elif k == "residual_mm":
            f64()
        elif k == "valid":
            slots.append(len(out))
            out.append(0xC2)
        else:  # pragma: no cover - a new field in POSE_FIELDS needs a slot here
            raise AssertionError(f"pose field {k!r} has no slot in the kernel template")
    key("calibration")
    # slot order as documented: seq, t_ns, t_mono, board_ticks, pos3, quat4, euler3, lengths6, residual,
    # iterations, valid, flags -- the template's key order puts them in exactly that order
    assert len(slots) == N_SLOTS
    return bytes(out), np.array(slots, dtype=np.int64)


def calibration_suffix(cal_id: str) -> bytes:
    """The msgpack string value of the calibration id (the map's last value)."""
    return msgpack.packb(cal_id, use_bin_type=True)


# ---------------------------------------------------------------- byte writers
@njit(cache=True, nogil=True, inline="always")
def _u64(buf, off, v):
    for k in range(8):
        buf[off + 7 - k] = (v >> (8 * k)) & 0xFF


@njit(cache=True, nogil=True)
def _f64(buf, off, x, scratch):
    scratch[0] = x
    u = scratch.view(np.uint64)[0]
    for k in range(8):
        buf[off + 7 - k] = (u >> np.uint64(8 * k)) & np.uint64(0xFF)


@njit(cache=True, nogil=True)
def _maxabs_diff(a, b):
    m = 0
    for i in range(a.shape[0]):
        d = a[i] - b[i]
        if d < 0:
            d = -d
        if d > m:
            m = d
    return m


# ---------------------------------------------------------------- the pieces
@njit(cache=True, nogil=True)
def _elapsed(tb0, th0, tb, th):
    """Time between two readings (ns): the larger of the board's and the host's clock. The board's is exact
    between consecutive reads; across lost replies it skips their intervals (the client sums the timestamps of
    the replies it saw), the host's does not."""
    db = tb - tb0
    dh = th - th0
    d = db if db > dh else dh
    return 0.0 if d < 0.0 else d


@njit(cache=True, nogil=True)
def _on_trajectory(counts, tb, th, wi, wf, strict=False, accel=-1.0):
    """Could an attached string have produced this reading, given the accepted ones before it?

    ``strict``: without two accepted readings to extrapolate (the history restarted after failed reads), say no
    -- a latch must not be released by the rate bound alone, which grows with the time since the event until it
    takes in any slip. ``accel`` >= 0: that acceleration bound (counts/ns^2) instead of ``amax``, and no without
    two readings to extrapolate from (the hold's release test after a gap, ``_gap_hold``).

    1. rate: no string moved further from the last accepted reading than ``rate * elapsed + margin``;
    2. trajectory: extrapolating the two accepted readings at least W apart (board clock) before it, the reading
       deviates by no more than the noise margin plus what ``amax`` allows:
       ``|dev| <= noise (1 + d1/d2) + amax d1 (d1 + d2) / 2`` with ``dev = (x - x1) - (x1 - x2) d1 / d2``
       (a constant-acceleration bound on the second difference).
    """
    size = int(wf[F_PARAMS + 5])
    idx = wi[I_J_IDX : I_J_IDX + size]
    hist = wi[I_J_IDX + size : I_J_IDX + size + size * N].reshape((size, N))
    ht = wf[F_J_T : F_J_T + size]
    last = wi[I_J_LAST : I_J_LAST + N]
    dt = _elapsed(wf[F_J_LAST_T], wf[F_J_LAST_TH], tb, th)
    if _maxabs_diff(counts, last) > wf[F_PARAMS + 0] * dt + wf[F_PARAMS + 1]:
        return False
    span = wf[F_PARAMS + 3]
    k1 = -1
    for k in range(size):
        if idx[k] >= 0 and tb - ht[k] >= span and (k1 < 0 or ht[k] > ht[k1]):
            k1 = k
    need = strict or accel >= 0.0  # no two readings to extrapolate from: say no
    if k1 < 0:
        return not need
    k2 = -1
    for k in range(size):
        if idx[k] >= 0 and ht[k1] - ht[k] >= span and (k2 < 0 or ht[k] > ht[k2]):
            k2 = k
    if k2 < 0:
        return not need
    d1 = tb - ht[k1]
    if wi[I_J_GAP] != 0:
        # failed reads since the last accepted reading: lost replies make the board clock skip their intervals,
        # so the extrapolation runs over the longer of the board's and the host's elapsed time since then
        d1h = (th - wf[F_J_LAST_TH]) + (wf[F_J_LAST_T] - ht[k1])
        d1 = d1h if d1h > d1 else d1
    d2 = ht[k1] - ht[k2]
    r = d1 / d2
    # the noise of the three readings enters dev as e0 - (1 + r) e1 + r e2: the margin scales with (1 + r)
    da = d1
    if strict:
        # releasing a latch: the acceleration allowance stays what it was at the event -- growing with the time
        # since, it would take in any slip after a few ms
        since = _elapsed(wf[F_J_EVENT_T], wf[F_J_EVENT_TH], tb, th)
        da = d1 - since if d1 > since else 0.0
    amax = wf[F_PARAMS + 6] if accel < 0.0 else accel
    lim = wf[F_PARAMS + 4] * (1.0 + r) + 0.5 * amax * da * (da + d2)
    for i in range(N):
        dev = (counts[i] - hist[k1, i]) - (hist[k1, i] - hist[k2, i]) * r
        if dev > lim or -dev > lim:
            return False
    return True


@njit(cache=True, nogil=True)
def _jump_check(counts, tb, th, wi, wf):
    """The length-jump detector (see acquisition.py): True when this reading is flagged.

    ``tb`` is the reading's time (ns) on the board's clock (the host's when the board gives none), ``th`` on the
    host's monotonic clock. A reading off the trajectory (``_on_trajectory``) is flagged and latches; while
    latched the accepted history is frozen and each reading is judged against it as if the flagged ones had never
    been: the first that fits releases the latch (a spike; a step small enough to be motion). A latch not released
    within the window (``jump_window_ms`` from the event) stays until reset (re-homing), and so does one with no
    trajectory to be released against. After failed reads the reading is still judged against the accepted ones
    before the gap, extrapolated over the real elapsed time (``I_J_GAP``).
    """
    if wi[I_J_LATCHED] != 0:
        if wi[I_J_HAVE_LAST] == 0:  # re-identified link, latch kept: nothing to judge the reading against
            return True
        if _elapsed(wf[F_J_EVENT_T], wf[F_J_EVENT_TH], tb, th) > wf[F_PARAMS + 2]:
            return True
        if not _on_trajectory(counts, tb, th, wi, wf, True):
            return True
        wi[I_J_LATCHED] = 0
        _accept(counts, tb, th, wi, wf)
        return False
    if wi[I_J_HAVE_LAST] == 0:
        _accept(counts, tb, th, wi, wf)
        return False
    if _on_trajectory(counts, tb, th, wi, wf):
        _accept(counts, tb, th, wi, wf)
        return False
    wi[I_J_LATCHED] = 1
    wi[I_J_EVENTS] += 1
    wf[F_J_EVENT_T] = tb
    wf[F_J_EVENT_TH] = th
    return True


@njit(cache=True, nogil=True)
def _accept(counts, tb, th, wi, wf):
    """Take the reading into the history (a ring: a free row, else the oldest) as the last accepted one."""
    size = int(wf[F_PARAMS + 5])
    idx = wi[I_J_IDX : I_J_IDX + size]
    hist = wi[I_J_IDX + size : I_J_IDX + size + size * N].reshape((size, N))
    ht = wf[F_J_T : F_J_T + size]
    last = wi[I_J_LAST : I_J_LAST + N]
    if wi[I_J_GAP] != 0 and wi[I_J_HAVE_LAST] != 0:
        # first reading after failed reads: the board clock skipped what the lost replies would have counted --
        # move the older rows back by that much (host elapsed - board elapsed), so the history stays one timeline
        skip = (th - wf[F_J_LAST_TH]) - (tb - wf[F_J_LAST_T])
        if skip > 0.0:
            for j in range(size):
                if idx[j] >= 0:
                    ht[j] -= skip
    k = 0
    for j in range(size):
        if idx[j] < 0:
            k = j
            break
        if ht[j] < ht[k]:
            k = j
    idx[k] = 1
    ht[k] = tb
    for i in range(N):
        hist[k, i] = counts[i]
        last[i] = counts[i]
    wf[F_J_LAST_T] = tb
    wf[F_J_LAST_TH] = th
    wi[I_J_HAVE_LAST] = 1
    wi[I_J_GAP] = 0


@njit(cache=True, nogil=True)
def _gap_hold(counts, tb, th, homed, wi, wf):
    """The hold after a blind gap (see acquisition.py, "The hold after a blind gap"): True while this reading is
    held (AFTER_GAP). The one place the decision is made: the tick kernel calls it for every reading (flagged or not)
    and sets AFTER_GAP when it returns True.

    A blind gap is more than ``blind_gap_ms`` without any reading, on the larger of the board's and the host's clock
    (a lost reply makes the board's skip its interval); a re-identified link asks for a hold too (``I_H_STATE`` 2).
    A hold watches the readings from its start and ends at the first reading, at least ``hold_min_ms`` after the
    start, at which no leg has shortened from its largest reading since the start by more than
    ``release_rate * elapsed + margin`` -- a string that came off before the start is reeling in at ``reel_speed``
    or more, twice the release rate -- or once every leg would have reached the encoder's lower window edge reeling
    in from the start (``F_H_UNTIL``: from then on a detached string reads out of range).

    Where a hold starts, and what a further gap does (the reel-in test carries across readings, so readings far
    apart -- a starved host -- release a hold as readings close together do):

    * a gap during a hold does not restart it: the hold goes on from its start, its test sees the reading after the
      gap like any other;
    * a gap of at most ``hold_carry_ms`` after a reading that was not held starts the hold at that reading, the last
      one before the gap (``I_H_MAX`` holds its counts): the reading after the gap is judged by the test at once,
      released when the gap is at least ``hold_min_ms`` and no leg shortened at the release rate across it;
    * a longer gap (or a re-identified link) starts the hold at the first reading after it, which is held;
    * a reading after a gap is released only if it also lies on the trajectory of the readings before the gap within
      ``hold_release_accel_m_s2`` (``_on_trajectory`` with that bound): a string that came off just before it has
      barely shortened yet, only the kink in its trajectory shows.

    A condition that skips the hold (e.g. strings enough to see a detach in the residual) belongs in this function,
    after the bookkeeping of the reading's time (``F_H_READ_T``) and counts, so the AFTER_GAP decision stays here.
    """
    p = F_H_PARAMS
    hmax = wi[I_H_MAX : I_H_MAX + N]
    state = wi[I_H_STATE]
    after_gap = False
    if wi[I_H_HAVE_READ] != 0:
        gap = _elapsed(wf[F_H_READ_T], wf[F_H_READ_TH], tb, th)
        after_gap = gap > wf[p]
        if after_gap:
            if state == 0 and gap <= wf[p + 6]:
                # carried: the hold starts at the reading before the gap (its counts are in hmax)
                state = 1
                wi[I_COUNTERS + C_GAP_HOLDS] += 1
                wf[F_H_T0] = wf[F_H_READ_T]
                wf[F_H_T0H] = wf[F_H_READ_TH]
                wf[F_H_UNTIL] = _hold_until(hmax, homed, wi, wf)
            elif state == 0:
                state = 2
            # state 1: the hold goes on; state 2: it starts at this reading
    wf[F_H_READ_T] = tb
    wf[F_H_READ_TH] = th
    wi[I_H_HAVE_READ] = 1
    if state == 0:
        for i in range(N):
            hmax[i] = counts[i]  # the last reading: where a carried hold starts
        wi[I_H_STATE] = 0
        return False
    if state == 2:
        wi[I_H_STATE] = 1
        wi[I_COUNTERS + C_GAP_HOLDS] += 1
        wf[F_H_T0] = tb
        wf[F_H_T0H] = th
        for i in range(N):
            hmax[i] = counts[i]
        wf[F_H_UNTIL] = _hold_until(hmax, homed, wi, wf)
        return True
    wi[I_H_STATE] = 1
    el = _elapsed(wf[F_H_T0], wf[F_H_T0H], tb, th)
    fast = False
    lim = wf[p + 2] * el + wf[p + 3]
    for i in range(N):
        if counts[i] > hmax[i]:
            hmax[i] = counts[i]
        if hmax[i] - counts[i] > lim:
            fast = True
    if el >= wf[p + 1] and not fast and after_gap:
        # a reading after a gap: a string that came off in it, shortly before this reading, has not shortened much
        # yet -- it must also lie on the trajectory of the readings before the gap within the helmet's own
        # acceleration (hold_release_accel_m_s2), else the hold goes on
        fast = not _on_trajectory(counts, tb, th, wi, wf, False, wf[p + 7])
    if (el >= wf[p + 1] and not fast) or el >= wf[F_H_UNTIL]:
        wi[I_H_STATE] = 0
        for i in range(N):
            hmax[i] = counts[i]
        return False
    return True


@njit(cache=True, nogil=True)
def _hold_until(start_counts, homed, wi, wf):
    """A hold's longest duration from its start (ns): until every leg, reeling in from its start reading, would be
    below the encoder window's lower edge (plus the stop margin). Not homed: no readings, the hold ends by the motion
    rule only (the samples are NOT_HOMED meanwhile)."""
    if not homed:
        return 1e300
    p = F_H_PARAMS
    longest = 0.0
    for i in range(N):
        # counts to the window's lower edge (the reading is (counts + offset + 0.5) / cpm mm)
        d = start_counts[i] + wi[I_OFFSETS + i] + 0.5 - wf[F_LIMITS + 1] / wf[F_LIMITS + 0]
        if d > longest:
            longest = d
    return longest / wf[p + 4] + wf[p + 5]


@njit(cache=True, nogil=True)
def _tare(x, R, t, out):
    """out = the pose of D = T(x) @ inv(T_tare), T_tare = (R (3, 3), t (3,))."""
    Rc = rotation_zyx(x[3], x[4], x[5])
    Rd = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Rd[i, j] = Rc[i][0] * R[j, 0] + Rc[i][1] * R[j, 1] + Rc[i][2] * R[j, 2]
    for i in range(3):
        out[i] = x[i] - (Rd[i, 0] * t[0] + Rd[i, 1] * t[1] + Rd[i, 2] * t[2])
    s = -Rd[2, 0]
    s = -1.0 if s < -1.0 else (1.0 if s > 1.0 else s)
    out[4] = math.asin(s)
    if math.hypot(Rd[0, 0], Rd[1, 0]) > 1e-9:
        out[3] = math.atan2(Rd[1, 0], Rd[0, 0])
        out[5] = math.atan2(Rd[2, 1], Rd[2, 2])
    else:
        out[3] = math.atan2(-Rd[0, 1], Rd[1, 1])
        out[5] = 0.0


@njit(cache=True, nogil=True)
def _quat(p, q):
    cz, sz = math.cos(0.5 * p[3]), math.sin(0.5 * p[3])
    cy, sy = math.cos(0.5 * p[4]), math.sin(0.5 * p[4])
    cx, sx = math.cos(0.5 * p[5]), math.sin(0.5 * p[5])
    w = cz * cy * cx + sz * sy * sx
    a = cz * cy * sx - sz * sy * cx
    b = cz * sy * cx + sz * cy * sx
    c = sz * cy * cx - cz * sy * sx
    s = -1.0 if w < 0.0 else 1.0
    q[0] = s * w
    q[1] = s * a
    q[2] = s * b
    q[3] = s * c


@njit(cache=True, nogil=True)
def _near_singular(B, H, x, min_sigma, wf):
    """sigma_min of the inverse Jacobian at x below ``min_sigma``?

    The SVD costs ~20 us per tick, so it is only done when a cheap lower bound cannot settle it:
    sigma_min >= 1 / ||J^-1||_F (six 6x6 solves, ~1 us); at the rig's poses the bound is within a factor of about
    sqrt(3) of sigma_min (three small singular values), so the SVD runs only within reach of the threshold.
    """
    if min_sigma <= 0.0:
        return False
    J = wf[F_JAC : F_JAC + 36].reshape((N, N))
    jacobian_into(B, H, x, J)
    e = wf[F_UNIT : F_UNIT + N]
    col = wf[F_COL : F_COL + N]
    acc = 0.0
    for j in range(N):
        for i in range(N):
            e[i] = 0.0
        e[j] = 1.0
        if not solve6(J, e, col):
            return True  # numerically singular
        for i in range(N):
            acc += col[i] * col[i]
    if 1.0 / math.sqrt(acc) >= min_sigma:
        return False
    return jacobian_min_singular_value(B, H, x) < min_sigma


@njit(cache=True, nogil=True)
def _pose(B, H, lengths, opts, th, wi, wf, seeds, sols, sres):
    """FK with the trust chain (kinematics/uniqueness.py) -> (status, iterations, residual, flags); pose in F_X.

    Tracking (the previous sample was valid): one solve seeded with its pose, taken when it converges inside the
    workspace within reach of it. Otherwise (SEED_RESET) the uniqueness search, resolved by ``uniqueness.choose``:
    UNIQUE or CONTINUITY give the pose; AMBIGUOUS gives the candidate nearest the trusted pose, flagged. The
    search counts every solution up to the search margin outside the workspace: the measured lengths' solution next
    to a true pose on the workspace's edge may lie just outside it, and would otherwise leave another solution
    inside looking unique. When no
    solution lies inside the workspace, a production solve from the nominal pose decides between
    OUT_OF_WORKSPACE (it converged outside) and FK_NOT_CONVERGED.

    Long on purpose: it is compiled and runs inside the one compiled call per tick; split into helpers it would
    cost calls in numba's nopython mode (or, inlined, gain nothing), and the straight line is its documentation.
    """
    x = wf[F_X : F_X + N]
    seed = wf[F_SEED : F_SEED + N]
    trust = wf[F_TRUST : F_TRUST + N]
    have_trust = wi[I_HAVE_TRUST] != 0
    reach_t = 0.0
    reach_r = 0.0
    if have_trust:
        dt = th - wf[F_TRUST_T]
        if dt < 0.0:
            dt = 0.0
        reach_t = wf[F_REACH + 0] * dt + wf[F_REACH + 2]
        reach_r = wf[F_REACH + 1] * dt + wf[F_REACH + 3]
    max_t2 = wf[F_LIMITS + 3]
    max_rot = wf[F_LIMITS + 4]
    wi[I_SEARCH_N] = 0
    iterations = 0
    if wi[I_RESEED] == 0 and have_trust:
        st, iterations, residual = fk_solve(B, H, lengths, trust, opts, x)
        if st == CONVERGED and uq.inside_workspace(x, max_t2, max_rot) and uq.within_reach(x, trust, reach_t, reach_r):
            return st, iterations, residual, 0
    # ---- the search
    extra = wf[F_EXTRA : F_EXTRA + 3 * N].reshape((3, N))
    n_extra = 0
    for i in range(N):
        extra[n_extra, i] = seed[i]
    n_extra += 1
    if have_trust:
        for i in range(N):
            extra[n_extra, i] = trust[i]
        n_extra += 1
    for i in range(N):
        extra[n_extra, i] = wf[F_NOMINAL + i]
    n_extra += 1
    wi[I_COUNTERS + C_SEARCHES] += 1
    scratch = wf[F_SCRATCH6 : F_SCRATCH6 + N]
    n, its = uq.search_solutions(
        B, H, lengths, seeds, wf[F_SEARCH_SCALE : F_SEARCH_SCALE + N], extra, n_extra,
        wf[F_SEARCH_OPTS : F_SEARCH_OPTS + 7], wf[F_SEARCH_BOX], wf[F_SEARCH_BOX + 1], sols, sres, scratch,
    )  # fmt: skip
    wi[I_SEARCH_N] = n
    iterations += its
    outcome, j = uq.choose(sols, n, trust, have_trust, reach_t, reach_r, wf[F_REACH + 4])
    if outcome == uq.NO_SOLUTION:
        st, it2, residual = fk_solve(B, H, lengths, wf[F_NOMINAL : F_NOMINAL + N], opts, x)
        if st == CONVERGED and uq.inside_workspace(x, max_t2, max_rot):
            # converged to the production tolerance but the search could not confirm it: not a pose to trust
            return st, iterations + it2, residual, F_SEED_RESET | F_AMBIGUOUS
        return st, iterations + it2, residual, F_SEED_RESET
    for i in range(N):
        x[i] = sols[j, i]
    # (a solution in the search's margin outside the workspace is flagged OUT_OF_WORKSPACE by the caller)
    if outcome == uq.CONTINUITY:
        wi[I_COUNTERS + C_CONTINUITY] += 1
    if outcome == uq.AMBIGUOUS:
        return CONVERGED, iterations, sres[j], F_SEED_RESET | F_AMBIGUOUS
    return CONVERGED, iterations, sres[j], F_SEED_RESET


# ---------------------------------------------------------------- one tick
@njit(cache=True, nogil=True)
def tick_kernel(
    counts, seq, missed, t_ns, t_mono_ns, board_ticks, flags, mode, wi, wf, cal, buf, scratch, seeds, sols, sres
):
    """One tick -> its flags; the encoded sample is in ``buf`` (template + calibration suffix, filled in).

    counts (6,) int64 board counts; seq: tick index; missed: ticks skipped before it; t_ns/t_mono_ns: reply
    (or failure) times; board_ticks; flags: the flags known before (UNCALIBRATED, LATE, BOARD_ERROR for an
    unidentified board); mode: M_* bits; wi/wf: workspaces; cal: calibration pack; scratch: (1,) float64;
    seeds (K, 6): the search's unit seeds (uniqueness.SEEDS_UNIT); sols (K + 3, 6), sres (K + 3,): its scratch.

    Long on purpose: it is the one compiled call per tick; split into helpers it would cost calls in numba's
    nopython mode (or, inlined, gain nothing), and the straight line is its documentation.
    """
    c = wi[I_COUNTERS : I_COUNTERS + N_COUNTERS]
    readings = wf[F_READINGS : F_READINGS + N]
    out = wf[F_OUT : F_OUT + N]
    quat = wf[F_QUAT : F_QUAT + 4]
    x = wf[F_X : F_X + N]
    iterations = 0
    residual = -1.0
    has_pose = False
    for i in range(N):
        out[i] = 0.0
    quat[0] = 1.0
    quat[1] = 0.0
    quat[2] = 0.0
    quat[3] = 0.0
    if mode & M_HOMED == 0 or mode & M_HOMING_MODE:
        flags |= F_NOT_HOMED
    if mode & M_OK == 0:
        flags |= F_BOARD_TIMEOUT if mode & M_TIMEOUT else F_BOARD_ERROR
        c[C_TIMEOUTS if mode & M_TIMEOUT else C_ERRORS] += 1
        wi[I_RESEED] = 1
        # the next reading is judged against the trajectory of the accepted readings before the gap, over the time
        # that really passed (a slip or a detaching string that starts in a gap must not pass for motion); a
        # latch stays
        wi[I_J_GAP] = 1
        for i in range(N):
            readings[i] = 0.0
    else:
        tb = board_ticks * BOARD_NS_PER_TICK if board_ticks > 0 else float(t_mono_ns)
        if _jump_check(counts, tb, float(t_mono_ns), wi, wf):
            flags |= F_LENGTH_JUMP
            c[C_JUMPS] += 1
        if _gap_hold(counts, tb, float(t_mono_ns), mode & M_HOMED != 0, wi, wf):
            flags |= F_AFTER_GAP
            c[C_AFTER_GAP] += 1
        if mode & M_HOMED == 0:
            for i in range(N):
                readings[i] = 0.0
        else:
            inv_cpm = wf[F_LIMITS + 0]
            lo = wf[F_LIMITS + 1]
            hi = wf[F_LIMITS + 2]
            lengths = wf[F_LENGTHS : F_LENGTHS + N]
            dl = cal[CAL_DL : CAL_DL + N]
            k = cal[CAL_SCALE:CAL_GUIDED]  # 1.0 without a length scale: r * 1.0 is r exactly
            out_of_range = False
            for i in range(N):
                r = (counts[i] + wi[I_OFFSETS + i] + 0.5) * inv_cpm
                readings[i] = r
                lengths[i] = r * k[i] + dl[i]
                if r < lo or r > hi:
                    out_of_range = True
            if out_of_range:
                flags |= F_LENGTH_OUT_OF_RANGE
                c[C_OUT_OF_RANGE] += 1
            if mode & M_HOMING_MODE == 0:
                # with exit guides FK, its Jacobian and the search take B as (6, 7) [B_i, r_i, a_i]
                B = cal[CAL_FKB:CAL_SIZE].reshape((N, 7)) if cal[CAL_GUIDED] > 0.0 else cal[CAL_B:CAL_H].reshape((N, 3))
                H = cal[CAL_H:CAL_DL].reshape((N, 3))
                opts = cal[CAL_OPTS:CAL_SCALE]
                st, iterations, residual, pflags = _pose(
                    B, H, lengths, opts, float(t_mono_ns), wi, wf, seeds, sols, sres
                )
                flags |= pflags
                if flags & F_SEED_RESET:
                    c[C_SEED_RESETS] += 1
                if st != CONVERGED:
                    flags |= F_FK_NOT_CONVERGED
                    c[C_FK_FAILURES] += 1
                else:
                    has_pose = True
                    if flags & F_AMBIGUOUS:
                        c[C_AMBIGUOUS] += 1
                    max_rot = wf[F_LIMITS + 4]
                    if not uq.inside_workspace(x, wf[F_LIMITS + 3], max_rot):
                        flags |= F_OUT_OF_WORKSPACE
                        c[C_OUT_OF_WORKSPACE] += 1
                    elif _near_singular(B, H, x, wf[F_LIMITS + 5], wf):
                        # next to a singular configuration: length errors are amplified and another solution may
                        # lie close by; the pose stays the next search's first seed (continuity), never trusted
                        flags |= F_NEAR_SINGULAR
                        c[C_NEAR_SINGULAR] += 1
                    if mode & M_TARED:
                        flags |= F_TARED
                        _tare(x, wf[F_TARE : F_TARE + 9].reshape((3, 3)), wf[F_TARE + 9 : F_TARE + 12], out)
                    else:
                        for i in range(N):
                            out[i] = x[i]
                    _quat(out, quat)
    wi[I_HAS_POSE] = 1 if has_pose else 0
    if flags & F_NOT_HOMED:
        c[C_NOT_HOMED] += 1
    if flags & F_LATE:
        c[C_LATE] += 1
    c[C_MISSED] += missed
    c[C_SAMPLES] += 1
    valid = (flags & INVALIDATING) == 0
    if valid:
        c[C_VALID] += 1
    # the trust chain: only a valid sample's pose is trusted (the next tick tracks from it); any other sample makes
    # the next tick search. A converged pose is the next search's first seed either way (continuity).
    if valid and has_pose:
        trust = wf[F_TRUST : F_TRUST + N]
        for i in range(N):
            trust[i] = x[i]
        wf[F_TRUST_T] = float(t_mono_ns)
        wi[I_HAVE_TRUST] = 1
        wi[I_RESEED] = 0
    else:
        wi[I_RESEED] = 1
    if has_pose:
        seed = wf[F_SEED : F_SEED + N]
        for i in range(N):
            seed[i] = x[i]
    # ---- encode
    s = wi[I_SLOTS : I_SLOTS + N_SLOTS]
    _u64(buf, s[0], seq)
    _u64(buf, s[1], t_ns)
    _u64(buf, s[2], t_mono_ns)
    _u64(buf, s[3], board_ticks)
    for i in range(3):
        _f64(buf, s[4 + i], out[i], scratch)
    for i in range(4):
        _f64(buf, s[7 + i], quat[i], scratch)
    for i in range(3):
        _f64(buf, s[11 + i], out[3 + i], scratch)
    for i in range(N):
        _f64(buf, s[14 + i], readings[i], scratch)
    _f64(buf, s[20], residual, scratch)
    _u64(buf, s[21], iterations)
    buf[s[22]] = 0xC3 if valid else 0xC2
    _u64(buf, s[23], flags)
    return flags

