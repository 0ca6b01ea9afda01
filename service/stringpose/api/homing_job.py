"""The homing job and the resync of a saved homing after a core restart.

Homing waits for every string's first index pulse, from the board's index latches (the latch extension) or, on a
stock board, from the core's watch of the live I bit (``index_watch`` in the counters reply: each first pulse's
centre, the index count, with its uncertainty); either way ``offset = first index (absolute) - count at the
index``. The offsets go to the core and are saved (``homing.HomingStateFile``) with the board's fingerprint and
the reset sentinel, so that a restarted core gets them back only when the board provably kept its counters.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any

import numpy as np

from stringpose_client.messages import HomingCommand

from .context import RigContext
from .errors import CoreRefused, JobFailed
from .homing import HomingState, board_identity, board_reset_reason, latches_of, offsets_from_latches
from .jobs import Job
from .models import HomingRequest
from .positioning import guarded

log = logging.getLogger("stringpose.api")
QUIET_S = 0.5  # the index pulses seen must stay unchanged this long before the job takes them


async def latches_retry(svc: RigContext, epoch: int, what: str, attempts: int = 10):
    """(counters reply, latches or None): a latch read that failed once is retried a few times (not on a stock
    board, which has none)."""
    for _ in range(attempts):
        reply = await guarded(svc.link, epoch, svc.counters(), what)
        lat = latches_of(reply)
        if lat is not None or reply.get("index_source") == "live":
            return reply, lat
        await asyncio.sleep(svc.poll_s)
    return reply, None


class HomingJob:
    """One homing run: enter homing mode, watch the index pulses (running the emulated gesture beside it), send
    the offsets, leave homing mode and save the homing. Homing mode is always left, even on failure."""

    def __init__(self, svc: RigContext, job: Job, req: HomingRequest) -> None:
        self.svc, self.job, self.req = svc, job, req
        self.link, self.enc = svc.link, svc.settings.rig.encoder
        self.n = len(self.enc.first_index_mm)  # the rig's strings: six, or seven or eight (one first index each)
        self.gesture_task: asyncio.Task | None = None
        self.gestures = 0  # emulated gestures started
        self.gesture = False  # the last gesture finished and reported it moved the strings
        self.live = False  # a stock board: index pulses from the live I bit, not latches
        self.reply: dict[str, Any] = {}
        self.strings: list[dict] = []

    async def run(self) -> dict[str, Any]:
        epoch = self.svc.require_core()
        observe = await self._observer(epoch)
        entered_reply = await guarded(
            self.link, epoch, self.svc.command(HomingCommand("enter")), "entering homing mode"
        )
        marker = entered_reply.get("reset_sentinel") if isinstance(entered_reply, dict) else None
        entered = True
        try:
            if self.req.gesture:  # the gesture (emulator only) runs beside the polling: progress shows each string
                self._start_gesture()
                await asyncio.sleep(0)
            await self._wait_for_pulses(epoch, observe)
            offsets, index_counts = self._offsets(observe)
            await self._send_offsets(epoch, offsets, marker)
            await guarded(self.link, epoch, self.svc.command(HomingCommand("leave")), "leaving homing mode")
            entered = False
            return await self._save(epoch, observe, offsets, index_counts, marker)
        finally:
            if self.gesture_task is not None and not self.gesture_task.done():
                self.gesture_task.cancel()
                await asyncio.gather(self.gesture_task, return_exceptions=True)
            if entered:
                with contextlib.suppress(Exception):
                    await self.svc.command(HomingCommand("leave"), timeout_s=1.0)

    async def _observer(self, epoch: int):
        before, latches0 = await latches_retry(self.svc, epoch, "reading the latches before homing")
        self.live = latches0 is None and before.get("index_source") == "live"
        if latches0 is None and not self.live:
            why = before.get("latches_error") or "the counters reply has no latch_counter/latched_counts"
            raise JobFailed(f"the core cannot read the index latches ({why}); homing needs them")
        seen = len(latches0[0]) if latches0 is not None else len(before.get("counts") or [])
        if seen not in (0, self.n):
            raise JobFailed(f"the core reads {seen} strings; rig.encoder.first_index_mm gives {self.n}: the core "
                            "and the API disagree about the rig")  # fmt: skip
        return _LiveIndexObserver(self.n) if self.live else _LatchObserver(latches0[0])

    def _start_gesture(self) -> None:
        self.gesture_task = asyncio.ensure_future(self.svc.positioner.homing_gesture())
        self.gestures += 1
        self.gesture = False

    def _gesture_running(self) -> bool:
        """Whether the gesture still runs; a finished one's outcome is taken (its failure fails the job)."""
        task = self.gesture_task
        if task is None:
            return False
        if not task.done():
            return True
        exc = task.exception()
        if exc is not None:
            raise JobFailed(f"the positioner's homing gesture failed: {exc}")
        self.gesture = bool(task.result())
        return False

    def _hint(self) -> str:
        if self.req.gesture and getattr(self.svc.positioner, "name", "") not in ("ur", "none"):
            return "the emulated rig is performing the homing gesture"
        return "draw each string back towards its encoder body past its first index pulse, then let it out"

    async def _wait_for_pulses(self, epoch: int, observe) -> None:
        """Poll the counters until every string passed its first pulse, the pulses stay unchanged for QUIET_S, no
        index is live and no gesture runs; a stock board's gesture is repeated while a string was missed."""
        poll_s, hint = self.svc.poll_s, self._hint()
        deadline = time.monotonic() + self.req.timeout_s
        last_change, prev_key = time.monotonic(), None
        while True:
            reply = await guarded(self.link, epoch, self.svc.counters(), "homing")
            obs = observe(reply)
            if obs is None:
                await asyncio.sleep(poll_s)
                continue
            done, key, self.strings = obs
            self.reply = reply
            gesture_running = self._gesture_running()
            if key != prev_key:
                last_change, prev_key = time.monotonic(), key
            n_done = int(sum(done))
            n = self.n
            self.job.progress(
                n_done, n, f"{n_done} of {n} strings passed their first index pulse; {hint}", strings=self.strings
            )
            quiet = time.monotonic() - last_change >= QUIET_S
            if all(done) and quiet and not any(reply.get("index_live") or [False] * n) and not gesture_running:
                return
            if quiet and not gesture_running and self._may_repeat_gesture():
                self._repeat_gesture(done)
                await asyncio.sleep(poll_s)
                continue
            if time.monotonic() > deadline:
                raise self._timed_out(done, observe)
            await asyncio.sleep(poll_s)

    def _may_repeat_gesture(self) -> bool:
        return self.live and self.gesture and self.gestures < self.svc.live_gesture_attempts

    def _repeat_gesture(self, done: list[bool]) -> None:
        # A stock board sees a pulse only if a reading falls inside it (5 counts, ~3 ms at 30 mm/s): a host that
        # stalls the core that long can miss it on both passes. Latches never miss one; here the emulated gesture
        # is simply repeated (the watch keeps what it has seen).
        missing = [i + 1 for i in range(self.n) if not done[i]]
        log.warning("homing (live I bit): string(s) %s not seen after gesture %d; repeating it", missing, self.gestures)
        self._start_gesture()

    def _timed_out(self, done: list[bool], observe) -> JobFailed:
        missing = [i + 1 for i in range(self.n) if not done[i]]
        coarse = observe.coarse_text() if self.live else ""
        if coarse:
            return JobFailed(coarse)
        t = self.req.timeout_s
        if missing:
            return JobFailed(
                f"homing timed out after {t:g} s: string(s) {missing} never passed their "
                "first index pulse; draw them back towards the encoder body and run homing again"
            )
        return JobFailed(
            f"homing timed out after {t:g} s: every string latched but the index pulses kept "
            "changing (strings still moving?); hold the helmet still and run homing again"
        )

    def _offsets(self, observe) -> tuple[np.ndarray, np.ndarray]:
        index_counts = observe.index_counts(self.reply)  # (n,) int64 board (leg) counts at the first index pulses
        return offsets_from_latches(index_counts, self.enc), index_counts

    async def _send_offsets(self, epoch: int, offsets: np.ndarray, marker: Any) -> None:
        cmd = HomingCommand("set_offsets", [int(v) for v in offsets], None if marker is None else int(marker))
        await guarded(self.link, epoch, self.svc.command(cmd), "sending the offsets")

    async def _save(self, epoch, observe, offsets: np.ndarray, index_counts: np.ndarray, marker) -> dict[str, Any]:
        """Save the homing with the board's fingerprint; the job's result."""
        # the reset sentinel proves the board's counters over a core restart, latch board or stock; without one a
        # stock board has no latches to fingerprint it with, and a core restart will not trust this homing
        after, lat_after = await latches_retry(self.svc, epoch, "reading the latches after homing")
        state = HomingState(
            offsets_counts=tuple(int(v) for v in offsets),
            homed_ns=time.time_ns(),
            board=board_identity(after),
            latch_counter=None if lat_after is None else tuple(int(v) for v in lat_after[0]),
            latched_counts=None if lat_after is None else tuple(int(v) for v in lat_after[1]),
            job_id=self.job.id,
            reset_sentinel=None if marker is None else int(marker),
        )
        self.svc.homing_file.save(state)
        counts = after.get("counts") or [0] * self.n
        enc = self.enc
        readings = [(int(c) + int(o) + 0.5) / enc.counts_per_mm for c, o in zip(counts, offsets, strict=True)]
        self.job.progress(self.n, self.n, "homed", strings=self.strings)
        return {
            "offsets_counts": [int(v) for v in offsets],
            "latched_counts": [int(v) for v in index_counts],
            "first_index_mm": list(enc.first_index_mm),
            "readings_mm": readings,
            "gesture": self.gesture,
            "board": state.board,
            "index_source": "live" if self.live else "latch",
            "gestures": self.gestures,
            **observe.result_extra(self.reply),
        }


