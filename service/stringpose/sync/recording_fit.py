"""The sync-out fit of one recording: edges replayed from its samples, matched to the scanner's tags, one clock
offset per stretch of unbroken board time under a common drift.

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
from .edges import segment_ranges, sync_out_rising_ticks
from .match import MatchResult, SyncError, match_edges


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
) -> RecordingFit:
    """``seq``, ``board_ticks``, ``ok`` (the read succeeded), ``t_mono_ns`` (the core's host clock): the samples;
    ``tags_ms``: the scanner's tags (list-mode ms)."""
    seq = np.asarray(seq, dtype=np.int64)
    order = np.argsort(seq, kind="stable")
    seq = seq[order]
    bt = np.asarray(board_ticks, dtype=np.int64)[order]
    ok = np.asarray(ok, dtype=bool)[order] & (bt > 0)
    mono = np.asarray(t_mono_ns, dtype=np.int64)[order]
    edges, edge_seg, seg = sync_out_rising_ticks(seq, bt, ok, code, write_latency_ticks, with_segments=True)
    if len(edges) == 0:
        raise SyncError("no sync-out edge in the recording: was core.sync_out enabled while it was made?")
    good = np.nonzero(ok)[0]
    # the board time missing at each break: host time across it minus board time across it. A break that lost
    # no board time (a stale reply the core still counted, samples the recorder missed) is no break: about 0
    # against about a tick for a lost reply -- below half a tick the two stretches are one.
    period = float(np.median(np.diff(bt[good]))) if len(good) > 1 else 0.0
    brk = np.zeros(len(seq), bool)
    brk[good[1:]] = seg[good[1:]] != seg[good[:-1]]
    step = np.zeros(len(seq))
    starts = np.nonzero(brk)[0]
    prevs = good[np.searchsorted(good, starts) - 1]
    step[starts] = np.maximum((mono[starts] - mono[prevs]) * 1e-9 * BOARD_TICKS_PER_S - (bt[starts] - bt[prevs]), 0.0)
    lost = brk & (step >= 0.5 * period)
    step[~lost] = 0.0
    new_seg = np.cumsum(lost & ok)
    old_to_new = dict(zip(seg[good].tolist(), new_seg[good].tolist(), strict=True))
    edge_seg = np.array([old_to_new[int(k)] for k in edge_seg], dtype=np.int64)
    seg = np.where(ok, new_seg, -1)
    deficit = np.cumsum(step)  # per sample: board ticks lost before it
    # each edge's sample: the first good sample with its board_ticks (edges are board_ticks + latency)
    edge_idx = good[np.searchsorted(bt[good], edges - int(write_latency_ticks))]
    edges_c = (edges + deficit[edge_idx]) / BOARD_TICKS_PER_S
    r = match_edges(
        edges_c, np.asarray(tags_ms, dtype=np.float64) / 1e3, max_drift_ppm=max_drift_ppm, edge_segments=edge_seg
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
    code: SyncCode,
    tags_file: str = "",
    line: int = 0,
):
    """The :class:`~stringpose.sync.mapping.SyncMapping` of a fit (``offset_ms``: that of the longest stretch)."""
    from .mapping import SyncMapping

    r = fit.result
    longest = max(fit.segments, key=lambda g: g[1] - g[0])
    return SyncMapping(
        wiring="out",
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
        code=code.as_dict(),
        tags_file=tags_file,
        line=line,
        segments=[[a, b, off] for a, b, off in fit.segments],
    )
