"""The core's tick on seven and eight strings (core/redundant_tick.py through Acquisition): a walking helmet read
from quantised counts, a string fault (detach, slip) at onset and inside a gap of failed reads.

Judged against the truth of every reading: no VALID sample more than 0.5 mm off; eight strings name the faulty
string within 2 readings of the first one that shows the fault and keep the pose VALID from the others; seven
strings catch it within 2 readings but cannot name it (the samples are invalid, INCONSISTENT).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from stringpose.config import CONFIG_DIR, load_geometry
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits
from stringpose.core.pacer import Tick
from stringpose.kinematics.geometry import Geometry
from stringpose.kinematics.ik import raw_lengths_from_pose
from stringpose_client.messages import Flags, decode_pose
from tests.support.block import Block

CPM = 60.0
PERIOD_NS = 1_000_000
POSE = np.array([1.0, -1.5, 0.8, math.radians(1.0), math.radians(-0.8), math.radians(0.6)])
BOUND_MM = 0.5
EIGHT = load_geometry(CONFIG_DIR / "geometry-table2-plus-2.yaml")


def _seven() -> Geometry:
    g = EIGHT
    return Geometry(g.base_mm[:7], g.helmet_mm[:7], g.dl_mm[:7], name="table2-plus-1")


def _truth(k: int) -> np.ndarray:
    t = k / 1000.0
    w = 2 * math.pi
    return POSE + np.array([3 * math.sin(w * 1.9 * t), 2 * math.cos(w * 1.3 * t), 1.5 * math.sin(w * 0.7 * t),
                            math.radians(2) * math.sin(w * t), math.radians(1.5) * math.cos(w * 0.8 * t),
                            math.radians(1) * math.sin(w * 1.1 * t)])  # fmt: skip


# the size of each fault: a detach reels in at 500 mm/s, a slip is a step that stays, a glitch one reading off, a
# string moving on its own drifts at this rate (mm/s)
FAULT_SIZE = {"detach": 500.0, "slip": 1.5, "glitch": 2.0, "drift": 50.0}


class Rig:
    """Counts of a walking helmet on ``geometry``, with one fault on string ``leg`` from reading ``onset`` (``size``:
    FAULT_SIZE's unit for it). Readings in ``gap`` fail (board timeouts), or with ``stall`` are not taken at all (a
    host stalled: no tick); a glitch is on the first reading taken at or after its onset."""

    def __init__(self, geometry: Geometry, fault: str | None = None, leg: int = 0, onset: int = 10**9,
                 gap: tuple[int, int] = (0, 0), size: float | None = None, stall: bool = False,
                 seed: int = 7) -> None:  # fmt: skip
        self.g = geometry
        self.fault, self.leg, self.onset, self.gap, self.stall = fault, leg, onset, gap, stall
        self.size = FAULT_SIZE.get(fault or "", 0.0) if size is None else size
        self.acq = Acquisition(ActiveCalibration.from_geometry("cal", geometry), Limits(),
                               offsets_counts=[0] * geometry.n_legs, period_ns=PERIOD_NS)  # fmt: skip
        self.acq.board_identified = True
        self.rng = np.random.default_rng(seed)

    @property
    def first(self) -> int:
        """The first reading that shows the fault."""
        return self.gap[1] if self.gap[0] <= self.onset < self.gap[1] else self.onset

    def raw(self, k: int) -> np.ndarray:
        raw = raw_lengths_from_pose(_truth(k), self.g) + self.rng.uniform(-0.005, 0.005, self.g.n_legs)
        if k >= self.onset:
            if self.fault in ("detach", "drift"):  # the spring reels it in; a string moving on its own
                raw[self.leg] -= self.size * 1e-3 * (k - self.onset + 1)
            elif self.fault == "slip" or (self.fault == "glitch" and k == self.first):
                raw[self.leg] += self.size
        return raw

    def run_one(self, k: int):
        """Reading k (1 ms apart) -> the decoded sample."""
        t = k * PERIOD_NS
        if self.gap[0] <= k < self.gap[1]:
            block = Block(np.zeros(self.g.n_legs, np.int64), t + 100_000, False, "timeout", 0)
        else:
            counts = np.floor(self.raw(k) * CPM).astype(np.int64)
            block = Block(counts, t + 100_000, True, None, round(t * 49.152e-3))
            block.index_live = np.zeros(self.g.n_legs, bool)
        return decode_pose(self.acq.sample_from_block(Tick(k, t, t, 0), block))

    def run(self, n_ticks: int):
        ks = range(1, n_ticks + 1)
        if self.stall:
            ks = [k for k in ks if not self.gap[0] <= k < self.gap[1]]
        return [(k, self.run_one(k)) for k in ks]


def _worst_valid_error(samples) -> float:
    worst = 0.0
    for k, s in samples:
        if s.valid:
            worst = max(worst, float(np.linalg.norm(np.array(s.pos_mm) - _truth(k)[:3])))
    return worst


@pytest.mark.parametrize("geometry", [EIGHT, _seven()], ids=["8", "7"])
def test_walk_without_fault_valid_and_right(geometry):
    samples = Rig(geometry).run(300)
    n = geometry.n_legs
    s = samples[-1][1]
    assert s.n_strings == n and len(s.string_lengths_mm) == n and s.string_lengths_mm[:6] == s.lengths_mm
    assert not any(s.string_excluded)
    valid = sum(s.valid for _k, s in samples)
    assert valid >= 0.9 * len(samples), [Flags(s.flags) for _k, s in samples if not s.valid][:5]
    assert _worst_valid_error(samples) <= BOUND_MM
    assert not any(s.flags & (Flags.LENGTH_JUMP | Flags.AFTER_GAP) for _k, s in samples)


@pytest.mark.parametrize("fault", ["detach", "slip"])
@pytest.mark.parametrize("gap", [(0, 0), (148, 155)], ids=["onset", "in-gap"])
@pytest.mark.parametrize("leg", [1, 6])
def test_eight_strings_name_the_fault_and_stay_valid(fault, gap, leg):
    onset = 150
    rig = Rig(EIGHT, fault, leg, onset, gap)
    samples = rig.run(260)
    first = max(onset, gap[1])  # the first reading that shows it
    after = [(k, s) for k, s in samples if k >= first and not s.flags & Flags.BOARD_TIMEOUT]
    caught = [k for k, s in after if s.string_excluded[leg] or not s.valid]
    assert caught and caught[0] - first <= 1, [(k, Flags(s.flags)) for k, s in after[:4]]
    assert _worst_valid_error(samples) <= BOUND_MM
    # named: the faulty string, and no other, is excluded; the pose stays VALID from the others
    late = [s for k, s in after if k >= first + 2]
    assert all(s.string_excluded[leg] for s in late)
    assert not any(s.string_excluded[j] for s in late for j in range(8) if j != leg)
    assert sum(s.valid for s in late) >= 0.9 * len(late)
    assert all(s.flags & Flags.STRING_EXCLUDED for s in late)
    # re-homing puts every string back in use
    rig.acq.set_offsets([0] * 8)
    assert rig.acq.excluded_strings == []


@pytest.mark.parametrize("fault", ["detach", "slip"])
@pytest.mark.parametrize("gap", [(0, 0), (148, 155)], ids=["onset", "in-gap"])
def test_seven_strings_catch_the_fault_but_do_not_name_it(fault, gap):
    onset, leg = 150, 3
    samples = Rig(_seven(), fault, leg, onset, gap).run(220)
    first = max(onset, gap[1])
    after = [(k, s) for k, s in samples if k >= first and not s.flags & Flags.BOARD_TIMEOUT]
    caught = [k for k, s in after if not s.valid]
    assert caught and caught[0] - first <= 1
    assert _worst_valid_error(samples) <= BOUND_MM
    assert not any(any(s.string_excluded) for _k, s in samples)
    late = [s for k, s in after if k >= first + 2]
    assert not any(s.valid for s in late)
    # the lengths disagree; later a detached string far off leaves no least-squares pose at all (FK_NOT_CONVERGED)
    assert all(s.flags & Flags.INCONSISTENT for s in late[:5])


def test_calibration_of_another_string_count_refused():
    acq = Rig(EIGHT).acq
    with pytest.raises(ValueError, match="8"):
        acq.calibration = ActiveCalibration.from_geometry("seven", _seven())


def test_two_alike_strings_named_by_the_jump_at_onset():
    """At this walk's poses a slip of string 1 and one of string 6 leave the same residual pattern (two
    leave-one-out sets fit): leave-one-out alone never named it; the length that left its own trajectory does."""
    for leg in (0, 5):
        rig = Rig(EIGHT, "slip", leg, 150)
        samples = rig.run(170)
        named = next((k for k, s in samples if k >= 150 and s.string_excluded[leg]), None)
        assert named is not None and named - 150 <= 1, [(k, Flags(s.flags)) for k, s in samples[148:154]]
        assert _worst_valid_error(samples) <= BOUND_MM
        assert not any(s.string_excluded[j] for _k, s in samples for j in range(8) if j != leg)


def test_tracked_after_failed_reads_no_search():
    """After 7 failed reads a fault-free walk is tracked from the last trusted pose (no search, no SEED_RESET);
    with tracking after a gap switched off (the rule before) the first reading after it searches."""
    from stringpose.core import redundant_tick as rt

    for track in (True, False):
        rig = Rig(EIGHT, gap=(100, 107))
        rig.acq._red.fn[rt.RF_TRACK_AFTER_GAP] = 1.0 if track else 0.0
        samples = dict(rig.run(107))
        s = samples[107]
        assert s.valid and float(np.linalg.norm(np.array(s.pos_mm) - _truth(107)[:3])) <= 0.1
        assert bool(s.flags & Flags.SEED_RESET) is not track
        assert (rig.acq.search_solutions == 0) is track


# The campaign through the compiled tick, a seeded sample of it (bench/redundant_tick.py runs all of it): every
# single-string fault, at onset or inside failed reads or a host stall
CAMPAIGN = [(f, s) for f in ("detach", "slip", "glitch") for s in (None,)] + [("drift", 200.0)]
CAMPAIGN_GAPS = [(0, False), (2, False), (7, False), (20, False), (7, True)]


def _campaign_cases(count: int, seed: int = 2027):
    rng = np.random.default_rng(seed)
    cases = []
    for i in range(count):
        fault, size = CAMPAIGN[i % len(CAMPAIGN)]
        gap, stall = CAMPAIGN_GAPS[int(rng.integers(len(CAMPAIGN_GAPS)))] if i >= len(CAMPAIGN) else (0, False)
        cases.append((fault, size, int(rng.integers(8)), gap, stall))
    return cases


@pytest.mark.parametrize(("fault", "size", "leg", "gap", "stall"), _campaign_cases(16))
def test_campaign_in_the_compiled_tick(fault, size, leg, gap, stall):
    onset = 150
    g = (onset - gap // 2, onset - gap // 2 + gap) if gap else (0, 0)
    rig = Rig(EIGHT, fault, leg, onset, g, size=size, stall=stall)
    samples = rig.run(200)
    first = rig.first
    after = [(k, s) for k, s in samples if k >= first and not s.flags & Flags.BOARD_TIMEOUT]
    # safety, on every run: no VALID sample off the truth, no good string ever excluded
    assert _worst_valid_error(samples) <= BOUND_MM
    assert not any(s.string_excluded[j] for _k, s in samples for j in range(8) if j != leg)
    # caught within 2 readings of the first that shows it (a drift faster than two readings can show)
    caught = next((k for k, s in after if s.string_excluded[leg] or not s.valid), None)
    assert caught is not None and caught - first <= 1, [(k, Flags(s.flags)) for k, s in after[:3]]
    named = next((k for k, s in after if s.string_excluded[leg]), None)
    if gap == 0:  # at onset every such fault is named within 2 readings, on every string
        assert named is not None and named - first <= 1, [(k, Flags(s.flags)) for k, s in after[:3]]
    if fault != "glitch":
        # until it is named, nothing after the fault is VALID (a glitch is one reading: the next ones are good)
        unnamed = [s for k, s in after if k >= first + 2 and (named is None or k < named)]
        assert not any(s.valid for s in unnamed)


ALLOC_SCRIPT = """
import numpy as np
from numba import njit
from numba.core.runtime import rtsys
from tests.unit.test_core_redundant_tick import EIGHT, Rig


