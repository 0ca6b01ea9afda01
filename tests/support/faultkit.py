"""Tools of the reliability tests (fault campaign, process restarts, soak): capture the core's samples and the
emulator's ground truth from Zenoh, match them by time, and judge every sample against the truth.

Matching. The truth is published at every emulator tick (1 kHz) with its ``t_mono_ns`` (same host, same monotonic
clock as the core). A sample's ``t_mono_ns`` is when the core *processed* the board's reply; the encoders were
sampled when the emulator received the request. On a loaded host the core may process a reply milliseconds late
(measured here: up to ~35 ms; the client takes a reply that is in its socket when the loop wakes up, even past the
read timeout), so ``t_mono_ns`` alone would misdate some samples by more than the walk moves within the accuracy
bound. The sample's ``board_ticks`` (the board's clock: the sum of the block timestamps the client saw) dates the
sampling exactly up to an offset that is constant over a run of good reads and grows by the interval of every
reply the client did not see (see ``data_time_bounds_ns``; a sample the subscriber did not receive ends a run too:
it may have been such a reply's timeout). Each valid sample's pose is compared with the truth
interpolated over the interval its sampling time must lie in (a point for samples in long runs; a few ms at most
for short runs between failures), less 1 ms (the reply latency, the truth's own tick), and the best match kept: at
the walk's peak speed (~50 mm/s) 1 ms forgives at most 0.05 mm. Truth ticks more than ``max_gap_ns`` apart (truth
lost on the way) leave the sample unmatched: counted, never silently taken as a pass. A sample that fits nowhere in
its window while part of that window has no truth (on a starved host the emulator's 1 kHz truth ticker skips ticks
exactly when its replies are late) cannot be judged either way: counted as "unjudged", not as a pass.
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass, field

import msgpack
import numpy as np

from stringpose_client.messages import INVALIDATING_FLAGS, Flags, PoseSample, flag_names

INVALIDATING = int(INVALIDATING_FLAGS)

# The accuracy bound a valid sample must meet against the ground truth. Paper: the system must reach 0.5 mm for
# fine motion correction, and the calibrated rotation RMS is < 0.2 deg. With the emulator's true geometry as the
# calibration the only error left is quantization (1/60 mm) and 5 um noise: calm runs measure < 0.1 mm / 0.05 deg
# (see docs/reliability.md), so the bound has a margin of 5x over honest samples and still catches any wrong pose
# that matters (a count error of 30 counts -- 0.5 mm on one string -- or worse).
BOUND_MM = 0.5
BOUND_DEG = 0.2


def flags_text(flags: int) -> str:
    """``NOT_HOMED|LATE``, or ``-`` for none (for messages and reports)."""
    return "|".join(flag_names(flags)) or "-"


class TruthIndex:
    """The emulator's truth as arrays: ``t`` (N,) int64 monotonic ns, ``pose`` (N, 6) [t_mm, euler_zyx_rad]."""

    def __init__(self, maps: list[dict]) -> None:
        maps = sorted(maps, key=lambda m: m["t_mono_ns"])
        self.t = np.array([m["t_mono_ns"] for m in maps], dtype=np.int64)
        self.pose = np.array([m["pose"] for m in maps], dtype=float).reshape(-1, 6)

    def __len__(self) -> int:
        return len(self.t)

    def pose_at(self, t_ns: np.ndarray, max_gap_ns: int = 5_000_000) -> np.ndarray:
        """(M,) times -> (M, 6) interpolated poses; rows NaN where no two truth ticks within max_gap_ns bracket t."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        out = np.full((len(t_ns), 6), np.nan)
        if len(self.t) < 2 or len(t_ns) == 0:
            return out
        i = np.searchsorted(self.t, t_ns, side="right")
        ok = (i > 0) & (i < len(self.t))
        i0 = np.clip(i - 1, 0, len(self.t) - 1)
        i1 = np.clip(i, 0, len(self.t) - 1)
        gap = self.t[i1] - self.t[i0]
        ok &= gap <= max_gap_ns
        f = np.where(gap > 0, (t_ns - self.t[i0]) / np.maximum(gap, 1), 0.0)[:, None]
        interp = self.pose[i0] + f * (self.pose[i1] - self.pose[i0])
        out[ok] = interp[ok]
        return out


def _quat_from_euler(e: np.ndarray) -> np.ndarray:
    cz, sz = np.cos(0.5 * e[:, 0]), np.sin(0.5 * e[:, 0])
    cy, sy = np.cos(0.5 * e[:, 1]), np.sin(0.5 * e[:, 1])
    cx, sx = np.cos(0.5 * e[:, 2]), np.sin(0.5 * e[:, 2])
    return np.stack(
        [cz * cy * cx + sz * sy * sx, cz * cy * sx - sz * sy * cx, cz * sy * cx + sz * cy * sx,
         sz * cy * cx - cz * sy * sx], axis=-1,
    )  # fmt: skip


@dataclass
class TruthCheck:
    """Errors of the valid samples against the truth. ``violations``: (seq, err_mm, err_deg, flags) over a bound."""

    n_valid: int = 0
    n_matched: int = 0
    n_unmatched: int = 0
    err_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    err_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    violations: list[tuple[int, float, float, int]] = field(default_factory=list)
    processing_lag_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    n_unjudged: int = 0  # off the truth where part of its time window had no truth: neither pass nor fail
    window_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))  # width of each sample's data-time interval

    def summary(self) -> dict:
        e, d = self.err_mm, self.err_deg
        return {
            "valid": self.n_valid,
            "matched": self.n_matched,
            "unmatched": self.n_unmatched,
            "max_mm": float(e.max()) if len(e) else None,
            "p99_mm": float(np.percentile(e, 99)) if len(e) else None,
            "median_mm": float(np.median(e)) if len(e) else None,
            "max_deg": float(d.max()) if len(d) else None,
            "violations": len(self.violations),
            "unjudged": self.n_unjudged,
            # how late the core processed the replies of valid samples (t_mono_ns minus their data time)
            "processing_lag_p99_ms": float(np.percentile(lag, 99) / 1e6)
            if len(lag := self.processing_lag_ns)
            else None,
            "processing_lag_max_ms": float(lag.max() / 1e6) if len(lag) else None,
            "data_time_window_max_ms": float(self.window_ms.max()) if len(self.window_ms) else None,
        }


BOARD_NS_PER_TICK = 1e9 / 49.152e6
READ_FAILED = int(Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR)


def data_time_bounds_ns(
    samples: list[PoseSample], period_ns: int = 1_000_000, reliable_run: int = 20
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M,) samples sorted by seq -> when the board sampled each one: (earliest (M,), latest (M,)) ns on the host's
    monotonic clock, and the processing lag (M,) ns (``t_mono_ns`` minus the latest).

    See the module docstring. ``d = t_mono_ns - board_ns`` is ``offset + latency + processing lag``; the offset
    is constant within a run of good reads of consecutive seqs (a sample this subscriber did not receive may have
    been a failed read) and grows by each interval the board clock skips (a lost reply), so
    across runs it never decreases -- except where the board clock itself jumps (a flipped timestamp bit, a board
    restart), which starts a new epoch. A run of ``reliable_run`` or more reads pins its offset at its smallest
    ``d``; a shorter run's offset lies between the reliable runs around it (and at most its own smallest ``d``).
    Failed-read samples get ``t_mono_ns`` for both bounds.
    """
    n = len(samples)
    t = np.array([s.t_mono_ns for s in samples], dtype=np.int64)
    d = np.array([s.t_mono_ns - s.board_ticks * BOARD_NS_PER_TICK for s in samples])
    good = np.array([not (s.flags & READ_FAILED) and s.board_ticks > 0 for s in samples], dtype=bool)
    runs: list[list[int]] = []  # consecutive good reads
    epoch_of_run: list[int] = []
    epoch = 0
    prev: int | None = None
    for k in range(n):
        # a failed read ends a run; so does a seq gap: the samples not received may have been failed reads
        # whose intervals the board clock's sum lost (a starved subscriber loses samples exactly when the core's
        # reads fail), so the offset after it may be larger than before
        gap = k > 0 and samples[k].seq != samples[k - 1].seq + 1
        if (not good[k] or gap) and runs and runs[-1]:
            runs.append([])
            epoch_of_run.append(epoch)
        if not good[k]:
            continue
        if prev is not None and abs(d[k] - d[prev]) > 50_000_000:
            epoch += 1  # the board clock jumped
            runs.append([])
            epoch_of_run.append(epoch)
        if not runs:
            runs.append([])
            epoch_of_run.append(epoch)
        runs[-1].append(k)
        prev = k
    lo = t.astype(float).copy()
    hi = t.astype(float).copy()
    runs_e = [(r, e) for r, e in zip(runs, epoch_of_run, strict=True) if r]
    dmins = [float(d[r].min()) for r, _ in runs_e]
    for ri, (r, e) in enumerate(runs_e):
        if len(r) >= reliable_run:
            off_lo = off_hi = dmins[ri]
        else:
            before = [dmins[q] for q in range(ri) if runs_e[q][1] == e and len(runs_e[q][0]) >= reliable_run]
            after = [dmins[q] for q in range(ri + 1, len(runs_e)) if runs_e[q][1] == e
                     and len(runs_e[q][0]) >= reliable_run]  # fmt: skip
            off_hi = min([dmins[ri], *after[:1]])
            off_lo = before[-1] if before else off_hi - 2 * period_ns
            off_lo = min(off_lo, off_hi)
        for k in r:
            b = samples[k].board_ticks * BOARD_NS_PER_TICK
            lo[k] = b + off_lo
            hi[k] = b + off_hi
    lag = (t - hi).astype(np.int64)
    return lo.astype(np.int64), hi.astype(np.int64), lag


