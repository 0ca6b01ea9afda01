"""Ordering of live samples, and recovery of the ones lost on the way from the core's pose history.

Two parts, used by PoseSubscriber and Recorder:

* :class:`SeqJudge` (pure, no threads) decides for each sample that arrives live whether it is newer than the
  last one accepted -- same core: higher ``seq`` and later ``t_mono_ns`` -- or a restarted core (lower ``seq``
  but a later wall-clock ``t_ns``), or old (a duplicate or an out-of-order arrival: never "latest", never fresh).
  A jump in ``seq`` is a gap: samples the core skipped (its loop overran: no sample was published) or samples lost
  between the core and this process (Zenoh drops them at the core's transmit queue when this link cannot take
  them -- the core publishes with congestion control DROP so that a slow subscriber never stalls it).
* :class:`Recovery` asks the core for each gap (``stringpose/<rig>/pose/history``, see the service's
  ``core/history.py``) on its own thread and hands every sample it gets back -- exactly once, marked recovered --
  to ``deliver(payload, sample)``. A seq the core says it never published (a skipped tick) is counted as
  ``skipped``; a seq it no longer keeps, or when no history answers (an older core, an ACL that denies
  ``pose/history``, a timeout), is counted as ``lost`` and reported to ``on_lost(Lost)``: never silent.

Safety: a recovered sample is late by construction (it was published before newer samples already received).
It must never be taken for a fresh pose: PoseSubscriber gives it only to ``on_recovered`` (and a Recorder writes it
as a recovered frame), never to ``latest()``/``latest_valid()``/the watchdog/``on_sample``/``stream()``.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack
import zenoh

from .messages import DecodeError, PoseSample, decode_pose, encode_map

_QUERY_MAX = 50_000  # seqs per history query (the core answers at most 100 000)

# SeqJudge verdicts
FIRST = "first"  # the first sample seen: accepted
NEXT = "next"  # seq = last + 1: accepted
GAP = "gap"  # seq > last + 1: accepted; seqs last+1 .. seq-1 are missing
RESTART = "restart"  # a new core (seq went back, wall clock forward): accepted, a new stream
OLD = "old"  # not newer than the last accepted (duplicate, out of order, clock went back): rejected


class SeqJudge:
    """Judges live samples against the last accepted one (not thread-safe: call it under your own lock).

    Accepted (``FIRST``/``NEXT``/``GAP``/``RESTART``): seq and t_mono_ns both later than the last accepted sample's
    (same core), or -- a new core -- seq not later but the wall clock ``t_ns`` later. Anything else is ``OLD``:
    so the accepted stream never goes back in seq or in time within one core's run."""

    __slots__ = ("last_seq", "last_t_ns", "last_t_mono_ns")

    def __init__(self) -> None:
        self.last_seq: int | None = None
        self.last_t_ns = 0
        self.last_t_mono_ns = 0

    def judge(self, seq: int, t_ns: int, t_mono_ns: int) -> str:
        last = self.last_seq
        if last is None:
            verdict = FIRST
        elif seq > last and t_mono_ns > self.last_t_mono_ns:
            verdict = NEXT if seq == last + 1 else GAP
        elif t_ns > self.last_t_ns and (seq <= last or t_mono_ns <= self.last_t_mono_ns):
            verdict = RESTART  # seq restarted, or another host's monotonic clock: a new core run
        else:
            return OLD
        self.last_seq = seq
        self.last_t_ns = t_ns
        self.last_t_mono_ns = t_mono_ns
        return verdict


@dataclass(frozen=True)
class Lost:
    """Samples that were missing and could not be recovered.

    first_seq, last_seq: the run of seqs (inclusive); count: how many of them were lost (published, not recovered)
    reason: 'no longer kept by the core' | 'no history reply (...)' | 'gap longer than ...' | 'core restarted'"""

    first_seq: int
    last_seq: int
    count: int
    reason: str


