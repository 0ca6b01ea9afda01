"""The clock fit of one recording, for both wirings: the board's edge times against the scanner's times of the
same edges, one clock offset per stretch of unbroken board time under a common drift.

* sync out (:func:`fit_sync_out`): the edges replayed from the samples (sync/edges.py), against the scanner's
  gating tags;
* sync in (:func:`fit_sync_in`): the edges the core saw on its input (recorded, sync/sync_in.py), against the
  scanner's log of the TTL edges it drove.

Why stretches: ``board_ticks`` lose a failed read's interval (sync/edges.py:segment_ids), so board time steps
back by about one tick at every failed read (not always: a request lost on its way reset nothing). For matching,
each step is estimated from the host's monotonic clock across it (the samples' ``t_mono_ns``: good to the host's
jitter, tens of us); the final fit gives every stretch its own offset, so the estimate's error costs nothing.
A stretch with no matched tag gets no offset: its samples have no scanner time (export leaves them
out as a gap) -- never a guessed one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .code import BOARD_TICKS_PER_S, SyncCode
from .edges import segment_ids, segment_ranges, sync_out_rising_ticks
from .match import MatchResult, SyncError, match_edges
from .sync_in import EdgeTimes, rising_edge_times


@dataclass(frozen=True)
class RecordingFit:
    result: MatchResult
    scale: float
    ref_board_ticks: int
    # (first seq, last seq, scanner ms at ref_board_ticks on the recorded board_ticks) per stretch with an offset
    segments: list[tuple[int, int, float]]
    segments_without_offset: int
    samples_without_offset: int


def fit_sync_out(
    seq,
    board_ticks,
    ok,
    code: SyncCode,
    tags_ms,
    t_mono_ns,
    *,
    write_latency_ticks: int = 0,
    max_drift_ppm: float = 500.0,
    writes: dict | None = None,
) -> RecordingFit:
    """``seq``, ``board_ticks``, ``ok`` (the read succeeded), ``t_mono_ns`` (the core's host clock): the samples;
    ``tags_ms``: the scanner's tags (list-mode ms). ``writes``: the recorded SyncOutWrite fields (arrays): when
    there are any, each rising edge's board time is its read's ``board_ticks`` plus the measured delay; else
    the schedule is replayed on the samples (which cannot see a write the core sent late)."""
    seq, bt, ok, mono = _sorted_samples(seq, board_ticks, ok, t_mono_ns)
    if writes is not None and len(writes.get("n", ())):
        edges, edge_idx = recorded_write_ticks(writes, seq, bt, ok)
        edges = edges + float(write_latency_ticks)
    else:
        edges = sync_out_rising_ticks(seq, bt, ok, code, write_latency_ticks)
        good = np.nonzero(ok)[0]
        # each edge's sample: the first good sample with its board_ticks (edges are board_ticks + latency)
        edge_idx = good[np.searchsorted(bt[good], edges - int(write_latency_ticks))]
        edges = edges.astype(np.float64)
    if len(edges) == 0:
        raise SyncError("no sync-out edge in the recording: was core.sync_out enabled while it was made?")
    return _fit_edges(seq, bt, ok, mono, edges, edge_idx, tags_ms, max_drift_ppm)


def recorded_write_ticks(writes: dict, seq, bt, ok) -> tuple[np.ndarray, np.ndarray]:
    """The rising edges of the recorded sync-out writes -> (board ticks: the read's plus the measured delay,
    float; the index of each one's sample). A write whose sample is missing, failed or has another board time
    is left out."""
    lev = np.asarray(writes["level"], dtype=bool)
    wseq = np.asarray(writes["seq"], dtype=np.int64)[lev]
    wbt = np.asarray(writes["board_ticks"], dtype=np.int64)[lev]
    delay = np.asarray(writes["delay_ns"], dtype=np.float64)[lev]
    if len(seq) == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    i = np.clip(np.searchsorted(seq, wseq), 0, len(seq) - 1)
    use = (seq[i] == wseq) & ok[i] & (bt[i] == wbt)
    ticks = wbt[use] + delay[use] * (BOARD_TICKS_PER_S * 1e-9)
    order = np.argsort(ticks, kind="stable")
    return ticks[order], i[use][order]


def fit_sync_in(
    seq,
    board_ticks,
    ok,
    t_mono_ns,
    edges,
    scanner_edges_ms,
    *,
    max_drift_ppm: float = 500.0,
) -> tuple[RecordingFit, EdgeTimes]:
    """Sync in: the recorded edges of the scanner's TTL (``edges``: a dict of SyncInEdge field arrays, n, seq,
    board_ticks, prev_board_ticks, level) against the scanner's own log of the rising edges it drove
    (``scanner_edges_ms``, list-mode ms). Each edge's board time is the middle of the interval between the two
    reads that bracket it (sync/sync_in.py); the fit is the sync-out one (missing and extra edges left out)."""
    seq, bt, ok, mono = _sorted_samples(seq, board_ticks, ok, t_mono_ns)
    et = rising_edge_times(
        edges["n"], edges["seq"], edges["board_ticks"], edges["prev_board_ticks"], edges["level"], seq, bt, ok
    )
    if len(et.ticks) == 0:
        raise SyncError(
            f"no usable sync-in edge in the recording ({et.edges} rising edges, {et.unusable} without a known "
            "interval or sample): was core.sync_in enabled and the scanner's TTL wired to its line?"
        )
    scanner_ms = np.sort(np.asarray(scanner_edges_ms, dtype=np.float64))
    # the pairing tolerance from the scanner's log (the clean side here: noise on the line adds board edges, so
    # their shortest gap says nothing about the code's)
    gaps = np.diff(scanner_ms)
    tol_s = min(5e-3, float(gaps.min()) / 4e3) if len(gaps) and gaps.min() > 0 else None
    # an edge's time is known to +- half its read interval (uniform): edges whose interval is wider than 1.5 reads
    # (ticks the pacer skipped) are left out, the rest weigh alike
    hw_med = float(np.median(et.half_width_ticks))
    narrow = et.half_width_ticks <= 1.5 * hw_med
    et = EdgeTimes(et.ticks[narrow], et.sample_index[narrow], et.half_width_ticks[narrow], et.edges,
                   et.unusable + int((~narrow).sum()), et.lost)  # fmt: skip
    pair_sd_s = max(hw_med / BOARD_TICKS_PER_S / np.sqrt(3), 1e-6)
    return _fit_edges(seq, bt, ok, mono, et.ticks, et.sample_index, scanner_ms, max_drift_ppm, tol_s, pair_sd_s), et


def _low(v):
    """The host-minus-board time of a few samples, taken where the replies were least delayed: a reply is only
    ever handled late (a loaded host), never early, so the low end is the board's clock; the second lowest of
    more than three (one freak early stamp does not set it)."""
    if len(v) <= 3:
        return float(v.min())
    return float(np.partition(v, 1)[1])


def _pooled_slope(x, y, groups) -> float:
    """The slope of y on x within groups (each group its own intercept), least squares; 0 without spread."""
    _, inv = np.unique(groups, return_inverse=True)
    cnt = np.bincount(inv).astype(np.float64)
    dx = x - (np.bincount(inv, x) / cnt)[inv]
    dy = y - (np.bincount(inv, y) / cnt)[inv]
    sxx = float((dx * dx).sum())
    return float((dx * dy).sum()) / sxx if sxx > 0 else 0.0


def _break_steps(seq, bt, mono, seg, good, starts, prevs, n_side: int = 25, n_local: int = 200):
    """The board time lost at each break (ticks, and its variance): host time across it minus board time across
    it. The host-minus-board time (detrended by the host's rate against the board's, fitted within the
    stretches) is flat within a stretch but for the replies handled late (a loaded host: only ever later, never
    earlier), so each side's low end is taken: as many good samples of its stretch on each side (up to
    ``n_side``, the nearest to the break), the second lowest of more than three. Variance: twice the local
    jitter over that count, the jitter the robust spread of consecutive samples' differences among the
    ``n_local`` good samples around the break (a break in a burst of load is measured worse, and says so)."""
    sg = seg[good]
    x = bt[good].astype(np.float64)
    h = mono[good] * (1e-9 * BOARD_TICKS_PER_S) - x
    h = h - _pooled_slope(x, h, sg) * x
    same = sg[1:] == sg[:-1]
    dh = np.where(same, np.abs(np.diff(h)), np.nan)  # |difference| to the next good sample of its stretch
    glob = float(np.nanmedian(dh)) if np.isfinite(dh).sum() >= 10 else 50.0 / 1.4826 * np.sqrt(2)
    ps = np.searchsorted(good, starts)
    pp = np.searchsorted(good, prevs)
    step = np.zeros(len(starts))
    var = np.zeros(len(starts))
    for j in range(len(starts)):
        a = h[ps[j] : ps[j] + n_side]
        a = a[sg[ps[j] : ps[j] + n_side] == sg[ps[j]]]
        lo = max(0, pp[j] - n_side + 1)
        b = h[lo : pp[j] + 1]
        b = b[sg[lo : pp[j] + 1] == sg[pp[j]]]
        k = min(len(a), len(b))
        a, b = a[:k], b[len(b) - k :]  # as many on each side, the nearest to the break
        step[j] = max(float(_low(a) - _low(b)), 0.0)
        w = dh[max(0, ps[j] - n_local // 2) : ps[j] + n_local // 2]
        w = w[np.isfinite(w)]
        med = float(np.median(w)) if len(w) >= 10 else glob
        jit = max(1.4826 * med / np.sqrt(2), 1.0)  # (the median |difference| of two samples: ~0.95 sd sqrt 2)
        var[j] = 2 * jit * jit / k
    return step, var


def _sorted_samples(seq, board_ticks, ok, t_mono_ns):
    seq = np.asarray(seq, dtype=np.int64)
    order = np.argsort(seq, kind="stable")
    seq = seq[order]
    bt = np.asarray(board_ticks, dtype=np.int64)[order]
    ok = np.asarray(ok, dtype=bool)[order] & (bt > 0)
    mono = np.asarray(t_mono_ns, dtype=np.int64)[order]
    return seq, bt, ok, mono


def _fit_edges(
    seq, bt, ok, mono, edges, edge_idx, tags_ms, max_drift_ppm: float, tol_s=None, ties=None
) -> RecordingFit:
    """The fit of board edges (``edges``: recorded board ticks, float; ``edge_idx``: the index of each one's
    sample) against the scanner's times of them (``tags_ms``), one offset per stretch of unbroken board time."""
    good = np.nonzero(ok)[0]
    if len(good) > 1 and bool((np.diff(bt[good]) <= 0).any()):
        raise SyncError(
            "board_ticks go back within the recording (the core restarted, its board clock origin "
            "moved): sync each core run's part separately"
        )
    seg = segment_ids(seq, bt, ok)
    # the board time missing at each break: host time across it minus board time across it. A break that lost
    # no board time (a stale reply the core still counted, samples the recorder missed) is no break: about 0
    # against about a tick for a lost reply -- below half a tick the two stretches are one.
    period = float(np.median(np.diff(bt[good]))) if len(good) > 1 else 0.0
    brk = np.zeros(len(seq), bool)
    brk[good[1:]] = seg[good[1:]] != seg[good[:-1]]
    step = np.zeros(len(seq))
    step_var = np.zeros(len(seq))
    starts = np.nonzero(brk)[0]
    prevs = good[np.searchsorted(good, starts) - 1]
    step[starts], step_var[starts] = _break_steps(seq, bt, mono, seg, good, starts, prevs)
    lost = brk & (step >= 0.5 * period)
    step[~lost] = 0.0
    new_seg = np.cumsum(lost & ok)
    # the variance of the step at the start of each (new) stretch, in s^2 (stretch 0: none)
    seg_step_var = np.zeros(int(new_seg[-1]) + 1 if len(new_seg) else 1)
    seg_step_var[new_seg[lost & ok]] = step_var[lost & ok] / BOARD_TICKS_PER_S**2
    seg = np.where(ok, new_seg, -1)
    edge_seg = seg[edge_idx]
    deficit = np.cumsum(step)  # per sample: board ticks lost before it
    edges_c = (edges + deficit[edge_idx]) / BOARD_TICKS_PER_S
    r = match_edges(
        edges_c,
        np.asarray(tags_ms, dtype=np.float64) / 1e3,
        max_drift_ppm=max_drift_ppm,
        edge_segments=edge_seg,
        tol_s=tol_s,
        pair_sd_s=None if ties is None else ties,
        step_var_s2=None if ties is None else seg_step_var,
        track=True,
    )
    ref_ticks = round(r.ref_board_s * BOARD_TICKS_PER_S)
    offsets = r.segment_offsets_s or {}
    segments = []
    missing_segments = 0
    missing_samples = 0
    for sid, first, last in segment_ranges(seq, seg):
        i = int(np.searchsorted(seq, first))
        if sid not in offsets:
            missing_segments += 1
            missing_samples += int(((seq >= first) & (seq <= last)).sum())
            continue
        # scanner s = a_c + b (bt + d - ref) = (a_c + b d) + b (bt - ref): the offset on the recorded ticks
        a_raw_s = offsets[sid] + r.scale * deficit[i] / BOARD_TICKS_PER_S
        a_raw_s += r.scale * (ref_ticks / BOARD_TICKS_PER_S - r.ref_board_s)
        segments.append((first, last, a_raw_s * 1e3))
    return RecordingFit(r, r.scale, ref_ticks, segments, missing_segments, missing_samples)