def check_against_truth(
    samples: list[PoseSample],
    truth: TruthIndex,
    bound_mm: float = BOUND_MM,
    bound_deg: float = BOUND_DEG,
    slack_ns: int = 1_000_000,
    step_ns: int = 250_000,
) -> TruthCheck:
    """Compare every VALID sample with the truth at its data time: the best match over the interval
    ``[earliest - slack, latest]`` of ``data_time_bounds_ns`` (see the module docstring)."""
    samples = sorted(samples, key=lambda s: s.seq)
    t_lo, t_hi, lag_all = data_time_bounds_ns(samples)
    keep = [k for k, s in enumerate(samples) if s.valid]
    valid = [samples[k] for k in keep]
    out = TruthCheck(n_valid=len(valid))
    out.processing_lag_ns = lag_all[keep] if keep else np.zeros(0, dtype=np.int64)
    if not valid:
        return out
    lo = t_lo[keep] - slack_ns
    hi = t_hi[keep]
    pos = np.array([s.pos_mm for s in valid], dtype=float)
    q = np.array([s.quat_wxyz for s in valid], dtype=float)
    best_mm = np.full(len(valid), np.inf)
    best_deg = np.full(len(valid), np.inf)
    best_score = np.full(len(valid), np.inf)
    matched = np.zeros(len(valid), dtype=bool)
    gappy = np.zeros(len(valid), dtype=bool)  # part of the sample's window has no truth (the emulator stalled)
    n_steps = int(np.max((hi - lo) // step_ns)) + 1
    for j in range(n_steps + 1):
        # only the samples whose window still reaches back this far (a few with wide windows, after the first
        # steps): the cost is the sum of the windows, not the widest window times the samples
        if j == n_steps:  # make sure the earliest end is tried too
            idx = np.arange(len(valid))
            tq = lo
        else:
            idx = np.nonzero(hi - j * step_ns >= lo)[0]
            tq = hi[idx] - j * step_ns
        if len(idx) == 0:
            continue
        tp = truth.pose_at(tq)
        have = ~np.isnan(tp[:, 0])
        gappy[idx[~have]] = True
        if not have.any():
            continue
        k = idx[have]
        tp = tp[have]
        em = np.linalg.norm(pos[k] - tp[:, :3], axis=1)
        qt = _quat_from_euler(tp[:, 3:])
        dot = np.clip(np.abs(np.sum(qt * q[k], axis=1)), 0.0, 1.0)
        ed = np.degrees(2.0 * np.arccos(dot))
        score = np.maximum(em / bound_mm, ed / bound_deg)
        better = score < best_score[k]
        kb = k[better]
        best_score[kb] = score[better]
        best_mm[kb] = em[better]
        best_deg[kb] = ed[better]
        matched[k] = True
    out.n_matched = int(matched.sum())
    out.n_unmatched = int((~matched).sum())
    judged = matched & ~(gappy & (best_score > 1.0))
    out.err_mm = best_mm[judged]
    out.err_deg = best_deg[judged]
    out.window_ms = (hi - lo) / 1e6
    # a sample that fits nowhere in its window is a violation -- unless part of the window had no truth (the
    # emulator's truth lost or stalled there): then it cannot be judged, and is counted as such
    out.n_unjudged = int(np.sum(matched & (best_score > 1.0) & gappy))
    for k in np.nonzero(matched & (best_score > 1.0) & ~gappy)[0]:
        s = valid[k]
        out.violations.append((s.seq, float(best_mm[k]), float(best_deg[k]), s.flags))
    return out


def inconsistent_validity(samples: list[PoseSample]) -> list[tuple[int, bool, int]]:
    """Samples whose ``valid`` disagrees with the rule 'valid iff no invalidating flag' (must be empty)."""
    return [(s.seq, s.valid, s.flags) for s in samples if s.valid != ((s.flags & INVALIDATING) == 0)]


def truth_maps_from_bytes(raw: list[bytes]) -> list[dict]:
    out = []
    for b in raw:
        with contextlib.suppress(Exception):
            m = msgpack.unpackb(b)
            out.append({"t_mono_ns": int(m["t_mono_ns"]), "pose": list(m["pose"])})
    return out


class TruthRecorder:
    """Records the emulator's truth (raw bytes, decoded on demand) from a Zenoh session while ``active``."""

    def __init__(self, session, key: str) -> None:
        self._raw: list[bytes] = []
        self._lock = threading.Lock()
        self.active = False
        self.count = 0
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, zsample) -> None:
        self.count += 1
        if self.active:
            b = zsample.payload.to_bytes()
            with self._lock:
                self._raw.append(b)

    def take(self) -> TruthIndex:
        with self._lock:
            raw, self._raw = self._raw, []
        return TruthIndex(truth_maps_from_bytes(raw))

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


class SampleRecorder:
    """Collects decoded samples (a PoseSubscriber's on_sample) while ``active``; ``take()`` returns them by seq."""

    def __init__(self) -> None:
        self._samples: list[PoseSample] = []
        self._lock = threading.Lock()
        self.active = False

    def __call__(self, s: PoseSample) -> None:
        if self.active:
            with self._lock:
                self._samples.append(s)

    def take(self) -> list[PoseSample]:
        with self._lock:
            out, self._samples = self._samples, []
        return out


def first_at_or_after(samples: list[PoseSample], t_ns: int, pred) -> PoseSample | None:
    for s in samples:
        if s.t_mono_ns >= t_ns and pred(s):
            return s
    return None


def recovered_at(samples: list[PoseSample], t_ns: int, run: int = 50) -> PoseSample | None:
    """The first valid sample at or after ``t_ns`` that starts ``run`` valid samples, where a single read timeout
    between valid samples (a loaded host's background) neither counts nor breaks the streak; anything else does."""
    first: PoseSample | None = None
    n = 0
    prev_ok = False
    for s in samples:
        if s.t_mono_ns < t_ns:
            continue
        if s.valid:
            if first is None:
                first = s
            n += 1
            prev_ok = True
            if n >= run:
                return first
        elif prev_ok and s.flags & INVALIDATING == int(Flags.BOARD_TIMEOUT):
            prev_ok = False  # one background timeout: tolerated, the next must be valid
        else:
            first, n, prev_ok = None, 0, False
    return None


def ms(a_ns: int | None, b_ns: int | None) -> float | None:
    return None if a_ns is None or b_ns is None else round((a_ns - b_ns) / 1e6, 2)


def now_ns() -> int:
    return time.monotonic_ns()
