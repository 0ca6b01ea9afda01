"""Stock-board homing: the first index pulse from the live I bit (fpga.index_watch), and the stock emulated board.

The edge -> count logic is checked against a pulse whose position is known exactly (the rig model's I line), at
homing speeds and at sampling rates from 1 kHz up; the emulator's stock mode and its live I bit against the rig
model.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stringpose.config import Settings
from stringpose.emulator.app import Emulator
from stringpose.fpga import registers as R
from stringpose.fpga.index_watch import FirstIndexWatch
from stringpose.rig.model import EncoderSpec

MS = 1_000_000


def _level(c: int, idx: int, w: int) -> bool:
    return abs(c - idx) <= w


def _sweep(watch: FirstIndexWatch, start: float, stop: float, step: float, idx: int, w: int, leg: int = 0,
           jitter=None) -> None:
    """Feed readings of a string moving from ``start`` to ``stop`` (counts, continuous) every ``step`` counts."""
    n = int(abs(stop - start) / step) + 1
    for k in range(n):
        x = start + np.sign(stop - start) * k * step
        if jitter is not None:
            x += jitter()
        c = int(np.floor(x))
        counts = [0] * 6
        levels = [False] * 6
        counts[leg] = c
        levels[leg] = _level(c, idx, w)
        watch.update(counts, levels)


def test_a_slow_pass_down_gives_the_index_count_exactly():
    w = FirstIndexWatch()
    _sweep(w, 800.0, 600.0, 0.5, idx=700, w=2)
    e = w.estimate(0)
    assert e.complete and e.index_count == 700.0 and e.uncertainty_counts == 0.0
    assert (e.high_lo, e.high_hi, e.low_below, e.low_above) == (698, 702, 697, 703)
    # the edge where I went high, coming down: the pulse's high end, direction -1, bracketed by the reading before
    assert (e.rise_count, e.rise_direction, e.rise_from_count, e.rise_uncertainty_counts) == (702, -1, 703, 0)
    assert w.estimate(1) is None


def test_up_and_down_rise_edges_differ_by_the_pulse_width_but_the_centre_does_not():
    up, down = FirstIndexWatch(), FirstIndexWatch()
    _sweep(up, 600.0, 800.0, 1.0, idx=700, w=2)
    _sweep(down, 800.0, 600.0, 1.0, idx=700, w=2)
    eu, ed = up.estimate(0), down.estimate(0)
    assert (eu.rise_count, eu.rise_direction) == (698, 1)
    assert (ed.rise_count, ed.rise_direction) == (702, -1)
    assert eu.index_count == ed.index_count == 700.0


def test_an_incomplete_pass_gives_no_count():
    w = FirstIndexWatch()
    _sweep(w, 800.0, 700.0, 1.0, idx=700, w=2)  # stops inside the pulse: the low edge is not bracketed
    e = w.estimate(0)
    assert not e.complete and e.index_count is None and e.low_above == 703 and e.low_below is None


@settings(max_examples=150, deadline=None, derandomize=True)
@given(
    idx=st.integers(500, 5000),
    half_width=st.integers(0, 4),
    step=st.floats(0.05, 4.9),
    phase=st.floats(0.0, 1.0),
    down_first=st.booleans(),
)
def test_the_true_index_count_lies_within_the_reported_uncertainty(idx, half_width, step, phase, down_first):
    """Whatever the speed (up to a pulse width per reading), the sampling phase and the direction: the true index
    count lies within index_count ± uncertainty, and the uncertainty is at most (ceil(step) - 1) / 2 (whole
    counts between readings, less one, per edge, averaged over both edges)."""
    if step >= 2 * half_width + 1:
        step = 2 * half_width + 0.99  # at most a pulse width per reading, or the pulse may be missed
    w = FirstIndexWatch()
    a, b = idx + 300 + phase, idx - 300 - phase
    if down_first:
        _sweep(w, a, b, step, idx, half_width)
    else:
        _sweep(w, b, a, step, idx, half_width)
    e = w.estimate(0)
    assert e is not None and e.complete
    assert abs(e.index_count - idx) <= e.uncertainty_counts + 1e-9
    assert e.uncertainty_counts <= (np.ceil(step) - 1) / 2 + 1e-9


def test_the_lowest_pulse_is_the_first_index_and_a_jump_forgets():
    w = FirstIndexWatch(spacing_counts=4000)
    _sweep(w, 4900.0, 4500.0, 1.0, idx=4700, w=2)  # the second index (a higher one) first ...
    assert w.estimate(0).index_count == 4700.0
    _sweep(w, 4500.0, 500.0, 1.0, idx=700, w=2)  # ... then down past the first: that one counts
    assert w.estimate(0).index_count == 700.0
    _sweep(w, 500.0, 900.0, 1.0, idx=700, w=2)  # and back up over it again: still the same
    assert w.estimate(0).index_count == 700.0
    w.update([100_000, 0, 0, 0, 0, 0], [False] * 6)  # a board reset / preload: the counts jumped
    assert w.estimate(0) is None


def test_noise_that_moves_the_count_moves_the_level_with_it():
    """With I a function of the count (the rig model), jitter of the count only adds readings: still exact."""
    rng = np.random.default_rng(3)
    w = FirstIndexWatch()
    _sweep(w, 800.0, 600.0, 0.3, idx=700, w=2, jitter=lambda: rng.normal(0.0, 0.3))
    e = w.estimate(0)
    assert e.complete and e.index_count == 700.0 and w.inconsistent == 0


# ---------------------------------------------------------------- the emulated stock board
class FakeClock:
    def __init__(self, t0: int = 10**12) -> None:
        self.t = t0

    def __call__(self) -> int:
        return self.t


def _emulator(stock: bool, **emu) -> tuple[Emulator, FakeClock]:
    s = Settings()
    s = s.model_copy(update={"emulator": s.emulator.model_copy(update={"index_latch": not stock, **emu})})
    c = FakeClock()
    return Emulator(s, clock_ns=c), c


def _qread(e: Emulator, address: int) -> int:
    return e.board.read_quadlet(address, e.clock_ns())


def test_stock_board_has_no_latch_extension():
    e, _ = _emulator(stock=True)
    assert _qread(e, R.ADDR_LATCH_ID) == 0
    assert e.handle_command("state", {})["board"]["has_index_latch"] is False
    r = e.handle_command("gesture", {"kind": "homing", "speed_mm_s": 200})
    e._on_tick(e.clock_ns() + int(r["duration_s"] * 1e9), 1)
    assert all(_qread(e, R.address(ch, R.OFF_LATCH)) == 0 for ch in range(1, 7))
    latch, _ = _emulator(stock=False)
    assert _qread(latch, R.ADDR_LATCH_ID) == R.LATCH_EXTENSION_ID


def test_emulated_live_i_is_the_rig_models_pulse_of_the_count_read():
    """Every block read during a gesture (noise on): I high exactly when the count read lies in the rig model's
    pulse (2 w + 1 counts, centred on the index count); over the gesture every count of each first pulse is seen
    high and no other."""
    e, c = _emulator(stock=True, noise_mm=0.005)
    spec: EncoderSpec = e.rig.encoder
    lay = R.BlockLayout(8, 8)
    r = e.handle_command("gesture", {"kind": "homing", "speed_mm_s": 20.0})
    seen_high: list[set[int]] = [set() for _ in range(6)]
    t_end = c.t + int(r["duration_s"] * 1e9)
    n = 0
    while c.t < t_end:
        c.t += MS // 4
        if n % 4 == 0:
            e._on_tick(c.t, 1)
        n += 1
        q = e.board.block_quadlets(c.t)
        pos = np.array([((q[lay.enc_data_index(ch)] & R.ENC_COUNT_MASK) - R.ENC_MIDRANGE) for ch in range(1, 7)])
        live = np.array([bool(q[lay.enc_data_index(ch)] & R.ENC_I_BIT) for ch in range(1, 7)])
        abs_counts = pos + np.array(e.board.origin)
        np.testing.assert_array_equal(live, spec.index_live_from_abs_counts(abs_counts))
        for i in np.flatnonzero(live):
            seen_high[i].add(int(abs_counts[i]))
    w = spec.index_halfwidth_counts
    for i in range(6):
        idx = int(spec.index_counts_abs()[i, 0])
        assert seen_high[i] == set(range(idx - w, idx + w + 1)), i


@pytest.mark.parametrize("rate_khz", [1, 4])
def test_watch_on_the_emulated_gesture_recovers_the_true_offsets(rate_khz):
    """The whole chain without processes: the stock board's block reads during the API's gesture (30 mm/s)
    at 1 kHz and 4 kHz -> FirstIndexWatch -> offsets, against the emulator's truth."""
    e, c = _emulator(stock=True, noise_mm=0.005)
    lay = R.BlockLayout(8, 8)
    watch = FirstIndexWatch(e.rig.encoder.index_spacing_counts)
    r = e.handle_command("gesture", {"kind": "homing", "speed_mm_s": 30.0})
    t_end = c.t + int(r["duration_s"] * 1e9)
    dt = MS // rate_khz
    k = 0
    while c.t < t_end:
        c.t += dt
        if k % rate_khz == 0:
            e._on_tick(c.t, 1)
        k += 1
        q = e.board.block_quadlets(c.t)
        pos = [((q[lay.enc_data_index(ch)] & R.ENC_COUNT_MASK) - R.ENC_MIDRANGE) for ch in range(1, 7)]
        live = [bool(q[lay.enc_data_index(ch)] & R.ENC_I_BIT) for ch in range(1, 7)]
        watch.update(pos, live)
    est = watch.estimates()
    assert all(x is not None and x.complete for x in est)
    first_abs = e.rig.encoder.index_counts_abs()[:, 0]
    offsets = first_abs - np.round([x.index_count for x in est]).astype(np.int64)
    truth = np.array(e.handle_command("state", {})["true_homing_offsets_counts"])
    err = np.abs(offsets - truth)
    unc = np.array([x.uncertainty_counts for x in est])
    assert np.all(err <= unc + 0.5), (err, unc)
    assert np.all(unc <= 1.0)  # 30 mm/s = 1.8 counts per 1 kHz read: each edge within a count
