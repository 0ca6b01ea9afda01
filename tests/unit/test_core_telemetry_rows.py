"""The core's telemetry bins a batch of ticks at a time (Telemetry.flush): the same figures as one add per value."""

from __future__ import annotations

import numpy as np

from stringpose.core.stats import Histogram, HistogramSet, Window
from stringpose.core.telemetry import ROW, Telemetry


def test_histogram_add_many_is_add_of_each_value():
    rng = np.random.default_rng(7)
    values = np.concatenate([rng.integers(0, 3_000_000, 5000), [-5, 0, 999, 1000, 10**12]])
    one, many = Histogram(cap_us=2000), Histogram(cap_us=2000)
    for v in values:
        one.add(int(v))
    many.add_many(values[:1234])
    many.add_many(values[1234:])
    many.add_many(np.array([], np.int64))
    assert np.array_equal(one.counts, many.counts)
    assert one.n == many.n == len(values) and one.max_ns == many.max_ns == 10**12
    assert one.summary() == many.summary()


def test_histogram_set_add_rows_is_add_many_of_each_columns_measured_values():
    rng = np.random.default_rng(11)
    one = [Histogram(cap_us=3000) for _ in range(4)]
    many = HistogramSet(4, cap_us=3000)
    for n in (0, 1, 57, 300):
        a = rng.integers(-1, 5_000_000, (n, 4))  # -1: not measured; values past the cap land in the last bin
        a[rng.random((n, 4)) < 0.3] = -1
        if n == 57:
            a[:, 2] = -1  # a column with nothing measured in this batch
        for col, h in enumerate(one):
            v = a[:, col]
            h.add_many(v[v >= 0])
        many.add_rows(a)
    for h0, h1 in zip(one, many.hists, strict=True):
        assert np.array_equal(h0.counts, h1.counts)
        assert (h0.n, h0.max_ns, h0.summary()) == (h1.n, h1.max_ns, h1.summary())
    assert sum(h.n for h in one) > 0 and int(many.counts.sum()) == sum(h.n for h in one)


def test_window_add_many_keeps_the_last_values():
    one, many = Window(size=100), Window(size=100)
    values = np.arange(1, 351, dtype=np.int64) * 1000
    for v in values:
        one.add(int(v))
    for chunk in (values[:30], values[30:275], values[275:]):
        many.add_many(chunk)
    assert sorted(one.values()) == sorted(many.values()) == list(values[-100:])
    assert one.percentiles_us() == many.percentiles_us() and one.max_us() == many.max_us() == 350.0
    few = Window(size=100)
    few.add_many(values[:7])
    assert sorted(few.values()) == list(values[:7])


class _Opt:
    rate_hz = 1000.0
    stats_file = None


def test_flush_bins_every_row_into_its_histogram_and_skips_unmeasured():
    tel = Telemetry(acq=None, board=None, link=None, opt=_Opt(), history_server=None)  # type: ignore[arg-type]
    rows = [(k * 1000, 2000, 3000, 40_000 + k, 5000, 6000, 7000, 8000, 9000 if k % 2 else -1, 50_000)
            for k in range(10)]
    rows.append((1000, -1, -1, -1, -1, -1, -1, -1, -1, 20_000))  # a failed read: only lateness and tick
    tel.rows.extend(rows)
    tel.flush()
    assert tel.rows == []
    n = {name: h.n for name, h in zip(ROW, tel._row_hists.hists, strict=True)}
    assert n == {"lateness": 11, "wake": 10, "hop": 10, "rtt": 10, "resume": 10, "build": 10, "put": 10,
                 "work": 10, "fk": 5, "tick": 11}
    assert tel.rtt_hist.max_ns == 40_009 and tel.lateness_hist.max_ns == 9000
    assert tel.lateness_win.n == 11 and tel.fk_win.n == 5
    tel.flush()  # nothing new: nothing changes
    assert tel.tick_hist.n == 11