@njit
def _boxing_only(a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10):
    return a0.shape[0]


rig = Rig(EIGHT)
rig.run(50)
arrays = [np.zeros(3) for _ in range(11)]  # the tick's array arguments: counts, wi, wf, cal, buf, scratch, seeds,
_boxing_only(*arrays)  # sols, sres, wn, fn -- each costs one allocation to pass in, nothing else should
s0 = rtsys.get_allocation_stats()
_boxing_only(*arrays)
s1 = rtsys.get_allocation_stats()
for k in range(51, 151):
    rig.run_one(k)
s2 = rtsys.get_allocation_stats()
print((s1.alloc - s0.alloc), (s2.alloc - s1.alloc) / 100, rig.acq.last.fk_ns > 0)
"""


def test_tracked_reading_allocates_nothing():
    """A reading whose lengths agree allocates nothing inside the compiled tick: every allocation the runtime
    counts is one per array argument passed in (measured against a function that only takes them)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, NUMBA_NRT_STATS="1")
    out = subprocess.run([sys.executable, "-c", ALLOC_SCRIPT], cwd=root, env=env, capture_output=True, text=True,
                         timeout=300, check=True).stdout.split()  # fmt: skip
    boxing, per_tick = int(out[0]), float(out[1])
    assert boxing == 11 and per_tick == boxing, out


