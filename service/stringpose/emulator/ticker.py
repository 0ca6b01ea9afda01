"""A periodic tick for an asyncio loop, finer than asyncio's own timers.

asyncio's timers round to whole milliseconds (the selector's timeout; uvloop's clock has 1 ms resolution),
so a 1 kHz tick from ``call_later`` drifts and bunches. On Linux this uses a ``timerfd`` (CLOCK_MONOTONIC,
via ctypes: Python 3.11 has no ``os.timerfd_*``) registered with ``loop.add_reader``; the kernel counts
expirations, so a late wake-up reports how many periods passed. Elsewhere it falls back to ``call_at`` on an
absolute schedule.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import os
import time
from collections.abc import Callable

CLOCK_MONOTONIC = 1
TFD_NONBLOCK = 0o4000
TFD_CLOEXEC = 0o2000000


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc():
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        lib.timerfd_create  # noqa: B018 - probe
        return lib
    except (OSError, AttributeError):
        return None


class PeriodicTicker:
    """Calls ``callback(t_mono_ns, expirations)`` every ``period_ns`` on the running loop.

    ``expirations`` > 1 means periods were missed (the loop was busy); they are counted in ``missed``.
    ``t_mono_ns`` is read from ``clock_ns`` when the tick fires: the emulator passes its own clock, so its ticks
    and its board reads are stamped by one clock (the period itself is paced by CLOCK_MONOTONIC or the loop)."""

    def __init__(
        self, period_ns: int, callback: Callable[[int, int], None], *, clock_ns: Callable[[], int] = time.monotonic_ns
    ) -> None:
        if period_ns < 50_000:
            raise ValueError(f"tick period {period_ns} ns is too short (at least 50 us)")
        self.period_ns = period_ns
        self.callback = callback
        self.clock_ns = clock_ns
        self.ticks = 0
        self.missed = 0
        self.kind = "none"
        self._fd = -1
        self._loop: asyncio.AbstractEventLoop | None = None
        self._handle: asyncio.TimerHandle | None = None
        self._next = 0.0

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        lib = _libc()
        if lib is not None:
            fd = lib.timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
            if fd >= 0:
                sec, nsec = divmod(self.period_ns, 1_000_000_000)
                spec = _Itimerspec(_Timespec(sec, nsec), _Timespec(sec, nsec))
                if lib.timerfd_settime(fd, 0, ctypes.byref(spec), None) == 0:
                    self._fd = fd
                    self.kind = "timerfd"
                    self._loop.add_reader(fd, self._on_timerfd)
                    return
                os.close(fd)
        self.kind = "call_at"
        self._next = self._loop.time() + self.period_ns * 1e-9
        self._handle = self._loop.call_at(self._next, self._on_timer)

    def fileno(self) -> int:
        """The timerfd (readable when a tick is due), or -1 when the tick is not a timerfd."""
        return self._fd

    def _on_timerfd(self) -> None:
        try:
            n = int.from_bytes(os.read(self._fd, 8), "little")
        except BlockingIOError:
            return
        self._fire(n)

    def _on_timer(self) -> None:
        assert self._loop is not None
        now = self._loop.time()
        period = self.period_ns * 1e-9
        n = 1
        self._next += period
        if now > self._next:
            late = int((now - self._next) / period) + 1
            n += late
            self._next += late * period
        self._handle = self._loop.call_at(self._next, self._on_timer)
        self._fire(n)

    def _fire(self, n: int) -> None:
        self.ticks += 1
        if n > 1:
            self.missed += n - 1
        self.callback(self.clock_ns(), n)

    def stop(self) -> None:
        if self._fd >= 0 and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._fd)
            os.close(self._fd)
            self._fd = -1
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None
