"""Pacing the core's ticks: an absolute CLOCK_MONOTONIC schedule from a Linux timerfd, waited on directly or by asyncio.

asyncio's own timers round to whole milliseconds, so the tick comes from a timerfd armed with an absolute
start time and a period (``timerfd_settime(TFD_TIMER_ABSTIME)``); the kernel then expires it at
``start + k * period`` for k = 0, 1, 2, ... whatever the process does. Reading it returns the number of
expirations since the last read, so an overrun does not burst: the tick that follows it is the *newest* scheduled
tick, and the expirations in between are counted as missed (they leave a gap in the sample ``seq``, which is the
tick index).

Two ways to wait for a tick, sharing one count of expirations:

* ``next_tick_now()`` -- the core's usual way: ``poll`` on the timerfd and the descriptors given to ``watch`` (the
  board's socket) in the calling thread, no event loop, no future (``Pacer.next_tick_now``);
* ``await next_tick()`` -- while asyncio has work beside the ticks (a task waiting for the board): the fd is
  registered with the event loop (``loop.add_reader``) and its reader callback wakes the waiting future.

Python 3.11 has no ``os.timerfd_create`` (3.13 does); the syscalls are called through ctypes.

Pure accounting lives in :class:`TickSchedule` so it can be tested with a fake clock.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import os
import select
import time
from typing import NamedTuple, Protocol

CLOCK_MONOTONIC = 1
TFD_TIMER_ABSTIME = 1
TFD_NONBLOCK = os.O_NONBLOCK
TFD_CLOEXEC = os.O_CLOEXEC


class Tick(NamedTuple):
    """One tick of the schedule (a named tuple: one is made every tick, and a frozen dataclass took 3 us).

    index:       tick number since the schedule's start (0-based); the pose sample's ``seq``
    scheduled_ns: when it was due (CLOCK_MONOTONIC, ns)
    woke_ns:     when the loop noticed it (CLOCK_MONOTONIC, ns)
    missed:      ticks skipped just before this one (0 in a calm run)
    """

    index: int
    scheduled_ns: int
    woke_ns: int
    missed: int

    @property
    def lateness_ns(self) -> int:
        return self.woke_ns - self.scheduled_ns


class TickSchedule:
    """The absolute schedule ``start_ns + k * period_ns`` and its accounting (pure; no clock of its own).

    ``advance(expirations, now_ns)`` consumes ``expirations`` scheduled instants (what a timerfd read returns)
    and returns the newest of them as a :class:`Tick`; the others are counted as missed.
    """

    def __init__(self, start_ns: int, period_ns: int) -> None:
        if period_ns <= 0:
            raise ValueError(f"tick period must be positive, got {period_ns} ns")
        self.start_ns = int(start_ns)
        self.period_ns = int(period_ns)
        self.next_index = 0
        self.ticks = 0
        self.missed = 0

    def advance(self, expirations: int, now_ns: int) -> Tick:
        if expirations < 1:
            expirations = 1
        index = self.next_index + expirations - 1
        self.next_index = index + 1
        missed = expirations - 1
        self.ticks += 1
        self.missed += missed
        return Tick(index, self.start_ns + index * self.period_ns, now_ns, missed)

    def expirations_at(self, now_ns: int) -> int:
        """How many scheduled instants up to ``now_ns`` are not consumed yet (what the kernel would report)."""
        if now_ns < self.start_ns:
            return 0
        due = (now_ns - self.start_ns) // self.period_ns + 1
        return max(0, due - self.next_index)

    def next_due_ns(self) -> int:
        return self.start_ns + self.next_index * self.period_ns


class TimerSource(Protocol):
    """What the pacer needs from a timer: an fd to wait on and a read returning the expiration count."""

    def arm(self, start_ns: int, period_ns: int) -> None: ...
    def fileno(self) -> int: ...
    def read_expirations(self) -> int: ...
    def close(self) -> None: ...


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


_libc: ctypes.CDLL | None = None


def _get_libc() -> ctypes.CDLL:
    global _libc
    if _libc is None:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        lib.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        lib.timerfd_create.restype = ctypes.c_int
        lib.timerfd_settime.argtypes = [
            ctypes.c_int,
            ctypes.c_int,
            ctypes.POINTER(_Itimerspec),
            ctypes.POINTER(_Itimerspec),
        ]
        lib.timerfd_settime.restype = ctypes.c_int
        _libc = lib
    return _libc


def timerfd_available() -> bool:
    try:
        t = Timerfd()
    except OSError:
        return False
    t.close()
    return True


class Timerfd:
    """A non-blocking CLOCK_MONOTONIC timerfd (ctypes). ``arm`` uses an absolute start and a period."""

    def __init__(self) -> None:
        lib = _get_libc()
        fd = lib.timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_create failed: {os.strerror(err)}")
        self._fd = fd

    def arm(self, start_ns: int, period_ns: int) -> None:
        spec = _Itimerspec(
            _Timespec(period_ns // 1_000_000_000, period_ns % 1_000_000_000),
            _Timespec(start_ns // 1_000_000_000, start_ns % 1_000_000_000),
        )
        if _get_libc().timerfd_settime(self._fd, TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime failed: {os.strerror(err)}")

    def fileno(self) -> int:
        return self._fd

    def read_expirations(self) -> int:
        """Expirations since the last read; 0 when none (EAGAIN)."""
        try:
            data = os.read(self._fd, 8)
        except BlockingIOError:
            return 0
        return int.from_bytes(data, "little")

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class Pacer:
    """Ticks on an absolute schedule: ``tick = pacer.next_tick_now()`` or ``tick = await pacer.next_tick()``.

    The timer's fd is registered with the running loop; its reader callback reads the expiration count and
    wakes the waiter. ``next_tick_now`` polls the fd itself. Between calls expirations accumulate, so a slow tick
    makes the next call return at once with ``missed`` > 0 (never a burst of back-to-back ticks).
    """

    def __init__(
        self,
        period_ns: int,
        *,
        source: TimerSource | None = None,
        clock_ns=time.monotonic_ns,
        start_delay_ns: int = 2_000_000,
    ) -> None:
        self.period_ns = int(period_ns)
        self._source = source if source is not None else Timerfd()
        self._clock_ns = clock_ns
        self._start_delay_ns = start_delay_ns
        self.schedule: TickSchedule | None = None
        self._pending = 0
        self._waiter: asyncio.Future | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.fired_ns = 0  # when the timer's expiry was last seen (monotonic ns): wake-up vs resume diagnostics
        self._poll: select.poll | None = None  # next_tick_now's: the timerfd and the watched descriptors

    def start(self, start_ns: int | None = None) -> TickSchedule:
        """Arm the timer (first tick at ``start_ns``, default now + 2 ms) and register it with the loop."""
        self._loop = asyncio.get_running_loop()
        start = self._clock_ns() + self._start_delay_ns if start_ns is None else int(start_ns)
        self.schedule = TickSchedule(start, self.period_ns)
        self._source.arm(start, self.period_ns)
        self._loop.add_reader(self._source.fileno(), self._on_readable)
        self._poll = select.poll()
        self._poll.register(self._source.fileno(), select.POLLIN)
        return self.schedule

    def watch(self, fd: int) -> None:
        """``next_tick_now`` also returns (None) when ``fd`` is readable before the tick is due (after ``start``)."""
        assert self._poll is not None, "Pacer.start() first"
        self._poll.register(fd, select.POLLIN)

    def _on_readable(self) -> None:
        self.fired_ns = self._clock_ns()
        n = self._source.read_expirations()
        if n <= 0:
            return
        self._pending += n
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    async def next_tick(self) -> Tick:
        assert self.schedule is not None, "Pacer.start() first"
        # Sweep expirations the reader callback has not seen yet, so the tick returned is the newest one (only
        # when the next one is due: before that there is nothing to read, and the read's EAGAIN costs a syscall
        # and an exception every tick).
        if self._clock_ns() >= self.schedule.next_due_ns():
            self._pending += self._source.read_expirations()
        if self._pending == 0:
            self._waiter = self._loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        n = self._pending
        self._pending = 0
        return self.schedule.advance(n, self._clock_ns())

    def next_tick_now(self) -> Tick | None:
        """The next tick without the event loop: ``poll`` in this thread until the timer expires -> the Tick; None
        when a watched descriptor became readable first (the caller reads it and calls again). The poll's timeout
        (whole ms, past the due time) only bounds the wait should the timer be lost: its expiry ends the wait."""
        sched = self.schedule
        assert sched is not None and self._poll is not None, "Pacer.start() first"
        clock, source, tfd = self._clock_ns, self._source, self._source.fileno()
        while True:
            if not self._pending:  # (after the poll saw the timer expire, its count is read: no second read)
                now = clock()
                due = sched.next_due_ns()
                if now >= due:
                    self._pending += source.read_expirations()
            if self._pending:
                n = self._pending
                self._pending = 0
                return sched.advance(n, clock())
            other = False
            for fd, _ in self._poll.poll((due - now) // 1_000_000 + 2):
                if fd == tfd:
                    self.fired_ns = clock()
                    self._pending += source.read_expirations()
                else:
                    other = True
            if other and not self._pending:
                return None

    def slack_ns(self) -> int:
        """Time until the next scheduled tick (negative when it is already due)."""
        if self.schedule is None:
            return 0
        return self.schedule.next_due_ns() - self._clock_ns()

    def stop(self) -> None:
        if self._loop is not None:
            self._loop.remove_reader(self._source.fileno())
        self._poll = None
        self._source.close()