class Recovery:
    """Fetches missing seq ranges from the core's pose history on a thread of its own.

    session, key:   a zenoh.Session and the history key (``Keys(rig).pose_history``)
    deliver(payload, sample): a recovered sample (payload: the bytes the core published), at most once per seq,
                    on this object's thread
    on_lost(Lost):  runs of seqs that could not be recovered (this object's thread)
    delay_s:        wait this long after a gap before asking (gaps close together share one query)
    timeout_s:      of each history query; max_gap: a gap longer than this is asked only for its last max_gap
    attempts:       queries per gap while replies leave some of it uncovered (then those seqs are lost)
    backoff_s:      after a query nothing answered, gaps are reported lost without asking for this long
    """

    def __init__(
        self,
        session: Any,
        key: str,
        deliver: Callable[[bytes, PoseSample], None],
        on_lost: Callable[[Lost], None] | None = None,
        *,
        delay_s: float = 0.02,
        timeout_s: float = 3.0,
        max_gap: int = 20_000,
        attempts: int = 3,
        backoff_s: float = 10.0,
    ) -> None:
        self.session = session
        self.key = key
        self.deliver = deliver
        self.on_lost = on_lost
        self.delay_s = float(delay_s)
        self.timeout_s = float(timeout_s)
        self.max_gap = int(max_gap)
        self.attempts = max(1, int(attempts))
        self.backoff_s = float(backoff_s)
        self._down_until = 0.0
        self._down_error = ""
        self._lock = threading.Lock()
        self._wanted: set[int] = set()
        self._ranges: deque[tuple[int, int, int]] = deque()
        self._gen = 0
        self._closed = False
        self._wake = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self.stats = {"requested": 0, "recovered": 0, "skipped": 0, "lost": 0, "duplicates": 0, "queries": 0,
                      "failed_queries": 0, "callback_errors": 0}  # fmt: skip
        self._thread = threading.Thread(target=self._run, name="pose-recovery", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ producer side (any thread)
    def missing(self, first: int, last: int) -> None:
        """Seqs ``first..last`` did not arrive; fetch them (never blocks)."""
        if last < first:
            return
        lost = None
        with self._lock:
            n = last - first + 1
            self.stats["requested"] += n
            if n > self.max_gap:
                cut = first + (n - self.max_gap)
                self.stats["lost"] += cut - first
                lost = Lost(first, cut - 1, cut - first, f"gap longer than {self.max_gap} samples: not asked for")
                first = cut
            self._wanted.update(range(first, last + 1))
            self._ranges.append((first, last, self._gen))
            self._idle.clear()
        self._wake.set()
        if lost is not None:
            self._report([lost])

    def late(self, payload: bytes, sample: PoseSample) -> bool:
        """A live arrival older than the last accepted sample: delivered as recovered if it is a missing one
        (True), else a duplicate (False, counted)."""
        return self._take(payload, sample, count_duplicate=True)

    def reset(self, reason: str = "core restarted") -> None:
        """The stream restarted (a new core): everything still missing is lost; pending answers are ignored."""
        with self._lock:
            self._gen += 1
            wanted = sorted(self._wanted)
            self._wanted.clear()
            self._ranges.clear()
            self.stats["lost"] += len(wanted)
        self._report(_runs(wanted, reason))

    @property
    def pending(self) -> int:
        """Seqs still missing and not resolved yet."""
        with self._lock:
            return len(self._wanted)

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until every gap so far is resolved (recovered, skipped or lost); False on timeout."""
        return self._idle.wait(timeout_s)

    def close(self) -> None:
        self._closed = True
        self._wake.set()
        if self._thread is not threading.current_thread():
            self._thread.join(self.timeout_s + 1.0)

    # ------------------------------------------------------------------ the recovery thread
    def _take(self, payload: bytes, sample: PoseSample, count_duplicate: bool = False) -> bool:
        with self._lock:
            if sample.seq not in self._wanted:
                if count_duplicate:
                    self.stats["duplicates"] += 1
                return False
            self._wanted.discard(sample.seq)
            self.stats["recovered"] += 1
        try:
            self.deliver(payload, sample)
        except Exception:
            self.stats["callback_errors"] += 1
        return True

    def _run(self) -> None:
        while not self._closed:
            self._wake.wait(0.5)
            if self._closed:
                return
            self._wake.clear()
            with self._lock:
                if not self._ranges:
                    if not self._wanted:
                        self._idle.set()
                    continue
            time.sleep(self.delay_s)  # let close gaps gather into one query
            with self._lock:
                ranges = list(self._ranges)
                self._ranges.clear()
            for first, last, gen in _merge(ranges):
                for a in range(first, last + 1, _QUERY_MAX):
                    if self._closed:
                        return
                    self._query(a, min(last, a + _QUERY_MAX - 1), gen)
            with self._lock:
                if not self._ranges and not self._wanted:
                    self._idle.set()
                elif self._ranges:
                    self._wake.set()

    def _query(self, first: int, last: int, gen: int) -> None:
        """Ask for ``first..last``; resolve each wanted seq: recovered, skipped (never published), lost (no longer
        kept); seqs no reply covered are asked again (``attempts``), then lost."""
        error = ""
        todo = [(first, last)]
        if time.monotonic() < self._down_until:
            error = self._down_error
        else:
            for attempt in range(self.attempts):
                uncovered: list[tuple[int, int]] = []
                any_covered = False
                for a, b in todo:
                    covered, err = self._ask(a, b, gen)
                    error = err or error
                    any_covered = any_covered or bool(covered)
                    uncovered += _holes(a, b, covered)
                todo = [(a, b) for a, b in uncovered if self._any_wanted(a, b)]
                if not todo or gen != self._gen or self._closed:
                    break
                if attempt == 0 and not any_covered:
                    # no history answers at all (an older core, an ACL denying pose/history, a timeout): do not
                    # wait for it again and again; gaps within the next backoff_s are reported lost at once
                    self._down_until = time.monotonic() + self.backoff_s
                    self._down_error = (error or f"none within {self.timeout_s:g} s") + "; not asked again for a while"
                    break
        lost: list[int] = []
        with self._lock:
            if gen != self._gen:
                return
            for a, b in todo:
                for s in range(a, b + 1):
                    if s in self._wanted:
                        self._wanted.discard(s)
                        lost.append(s)
            self.stats["lost"] += len(lost)
        if lost:
            self.stats["failed_queries"] += 1
        self._report(_runs(lost, f"no history reply ({error or 'none within ' + format(self.timeout_s, 'g') + ' s'})"))

    def _any_wanted(self, a: int, b: int) -> bool:
        with self._lock:
            return any(s in self._wanted for s in range(a, b + 1))

    def _ask(self, first: int, last: int, gen: int) -> tuple[list[tuple[int, int]], str]:
        """One history query; resolves what its replies say. Returns (seq ranges the replies covered, error)."""
        self.stats["queries"] += 1
        covered: list[tuple[int, int]] = []
        error = ""
        try:
            # consolidation NONE: the chunks all carry the same key; Zenoh's default would keep only one of them
            replies = self.session.get(self.key, payload=encode_map({"from": first, "to": last}),
                                       consolidation=zenoh.ConsolidationMode.NONE, timeout=self.timeout_s)  # fmt: skip
            for r in replies:
                if r.ok is None:
                    with contextlib.suppress(Exception):
                        error = str(msgpack.unpackb(r.err.payload.to_bytes()).get("error"))
                    continue
                try:
                    m = msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
                    a, b, fr = int(m["from"]), int(m["to"]), int(m["first_retained"])
                    samples, skipped = m["samples"], [int(q) for q in m["skipped"]]
                except Exception as exc:
                    error = f"malformed history reply ({type(exc).__name__})"
                    continue
                for p in samples:
                    try:
                        s = decode_pose(p)
                    except DecodeError:
                        continue
                    if a <= s.seq <= b and gen == self._gen:
                        self._take(bytes(p), s)
                lost: list[int] = []
                with self._lock:
                    if gen != self._gen:
                        continue
                    for q in skipped:
                        if a <= q <= b and q in self._wanted:
                            self._wanted.discard(q)
                            self.stats["skipped"] += 1  # the core never published it (a tick it skipped)
                    for q in range(a, min(b, fr - 1) + 1):  # below the window: overwritten
                        if q in self._wanted:
                            self._wanted.discard(q)
                            lost.append(q)
                    self.stats["lost"] += len(lost)
                self._report(_runs(lost, "no longer kept by the core"))
                covered.append((a, b))
        except Exception as exc:  # zenoh error, session closed
            error = f"{type(exc).__name__}: {exc}"
        return covered, error

    def _report(self, lost: list[Lost]) -> None:
        if self.on_lost is None:
            return
        for ev in lost:
            try:
                self.on_lost(ev)
            except Exception:
                self.stats["callback_errors"] += 1


def _merge(ranges: list[tuple[int, int, int]], span: int = 64) -> list[tuple[int, int, int]]:
    """Ranges of the same generation less than ``span`` seqs apart merged into one (one query), in order."""
    out: list[tuple[int, int, int]] = []
    for a, b, g in sorted(ranges, key=lambda r: (r[2], r[0])):
        if out and out[-1][2] == g and a <= out[-1][1] + span:
            pa, pb, _ = out[-1]
            out[-1] = (pa, max(pb, b), g)
        else:
            out.append((a, b, g))
    return out


def _holes(first: int, last: int, covered: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """The parts of ``first..last`` not in any of the ``covered`` ranges."""
    out: list[tuple[int, int]] = []
    at = first
    for a, b in sorted(covered):
        if a > at:
            out.append((at, min(a - 1, last)))
        at = max(at, b + 1)
        if at > last:
            break
    if at <= last:
        out.append((at, last))
    return out


def _runs(seqs: list[int], reason: str) -> list[Lost]:
    """Sorted seqs -> Lost runs of consecutive seqs."""
    out: list[Lost] = []
    start = prev = None
    for s in seqs:
        if start is None:
            start = prev = s
        elif s == prev + 1:
            prev = s
        else:
            out.append(Lost(start, prev, prev - start + 1, reason))
            start = prev = s
    if start is not None:
        out.append(Lost(start, prev, prev - start + 1, reason))
    return out