# ---------------------------------------------------------------------- resync after a core (re)start
async def resync_saved_homing(svc: RigContext) -> str:
    """Re-send the saved homing to a freshly started core when the board provably kept its counters (its reset
    sentinel, else its latch fingerprint); drop it when the board was reset; keep it unsent when nothing is proven
    either way. Returns what was done, for ``/status``."""
    saved = svc.homing_file.load()
    if saved is None:
        return "no saved homing"
    epoch = svc.link.core_epoch
    deadline = time.monotonic() + 15.0
    while True:  # a freshly started core identifies the board first; latches read only on a live link
        reply = await guarded(svc.link, epoch, svc.counters(), "waiting for the core's board link")
        if reply.get("board_link", "ok") == "ok" or time.monotonic() > deadline:
            break
        await asyncio.sleep(0.1)
    reply, lat = await latches_retry(svc, epoch, "reading the latches after a core start")
    if reply.get("homed"):
        if list(reply.get("offsets_counts") or []) == list(saved.offsets_counts):
            return "core already homed with the saved offsets"
        return "core already homed (with other offsets); saved homing left alone"
    if saved.reset_sentinel is not None:
        return await _resend_with_sentinel(svc, saved)
    info = reply.get("board_info") or {}
    if lat is None and info.get("has_index_latch", True) and saved.latch_counter is not None:
        # a latch board whose latches did not read just now: nothing is proven either way; keep the saved
        # homing (not sent) rather than lose it to a transient failure
        why = reply.get("latches_error") or "no latch fields in the counters reply"
        return (
            f"saved homing kept but NOT re-sent: the index latches could not be read to verify the board ({why}); "
            "restart the core to retry, or home again"
        )
    reason = board_reset_reason(saved, reply, svc.settings.rig.encoder)
    if reason is not None:
        svc.homing_file.drop()
        log.warning("saved homing dropped: %s", reason)
        return f"saved homing dropped: {reason}; home again (POST /api/v1/homing)"
    await svc.command(HomingCommand("set_offsets", list(saved.offsets_counts)))
    return "saved homing offsets re-sent (the board kept its counters)"