def test_jumped_string_bound():
    """The jump test on lengths extrapolated from the last two valid readings: a string beyond the bound (the
    acceleration limit's term plus the readings' errors) is named, one inside it is not, two are -2, and without
    two valid readings behind the trusted pose nothing is judged."""
    from stringpose.core import kernel as kk
    from stringpose.core import redundant_tick as rt

    acq = Rig(EIGHT).acq
    wi, wf, fn = acq.wi, acq.wf, acq._red.fn
    eb = fn[rt.RF_EBOUND : rt.RF_EBOUND + 16]
    use = np.ones(8, np.int64)
    lengths = np.linspace(60.0, 90.0, 8)
    slope = np.linspace(-0.01, 0.01, 8)  # mm per ms
    fn[rt.RF_HIST_L : rt.RF_HIST_L + 8] = lengths
    fn[rt.RF_HIST_L + 8 : rt.RF_HIST_L + 16] = lengths + slope
    fn[rt.RF_HIST_T : rt.RF_HIST_T + 2] = [1e6, 2e6]
    wf[kk.F_TRUST_T] = 2e6
    wi[kk.I_HAVE_TRUST] = 1
    accel = wf[kk.F_PARAMS + 6] * wf[kk.F_LIMITS + 0]
    for gap in (0, 7):
        th = 3e6 + gap * 1e6
        dt = th - 2e6
        bound = 0.5 * accel * dt * (th - 1e6) + (eb[:8] + eb[8:]) * (2 + 2 * dt / 1e6)
        on_line = lengths + slope * (1 + dt / 1e6)
        assert rt.jumped_string(on_line, use, th, wi, wf, fn, eb) == -1
        for f, want in ((1.05, 3), (0.95, -1)):
            L = on_line.copy()
            L[3] += f * bound[3]
            assert rt.jumped_string(L, use, th, wi, wf, fn, eb) == want, (gap, f)
        L = on_line.copy()
        L[[2, 5]] -= 1.05 * bound[[2, 5]]
        assert rt.jumped_string(L, use, th, wi, wf, fn, eb) == -2
        use[3] = 0  # a string out of use is not judged
        L = on_line.copy()
        L[3] += 2 * bound[3]
        assert rt.jumped_string(L, use, th, wi, wf, fn, eb) == -1
        use[3] = 1
    fn[rt.RF_HIST_T] = 0.0  # one valid reading only (after re-homing, a new calibration)
    L = lengths + 5.0
    assert rt.jumped_string(L, use, 3e6, wi, wf, fn, eb) == -1


