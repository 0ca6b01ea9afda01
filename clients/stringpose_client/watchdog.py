"""The staleness watchdog of a ``PoseSubscriber``: when a pose stream counts as stale, and the thread that reports it.

The rule (see ``subscriber``'s module docstring, "Freshness"): stale when no valid sample was received for
``stale_after_ns``, or when the core's liveliness token is gone. ``stale_locked`` computes it whenever it is read;
the thread only turns the fresh -> stale transition into one ``StaleEvent``. The state here (the last valid
sample, its arrival, the token, whether staleness was reported) is guarded by the subscriber's lock.
Standard library only.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .messages import PoseSample


@dataclass(frozen=True)
class StaleEvent:
    """Why the stream went stale.

    reason:        'no valid sample' | 'core gone' | 'closed'
    age_ms:        time since the last valid sample was received (None: none since start)
    last:          the last sample received (valid or not), for its flags; None if none
    """

    reason: str
    age_ms: float | None
    last: PoseSample | None


class StaleWatchdog:
    """Freshness state of one subscriber and its watchdog thread.

    lock:     the subscriber's lock (held by the callers of the ``*_locked`` methods; taken by the thread)
    stats:    the subscriber's counters (``stale_events`` is counted here)
    report:   called with the StaleEvent on the watchdog thread, outside the lock
    latest:   -> the last sample received, valid or not (for the event)
    The grace period for the first valid sample counts from this object's creation.
    """

    def __init__(self, stale_after_ns: int, lock: threading.Lock, stats: dict[str, int],
                 report: Callable[[StaleEvent], None], latest: Callable[[], PoseSample | None]) -> None:
        self.stale_after_ns = stale_after_ns
        self._lock = lock
        self._stats = stats
        self._report = report
        self._latest = latest
        self.started_ns = time.monotonic_ns()
        self.latest_valid: PoseSample | None = None
        self.valid_rx_ns = 0
        self.core_alive: bool | None = None  # the core's liveliness token: True present, False gone, None not seen
        self.reported = False
        self._closed = False
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="pose-watchdog", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ state (subscriber's threads)
    def fresh_locked(self, s: PoseSample, rx_ns: int) -> bool:
        """A fresh valid sample was received at ``rx_ns`` -> True when it ends a reported staleness (on_fresh)."""
        self.latest_valid = s
        self.valid_rx_ns = rx_ns
        if self.reported:
            self.reported = False
            return True
        return False

    def on_alive(self, zsample: Any) -> None:
        """Zenoh liveliness callback for the core's token: its disappearance wakes the thread at once."""
        import zenoh

        alive = zsample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self.core_alive = alive
        if not alive:
            self._wake.set()

    def stale_locked(self, now_ns: int, report: bool = False) -> bool:
        """Stale now? With ``report``: the watchdog's view, which gives a new subscriber stale_after_ms to
        receive its first valid sample before it reports (the property is stale until then)."""
        if self.core_alive is False:
            return True
        if self.latest_valid is None:
            return now_ns - self.started_ns > self.stale_after_ns if report else True
        return now_ns - self.valid_rx_ns > self.stale_after_ns

    def age_ms_locked(self) -> float | None:
        """Milliseconds since the last valid sample was received (None: none yet)."""
        if self.latest_valid is None:
            return None
        return (time.monotonic_ns() - self.valid_rx_ns) / 1e6

    def _event_locked(self) -> StaleEvent:
        reason = "core gone" if self.core_alive is False else "no valid sample"
        return StaleEvent(reason, self.age_ms_locked(), self._latest())

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        period_s = max(self.stale_after_ns / 4e9, 0.001)
        while not self._closed:
            self._wake.wait(period_s)
            self._wake.clear()
            if self._closed:
                return
            ev = None
            with self._lock:
                if not self.reported and self.stale_locked(time.monotonic_ns(), report=True):
                    self.reported = True
                    self._stats["stale_events"] += 1
                    ev = self._event_locked()
            if ev is not None:
                self._report(ev)

    def stop(self) -> None:
        """Ask the thread to end (it reports nothing more)."""
        self._closed = True
        self._wake.set()

    def join(self, timeout_s: float) -> None:
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout_s)
