"""The core process's event loop: pacing, the board link, publishing, commands, status.

One asyncio loop thread owns everything that changes per tick. Per tick, in order:

1. ``tick = await pacer.next_tick()``     (timerfd, absolute schedule; overruns skip, counted as missed)
2. ``block = await board.read_block()``   (awaited within the tick; a late reply is discarded by the client's
   tl check and never attributed to a later tick). While the board is not identified no read is made and the
   sample is flagged BOARD_TIMEOUT (or BOARD_ERROR for an incompatible board).
3. ``payload = acquisition.sample_from_block(tick, block)`` and ``publisher.put(payload)`` -- nothing else runs
   between the board's reply and the put.
4. Slack work: raw counts on ``/counts`` (when enabled or in homing mode), commands waiting to be applied (so a
   command always takes effect between two ticks), status when due, garbage collection when there is room.

The board link: the loop starts publishing at once; identification runs as a task beside the ticks (no reads
are made meanwhile, so the client is never used concurrently) and is retried until the board answers. A run of
failed reads longer than ``reconnect_after_ms`` drops the link back to "connecting" and re-identifies. When the
board was silent for longer than ``outage_unhome_ms``, or identifies differently, the homing offsets are cleared
(the board may have been power-cycled: its counters restarted) -- samples are NOT_HOMED until homed again.

Board resets and homing (the reset sentinel): a board power-cycled within a short outage comes back with every
counter restarted at 0 wherever the strings were. Near the power-up pose nothing in the counts tells, and the
old offsets would give valid poses millimetres off. So homing arms a reset sentinel: the client writes a random
marker into a spare encoder channel (no string on it) and checks it in every real-time block, which carries
every channel's ENC_DATA; a reset puts it back to the power-up value, and the client's ``on_reset`` clears the
offsets before that very reading becomes a sample. ``homing enter`` arms a fresh marker and returns it; the
control plane passes it back with ``set_offsets`` (refused if the board no longer reads it: it was reset during
homing), and saves it with the offsets so a restarted core verifies the board before trusting them.
``set_offsets`` without a marker arms a fresh one. Without an armed sentinel (``board.reset_sentinel`` off, or no
spare channel) a read outage longer than ``unverified_outage_unhome_ms`` clears the homing instead.

Commands arrive on Zenoh threads; a worker thread decodes and validates them (including building the new
calibration's FK), then hands a closure to the loop, which applies it between two ticks and replies.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import gc
import inspect
import json
import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stringpose_client.messages import ENCODING, Keys, Status, encode_map, encode_status

from ..fpga.client import BoardError
from ..fpga.index_watch import FirstIndexWatch
from ..kinematics.geometry import Geometry
from .acquisition import Acquisition, ActiveCalibration
from .board import Board, board_info_dict
from .commands import (
    CommandError,
    HomingRequest,
    activate_calibration_steps,
    apply_calibration,
    apply_homing,
    apply_tare,
    counts_state,
    decode_command,
    homing_state,
    parse_counters,
    parse_homing,
    parse_tare,
)
from .history import HistoryServer, PoseHistory
from .pacer import Pacer, Tick
from .stats import Histogram, Window

log = logging.getLogger("stringpose.core")


@dataclass
class CoreOptions:
    """Runtime options of the core (from the config tree and the command line)."""

    rig: str = "rig1"
    rate_hz: float = 1000.0
    status_rate_hz: float = 5.0
    publish_counts: bool = False
    range_mm: float = 200.0
    reconnect_after_ms: float = 100.0
    outage_unhome_ms: float = 1000.0
    unverified_outage_unhome_ms: float = 20.0
    identify_retry_ms: float = 200.0
    identify_timeout_ms: float = 20.0
    read_timeout_ms: float = 0.85  # the tick's read timeout: a reply handled later than this is stale
    identify_retries: int = 1
    realtime_priority: int | None = None
    cpu_affinity: list[int] | None = None
    gc_slack_fraction: float = 0.4
    stats_file: Path | None = None
    duration_s: float | None = None
    config_snapshot: dict[str, Any] = field(default_factory=dict)
    homing_extra_reads: int = 3  # stock board, homing mode: extra block reads per tick (slack) for the live I bit
    index_spacing_counts: int = 4000
    history_samples: int = 10_000  # published samples kept for recovery (pose/history queryable); 0: none


class Core:
    """The real-time core. ``await core.run()`` until ``core.stop()`` (or the duration) ends it."""

    def __init__(
        self,
        acquisition: Acquisition,
        board: Board,
        session: Any,
        options: CoreOptions,
        designed: Geometry,
        *,
        pacer_factory: Callable[[int], Pacer] | None = None,
    ) -> None:
        self.acq = acquisition
        self.board = board
        self.session = session
        self.opt = options
        self.designed = designed
        self.keys = Keys(options.rig)
        self.period_ns = int(round(1e9 / options.rate_hz))
        self._pacer_factory = pacer_factory or (lambda p: Pacer(p))
        self.pacer: Pacer | None = None
        self._stop = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._jobs: deque = deque()
        self._board_tasks: set[asyncio.Task] = set()
        self._stepped: list = []
        self._step_wait = 0
        self._cmd_queue: queue.Queue = queue.Queue()
        self._declared: list[Any] = []
        # board link
        self.link = "connecting"
        self.board_info: dict[str, Any] = {}
        self._identify_task: asyncio.Task | None = None
        self._next_identify_ns = 0
        self._fail_streak = 0
        self._last_ok_mono_ns = 0
        self.homing_lost_reason = ""
        self._identify_error = ""
        # stats
        self.lateness_win = Window()
        self.fk_win = Window()
        self.lateness_hist = Histogram()
        self.fk_hist = Histogram()
        self.work_hist = Histogram()  # board reply -> put returned
        self.tick_hist = Histogram()  # wake -> end of tick work
        self.resume_hist = Histogram()  # board reply -> the tick resumes after its await
        self.build_hist = Histogram()  # sample_from_block
        self.put_hist = Histogram()  # publisher.put
        self.rtt_hist = Histogram()  # read_block called -> reply arrived
        self.wake_hist = Histogram()  # scheduled -> the timerfd's reader callback ran (OS wake-up)
        self.hop_hist = Histogram()  # reader callback -> the tick resumed (event-loop hop)
        self.ticks = 0
        self.commands_ok = 0
        self.stale_replies = 0
        self.stale_reply_ns = int(options.read_timeout_ms * 1e6)
        self.commands_refused = 0
        self.gc_collections = 0
        self.gc_time_ns = 0
        self._status_seq_mark = 0
        self._status_time_mark = 0
        self._status_valid_mark = 0
        self._next_status_ns = 0
        self._next_gc1_ns = 0
        self._t_start_ns = 0
        self._first_tick_index = 0
        self._last_tick_index = -1
        self._block = _new_block_read()
        # homing mode: each leg's first index pulse from the live I bit (fpga.index_watch; what the API homes from
        # on a stock board, whose reads it also multiplies: see _watch_index)
        self.index_watch = FirstIndexWatch(options.index_spacing_counts)
        self._index_watching = False
        self._index_block = _new_block_read()
        self.index_extra_reads = 0
        self.index_extra_failed = 0
        # recent samples for subscribers that lost some on the way (core/history.py); None: no history
        self.history = PoseHistory(options.history_samples) if options.history_samples > 0 else None
        self._history_server = None if self.history is None else HistoryServer(self.history, self.keys.pose_history)
        if hasattr(board, "on_reset"):
            board.on_reset = self._on_board_reset

    # ------------------------------------------------------------------ zenoh declarations
    def _declare(self) -> None:
        import zenoh

        s = self.session
        k = self.keys
        self.pose_pub = s.declare_publisher(
            k.pose,
            encoding=ENCODING,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self.status_pub = s.declare_publisher(k.status, encoding=ENCODING)
        self.counts_pub = s.declare_publisher(
            k.counts, encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        self._declared += [self.pose_pub, self.status_pub, self.counts_pub]
        self._declared.append(s.declare_queryable(k.pose_latest, self._on_pose_latest))
        if self._history_server is not None:
            self._history_server.declare(s)
        self._declared.append(s.declare_queryable(k.config, self._on_config))
        for verb in ("activate_calibration", "homing", "tare", "counters"):
            key = f"{k.cmd}/{verb}"
            self._declared.append(s.declare_queryable(key, self._make_cmd_callback(verb, key)))
        self.token = s.liveliness().declare_token(k.alive)

    def _undeclare(self) -> None:
        with contextlib.suppress(Exception):
            self.token.undeclare()
        if self._history_server is not None:
            self._history_server.close()
        for d in reversed(self._declared):
            with contextlib.suppress(Exception):
                d.undeclare()
        self._declared.clear()

    # ------------------------------------------------------------------ queryables (zenoh threads)
    def _on_pose_latest(self, query: Any) -> None:
        payload = self.acq.last.payload
        try:
            if payload:
                query.reply(self.keys.pose_latest, payload, encoding=ENCODING)
            else:
                query.reply_err(encode_map({"ok": False, "error": "no sample published yet; the core is starting"}))
        except Exception:
            log.exception("pose/latest query failed")

    def config_dict(self) -> dict[str, Any]:
        acq = self.acq
        cal = acq.calibration
        return {
            "ok": True,
            "rig": self.opt.rig,
            "rate_hz": self.opt.rate_hz,
            "calibration": cal.id,
            "uncalibrated": cal.uncalibrated,
            "geometry": cal.geometry.to_dict(),
            "limits": {
                "counts_per_mm": acq.limits.counts_per_mm,
                "min_length_mm": acq.limits.min_length_mm,
                "max_length_mm": acq.limits.max_length_mm,
                "max_length_rate_mm_s": acq.limits.max_length_rate_mm_s,
                "range_mm": self.opt.range_mm,
            },
            **homing_state(acq),
            "tared": acq.tare is not None,
            "tare_pose": None if acq.tare is None else list(acq.tare.pose),
            "board_link": self.link,
            "board_info": self.board_info,
            "publish_counts": self.opt.publish_counts,
            "settings": self.opt.config_snapshot,
            "pid": os.getpid(),
        }

    def _on_config(self, query: Any) -> None:
        try:
            query.reply(self.keys.config, encode_map(self.config_dict()), encoding=ENCODING)
        except Exception as exc:  # never let a query take a zenoh thread down
            log.exception("config query failed")
            with contextlib.suppress(Exception):
                query.reply_err(encode_map({"ok": False, "error": f"config: {exc}"}))

    def _make_cmd_callback(self, verb: str, key: str) -> Callable[[Any], None]:
        def cb(query: Any) -> None:
            payload = query.payload
            self._cmd_queue.put((verb, key, query, None if payload is None else payload.to_bytes()))

        return cb

    # ------------------------------------------------------------------ command worker (its own thread)
    def _command_worker(self) -> None:
        while True:
            item = self._cmd_queue.get()
            if item is None:
                return
            verb, key, query, payload = item
            try:
                reply = self._handle_command(verb, payload)
            except CommandError as exc:
                reply = {"ok": False, "error": str(exc)}
            except Exception as exc:
                log.exception("command %s failed", verb)
                reply = {"ok": False, "error": f"{verb}: internal error {type(exc).__name__}: {exc}"}
            if reply.get("ok"):
                self.commands_ok += 1
                if verb == "counters":
                    log.debug("command counters: ok")
                else:
                    log.info("command %s: ok %s", verb, {k: v for k, v in reply.items() if k != "ok"})
            else:
                self.commands_refused += 1
                log.warning("command %s refused: %s", verb, reply.get("error"))
            try:
                query.reply(key, encode_map(reply), encoding=ENCODING)
            except Exception:
                log.exception("could not reply to %s", verb)
            finally:
                with contextlib.suppress(Exception):
                    query.drop()  # finalize now: the querier's get() completes without waiting for its timeout
            del query, item

    def _on_loop(self, fn: Callable[[], Any], timeout_s: float = 3.0, board: bool = False) -> Any:
        """Run ``fn`` on the loop between two ticks; return its result (or raise what it raised)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        loop = self._loop
        if loop is None or loop.is_closed():
            raise CommandError("the core is not running its loop (starting or stopping); retry in a second")
        loop.call_soon_threadsafe(self._jobs.append, (fn, fut, board))
        try:
            return fut.result(timeout_s)
        except concurrent.futures.TimeoutError:
            raise CommandError(f"the core's loop did not apply the command within {timeout_s} s; retry") from None

    def _handle_command(self, verb: str, payload: bytes | None) -> dict[str, Any]:
        m = decode_command(payload, verb)
        acq = self.acq
        lim = acq.limits
        if verb == "activate_calibration":
            designed = self.designed

            def steps():  # runs in the loop thread, one step per tick (no GIL contention with the ticks)
                req = yield from activate_calibration_steps(m, designed, lim.min_length_mm, lim.max_length_mm)
                prepared = ActiveCalibration.from_geometry(req.id, req.geometry, req.uncalibrated)
                yield
                return apply_calibration(acq, req, prepared)

            return self._on_loop(steps)
        if verb == "homing":
            req = parse_homing(m)
            return self._on_loop(lambda: self._homing(req), board=req.action in ("enter", "set_offsets"))
        if verb == "tare":
            action = parse_tare(m)
            return self._on_loop(lambda: apply_tare(acq, action))
        if verb == "counters":
            latches = parse_counters(m)
            return self._on_loop(lambda: self._counters_reply(latches), board=latches)
        raise CommandError(f"unknown command {verb!r}")

    # ------------------------------------------------------------------ homing and the reset sentinel
    def _sentinel_marker(self) -> int | None:
        return getattr(self.board, "reset_sentinel_marker", None)

    def _sentinel_capable(self) -> bool:
        return bool(getattr(self.board, "reset_sentinel_capable", False))

    def _homing(self, req: HomingRequest) -> Any:
        """Apply a homing command, arming or verifying the board's reset sentinel first (see the module docs).

        ``enter`` arms a fresh marker (the reply carries it as ``reset_sentinel``): a control plane that passes it
        back with ``set_offsets`` proves the board was not reset between entering homing and the offsets. A
        ``set_offsets`` with ``reset_sentinel`` is refused (nothing changed) when the board no longer reads that
        marker; without one a fresh marker is armed first (the caller vouches for the offsets as of now)."""
        acq = self.acq
        if req.action not in ("enter", "set_offsets") or not self._sentinel_capable():
            if req.reset_sentinel is not None and not self._sentinel_capable():
                raise CommandError(
                    "homing: reset_sentinel given, but this board has no reset sentinel "
                    f"(link {self.link}, board.reset_sentinel off or no spare channel); send set_offsets without it"
                )
            r = apply_homing(acq, req, self.opt.range_mm)
            if req.action == "set_offsets":
                self.homing_lost_reason = ""
            return {**r, "reset_sentinel": self._sentinel_marker()}
        if self.link != "ok":
            raise CommandError(f"homing: the board link is {self.link}; the reset sentinel needs the board -- retry")

        async def run() -> dict[str, Any]:
            b = self.board
            try:
                if req.action == "set_offsets" and req.reset_sentinel is not None:
                    why = await b.verify_reset_sentinel(req.reset_sentinel)
                    if why is not None:
                        raise CommandError(f"homing: {why}; these offsets are void -- home the encoders again")
                    marker = req.reset_sentinel
                else:
                    marker = await b.arm_reset_sentinel()
            except BoardError as exc:
                raise CommandError(f"homing: {exc}; nothing changed -- retry") from None
            r = apply_homing(acq, req, self.opt.range_mm)
            if req.action == "set_offsets":
                if marker is not None and self._sentinel_marker() != marker:
                    # the board reset while the command ran (a tick saw the sentinel change after it was checked)
                    acq.clear_offsets()
                    raise CommandError("homing: the board restarted while the offsets were applied; home again")
                self.homing_lost_reason = ""
            return {**r, "reset_sentinel": marker}

        return run

    def _unhome_if_unverified_outage(self, now_mono_ns: int) -> None:
        """Homed with no armed reset sentinel: a read outage long enough to hide a power cycle voids the homing."""
        last = self._last_ok_mono_ns
        if not self.acq.homed or not last or self._sentinel_marker() is not None:
            return
        gap_ms = (now_mono_ns - last) / 1e6
        if gap_ms > self.opt.unverified_outage_unhome_ms:
            self.acq.clear_offsets()
            self.homing_lost_reason = (
                f"the board did not answer for {gap_ms:.0f} ms (> unverified_outage_unhome_ms "
                f"{self.opt.unverified_outage_unhome_ms:g}) and has no armed reset sentinel, so a power cycle "
                "cannot be ruled out -- home the encoders again"
            )
            log.warning("homing cleared: %s", self.homing_lost_reason)

    def _spawn_board_task(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._board_tasks.add(task)
        task.add_done_callback(self._board_tasks.discard)

    async def _arm_sentinel_at_start(self) -> None:
        """Started homed (--homing-offsets): arm the reset sentinel at the first identification."""
        try:
            marker = await self.board.arm_reset_sentinel()
        except Exception as exc:  # noqa: BLE001 -- reported; the outage rule covers an unarmed homing
            log.warning("could not arm the reset sentinel (%s); outages > %g ms will unhome", exc,
                        self.opt.unverified_outage_unhome_ms)
            return
        log.info("reset sentinel armed (marker %s)", marker)

    async def _read_latches(self, attempts: int = 5, timeout_s: float = 0.003) -> dict[str, Any]:
        """The board's index latches, read beside the ticks (the client multiplexes transactions by tl).

        Six quadlet reads, each with a 3 ms timeout of its own (a loaded host answers later than the tick's read
        timeout); the block reads of the ticks keep theirs."""
        err = ""
        b = self.board
        for _ in range(attempts):
            if self.link != "ok":
                return {"latches_error": f"board link is {self.link}; no latches read"}
            try:
                r = await b.read_latches(timeout_s=max(getattr(b, "timeout_s", 0.0), timeout_s))
            except Exception as exc:  # LatchUnsupported on a stock board, ...
                return {"latches_error": f"{type(exc).__name__}: {exc}"}
            if r is not None:
                latch_counter, latched = r
                return {
                    "latch_counter": [int(v) for v in latch_counter],
                    "latched_counts": [int(v) for v in latched],
                }
            err = "a latch read got no reply in time"
        return {"latches_error": f"{err} ({attempts} attempts); retry"}

    def _counters_reply(self, latches: bool) -> Any:
        base = {
            "ok": True,
            "counters": self.acq.counters.as_dict(),
            "loop": self.loop_counters(),
            "board": self.board_counters(),
            "board_link": self.link,
            "board_info": self.board_info,
            "calibration": self.acq.calibration.id,
            "tared": self.acq.tare is not None,
            "length_jump_latched": self.acq.jump_latched,
            "homing_lost_reason": self.homing_lost_reason,
            "reset_sentinel": self._sentinel_marker(),
            **counts_state(self.acq),
        }
        base.update(self.index_state())
        if latches and base["index_source"] == "live":
            base["latches_error"] = (
                "the board has no index-latch extension (a stock board): index pulses come from the live I bit, "
                "see index_watch"
            )
            return base
        if not latches:
            return base

        async def with_latches() -> dict[str, Any]:
            return {**base, **(await self._read_latches())}

        return with_latches

    # ------------------------------------------------------------------ index pulses (homing)
    def index_source(self) -> str | None:
        """'latch' (the latch extension), 'live' (a stock board: the live I bit), None (not known: no board link)."""
        src = getattr(self.board, "index_source", None) if self.link == "ok" else None
        return src if src in ("latch", "live") else None

    def index_state(self) -> dict[str, Any]:
        """``index_source`` and ``index_watch`` of the counters reply (see core/README.md)."""
        return {
            "index_source": self.index_source(),
            "index_watch": {
                **self.index_watch.as_dict(),
                "active": self._index_watching,
                "extra_reads": self.index_extra_reads,
                "extra_failed": self.index_extra_failed,
            },
        }

    async def _watch_index(self, block: Any) -> None:
        """Homing mode (slack work of each tick): feed the first-index watch with the tick's reading, and on a stock
        board sample the I bit faster with up to ``homing_extra_reads`` more block reads while the tick's slack
        allows. Samples are NOT_HOMED in homing mode, so these reads cost no valid pose; outside homing mode the
        watch keeps its last estimates for the counters reply."""
        if not self.acq.homing_mode:
            self._index_watching = False
            return
        if not self._index_watching:  # homing mode just began: start afresh
            self._index_watching = True
            self.index_watch.reset()
            self.index_extra_reads = self.index_extra_failed = 0
        if block is None or not block.ok:
            return
        try:
            if getattr(block, "reset", False):
                self.index_watch.reset()
            self.index_watch.update(block.counts, block.index_live)
        except Exception as exc:  # nothing in the tick may raise: count it, forget what was seen
            self.index_extra_failed += 1
            self.index_watch.reset()
            log.warning("index watch: %s: %s", type(exc).__name__, exc)
            return
        if self.opt.homing_extra_reads > 0 and self.index_source() == "live" and self._index_block is not None:
            await self._extra_index_reads(self.opt.homing_extra_reads)

    async def _extra_index_reads(self, n: int, timeout_s: float = 0.0003) -> None:
        b = self.board
        blk = self._index_block
        saved = (getattr(b, "timeout_s", None), getattr(b, "retries", None))
        guard_ns = int(timeout_s * 1e9) + 150_000  # a read (or its timeout) must end well before the next tick
        try:
            if saved[0] is not None:
                b.timeout_s = min(saved[0], timeout_s)
            if saved[1] is not None:
                b.retries = 0
            for _ in range(n):
                if self.link != "ok" or self.pacer is None or self.pacer.slack_ns() < guard_ns:
                    break
                r = await b.read_block(blk)
                self.index_extra_reads += 1
                if not r.ok:
                    self.index_extra_failed += 1
                    break
                if r.reset:
                    self.index_watch.reset()
                self.index_watch.update(r.counts, r.index_live)
        except Exception as exc:  # never let a diagnosis read stop the loop
            self.index_extra_failed += 1
            log.warning("extra index read failed: %s: %s", type(exc).__name__, exc)
        finally:
            if saved[0] is not None:
                b.timeout_s = saved[0]
            if saved[1] is not None:
                b.retries = saved[1]

    # ------------------------------------------------------------------ counters
    def board_counters(self) -> dict[str, int]:
        stats = getattr(self.board, "stats", None)
        if callable(stats):
            with contextlib.suppress(Exception):
                stats = stats()
        if isinstance(stats, dict):
            return {str(k): int(v) for k, v in stats.items() if isinstance(v, int | float)}
        return {}

    def loop_counters(self) -> dict[str, int]:
        sched = self.pacer.schedule if self.pacer else None
        return {
            "ticks": self.ticks,
            "missed_ticks": sched.missed if sched else 0,
            "commands_ok": self.commands_ok,
            "commands_refused": self.commands_refused,
            "gc_collections": self.gc_collections,
            "gc_time_us": self.gc_time_ns // 1000,
            "stale_replies": self.stale_replies,
            **(self._history_server.counters() if self._history_server is not None else {}),
        }

    # ------------------------------------------------------------------ board link
    def _on_board_reset(self, node: int, reason: str) -> None:
        """The client saw the board restart (loop thread): its counters restarted, the homing offsets are void."""
        if self.acq.homed:
            self.acq.clear_offsets()
            self.homing_lost_reason = f"board node {node} was reset ({reason}) -- home the encoders again"
            log.warning("homing cleared: %s", self.homing_lost_reason)
        else:
            self.acq.reset_references()

    async def _identify(self) -> None:
        b = self.board
        saved = (getattr(b, "timeout_s", None), getattr(b, "retries", None))
        try:
            if saved[0] is not None:  # identify is not in the tick: it may wait as long as the config says
                b.timeout_s = self.opt.identify_timeout_ms / 1000.0
                b.retries = self.opt.identify_retries
            info = await b.identify()
        except Exception as exc:  # the board did not answer (-> BOARD_TIMEOUT), or is not usable (-> BOARD_ERROR)
            unusable = isinstance(exc, ValueError)
            self.link = "error" if unusable else "connecting"
            self.acq.board_identified = False
            self._next_identify_ns = time.monotonic_ns() + int(
                self.opt.identify_retry_ms * 1e6 * (10 if unusable else 1)
            )
            msg = f"{type(exc).__name__}: {exc}"
            if msg != self._identify_error:
                self._identify_error = msg
                (log.error if unusable else log.warning)("board identify failed (will retry): %s", msg)
            return
        finally:
            if saved[0] is not None:
                b.timeout_s, b.retries = saved
        new_info = board_info_dict(info)
        now = time.monotonic_ns()
        reasons = []
        if self.board_info and new_info != self.board_info:
            reasons.append(f"the board identifies differently now ({new_info} vs {self.board_info})")
        if self._last_ok_mono_ns and now - self._last_ok_mono_ns > self.opt.outage_unhome_ms * 1e6:
            reasons.append(
                f"the board was silent for {(now - self._last_ok_mono_ns) / 1e9:.1f} s "
                f"(> {self.opt.outage_unhome_ms:.0f} ms): it may have been power-cycled"
            )
        if reasons and self.acq.homed:
            self.acq.clear_offsets()
            self.homing_lost_reason = "; ".join(reasons) + " -- home the encoders again"
            log.warning("homing cleared: %s", self.homing_lost_reason)
        n_ch = new_info.get("n_channels")
        if isinstance(n_ch, int) and n_ch < 6:
            self.link = "error"
            self.acq.board_identified = False
            self._next_identify_ns = now + int(2e9)
            log.error("board has %d encoder channels; six strings need a DQLA (8) or two QLA boards", n_ch)
            return
        first = not self.board_info
        self.board_info = new_info
        if first and self.acq.homed and self._sentinel_capable() and self._sentinel_marker() is None:
            self._spawn_board_task(self._arm_sentinel_at_start())
        self.acq.board_identified = True
        self.acq.reset_references(keep_latch=True, keep_trust=True)
        self._fail_streak = 0
        self._identify_error = ""
        self.link = "ok"
        log.info("board identified: %s", new_info)

    def _start_identify(self, now_ns: int) -> None:
        if (self._identify_task is None or self._identify_task.done()) and now_ns >= self._next_identify_ns:
            self._identify_task = asyncio.get_running_loop().create_task(self._identify())

    # ------------------------------------------------------------------ the loop
    async def run(self) -> int:
        self._loop = asyncio.get_running_loop()
        self._declare()
        worker = threading.Thread(target=self._command_worker, name="core-commands", daemon=True)
        worker.start()
        try:
            await self.board.open()
            self._tune_process()
            self.pacer = self._pacer_factory(self.period_ns)
            gc.collect()
            gc.freeze()
            gc.disable()
            self.pacer.start()
            self._t_start_ns = time.monotonic_ns()
            self._next_status_ns = self._t_start_ns
            self._status_time_mark = self._t_start_ns
            self._next_gc1_ns = self._t_start_ns + 1_000_000_000
            end_ns = None if self.opt.duration_s is None else self._t_start_ns + int(self.opt.duration_s * 1e9)
            log.info(
                "core running: rig %s, %.0f Hz, calibration %s", self.opt.rig, self.opt.rate_hz, self.acq.calibration.id
            )
            while not self._stop.is_set():
                tick = await self.pacer.next_tick()
                await self._tick(tick)
                if end_ns is not None and tick.woke_ns >= end_ns:
                    break
        finally:
            gc.enable()
            if self.pacer is not None:
                self.pacer.stop()
            self._cmd_queue.put(None)
            for t in list(self._board_tasks):
                t.cancel()
            if self._identify_task is not None:
                self._identify_task.cancel()
                with contextlib.suppress(BaseException):
                    await self._identify_task
            self._write_stats()
            self._undeclare()
            with contextlib.suppress(Exception):
                await self.board.close()
        return 0

    def stop(self) -> None:
        self._stop.set()

    async def _tick(self, tick: Tick) -> None:
        acq = self.acq
        if self.ticks == 0:
            self._first_tick_index = tick.index
        self.ticks += 1
        self._last_tick_index = tick.index
        lateness = tick.woke_ns - tick.scheduled_ns
        fired = self.pacer.fired_ns
        if fired >= tick.scheduled_ns:
            self.wake_hist.add(fired - tick.scheduled_ns)
            self.hop_hist.add(tick.woke_ns - fired)
        block = None
        if self.link == "ok":
            t_sent = time.monotonic_ns()
            try:
                block = await self.board.read_block(self._block)
            except Exception as exc:  # only a misconfiguration raises here; keep ticking, flagged
                log.error("board read failed: %s: %s; re-identifying", type(exc).__name__, exc)
                self.link = "error"
                self.acq.board_identified = False
                block = _FailedRead(time.time_ns(), time.monotonic_ns())
            t_resume = time.monotonic_ns()
            if block.ok and block.t_mono_ns - t_sent > self.stale_reply_ns:
                # The reply was taken after the read's timeout had passed: the loop stalled (a loaded host) and
                # handled it late, so its arrival time is not when the board sampled -- the sample's age is
                # unknown by up to that stall. It is a timed-out read: BOARD_TIMEOUT, never a fresh pose.
                self.stale_replies += 1
                payload = acq.sample_from_failure(tick, "timeout", block.t_ns, block.t_mono_ns, block.board_ticks)
            else:
                payload = acq.sample_from_block(tick, block)
            t_built = time.monotonic_ns()
            self.pose_pub.put(payload)
            t_put = time.monotonic_ns()
            if self.history is not None:
                self.history.record(acq.last.seq, payload)
            if block.ok:
                self.work_hist.add(t_put - block.t_mono_ns)
                self.resume_hist.add(t_resume - block.t_mono_ns)
                self.build_hist.add(t_built - t_resume)
                self.put_hist.add(t_put - t_built)
                self.rtt_hist.add(block.t_mono_ns - t_sent)
            if block.ok:
                self._fail_streak = 0
                self._last_ok_mono_ns = block.t_mono_ns
            else:
                self._fail_streak += 1
                self._unhome_if_unverified_outage(block.t_mono_ns)
                if self._fail_streak * self.period_ns > self.opt.reconnect_after_ms * 1e6:
                    self.link = "connecting"
                    self.acq.board_identified = False
                    log.warning(
                        "board link lost after %d failed reads (%s); re-identifying", self._fail_streak, block.error
                    )
        else:
            now = time.monotonic_ns()
            payload = acq.sample_from_failure(
                tick, "timeout" if self.link == "connecting" else "error", time.time_ns(), now
            )
            self.pose_pub.put(payload)
            t_put = time.monotonic_ns()
            self._unhome_if_unverified_outage(now)
            if self.history is not None:
                self.history.record(acq.last.seq, payload)
            self._start_identify(now)
        # ---- slack work
        self.lateness_win.add(lateness)
        self.lateness_hist.add(lateness)
        if acq.homing_mode or self._index_watching:
            await self._watch_index(block)
        fk_ns = acq.last.fk_ns
        if fk_ns:
            self.fk_win.add(fk_ns)
            self.fk_hist.add(fk_ns)
        if self.opt.publish_counts or acq.homing_mode:
            self._publish_counts()
        while self._jobs:
            await self._run_job(self._jobs.popleft())
        if self._stepped:
            # a step when half a period is left, or anyway after 20 ticks without room (e.g. at 5 kHz)
            self._step_wait += 1
            if self._step_wait >= 20 or self.pacer.slack_ns() > self.period_ns // 2:
                self._step_wait = 0
                self._step_jobs()
        if t_put >= self._next_status_ns:
            self._publish_status(t_put)
            self._next_status_ns = t_put + int(1e9 / self.opt.status_rate_hz)
        self._collect_garbage()
        self.tick_hist.add(time.monotonic_ns() - tick.woke_ns)

    async def _run_job(self, job) -> None:
        """Apply a command between two ticks; a part that needs the board runs as a task beside the ticks."""
        fn, fut, _board = job
        try:
            result = fn()
            if callable(result):
                result = result()
            if inspect.isgenerator(result):  # stepped: one step per tick, in slack time (see _step_jobs)
                self._stepped.append((result, fut))
                return
            if asyncio.iscoroutine(result):
                task = asyncio.get_running_loop().create_task(result)
                self._board_tasks.add(task)
                task.add_done_callback(lambda t: self._finish_board_job(t, fut))
                return
            fut.set_result(result)
        except BaseException as exc:
            fut.set_exception(exc)

    def _step_jobs(self) -> None:
        """Advance each stepped command by one step (each step is well under 0.2 ms)."""
        for item in list(self._stepped):
            gen, fut = item
            try:
                next(gen)
            except StopIteration as stop:
                self._stepped.remove(item)
                fut.set_result(stop.value)
            except BaseException as exc:
                self._stepped.remove(item)
                fut.set_exception(exc)

    def _finish_board_job(self, task: asyncio.Task, fut: concurrent.futures.Future) -> None:
        self._board_tasks.discard(task)
        if task.cancelled():
            fut.set_exception(CommandError("the core stopped before the board answered"))
        elif task.exception() is not None:
            fut.set_exception(task.exception())
        else:
            fut.set_result(task.result())

    def _publish_counts(self) -> None:
        last = self.acq.last
        st = counts_state(self.acq)
        st["flags"] = last.flags
        with contextlib.suppress(Exception):
            self.counts_pub.put(encode_map(st))

    def status(self, now_ns: int | None = None) -> Status:
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        acq = self.acq
        c = acq.counters
        dt = (now_ns - self._status_time_mark) / 1e9
        dseq = c.samples - self._status_seq_mark
        dvalid = c.valid - self._status_valid_mark
        p50, p99 = self.lateness_win.percentiles_us()
        fk50, fk99 = self.fk_win.percentiles_us()
        st = Status(
            t_ns=time.time_ns(),
            seq=acq.last.seq,
            rate_hz=dseq / dt if dt > 0 else 0.0,
            target_rate_hz=self.opt.rate_hz,
            lateness_p50_us=p50,
            lateness_p99_us=p99,
            lateness_max_us=self.lateness_win.max_us(),
            missed_ticks=self.pacer.schedule.missed if self.pacer and self.pacer.schedule else 0,
            late_ticks=c.late,
            board_timeouts=c.board_timeouts,
            board_errors=c.board_errors,
            fk_failures=c.fk_failures,
            valid_fraction=dvalid / dseq if dseq > 0 else 0.0,
            homed=acq.homed,
            homing_mode=acq.homing_mode,
            calibration=acq.calibration.id,
            board_link=self.link,
            board_info=self.board_info,
            counters={
                **c.as_dict(),
                **self.loop_counters(),
                **{f"board_{k}": v for k, v in self.board_counters().items()},
            },
            uncalibrated=acq.calibration.uncalibrated,
            tared=acq.tare is not None,
            length_jump_latched=acq.jump_latched,
            homing_lost_reason=self.homing_lost_reason,
            fk_p50_us=fk50,
            fk_p99_us=fk99,
            last_flags=acq.last.flags,
        )
        self._status_time_mark = now_ns
        self._status_seq_mark = c.samples
        self._status_valid_mark = c.valid
        self.lateness_win.reset()
        self.fk_win.reset()
        return st

    def _publish_status(self, now_ns: int) -> None:
        try:
            self.status_pub.put(encode_status(self.status(now_ns)))
        except Exception:
            log.exception("status publish failed")

    def _collect_garbage(self) -> None:
        """Young-generation collections in slack time only; a fuller one about once a second when there is room."""
        pacer = self.pacer
        slack = pacer.slack_ns()
        if slack < self.opt.gc_slack_fraction * self.period_ns:
            return
        now = time.monotonic_ns()
        if now >= self._next_gc1_ns:
            gen = 1
            self._next_gc1_ns = now + 1_000_000_000
        elif gc.get_count()[0] > 500:
            gen = 0
        else:
            return
        t0 = time.perf_counter_ns()
        gc.collect(gen)
        self.gc_time_ns += time.perf_counter_ns() - t0
        self.gc_collections += 1

    # ------------------------------------------------------------------ process tuning and the stats file
    def _tune_process(self) -> None:
        if self.opt.cpu_affinity:
            try:
                os.sched_setaffinity(0, set(self.opt.cpu_affinity))
                log.info("loop thread pinned to CPUs %s", sorted(self.opt.cpu_affinity))
            except (OSError, ValueError) as exc:
                log.warning("CPU affinity %s not applied (%s); running unpinned", self.opt.cpu_affinity, exc)
        if self.opt.realtime_priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.opt.realtime_priority))
                log.info("loop thread runs SCHED_FIFO priority %d", self.opt.realtime_priority)
            except (OSError, AttributeError) as exc:
                log.warning(
                    "SCHED_FIFO priority %d not granted (%s); running at normal priority "
                    "(grant CAP_SYS_NICE or an rtprio limit to use it)",
                    self.opt.realtime_priority,
                    exc,
                )

    def run_stats(self) -> dict[str, Any]:
        now = time.monotonic_ns()
        elapsed = (now - self._t_start_ns) / 1e9 if self._t_start_ns else 0.0
        scheduled = self._last_tick_index - self._first_tick_index + 1 if self.ticks else 0
        return {
            "rate_hz_target": self.opt.rate_hz,
            "elapsed_s": elapsed,
            "ticks": self.ticks,
            "scheduled_ticks": scheduled,
            "missed_ticks": self.pacer.schedule.missed if self.pacer and self.pacer.schedule else 0,
            "rate_hz": self.ticks / elapsed if elapsed > 0 else 0.0,
            "lateness": self.lateness_hist.summary(),
            "fk": self.fk_hist.summary(),
            "reply_to_put": self.work_hist.summary(),
            "tick_work": self.tick_hist.summary(),
            "reply_to_resume": self.resume_hist.summary(),
            "build": self.build_hist.summary(),
            "put": self.put_hist.summary(),
            "board_rtt": self.rtt_hist.summary(),
            "timer_wake": self.wake_hist.summary(),
            "timer_to_tick": self.hop_hist.summary(),
            "counters": self.acq.counters.as_dict(),
            "loop": self.loop_counters(),
            "board": self.board_counters(),
        }

    def _write_stats(self) -> None:
        if self.opt.stats_file is None:
            return
        try:
            Path(self.opt.stats_file).write_text(json.dumps(self.run_stats(), indent=1))
        except OSError as exc:
            log.error("could not write stats file %s: %s", self.opt.stats_file, exc)


@dataclass
class _FailedRead:
    """A BlockRead-shaped failure for a read that raised."""

    t_ns: int
    t_mono_ns: int
    ok: bool = False
    error: str = "error"
    board_ticks: int = 0


def _new_block_read():
    """A reusable BlockRead for ``read_block(out=...)`` (no allocation per tick), or None with another board."""
    try:
        from ..fpga.client import BlockRead
    except ImportError:  # pragma: no cover - the fpga package is part of the distribution
        return None
    return BlockRead()
