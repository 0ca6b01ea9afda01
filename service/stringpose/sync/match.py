"""Matching the scanner's tags to the board's edges, and the robust offset + drift fit.

``scanner_s ~= offset_s + scale * (board_s - ref_board_s)`` where ``scale = 1 + drift`` (the scanner's clock
runs ``drift`` faster than the board's). Both inputs are event times in seconds, each on its own clock:

* sync out: the board's times of the code's rising edges (:mod:`.edges`), the scanner's gating tags;
* sync in: the board's times of the TTL edges seen on a digital input, the scanner's record of driving them.

Steps (:func:`match_edges`):

1. coarse offset: every tag of the first few seconds against every edge votes for ``tag - edge`` in 1 ms bins;
   the code's random gaps make one offset collect (nearly) every vote. Too few votes, or a second offset
   nearly as strong (a periodic signal, the wrong code), is :class:`SyncError` -- nothing is guessed.
2. growing window: each tag is paired with the nearest edge under the current fit if within ``tol_s``; a least
   squares fit of offset and drift on the pairs, outliers (beyond 4 robust sigmas) dropped, refit; the window
   doubles until it covers every tag. Lost tags simply have no pair; extra tags find no edge within tolerance;
   an edge is used at most once.
3. checks: enough pairs, enough of the tags inside the edges' span paired, the drift within ``max_drift_ppm``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


class SyncError(ValueError):
    """The code could not be matched (nothing is written then)."""


@dataclass(frozen=True)
class MatchResult:
    offset_s: float  # scanner time at ref_board_s
    scale: float  # d(scanner)/d(board) = 1 + drift
    ref_board_s: float  # the board time the offset refers to (the mean of the paired edges)
    n_edges: int
    n_tags: int
    n_matched: int
    n_extra_tags: int  # tags inside the edges' span with no edge
    n_missing_tags: int  # edges inside the tags' span with no tag
    residual_p50_us: float
    residual_p99_us: float
    residual_max_us: float
    residual_rms_us: float
    coarse_votes: int
    coarse_runner_up_votes: int
    # with edge segments (stretches of unbroken board time, see sync/edges.py): each segment's own offset
    # (scanner s at ref_board_s) under the common scale; a segment without matched tags has none
    segment_offsets_s: dict[int, float] | None = None

    @property
    def drift_ppm(self) -> float:
        return (self.scale - 1.0) * 1e6

    def to_scanner_s(self, board_s, segment=None):
        """Scanner s of board times; with segments, of board times in those segments (NaN: a segment with no
        offset of its own)."""
        b = np.asarray(board_s, dtype=np.float64)
        if segment is None or self.segment_offsets_s is None:
            return self.offset_s + self.scale * (b - self.ref_board_s)
        seg = np.asarray(segment)
        off = np.array([self.segment_offsets_s.get(int(k), np.nan) for k in np.ravel(seg)]).reshape(seg.shape)
        return off + self.scale * (b - self.ref_board_s)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["drift_ppm"] = self.drift_ppm
        return d


def _coarse_offset(edges: np.ndarray, tags_w: np.ndarray, bin_s: float, exclude_bins: int) -> tuple[float, int, int]:
    """(offset_s, votes of the best offset, votes of the best offset elsewhere) from tags_w against all edges."""
    lo = tags_w[0] - edges[-1]
    n_bins = int((tags_w[-1] - edges[0] - lo) / bin_s) + 3
    counts = np.zeros(n_bins, dtype=np.int64)
    for i in range(0, len(tags_w), 64):
        d = (tags_w[i : i + 64, None] - edges[None, :]).ravel()
        counts += np.bincount(((d - lo) / bin_s).astype(np.int64), minlength=n_bins)[:n_bins]
    score = counts.copy()
    score[1:] += counts[:-1]
    score[:-1] += counts[1:]
    best = int(np.argmax(score))
    masked = score.copy()
    masked[max(0, best - exclude_bins) : best + exclude_bins + 1] = 0
    runner_up = int(masked.max()) if len(masked) else 0
    # the centre of mass of the three bins
    sl = slice(max(0, best - 1), best + 2)
    w = counts[sl].astype(np.float64)
    centres = lo + (np.arange(sl.start, sl.start + len(w)) + 0.5) * bin_s
    return float((w * centres).sum() / max(w.sum(), 1.0)), int(score[best]), runner_up


def _pairs(edges: np.ndarray, tags: np.ndarray, a: float, b: float, ref: float, tol_s: float):
    """Indices (tag, edge) of the tags within tol_s of an edge under the fit (each edge at most once)."""
    pred = ref + (tags - a) / b  # the board time of each tag
    j = np.clip(np.searchsorted(edges, pred), 1, len(edges) - 1)
    left = edges[j - 1]
    right = edges[j]
    j = np.where(np.abs(pred - left) <= np.abs(right - pred), j - 1, j)
    res = tags - (a + b * (edges[j] - ref))
    ok = np.abs(res) <= tol_s
    ti = np.nonzero(ok)[0]
    ej = j[ok]
    # an edge claimed twice: keep the closer tag
    if len(ej) and len(np.unique(ej)) < len(ej):
        order = np.lexsort((np.abs(res[ok]), ej))
        keep = np.ones(len(order), bool)
        keep[1:] = ej[order][1:] != ej[order][:-1]
        sel = np.sort(order[keep])
        ti, ej = ti[sel], ej[sel]
    return ti, ej


def _local_vote(edges, tags, i: int, step: int, off: float, reach_s: float, bin_s: float, n_edges: int = 40):
    """The offset (tag - edge) that most of the ``n_edges`` edges from index ``i`` on (direction ``step``) agree
    on within ``reach_s`` of ``off``, or None when no offset stands out (too few votes, or a runner-up with 60 %
    of them)."""
    idx = np.arange(i, i + step * n_edges, step)
    idx = idx[(idx >= 0) & (idx < len(edges))]
    if len(idx) < 8:
        return None
    e = edges[idx]
    lo = np.searchsorted(tags, e.min() + off - reach_s)
    hi = np.searchsorted(tags, e.max() + off + reach_s)
    d = (tags[lo:hi][None, :] - e[:, None]).ravel()
    d = d[np.abs(d - off) <= reach_s]
    if len(d) == 0:
        return None
    k = np.floor((d - (off - reach_s)) / bin_s).astype(np.int64)
    votes = np.bincount(k)
    votes2 = votes.copy()
    votes2[:-1] += votes[1:]  # two bins together: an offset on a bin's edge is not split
    best = int(votes2.argmax())
    v = int(votes2[best])
    rest = votes2.copy()
    rest[max(0, best - 2) : best + 3] = 0
    if v < max(8, 0.3 * len(idx)) or (len(rest) and rest.max() >= 0.6 * v):
        return None
    sel = (k == best) | (k == best + 1)
    return float(np.median(d[sel]))


def _track_pairs(edges, tags, offset_s: float, centre_s: float, tol_s: float, n_recent: int = 15):
    """Pairs (tag index, edge index) found by walking the edges in time from ``centre_s`` (the coarse match)
    both ways, each edge paired with the nearest tag within ``tol_s`` of edge + the local offset, the local offset
    the median of the last ``n_recent`` pairs' (tag - edge): it follows a slow wander of the edges' corrected
    board time (a step of board time at a break measured a little wrong, many times over on a loaded host)
    which one straight line would not. After 6 edges in a row without a tag the offset is found again by a
    local vote over the next edges, within 50 ms (a step measured badly by milliseconds). An edge pairs once; a
    tag claimed twice keeps the closer edge."""
    i0 = int(np.clip(np.searchsorted(edges, centre_s), 0, len(edges) - 1))
    got: dict[int, tuple[int, float]] = {}  # tag -> (edge, |residual|)
    for start, stop, step in ((i0, len(edges), 1), (i0 - 1, -1, -1)):
        recent: list[float] = []
        off = offset_s
        misses = 0
        for i in range(start, stop, step):
            if misses >= 6:
                found = _local_vote(edges, tags, i, step, off, 50e-3, max(tol_s / 4, 2e-4))
                if found is not None:
                    off, recent = found, []
                misses = 0
            p = edges[i] + off
            j = int(np.searchsorted(tags, p))
            best, dist = -1, tol_s
            for k in (j - 1, j):
                if 0 <= k < len(tags) and abs(tags[k] - p) <= dist:
                    best, dist = k, abs(tags[k] - p)
            if best < 0:
                misses += 1
                continue
            misses = 0
            if best in got and got[best][1] <= dist:
                continue
            got[best] = (i, dist)
            recent.append(tags[best] - edges[i])
            if len(recent) > n_recent:
                recent.pop(0)
            if len(recent) >= 3:
                off = float(np.median(recent))
    ti = np.array(sorted(got), dtype=np.int64)
    ej = np.array([got[k][0] for k in ti.tolist()], dtype=np.int64)
    return ti, ej


def _fit(x: np.ndarray, y: np.ndarray, fix_scale: bool) -> tuple[float, float, float]:
    """Least squares y = a + b (x - ref), ref = mean(x) -> (a, b, ref)."""
    ref = float(x.mean())
    xc = x - ref
    a = float(y.mean())
    if fix_scale or len(x) < 3 or float(np.ptp(x)) <= 0:
        return a, 1.0, ref
    b = float((xc * (y - a)).sum() / (xc * xc).sum())
    return a, b, ref


def _segment_fit(x, y, seg, floor_s: float):
    """y = a[seg] + b (x - ref): one offset per segment, a common scale; robust (4 sigma). -> (a dict, b, ref,
    keep)."""
    ref = float(x.mean())
    keep = np.ones(len(x), bool)
    for _ in range(4):
        xs, ys, ss = x[keep], y[keep], seg[keep]
        uniq, inv = np.unique(ss, return_inverse=True)
        cnt = np.bincount(inv).astype(np.float64)
        xm = np.bincount(inv, xs) / cnt
        ym = np.bincount(inv, ys) / cnt
        dx, dy = xs - xm[inv], ys - ym[inv]
        b = float((dx * dy).sum() / (dx * dx).sum()) if (dx * dx).sum() > 0 else 1.0
        a = {int(k): float(ym[i] - b * (xm[i] - ref)) for i, k in enumerate(uniq)}
        new_keep = _inliers(y - (np.array([a.get(int(k), np.nan) for k in seg]) + b * (x - ref)), keep, floor_s)
        if new_keep is None:
            break
        keep = new_keep
    return a, b, ref, keep


def _inliers(r, keep, floor_s: float):
    """The pairs within 4 robust sigmas (MAD of the kept residuals ``r[keep]``, at least ``floor_s``) of a per-stretch
    fit -> the new keep mask, or None when the fit has converged (no change) or too few pairs would remain."""
    rk = r[keep]
    sigma = 1.4826 * float(np.median(np.abs(rk - np.median(rk))))
    new_keep = np.isfinite(r) & (np.abs(r) <= max(4 * sigma, floor_s))
    if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
        return None
    return new_keep


def _chained_segment_fit(x, y, seg, floor_s: float, pair_sd_s: float, step_var_s2):
    """y = a[seg] + b (x - ref) like :func:`_segment_fit`, but neighbouring stretches' offsets are tied: in the
    step-corrected board time ``x`` they differ only by the error of the step estimates (``step_var_s2[k]``: the
    variance of the step at the start of stretch ``k``). Weighted least squares, pairs ``pair_sd_s``; the
    tridiagonal system in the offsets is solved with the drift eliminated (two banded solves). For edges whose
    times are quantised to the read grid (sync in), a short stretch's own edges all see about the same
    quantisation phase (and, within it, the read grid's slope instead of the drift); the ties average that over
    the neighbours. Robust (pairs beyond 4 sigma dropped) -> (a dict, b, ref, keep)."""
    from scipy.linalg import solve_banded

    ref = float(x.mean())
    y0 = float(y.mean())
    keep = np.ones(len(x), bool)
    wq = 1.0 / pair_sd_s**2
    cum = np.cumsum(np.asarray(step_var_s2, dtype=np.float64))
    a, b = {}, 1.0
    for _ in range(6):
        xs, ys, ss = x[keep], y[keep] - y0, seg[keep]
        uniq, inv = np.unique(ss, return_inverse=True)
        dx = xs - ref
        n = np.bincount(inv).astype(np.float64)
        sdx = np.bincount(inv, dx)
        sy = np.bincount(inv, ys)
        # ties between consecutive stretches with pairs: the steps' variances between them add up
        wh = 1.0 / np.maximum(cum[uniq[1:]] - cum[uniq[:-1]], 1e-12)
        diag = wq * n
        diag[:-1] += wh
        diag[1:] += wh
        ab = np.zeros((3, len(uniq)))
        ab[0, 1:] = -wh
        ab[1] = diag
        ab[2, :-1] = -wh
        u = solve_banded((1, 1), ab, wq * sy)
        v = solve_banded((1, 1), ab, wq * sdx)
        d = wq * float((dx * dx).sum())
        rb = wq * float((dx * ys).sum())
        c = wq * sdx
        den = d - float(c @ v)
        b = (rb - float(c @ u)) / den if den > 0 else 1.0
        off = u - b * v + y0
        a = {int(k): float(off[i]) for i, k in enumerate(uniq)}
        new_keep = _inliers(y - (np.array([a.get(int(k), np.nan) for k in seg]) + b * (x - ref)), keep, floor_s)
        if new_keep is None:
            break
        keep = new_keep
    return a, b, ref, keep


def _robust_fit(x, y, fix_scale: bool, floor_s: float):
    a, b, ref = _fit(x, y, fix_scale)
    keep = np.ones(len(x), bool)
    for _ in range(3):
        r = y - (a + b * (x - ref))
        sigma = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        new_keep = np.abs(r) <= max(4 * sigma, floor_s)
        if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
        a, b, ref = _fit(x[keep], y[keep], fix_scale)
    return a, b, ref, keep


def match_edges(
    edges_s,
    tags_s,
    *,
    max_drift_ppm: float = 500.0,
    tol_s: float | None = None,
    min_matched: int = 20,
    min_fraction: float = 0.4,
    bin_s: float = 1e-3,
    coarse_window_s: float | None = None,
    edge_segments=None,
    pair_sd_s: float | None = None,
    step_var_s2=None,
    track: bool = False,
) -> MatchResult:
    """Match ``tags_s`` (scanner clock) to ``edges_s`` (board clock) and fit offset and drift; SyncError if the
    code cannot be matched. ``tol_s``: how far a tag may be from its edge (default a quarter of the shortest gap
    between edges, at most 5 ms). ``edge_segments``: each edge's stretch of unbroken board time (sync/edges.py):
    then one offset per stretch under the common drift; with ``pair_sd_s`` and ``step_var_s2`` (how well an edge's
    board time and each stretch's step are known) neighbouring stretches' offsets are tied
    (:func:`_chained_segment_fit`), which sync in needs: its edge times are quantised to the reads. ``track``:
    the pairs are found by following the local offset from the coarse match (:func:`_track_pairs`) instead of
    a growing window under one straight line (needed when the edges' board time is stitched across many breaks,
    each step measured on the host's clock: a loaded host)."""
    edges, segs, tags = _sorted_inputs(edges_s, tags_s, edge_segments, min_matched)
    if tol_s is None:
        tol_s = min(5e-3, float(np.diff(edges).min()) / 4)
    drift = max_drift_ppm * 1e-6
    if coarse_window_s is None:  # drift within the window stays below one bin
        coarse_window_s = float(np.clip(2 * bin_s / max(drift, 1e-9), 4.0, 20.0))
    a, votes, runner_up, edges_w = _coarse_match(edges, tags, tol_s, bin_s, coarse_window_s, min_matched)
    floor_s = min(tol_s, 200e-6)
    if track:  # pairs found by following the local offset
        ti, ej = _track_pairs(edges, tags, a, float(edges_w.mean()), tol_s)
        if len(ti) < 3:
            raise SyncError("the match was lost right after the coarse match")
        b, ref, keep = 1.0, 0.0, np.ones(len(ti), bool)
    else:
        ti, ej, a, b, ref, keep = _grown_fit(edges, tags, a, float(edges_w.mean()), tol_s, coarse_window_s, floor_s)
    seg_off = None
    if segs is not None:  # board time steps at each segment: one offset per segment
        if pair_sd_s is not None and step_var_s2 is not None:
            seg_off, b, ref, keep = _chained_segment_fit(edges[ej], tags[ti], segs[ej], floor_s, pair_sd_s, step_var_s2)
        else:
            seg_off, b, ref, keep = _segment_fit(edges[ej], tags[ti], segs[ej], floor_s)
        # the offset reported: that of the segment with the most pairs
        a = seg_off[int(np.bincount(segs[ej][keep]).argmax())]
    ti, ej = ti[keep], ej[keep]
    if abs(b - 1.0) > drift:
        raise SyncError(
            f"the fitted drift {1e6 * (b - 1):.1f} ppm exceeds max_drift_ppm {max_drift_ppm}: not a "
            "match (or raise the limit)"
        )
    fit = _Fit(a, b, ref, seg_off)
    return _checked_result(edges, tags, segs, ti, ej, fit, tol_s, min_matched, min_fraction, votes, runner_up)


def _sorted_inputs(edges_s, tags_s, edge_segments, min_matched: int):
    """(edges sorted, their segments in the same order or None, tags sorted); SyncError when either has too few."""
    edges = np.asarray(edges_s, dtype=np.float64)
    order = np.argsort(edges, kind="stable")
    edges = edges[order]
    segs = None if edge_segments is None else np.asarray(edge_segments)[order]
    tags = np.sort(np.asarray(tags_s, dtype=np.float64))
    if len(edges) < min_matched:
        raise SyncError(
            f"only {len(edges)} board edges (at least {min_matched} needed): was the sync output "
            "driven (core.sync_out.enabled) or the sync input wired?"
        )
    if len(tags) < min_matched:
        raise SyncError(
            f"only {len(tags)} scanner tags (at least {min_matched} needed): is the gating input "
            "wired and were its tags exported from list mode?"
        )
    return edges, segs, tags


def _coarse_match(edges, tags, tol_s: float, bin_s: float, coarse_window_s: float, min_matched: int):
    """The coarse offset (edge - tag): a few seconds of edges (at five places of the recording: the scanner may
    have acquired only part of it) against every tag; the window whose edges find the most tags at one offset
    wins -> (offset, votes, runner-up votes, that window's edges). SyncError when the code is not found or is
    found at two offsets."""
    exclude = int(np.ceil(2 * tol_s / bin_s)) + 2
    best = None
    e_span = edges[-1] - edges[0]
    for q in (0.0, 0.25, 0.5, 0.75, 1.0):
        lo = edges[0] + q * max(0.0, e_span - coarse_window_s)
        edges_w = edges[(edges >= lo) & (edges <= lo + coarse_window_s)]
        if len(edges_w) < min_matched:
            edges_w = edges[edges >= lo][:min_matched]
        neg, votes, runner_up = _coarse_offset(tags, edges_w, bin_s, exclude)  # votes for edge - tag
        cand = (votes / len(edges_w), -neg, votes, runner_up, edges_w)
        if best is None or cand[0] > best[0]:
            best = cand
    _, a, votes, runner_up, edges_w = best
    if votes < max(min_matched // 2, 0.3 * len(edges_w)):
        raise SyncError(
            f"the code was not found: the best offset pairs only {votes} of {len(edges_w)} edges with a tag (wrong "
            "code seed, wrong wiring, or tags from another acquisition)"
        )
    if runner_up >= 0.6 * votes:
        raise SyncError(
            f"the code matches at two offsets ({votes} and {runner_up} of {len(edges_w)} edges): a "
            "periodic signal cannot be matched without a coarse offset; use the pseudo-random code"
        )
    return a, votes, runner_up, edges_w


def _grown_fit(edges, tags, a: float, edges_w_mean: float, tol_s: float, coarse_window_s: float, floor_s: float):
    """Pairs under one straight line, from a window around the coarse match doubled until it holds every tag,
    then refitted on all of them -> (tag index, edge index, offset, scale, reference, kept)."""
    b, ref = 1.0, 0.0
    t_c = a + edges_w_mean  # the scanner time the growing window is centred on
    span = coarse_window_s
    while True:
        sel = tags[np.abs(tags - t_c) <= span]
        ti, ej = _pairs(edges, sel, a, b, ref, tol_s)
        if len(ti) < 3:
            raise SyncError(f"the match was lost {span:.1f} s around the coarse match")
        a, b, ref, keep = _robust_fit(edges[ej], sel[ti], fix_scale=span < 4 * coarse_window_s, floor_s=floor_s)
        if span >= max(t_c - tags[0], tags[-1] - t_c):
            break
        span *= 2
    ti, ej = _pairs(edges, tags, a, b, ref, tol_s)
    a, b, ref, keep = _robust_fit(edges[ej], tags[ti], fix_scale=False, floor_s=floor_s)
    return ti, ej, a, b, ref, keep


@dataclass(frozen=True)
class _Fit:
    """The fitted map: scanner = offset + scale (board - ref), with one offset per segment when ``seg_off``."""

    a: float
    b: float
    ref: float
    seg_off: np.ndarray | None


def _checked_result(
    edges, tags, segs, ti, ej, fit: _Fit, tol_s: float, min_matched: int, min_fraction: float, votes, runner_up
) -> MatchResult:
    """The residuals and the coverage of the kept pairs -> MatchResult; SyncError when too few of the edges
    inside the scanner's acquisition found their tag."""
    a, b, ref, seg_off = fit.a, fit.b, fit.ref, fit.seg_off
    if seg_off is None:
        res = tags[ti] - (a + b * (edges[ej] - ref))
    else:
        res = tags[ti] - (np.array([seg_off[int(k)] for k in segs[ej]]) + b * (edges[ej] - ref))
    pred = ref + (tags - a) / b
    in_span = int(((pred >= edges[0] - tol_s) & (pred <= edges[-1] + tol_s)).sum())
    tag_lo, tag_hi = a + b * (edges[0] - ref), a + b * (edges[-1] - ref)
    edges_pred = a + b * (edges - ref)
    edges_in_tags = int(
        ((edges_pred >= max(tags[0], tag_lo) - tol_s) & (edges_pred <= min(tags[-1], tag_hi) + tol_s)).sum()
    )
    n = len(ti)
    # of the edges the scanner was acquiring for, enough must have found their tag (a tag may be lost; an edge
    # the replay left out has a tag but no edge: tags are not the measure)
    if n < min_matched or n < min_fraction * edges_in_tags:
        raise SyncError(
            f"only {n} of the {edges_in_tags} board edges inside the scanner's acquisition paired with a tag "
            f"(at least {max(min_matched, int(np.ceil(min_fraction * edges_in_tags)))} needed)"
        )
    absr = np.sort(np.abs(res))
    return MatchResult(
        offset_s=a,
        scale=b,
        ref_board_s=ref,
        n_edges=len(edges),
        n_tags=len(tags),
        n_matched=n,
        n_extra_tags=in_span - n,
        n_missing_tags=max(0, edges_in_tags - n),
        residual_p50_us=float(np.percentile(absr, 50) * 1e6),
        residual_p99_us=float(np.percentile(absr, 99) * 1e6),
        residual_max_us=float(absr[-1] * 1e6),
        residual_rms_us=float(np.sqrt(np.mean(res * res)) * 1e6),
        coarse_votes=votes,
        coarse_runner_up_votes=runner_up,
        segment_offsets_s=seg_off,
    )