def test_no_string_named_from_a_cold_start():
    """A string already slipped at the first reading: no trusted pose yet, so the inconsistency may be the
    calibration's own and no string is named -- the rig stays invalid until re-homed (no consistent solution of all
    eight: unconfirmed, AMBIGUOUS, or INCONSISTENT where the least squares shows the disagreement)."""
    samples = Rig(EIGHT, "slip", leg=2, onset=0).run(80)
    assert not any(any(s.string_excluded) for _k, s in samples)
    assert not any(s.valid for _k, s in samples)
    assert all(s.flags & (Flags.INCONSISTENT | Flags.AMBIGUOUS) for _k, s in samples)


def test_a_calibration_whose_strings_disagree_names_no_string():
    """Every string's length offset 0.2 mm off the rig's (a calibration whose strings disagree): from a cold start
    the search's leave-one-out must not name a good string and publish the other seven's pose as VALID."""
    rng = np.random.default_rng(11)
    wrong = Geometry(EIGHT.base_mm, EIGHT.helmet_mm, EIGHT.dl_mm + rng.choice([-0.2, 0.2], 8), name="wrong")
    rig = Rig(EIGHT)
    rig.acq = Acquisition(ActiveCalibration.from_geometry("wrong", wrong), Limits(), offsets_counts=[0] * 8,
                          period_ns=PERIOD_NS)  # fmt: skip
    rig.acq.board_identified = True
    samples = rig.run(200)
    assert not any(any(s.string_excluded) for _k, s in samples)
    assert not any(s.valid for _k, s in samples)
