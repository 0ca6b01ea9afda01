"""The core's pacer: absolute schedule, overruns skip (counted) instead of bursting; fake clock and the real timerfd."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time

import pytest

from stringpose.core.pacer import Pacer, TickSchedule, Timerfd, timerfd_available

P = 1_000_000  # 1 ms


def test_schedule_counts_skipped_ticks_and_returns_the_newest():
    s = TickSchedule(start_ns=10 * P, period_ns=P)
    t = s.advance(1, now_ns=10 * P + 5_000)
    assert (t.index, t.scheduled_ns, t.missed, t.lateness_ns) == (0, 10 * P, 0, 5_000)
    t = s.advance(4, now_ns=14 * P + 300)  # ticks 1, 2, 3 were overrun
    assert (t.index, t.scheduled_ns, t.missed) == (4, 14 * P, 3)
    t = s.advance(1, now_ns=15 * P)
    assert (t.index, t.missed) == (5, 0)
    assert s.ticks == 3 and s.missed == 3 and s.next_due_ns() == 16 * P


def test_schedule_expirations_follow_a_fake_clock():
    s = TickSchedule(start_ns=0, period_ns=P)
    assert s.expirations_at(-1) == 0
    assert s.expirations_at(0) == 1
    s.advance(s.expirations_at(2 * P + 10), 2 * P + 10)  # late wake-up: 3 due at once
    assert s.missed == 2 and s.next_index == 3
    assert s.expirations_at(3 * P - 1) == 0 and s.expirations_at(3 * P) == 1


def test_schedule_rejects_a_bad_period():
    with pytest.raises(ValueError, match="period"):
        TickSchedule(0, 0)


class FakeTimer:
    """A TimerSource driven by a fake clock: expirations come from TickSchedule's arithmetic; a pipe is its fd."""

    def __init__(self, clock) -> None:
        self.clock = clock
        self.r, self.w = os.pipe()
        os.set_blocking(self.r, False)
        self.start = 0
        self.period = 1
        self.consumed = 0

    def arm(self, start_ns: int, period_ns: int) -> None:
        self.start, self.period = start_ns, period_ns

    def fileno(self) -> int:
        return self.r

    def fire(self) -> None:
        os.write(self.w, b"x")

    def read_expirations(self) -> int:
        with contextlib.suppress(BlockingIOError):
            os.read(self.r, 1024)
        now = self.clock()
        due = 0 if now < self.start else (now - self.start) // self.period + 1
        n = due - self.consumed
        self.consumed = due
        return max(n, 0)

    def close(self) -> None:
        os.close(self.r)
        os.close(self.w)


async def test_pacer_with_a_fake_clock_skips_overrun_ticks():
    now = [0]
    timer = FakeTimer(lambda: now[0])
    pacer = Pacer(P, source=timer, clock_ns=lambda: now[0])
    pacer.start(start_ns=0)
    timer.fire()
    t0 = await pacer.next_tick()
    assert (t0.index, t0.missed) == (0, 0)
    now[0] = 1 * P + 20
    timer.fire()
    t1 = await pacer.next_tick()
    assert (t1.index, t1.missed, t1.lateness_ns) == (1, 0, 20)
    now[0] = 5 * P + 7  # a 4 ms overrun: ticks 2, 3, 4 are skipped, tick 5 comes once
    timer.fire()
    t5 = await pacer.next_tick()
    assert (t5.index, t5.missed) == (5, 3)
    now[0] = 6 * P
    timer.fire()
    t6 = await pacer.next_tick()
    assert (t6.index, t6.missed) == (6, 0)
    assert pacer.schedule.missed == 3 and pacer.schedule.ticks == 4
    pacer.stop()