def to_mapping(
    fit: RecordingFit,
    *,
    recording: str,
    recording_created_t_ns: int,
    code: SyncCode | None,
    tags_file: str = "",
    line: int = 0,
    wiring: str = "out",
    edge_half_width_us: float = 0.0,
):
    """The :class:`~stringpose.sync.mapping.SyncMapping` of a fit (``offset_ms``: that of the longest stretch).
    ``code``: the sync-out code (None for sync in); ``edge_half_width_us``: how well each board edge time is known
    (sync in: half the read interval, the median over the edges)."""
    from .mapping import SyncMapping

    r = fit.result
    longest = max(fit.segments, key=lambda g: g[1] - g[0])
    return SyncMapping(
        wiring=wiring,
        offset_ms=longest[2],
        scale=fit.scale,
        ref_board_ticks=fit.ref_board_ticks,
        residual_p50_us=r.residual_p50_us,
        residual_p99_us=r.residual_p99_us,
        residual_max_us=r.residual_max_us,
        residual_rms_us=r.residual_rms_us,
        n_edges=r.n_edges,
        n_tags=r.n_tags,
        n_matched=r.n_matched,
        n_extra_tags=r.n_extra_tags,
        n_missing_tags=r.n_missing_tags,
        recording=recording,
        recording_created_t_ns=recording_created_t_ns,
        code={} if code is None else code.as_dict(),
        tags_file=tags_file,
        line=line,
        segments=[[a, b, off] for a, b, off in fit.segments],
        edge_half_width_us=edge_half_width_us,
    )