async def _resend_with_sentinel(svc: RigContext, saved: HomingState) -> str:
    # the core checks the board still holds the marker armed when homing began, before it takes the offsets
    try:
        await svc.command(HomingCommand("set_offsets", list(saved.offsets_counts), saved.reset_sentinel))
    except CoreRefused as exc:
        if str(exc).rstrip().endswith("-- retry"):  # the board did not answer: nothing proven either way
            return f"saved homing kept but NOT re-sent: {exc}; restart the core to retry, or home again"
        svc.homing_file.drop()
        log.warning("saved homing dropped: %s", exc)
        return f"saved homing dropped: {exc}; home again (POST /api/v1/homing)"
    return "saved homing offsets re-sent (the board still holds its reset sentinel)"


# ---------------------------------------------------------------------- homing observers (one counters reply each)
class _LatchObserver:
    """Index pulses from the latch extension: a string is done once its latch counter moved since the start."""

    def __init__(self, lc0: np.ndarray) -> None:
        self.lc0 = np.asarray(lc0, dtype=np.int64)
        self.misses = 0
        self.lv: np.ndarray | None = None

    def __call__(self, reply: dict[str, Any]) -> tuple[list[bool], Any, list[dict]] | None:
        lat = latches_of(reply)
        if lat is None:  # a latch read can fail now and then (a lost datagram): tolerate a few in a row
            self.misses += 1
            if self.misses > 20:
                why = reply.get("latches_error") or "no latch fields in the counters reply"
                raise JobFailed(f"the core stopped reporting index latches during homing ({why})")
            return None
        self.misses = 0
        lc, lv = lat
        self.lv = lv
        latched = lc != self.lc0
        n = len(lc)
        live = reply.get("index_live") or [False] * n
        strings = [
            {
                "leg": i + 1,
                "latched": bool(latched[i]),
                "index_edges": int((lc[i] - self.lc0[i]) % 256),
                "latched_count": int(lv[i]) if latched[i] else None,
                "index_live": bool(live[i]),
            }
            for i in range(n)
        ]
        return [bool(v) for v in latched], tuple(int(v) for v in lc), strings

    def index_counts(self, reply: dict[str, Any]) -> np.ndarray:
        assert self.lv is not None
        return np.asarray(self.lv, dtype=np.int64)

    def result_extra(self, reply: dict[str, Any]) -> dict[str, Any]:
        return {}


