"""The live-I-bit index-edge detector (pure)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from stringpose.fpga.index import IndexEdgeDetector, IndexEdgeDetectors


def feed(det, samples):
    return [e for c, lv in samples if (e := det.update(c, lv)) is not None]


def test_pulse_moving_up_and_down_gives_the_same_centre():
    up = feed(IndexEdgeDetector(2), [(996, False), (998, False), (1000, True), (1001, True), (1002, True),
                                     (1004, False)])
    down = feed(IndexEdgeDetector(2), [(1006, False), (1002, True), (1000, True), (998, False)])
    assert len(up) == 1 and len(down) == 1
    assert (up[0].leg, up[0].rise_count, up[0].centre_count, up[0].width_counts, up[0].direction) == (
        2, 1000, 1001.0, 2, 1)
    assert (down[0].rise_count, down[0].centre_count, down[0].direction) == (1002, 1001.0, -1)


def test_no_edge_until_pulse_ends_and_first_reading_high_has_unknown_direction():
    d = IndexEdgeDetector()
    assert d.update(4000, True) is None and d.high
    assert d.update(4000, True) is None
    e = d.update(4001, False)
    assert e is not None and e.direction == 0 and e.centre_count == 4000.0 and e.width_counts == 0
    assert not d.high
    assert d.update(4005, False) is None


def test_reset_forgets_a_pulse_in_progress():
    d = IndexEdgeDetector()
    d.update(0, False)
    d.update(10, True)
    d.reset()
    assert d.update(20, False) is None


def test_six_detectors():
    ds = IndexEdgeDetectors(6)
    counts = np.arange(6, dtype=np.int64) * 100
    assert ds.update(counts, np.zeros(6, bool)) == []
    lv = np.zeros(6, bool)
    lv[[1, 4]] = True
    assert ds.update(counts + 1, lv) == []
    edges = ds.update(counts + 2, np.zeros(6, bool))
    assert [(e.leg, e.rise_count) for e in edges] == [(1, 101), (4, 401)]


@settings(derandomize=True, max_examples=200, deadline=None)
@given(st.integers(-10_000, 10_000), st.integers(1, 9), st.integers(1, 5), st.integers(0, 4))
def test_sweep_finds_centre_of_any_pulse(centre, half_width, step, phase):
    """Sweeping through a pulse [centre-hw, centre+hw] in steps smaller than its width finds it once,
    with the centre within a step of the truth, in either direction."""
    step = min(step, 2 * half_width)
    lo, hi = centre - half_width, centre + half_width
    for sign in (1, -1):
        d = IndexEdgeDetector()
        start = (lo - 20 - phase) if sign > 0 else (hi + 20 + phase)
        edges = feed(d, [(c, lo <= c <= hi) for c in range(start, start + sign * 60, sign * step)])
        assert len(edges) == 1
        assert abs(edges[0].centre_count - centre) <= step / 2 + 0.5
        assert edges[0].direction == sign
