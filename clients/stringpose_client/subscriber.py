"""Subscribing to a rig's poses: a callback, an async iterator, ``latest()``, and a staleness watchdog.

    from stringpose_client.subscriber import PoseSubscriber

    def on_stale(ev):                      # "no valid sample for 20 ms" (or the core went away)
        robot.hold()

    with PoseSubscriber("rig1", ["tcp/127.0.0.1:7447"], stale_after_ms=20, on_stale=on_stale) as sub:
        sub.wait_valid(timeout_s=5)
        while running:
            s = sub.latest_valid()         # None when stale: never an old pose passed off as fresh
            ...

    async for s in PoseSubscriber("rig1").stream():   # every live sample, in order (bounded queue)
        ...

    PoseSubscriber("rig1", on_sample=keep, on_recovered=keep_late,   # every published sample, exactly once:
                   on_lost=report)                                     # live, or recovered later (never fresh)

Only zenoh and msgpack are needed (no numpy, nothing of the service).

Freshness. A sample counts as fresh when it is ``valid`` and was *received* less than ``stale_after_ms`` ago
(this host's monotonic clock). With ``max_latency_ms`` a valid sample also has to be younger than that when it
arrives, by its own timestamp: ``t_mono_ns`` when ``same_host`` (publisher on this machine), else the wall
clock ``t_ns`` (needs synchronized clocks) -- so a backlog delivered late is not taken for fresh poses.
``stale`` is computed whenever it is read; the watchdog thread only delivers the transitions as callbacks:
``on_stale(StaleEvent)`` once when the stream goes stale (also when no valid sample arrives within
``stale_after_ms`` of starting, and at once when the core's liveliness token disappears), ``on_fresh(sample)``
when valid samples come back.

Order and freshness (the safety contract). Only samples newer than the last one accepted -- higher ``seq`` and
later ``t_mono_ns`` from the same core, or a restarted core's (lower seq, later wall clock) -- reach ``latest()``,
``latest_valid()``, the watchdog, ``on_sample`` and ``stream()``: that path never goes back in seq or in time. A
sample that arrives older than that (a duplicate, out of order) is counted in ``stats['out_of_order']`` and is
never "latest".

Every sample (recovery). Samples can go missing between the core and this process: the core publishes with
congestion control DROP (a slow subscriber never stalls it), so when this process or its link stalls Zenoh drops
them at the core. With ``on_recovered`` (or ``recover=True``) each gap in ``seq`` is fetched from the core's pose
history (``stringpose/<rig>/pose/history``, the last 10 s by default) on a recovery thread, and every sample got
back is given -- once, late, never as fresh -- to ``on_recovered(sample)``; it never touches ``latest()`` or the
watchdog. ``on_sample`` + ``on_recovered`` together see each published seq exactly once. Seqs the core never
published (ticks it skipped) count as ``stats['skipped']``; seqs it could not give back (too old, no history
reply) as ``stats['lost']`` and go to ``on_lost(Lost)`` -- never silently.

Threads. ``on_sample``, ``on_fresh`` run on Zenoh's receive thread, ``on_stale`` on the watchdog thread,
``on_recovered``/``on_lost`` on the recovery thread (so ``on_sample`` and ``on_recovered`` may run at the same
time): keep them short (hand work to your own thread or loop). A callback that raises is counted
(``stats['callback_errors']``) and does not stop the subscriber.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Any

from .messages import DecodeError, Keys, PoseSample, decode_pose
from .recovery import GAP, OLD, RESTART, Lost, Recovery, SeqJudge
from .session import DEFAULT_ENDPOINT, open_session_retrying
from .watchdog import StaleEvent, StaleWatchdog

_STAT_KEYS = ("received", "valid", "decode_errors", "seq_gaps", "missed", "too_old", "stale_events",
              "callback_errors", "out_of_order", "restarts")


class PoseStream:
    """An async iterator over samples (see ``PoseSubscriber.stream``). Bounded: when the consumer falls behind by
    ``maxsize`` samples the oldest are dropped and counted in ``dropped`` (a seq gap shows where)."""

    def __init__(self, sub: PoseSubscriber, loop: asyncio.AbstractEventLoop, maxsize: int, valid_only: bool) -> None:
        self._sub = sub
        self._loop = loop
        self._q: asyncio.Queue[PoseSample | None] = asyncio.Queue()
        self._maxsize = maxsize
        self.valid_only = valid_only
        self.dropped = 0
        self._closed = False

    def _push(self, s: PoseSample) -> None:  # loop thread
        q = self._q
        if q.qsize() >= self._maxsize:
            with contextlib.suppress(asyncio.QueueEmpty):
                q.get_nowait()
                self.dropped += 1
        q.put_nowait(s)

    def _offer(self, s: PoseSample) -> None:  # zenoh thread
        if self._closed or (self.valid_only and not s.valid):
            return
        try:
            self._loop.call_soon_threadsafe(self._push, s)
        except RuntimeError:  # the loop is closed
            self._closed = True

    def __aiter__(self) -> PoseStream:
        return self

    async def __anext__(self) -> PoseSample:
        if self._closed and self._q.empty():
            raise StopAsyncIteration
        s = await self._q.get()
        if s is None:
            self._closed = True
            raise StopAsyncIteration
        return s

    def close(self) -> None:
        """End the iteration (pending samples are still delivered first)."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._q.put_nowait, None)
        self._sub._streams.discard(self)