class _LiveIndexObserver:
    """Index pulses from the core's watch of the live I bit (a stock board): a string is done once its first pulse
    was passed through (both edges bracketed, ``fpga.index_watch``); the index count is the pulse's centre."""

    max_uncertainty_counts = 2.0  # 1/30 mm: coarser means the string moved faster than a pulse width per read

    def __init__(self, n: int = 6) -> None:
        self.n = n
        self.legs: list[dict | None] = [None] * n

    def _legs(self, reply: dict[str, Any]) -> list[dict | None] | None:
        w = reply.get("index_watch")
        legs = w.get("legs") if isinstance(w, dict) else None
        if not isinstance(legs, list) or len(legs) != self.n:
            return None
        return [e if isinstance(e, dict) else None for e in legs]

    def __call__(self, reply: dict[str, Any]) -> tuple[list[bool], Any, list[dict]] | None:
        legs = self._legs(reply)
        if legs is None:
            raise JobFailed(
                "the core reports no index_watch (live I bit) in its counters reply: a core too old "
                "for stock-board homing; update the core"
            )
        self.legs = legs
        # done: passed through the pulse, its centre known well enough (a coarse one waits for more readings:
        # the way back up, a repeated gesture)
        done = [
            bool(e is not None and e.get("complete") and e["uncertainty_counts"] <= self.max_uncertainty_counts)
            for e in legs
        ]
        live = reply.get("index_live") or [False] * self.n
        strings = []
        for i, e in enumerate(legs):
            e = e or {}
            strings.append(
                {
                    "leg": i + 1,
                    "latched": done[i],
                    "index_count": e.get("index_count"),
                    "uncertainty_counts": e.get("uncertainty_counts"),
                    "rise_count": e.get("rise_count"),
                    "rise_direction": e.get("rise_direction"),
                    "readings_high": e.get("readings_high", 0),
                    "index_live": bool(live[i]),
                }
            )
        key = tuple(
            (e or {}).get(k) for e in legs for k in ("index_count", "high_lo", "high_hi", "low_below", "low_above")
        )
        return done, key, strings

    def coarse_text(self) -> str:
        """Why the job cannot use the pulses seen ("" when none is too coarse)."""
        coarse = [
            f"{i + 1} (±{e['uncertainty_counts']:g} counts)"
            for i, e in enumerate(self.legs)
            if e is not None and e.get("complete") and e["uncertainty_counts"] > self.max_uncertainty_counts
        ]
        if not coarse:
            return ""
        return (
            f"the first index pulse of string(s) {', '.join(coarse)} was seen too coarsely (more than "
            f"±{self.max_uncertainty_counts:g} counts): the string moved past it too fast for the live I bit; "
            "draw the strings back more slowly (a few cm/s) and run homing again"
        )

    def index_counts(self, reply: dict[str, Any]) -> np.ndarray:
        coarse = self.coarse_text()
        if coarse:  # never reached through the job's loop (a coarse pulse is not done); kept as the last guard
            raise JobFailed(coarse)
        return np.floor(np.asarray([e["index_count"] for e in self.legs], dtype=float) + 0.5).astype(np.int64)

    def result_extra(self, reply: dict[str, Any]) -> dict[str, Any]:
        w = reply.get("index_watch") or {}
        return {
            "index_counts": [e["index_count"] for e in self.legs],
            # the pulse centre's uncertainty plus the rounding to a whole count
            "offset_uncertainty_counts": [e["uncertainty_counts"] + 0.5 for e in self.legs],
            "index_watch": {k: w.get(k) for k in ("readings", "extra_reads", "extra_failed", "inconsistent")},
        }
