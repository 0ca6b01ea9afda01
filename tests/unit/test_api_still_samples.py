"""A waypoint is measured with the helmet still: samples over which a string moved (the robot not yet settled, or
samples taken before it settled that reached the control plane late) are taken again, and a helmet that never
holds still fails the job with the reason, instead of averaging lengths that belong to no single pose."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

import numpy as np
import pytest

from stringpose.api.errors import JobFailed
from stringpose.api.positioning import STILL_SPREAD_MM, STILL_TRIES, _still_samples


class _Link:
    """The CoreLink surface the sampling uses; ``batches``: the lengths (k, n) each collect() returns in turn."""

    def __init__(self, batches):
        self.batches = list(batches)
        self.core_alive, self.core_epoch, self.core_changed = True, 7, asyncio.Event()
        self.pose = None
        self.calls = 0

    async def collect(self, n, timeout_s, reject_flags=None):
        L = self.batches[min(self.calls, len(self.batches) - 1)]
        self.calls += 1
        assert len(L) == n
        return [SimpleNamespace(all_lengths_mm=list(row), seq=self.calls * 100 + k) for k, row in enumerate(L)]


def _still(n_strings=8, k=5, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.uniform(35.0, 45.0, n_strings)
    return base + rng.integers(-1, 2, (k, n_strings)) / 60.0  # within a count of the pose


def _moving(n_strings=8, k=5, speed_mm_per_sample=0.25):
    return _still(n_strings, k) + np.arange(k)[:, None] * speed_mm_per_sample * np.linspace(-1, 1, n_strings)


def _run(link, samples=5):
    return asyncio.run(_still_samples(link, samples, 0.0, 1.0, 7, "waypoint 1 of 1"))


def test_still_samples_are_taken_at_once():
    link = _Link([_still()])
    got, L = _run(link)
    assert link.calls == 1 and len(got) == 5
    assert np.array_equal(L, _still())


def test_samples_over_which_a_string_moved_are_taken_again():
    link = _Link([_moving(), _still(seed=1)])
    got, L = _run(link)
    assert link.calls == 2
    assert np.array_equal(L, _still(seed=1))
    assert (L.max(axis=0) - L.min(axis=0)).max() <= STILL_SPREAD_MM


def test_a_helmet_that_never_holds_still_fails_the_job_with_the_reason():
    link = _Link([_moving()])
    moved = r"waypoint 1 of 1: the strings moved while measured in 3 tries \(string [18] spread 1\.0\d\d mm over 5"
    with pytest.raises(JobFailed, match=moved):
        _run(link)
    assert link.calls == STILL_TRIES


def test_a_spread_just_inside_the_limit_is_still():
    L = _still()
    L[-1, 3] = L[:-1, 3].min() + STILL_SPREAD_MM * 0.99
    link = _Link([L])
    _run(link)
    assert link.calls == 1
    L2 = L.copy()
    L2[-1, 3] = L[:-1, 3].min() + STILL_SPREAD_MM * 1.01
    link = _Link([L2, L])
    _run(link)
    assert link.calls == 2
