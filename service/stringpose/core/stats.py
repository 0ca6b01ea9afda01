"""Loop statistics without allocation in the hot path: fixed-size ring buffers and histograms (numpy).

``Window`` keeps the last N values (for the status message's rolling percentiles); ``Histogram`` counts
values in 1 us bins up to a cap (for the whole-run figures written at exit and used by bench/loop.py). Both take
one value (``add``) or a batch (``add_many``: the core's telemetry bins a batch of ticks at a time, see
core/telemetry.py).
"""

from __future__ import annotations

import numpy as np


class Window:
    """The last ``size`` values (ns); percentiles in us."""

    def __init__(self, size: int = 8192) -> None:
        self.buf = np.zeros(size, dtype=np.int64)
        self.n = 0
        self.size = size

    def add(self, v_ns: int) -> None:
        self.buf[self.n % self.size] = v_ns
        self.n += 1

    def add_many(self, v_ns: np.ndarray) -> None:
        """Append every value of ``v_ns`` in order (the oldest drop out past ``size``)."""
        every = np.asarray(v_ns, dtype=np.int64)
        v = every[-self.size:]
        k = v.size
        if k == 0:
            return
        start = (self.n + every.size - k) % self.size  # where the first kept value goes, as add would put it
        first = min(k, self.size - start)
        self.buf[start:start + first] = v[:first]
        if first < k:
            self.buf[: k - first] = v[first:]
        self.n += every.size

    def values(self) -> np.ndarray:
        return self.buf[: min(self.n, self.size)]

    def percentiles_us(self, qs=(50, 99)) -> list[float]:
        v = self.values()
        if v.size == 0:
            return [0.0 for _ in qs]
        return [float(x) / 1e3 for x in np.percentile(v, qs)]

    def max_us(self) -> float:
        v = self.values()
        return float(v.max()) / 1e3 if v.size else 0.0

    def reset(self) -> None:
        self.n = 0


class Histogram:
    """Counts of values in 1 us bins, [0, cap_us); larger values land in the last bin; the max is kept exactly."""

    def __init__(self, cap_us: int = 100_000, counts: np.ndarray | None = None) -> None:
        # ``counts``: this histogram's bins in a larger array (a row of ``HistogramSet.counts``); else its own
        self.counts = np.zeros(cap_us, dtype=np.int64) if counts is None else counts
        self.cap = cap_us
        self.max_ns = 0
        self.n = 0

    def add(self, v_ns: int) -> None:
        b = v_ns // 1000
        if b < 0:
            b = 0
        elif b >= self.cap:
            b = self.cap - 1
        self.counts[b] += 1
        self.n += 1
        if v_ns > self.max_ns:
            self.max_ns = v_ns

    def add_many(self, v_ns: np.ndarray) -> None:
        """``add`` of every value of ``v_ns``."""
        v = np.asarray(v_ns, dtype=np.int64)
        if v.size == 0:
            return
        np.add.at(self.counts, np.clip(v // 1000, 0, self.cap - 1), 1)
        self.n += int(v.size)
        m = int(v.max())
        if m > self.max_ns:
            self.max_ns = m

    def percentile_us(self, q: float) -> float:
        """Upper edge of the bin holding the q-th percentile (us, resolution 1 us)."""
        if self.n == 0:
            return 0.0
        c = np.cumsum(self.counts)
        k = int(np.searchsorted(c, q / 100.0 * self.n, side="left"))
        return float(min(k, self.cap - 1)) + 0.5

    def summary(self) -> dict[str, float]:
        return {
            "n": int(self.n),
            "p50_us": self.percentile_us(50),
            "p90_us": self.percentile_us(90),
            "p99_us": self.percentile_us(99),
            "p999_us": self.percentile_us(99.9),
            "max_us": self.max_ns / 1e3,
        }


class HistogramSet:
    """One :class:`Histogram` per column of a table of rows (``hists``), their bins the rows of one array, so that
    ``add_rows`` bins a whole table in one ``np.add.at`` call: the same counts, ``n`` and ``max_ns`` as
    ``hists[k].add_many`` of every column's values >= 0, in a few numpy calls in all instead of a few per column."""

    def __init__(self, columns: int, cap_us: int = 100_000) -> None:
        self.counts = np.zeros((columns, cap_us), dtype=np.int64)
        self.cap = cap_us
        self.hists = tuple(Histogram(cap_us, self.counts[k]) for k in range(columns))
        self._cols = np.arange(columns, dtype=np.int64)

    def add_rows(self, a: np.ndarray) -> None:
        """Bin ``a`` (rows x columns, ns; a value < 0 is not measured and not counted)."""
        if a.size == 0:
            return
        keep = a >= 0
        v = a[keep]
        cols = np.broadcast_to(self._cols, a.shape)[keep]  # the column of each kept value, in the same order
        np.add.at(self.counts, (cols, np.minimum(v // 1000, self.cap - 1)), 1)
        ns = keep.sum(axis=0).tolist()
        maxes = np.where(keep, a, -1).max(axis=0).tolist()
        for hist, n, m in zip(self.hists, ns, maxes, strict=True):
            if n:
                hist.n += n
                if m > hist.max_ns:
                    hist.max_ns = m
