"""The emulator's homing gesture reaches every string's first index pulse whatever the head does meanwhile.

Regression (compose test flake): the gesture used to retract each string by a fixed depth *relative* to its
pose-driven length, computed when the gesture started. With ``--motion walk`` (the compose emulator) the head
kept moving, so the low point moved with it by up to ~±10 mm -- more than the 3 mm margin below the index --
and strings 4 and 5 (the ones the walk moves most) missed their index in about one gesture in ten. The
gesture's cap is absolute now: the low point is ``first_index_mm - margin_mm`` exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from stringpose.config import Settings
from stringpose.emulator.app import Emulator

MS = 1_000_000


class FakeClock:
    def __init__(self, t0: int = 10**12) -> None:
        self.t = t0

    def __call__(self) -> int:
        return self.t


def _walk_emulator(seed: int) -> tuple[Emulator, FakeClock]:
    s = Settings()
    s = s.model_copy(update={"emulator": s.emulator.model_copy(update={"motion": "walk", "seed": seed})})
    c = FakeClock()
    return Emulator(s, clock_ns=c), c


@pytest.mark.parametrize("start_s", [0.0, 0.37, 1.1, 2.9, 4.4, 7.3, 9.05, 13.6, 17.2, 21.75, 26.3, 29.9])
def test_gesture_under_walking_reaches_the_low_point_and_rehooks(start_s):
    e, c = _walk_emulator(seed=3)
    c.t += int(start_s * 1e9)
    t0 = c.t
    r = e.handle_command("gesture", {"kind": "homing", "speed_mm_s": 30.0, "margin_mm": 3.0})
    assert r["ok"], r
    low = np.array(r["low_mm"])
    first = np.array(e.rig.encoder.first_index_mm)
    n = int(r["duration_s"] * 1000) + 1
    L = np.empty((n, 6))
    for k in range(n):
        c.t = t0 + k * MS
        e._on_tick(c.t, 1)
        L[k] = e.twin.lengths_now(c.t)
    # every string went down to its low point (absolute), i.e. 3 mm past its first index pulse ...
    np.testing.assert_allclose(L.min(axis=0), low, atol=0.05)
    assert np.all(L.min(axis=0) < first - 2.9)
    # ... and is hooked on again when the gesture is over: the length follows the pose once more
    c.t = t0 + int(r["duration_s"] * 1e9) + 2 * MS
    e._on_tick(c.t, 1)
    pose_len = e.twin.pose_raw_lengths(e.twin.pose_at(e.twin.t_s(c.t)))
    np.testing.assert_allclose(e.twin.lengths_now(c.t), pose_len, atol=1e-3)


def test_gesture_index_coverage_per_string_over_many_starts():
    """The figure for the report: over 200 gesture starts during walking, every string passes its first index
    (crosses it down and up: the latch counter moves by 2) in every one."""
    rng = np.random.default_rng(7)
    e, c = _walk_emulator(seed=5)
    missed = np.zeros(6, int)
    for _ in range(200):
        c.t += int(rng.uniform(0.5, 3.0) * 1e9)
        before = list(e.board.latch_n)
        r = e.handle_command("gesture", {"kind": "homing", "speed_mm_s": 30.0})
        assert r["ok"], r
        end = c.t + int(r["duration_s"] * 1e9)
        while c.t < end + 2 * MS:
            c.t += MS
            e._on_tick(c.t, 1)
        moved = np.array(e.board.latch_n) - np.array(before)
        missed += moved < 2
        c.t += int(7e9)  # let the caps rise to the end of travel and drop
        e._on_tick(c.t, 1)
    assert missed.tolist() == [0] * 6