class PoseSubscriber:
    """Poses of rig ``rig`` from Zenoh (key ``stringpose/<rig>/pose``), with a staleness watchdog.

    rig, connect, mode, listen, config_file: where to find the core (see session.open_session); or ``session``,
        an open zenoh.Session to use (not closed by this object)
    on_sample(sample):   every decoded sample, valid or not (Zenoh thread)
    stale_after_ms:      no valid sample received for this long -> stale
    on_stale(StaleEvent), on_fresh(sample): transitions (see module docstring)
    max_latency_ms, same_host: optional age limit on a sample's own timestamp at arrival
    watch_liveliness:    treat the disappearance of the core's token (``/alive``) as stale at once
    open_timeout_s:      keep trying to reach ``connect`` this long (a client session needs its peer up)
    on_recovered(sample): samples that were missing, recovered from the core's history (late: never fresh;
                         recovery thread); on_lost(Lost): runs of seqs that could not be recovered
    recover:             fetch gaps from the core's history (default: when on_recovered or on_lost is given)
    recovery_timeout_s:  of each history query
    The staleness rule and its thread: ``watchdog.StaleWatchdog``.
    """

    def __init__(
        self,
        rig: str = "rig1",
        connect: Sequence[str] = (DEFAULT_ENDPOINT,),
        *,
        mode: str = "client",
        listen: Sequence[str] = (),
        config_file: str | None = None,
        session: Any = None,
        on_sample: Callable[[PoseSample], None] | None = None,
        stale_after_ms: float = 20.0,
        on_stale: Callable[[StaleEvent], None] | None = None,
        on_fresh: Callable[[PoseSample], None] | None = None,
        max_latency_ms: float | None = None,
        same_host: bool = False,
        watch_liveliness: bool = True,
        open_timeout_s: float = 10.0,
        on_recovered: Callable[[PoseSample], None] | None = None,
        on_lost: Callable[[Lost], None] | None = None,
        recover: bool | None = None,
        recovery_timeout_s: float = 3.0,
    ) -> None:
        if not stale_after_ms > 0:
            raise ValueError(f"stale_after_ms must be > 0, got {stale_after_ms!r}")
        if max_latency_ms is not None and not max_latency_ms > 0:
            raise ValueError(f"max_latency_ms must be > 0 or None, got {max_latency_ms!r}")
        self.keys = Keys(rig)
        self.stale_after_ns = int(stale_after_ms * 1e6)
        self.max_latency_ns = None if max_latency_ms is None else int(max_latency_ms * 1e6)
        self.same_host = same_host
        self.on_sample = on_sample
        self.on_stale = on_stale
        self.on_fresh = on_fresh
        self.on_recovered = on_recovered
        self.on_lost = on_lost
        self._lock = threading.Lock()
        self._stats = dict.fromkeys(_STAT_KEYS, 0)
        self._latest: PoseSample | None = None
        self._latest_rx_ns = 0
        self._watchdog = StaleWatchdog(self.stale_after_ns, self._lock, self._stats, self._report_stale, self.latest)
        self._streams: set[PoseStream] = set()
        self._valid_event = threading.Event()
        self._closed = False
        self._judge = SeqJudge()
        self._recovery: Recovery | None = None
        self._declared: list[Any] = []
        self._own_session = session is None
        if session is None:
            session = open_session_retrying(mode, connect, listen, config_file, open_timeout_s)
        self.session = session
        if recover is None:
            recover = on_recovered is not None or on_lost is not None
        self._declare(recover, watch_liveliness, recovery_timeout_s)
        self._watchdog.start()

    def _declare(self, recover: bool, watch_liveliness: bool, recovery_timeout_s: float) -> None:
        """The recovery, the pose subscriber and the liveliness subscriber; on failure closes and raises."""
        try:
            if recover:
                self._recovery = Recovery(self.session, self.keys.pose_history, self._deliver_recovered, self._lost,
                                          timeout_s=recovery_timeout_s)  # fmt: skip
            self._declared.append(self.session.declare_subscriber(self.keys.pose, self._on_pose))
            if watch_liveliness:
                self._declared.append(self.session.liveliness().declare_subscriber(
                    self.keys.alive, self._watchdog.on_alive, history=True))
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------ zenoh threads
    def _on_pose(self, zsample: Any) -> None:
        rx = time.monotonic_ns()
        try:
            s = decode_pose(zsample.payload.to_bytes())
        except DecodeError:
            self._stats["decode_errors"] += 1
            return
        st = self._stats
        fresh_valid = s.valid
        if fresh_valid and self.max_latency_ns is not None:
            age = (rx - s.t_mono_ns) if self.same_host else (time.time_ns() - s.t_ns)
            if age > self.max_latency_ns:
                fresh_valid = False
                st["too_old"] += 1
        came_back = False
        rec = self._recovery
        with self._lock:
            st["received"] += 1
            last_seq = self._judge.last_seq
            verdict = self._judge.judge(s.seq, s.t_ns, s.t_mono_ns)
            if verdict == OLD:
                st["out_of_order"] += 1
            else:
                if verdict == GAP:
                    st["seq_gaps"] += 1
                    st["missed"] += s.seq - last_seq - 1
                elif verdict == RESTART:
                    st["restarts"] += 1
                self._latest = s
                self._latest_rx_ns = rx
                if fresh_valid:
                    st["valid"] += 1
                    came_back = self._watchdog.fresh_locked(s, rx)
        if verdict == OLD:  # never "latest", never fresh; may be one that recovery is waiting for
            if rec is not None:
                rec.late(zsample.payload.to_bytes(), s)
            return
        if rec is not None:
            if verdict == GAP:
                rec.missing(last_seq + 1, s.seq - 1)
            elif verdict == RESTART:
                rec.reset("core restarted")
        if fresh_valid:
            self._valid_event.set()
        self._call(self.on_sample, s)
        for stream in tuple(self._streams):
            stream._offer(s)
        if came_back:
            self._call(self.on_fresh, s)

    def _deliver_recovered(self, payload: bytes, s: PoseSample) -> None:  # recovery thread
        self._call(self.on_recovered, s)

    def _lost(self, ev: Lost) -> None:  # recovery thread
        self._call(self.on_lost, ev)

    def _report_stale(self, ev: StaleEvent) -> None:  # watchdog thread
        self._call(self.on_stale, ev)

    def _call(self, fn: Callable | None, arg: Any) -> None:
        if fn is None:
            return
        try:
            fn(arg)
        except Exception:
            self._stats["callback_errors"] += 1

    # ------------------------------------------------------------------ API
    @property
    def stale(self) -> bool:
        """True when no valid sample was received within ``stale_after_ms`` (or the core's token is gone)."""
        with self._lock:
            return self._watchdog.stale_locked(time.monotonic_ns())

    @property
    def core_alive(self) -> bool | None:
        """The core's liveliness token: True present, False gone, None not seen yet."""
        return self._watchdog.core_alive

    def latest(self) -> PoseSample | None:
        """The most recent sample received, valid or not (check ``.valid`` and ``.flags``)."""
        return self._latest

    def latest_valid(self) -> PoseSample | None:
        """The most recent valid sample if the stream is fresh, else None (never a stale pose)."""
        with self._lock:
            if self._watchdog.stale_locked(time.monotonic_ns()):
                return None
            return self._watchdog.latest_valid

    def age_ms(self) -> float | None:
        """Milliseconds since the last valid sample was received (None: none yet)."""
        with self._lock:
            return self._watchdog.age_ms_locked()

    def wait_valid(self, timeout_s: float = 5.0) -> PoseSample:
        """Block until a fresh valid sample is there; TimeoutError says what was last seen."""
        deadline = time.monotonic() + timeout_s
        while True:
            s = self.latest_valid()
            if s is not None:
                return s
            left = deadline - time.monotonic()
            if left <= 0:
                last = self._latest
                what = "no sample at all" if last is None else f"last sample seq {last.seq} flags {last.flags}"
                raise TimeoutError(
                    f"no valid pose from rig {self.keys.rig!r} within {timeout_s} s ({what}); is the core running, "
                    "homed, and is the board answering?"
                )
            self._valid_event.clear()
            self._valid_event.wait(min(left, 0.05))

    @property
    def stats(self) -> dict[str, int]:
        """received, valid, decode_errors, seq_gaps, missed (seqs between gaps), too_old, stale_events,
        out_of_order, restarts; with recovery also recovered, skipped (ticks the core never published), lost
        (published, not recovered), pending (gaps not resolved yet), history_queries, history_failed."""
        with self._lock:
            st = dict(self._stats)
        rec = self._recovery
        if rec is not None:
            r = rec.stats
            st.update(recovered=r["recovered"], skipped=r["skipped"], lost=r["lost"], pending=rec.pending,
                      history_queries=r["queries"], history_failed=r["failed_queries"])  # fmt: skip
            st["callback_errors"] += r["callback_errors"]
        return st

    def wait_recovered(self, timeout_s: float = 5.0) -> bool:
        """Block until every gap seen so far is resolved (recovered, skipped or lost); False on timeout or when
        recovery is off."""
        return self._recovery.wait_idle(timeout_s) if self._recovery is not None else False

    def stream(self, maxsize: int = 1024, valid_only: bool = False) -> PoseStream:
        """An async iterator of samples for the running event loop (call from a coroutine)."""
        s = PoseStream(self, asyncio.get_running_loop(), maxsize, valid_only)
        self._streams.add(s)
        return s

    def __aiter__(self) -> AsyncIterator[PoseSample]:
        return self.stream()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._watchdog.stop()
        for st in tuple(self._streams):
            st.close()
        for d in reversed(getattr(self, "_declared", [])):
            with contextlib.suppress(Exception):
                d.undeclare()
        if getattr(self, "_recovery", None) is not None:
            self._recovery.close()
        if self._own_session:
            with contextlib.suppress(Exception):
                self.session.close()
        self._watchdog.join(1.0)

    def __enter__(self) -> PoseSubscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    async def __aenter__(self) -> PoseSubscriber:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await asyncio.to_thread(self.close)