@pytest.mark.skipif(not timerfd_available(), reason="needs Linux timerfd")
async def test_real_timerfd_ticks_in_order_and_an_overrun_is_counted():
    pacer = Pacer(P)
    pacer.start()
    indices = []
    for _ in range(20):
        indices.append((await pacer.next_tick()).index)
    time.sleep(0.005)  # block the loop for 5 ms: at least 4 deadlines pass unserved
    t = await pacer.next_tick()
    pacer.stop()
    assert indices == sorted(indices) and len(set(indices)) == 20
    assert t.missed >= 3 and t.index >= indices[-1] + 4
    assert pacer.schedule.missed == t.index + 1 - pacer.schedule.ticks  # every index not returned was counted


def test_timerfd_arms_an_absolute_schedule():
    if not timerfd_available():
        pytest.skip("needs Linux timerfd")
    t = Timerfd()
    try:
        t.arm(time.monotonic_ns() - 10 * P, P)  # a start in the past: the missed expirations are reported at once
        assert t.read_expirations() >= 10
        assert t.read_expirations() in (0, 1)  # non-blocking
    finally:
        t.close()


async def test_slack_is_time_to_the_next_due_tick():
    now = [0]
    timer = FakeTimer(lambda: now[0])
    pacer = Pacer(P, source=timer, clock_ns=lambda: now[0])
    pacer.start(start_ns=0)
    timer.fire()
    await pacer.next_tick()
    now[0] = 300_000
    assert pacer.slack_ns() == 700_000
    pacer.stop()
    await asyncio.sleep(0)


def _started_fake_pacer() -> tuple[list[int], FakeTimer, Pacer]:
    """A pacer on a fake clock (``now[0]``, ns) and a fake timer, started at 0 (call inside a running loop)."""
    now = [0]
    timer = FakeTimer(lambda: now[0])
    pacer = Pacer(P, source=timer, clock_ns=lambda: now[0])
    pacer.start(start_ns=0)
    return now, timer, pacer


async def test_next_tick_now_polls_the_timer_itself_and_skips_overrun_ticks():
    now, timer, pacer = _started_fake_pacer()
    timer.fire()
    t0 = pacer.next_tick_now()
    assert (t0.index, t0.missed) == (0, 0)
    now[0] = 5 * P + 7  # an overrun: ticks 1-4 are skipped, tick 5 comes once
    timer.fire()
    t5 = pacer.next_tick_now()
    assert (t5.index, t5.missed, t5.lateness_ns) == (5, 4, 7)
    now[0] = 6 * P
    timer.fire()
    assert pacer.next_tick_now().index == 6
    # the two ways share one count: an expiry seen by the loop's reader is the next tick of either
    now[0] = 7 * P
    timer.fire()
    t7 = await pacer.next_tick()
    assert (t7.index, t7.missed) == (7, 0)
    assert pacer.schedule.missed == 4 and pacer.schedule.ticks == 4
    pacer.stop()


async def test_next_tick_now_returns_none_when_a_watched_descriptor_is_readable_first():
    now, timer, pacer = _started_fake_pacer()
    timer.fire()
    assert pacer.next_tick_now().index == 0
    r, w = os.pipe()
    try:
        pacer.watch(r)
        now[0] = P // 2
        os.write(w, b"x")  # a datagram before the tick is due
        assert pacer.next_tick_now() is None
        os.read(r, 1)
        now[0] = P
        timer.fire()
        os.write(w, b"x")  # readable together with the timer: the tick wins
        assert pacer.next_tick_now().index == 1
    finally:
        pacer.stop()
        os.close(r)
        os.close(w)


@pytest.mark.skipif(not timerfd_available(), reason="needs Linux timerfd")
async def test_next_tick_now_on_the_real_timerfd_keeps_the_schedule():
    pacer = Pacer(P)
    pacer.start()
    ticks = [pacer.next_tick_now() for _ in range(20)]
    time.sleep(0.005)  # 5 ms without waiting: at least 4 deadlines pass unserved
    t = pacer.next_tick_now()
    pacer.stop()
    indices = [k.index for k in ticks]
    assert indices == sorted(indices) and len(set(indices)) == 20
    assert all(k.woke_ns >= k.scheduled_ns for k in ticks)
    assert t.missed >= 3 and pacer.schedule.missed == t.index + 1 - pacer.schedule.ticks
