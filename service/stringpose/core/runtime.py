"""The core process's event loop: pacing, the tick, and applying commands between two ticks.

One asyncio loop thread owns everything that changes per tick. Per tick, in order:

1. ``tick = await pacer.next_tick()``     (timerfd, absolute schedule; overruns skip, counted as missed)
2. ``block = board.read_block_now()``    (the board's socket waited on directly, for at most the read timeout:
   no future and no loop iteration between the reply and the sample; a board without it -- a test's fake -- is
   awaited with ``read_block()``. A late reply is discarded by the client's tl check and never attributed to a
   later tick). While the board is not identified no read is made and the sample is flagged BOARD_TIMEOUT (or
   BOARD_ERROR for an incompatible board).
3. ``payload = acquisition.sample_from_block(tick, block)`` and ``publisher.put(payload)`` -- nothing else runs
   between the board's reply and the put.
4. Slack work: raw counts on ``/counts`` (when enabled or in homing mode), commands waiting to be applied (so a
   command always takes effect between two ticks), status when due, garbage collection when there is room.

The rest of the core is in its own modules, each driven from here:

* core/board_link.py (``Core.link``) -- identification beside the ticks, outages, board resets, and when they void
  the homing offsets;
* core/homing_state.py (``Core.homing``) -- the homing command's reset sentinel, the index latches, the homing-mode
  watch of the live I bit (with its extra reads in the tick's slack);
* core/zenoh_side.py (``Core.zenoh``) -- the declarations, the queryables and the command worker, which hands
  each command to the loop (``Core.on_loop``) to be applied between two ticks;
* core/telemetry.py (``Core.telemetry``) -- histograms, the loop's counters, status and the run stats.

Commands arrive on Zenoh threads; a worker thread decodes and validates them (including building the new
calibration's FK), then hands a closure to the loop, which applies it between two ticks and replies. A closure may
return a generator (stepped: one step per tick, in slack time) or a coroutine (it needs the board: a task beside
the ticks).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import gc
import inspect
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stringpose_client.messages import Keys

from ..fpga.timing import BoardTiming
from ..kinematics.geometry import Geometry
from ..realtime import RealtimeState, log_outcome, make_normal, make_realtime
from .acquisition import Acquisition
from .board import BlockRead, Board, ReadFailure
from .board_link import BoardLink
from .commands import CommandError
from .history import HistoryServer, PoseHistory
from .homing_state import Homing
from .pacer import Pacer, Tick
from .sync_in import SyncIn
from .sync_out import SyncOut
from .telemetry import FLUSH_ROWS, Telemetry
from .zenoh_side import ZenohSide

log = logging.getLogger("stringpose.core")

_STALE = ReadFailure.STALE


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
    timing: BoardTiming = field(default_factory=BoardTiming)  # the board's timeouts and windows (fpga/timing.py)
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
    sync_out: Any = None  # config.SyncOutConfig when the sync code is driven on a digital output (core/sync_out.py)
    sync_out_node: int = 0  # the board whose output it is (the first board: its board_ticks date the edges)
    sync_in: Any = None  # config.SyncInConfig when a home input is watched for the scanner's TTL (core/sync_in.py)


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
        self.opt = options
        self.period_ns = int(round(1e9 / options.rate_hz))
        self.stale_reply_ns = options.timing.stale_reply_ns
        self._pacer_factory = pacer_factory or (lambda p: Pacer(p))
        self.pacer: Pacer | None = None
        self._stop = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self.realtime: RealtimeState | None = None  # what the loop thread obtained (core/realtime: status)
        self._jobs: deque = deque()
        self._board_tasks: set[asyncio.Task] = set()
        self._stepped: list = []
        self._step_wait = 0
        self._next_gc1_ns = 0
        n = acquisition.n_strings
        # the ticks' (read_block fills it in place: no allocation per tick)
        self._block = BlockRead(counts=np.zeros(n, np.int64), index_live=np.zeros(n, bool),
                                enc_overflow=np.zeros(n, bool))  # fmt: skip
        # the tick's read: the board's blocking real-time read when it has one (fpga.BoardClient.read_block_now)
        self._read_now: Callable[[BlockRead], BlockRead] | None = getattr(board, "read_block_now", None)
        self._put: Callable[[bytes], Any] = _not_running  # the pose publisher's put, bound once in run()
        self._record: Callable[[int, bytes], None] | None = None  # history.record, bound once in run()
        keys = Keys(options.rig)
        # recent samples for subscribers that lost some on the way (core/history.py); None: no history
        self.history = PoseHistory(options.history_samples) if options.history_samples > 0 else None
        history_server = None if self.history is None else HistoryServer(self.history, keys.pose_history)
        self.link = BoardLink(board, acquisition, options, self.period_ns)
        self.sync_out = (None if options.sync_out is None else
                         SyncOut(board, options.sync_out_node, options.sync_out.line, options.sync_out.code()))
        self.sync_in = None if options.sync_in is None else SyncIn(options.sync_in.line)
        self.homing = Homing(acquisition, board, self.link, options)
        self.telemetry = Telemetry(acquisition, board, self.link, options, history_server)
        self.zenoh = ZenohSide(session, keys, options, acquisition, designed, self.link, self.homing,
                               self.telemetry, history_server, self.on_loop)

    # ------------------------------------------------------------------ the loop
    async def run(self) -> int:
        self._loop = asyncio.get_running_loop()
        zs = self.zenoh
        zs.declare()
        zs.start_worker()
        try:
            await self.board.open()
            # after the Zenoh threads and the command worker started: they stay at normal priority
            self.realtime = self.telemetry.realtime = _tune_process(self.opt)
            self.pacer = pacer = self._pacer_factory(self.period_ns)
            self._put = zs.pose_pub.put  # bound once: every tick calls it
            if self.sync_in is not None:
                self.sync_in.put = zs.declare_sync_in()
            if self.sync_out is not None:
                self.sync_out.put = zs.declare_sync_out()
            self._record = self.history.record if self.history is not None else None
            gc.collect()
            gc.freeze()
            gc.disable()
            pacer.start()
            t_start = time.monotonic_ns()
            self.telemetry.start(pacer, t_start)
            self._next_gc1_ns = t_start + 1_000_000_000
            end_ns = None if self.opt.duration_s is None else t_start + int(self.opt.duration_s * 1e9)
            log.info(
                "core running: rig %s, %.0f Hz, calibration %s", self.opt.rig, self.opt.rate_hz, self.acq.calibration.id
            )
            while not self._stop.is_set():
                tick = await pacer.next_tick()
                await self._tick(tick)
                if end_ns is not None and tick.woke_ns >= end_ns:
                    break
        finally:
            gc.enable()
            if self.realtime is not None:
                make_normal(self.realtime)  # the thread may live on (a test's): not real-time outside the loop
            if self.pacer is not None:
                self.pacer.stop()
            zs.stop_worker()
            for t in list(self._board_tasks):
                t.cancel()
            await self.link.close()
            self.telemetry.write_stats()
            if self.sync_out is not None or self.sync_in is not None:  # issue 17: what the sync lines did
                log.info("sync: out %s, in %s", self.sync_out and self.sync_out.stats(),
                         self.sync_in and self.sync_in.stats())
            zs.undeclare()
            with contextlib.suppress(Exception):
                await self.board.close()
        return 0

    def stop(self) -> None:
        self._stop.set()

    async def _tick(self, tick: Tick) -> None:
        acq, link, tel = self.acq, self.link, self.telemetry
        if tel.ticks == 0:
            tel.first_tick_index = tick.index
        tel.ticks += 1
        tel.last_tick_index = tick.index
        scheduled, woke = tick.scheduled_ns, tick.woke_ns
        fired = self.pacer.fired_ns
        wake = hop = rtt = resume = build = put = work = -1  # telemetry.ROW: -1 where not measured
        if fired >= scheduled:
            wake, hop = fired - scheduled, woke - fired
        block = None
        if link.state == "ok":
            t_sent = time.monotonic_ns()
            try:
                read_now = self._read_now
                if read_now is not None:
                    block = read_now(self._block)
                else:
                    block = await self.board.read_block(self._block)
            except Exception as exc:  # only a misconfiguration raises here; keep ticking, flagged
                block = link.read_raised(exc)
            t_resume = time.monotonic_ns()
            if block.ok and block.t_mono_ns - t_sent > self.stale_reply_ns:
                # The reply was taken after the read's timeout had passed: the loop stalled (a loaded host) and
                # handled it late, so its arrival time is not when the board sampled -- the sample's age is
                # unknown by up to that stall. It is a timed-out read: BOARD_TIMEOUT, never a fresh pose.
                tel.stale_replies += 1
                payload = acq.sample_from_failure(tick, _STALE, block.t_ns, block.t_mono_ns, block.board_ticks)
            else:
                payload = acq.sample_from_block(tick, block)
            t_built = time.monotonic_ns()
            self._put(payload)
            t_put = time.monotonic_ns()
            # sync out (issue 17): the code's edge, if one is due, written now -- after the put, so nothing comes
            # between the reply and the put
            if self.sync_out is not None and (level := self.sync_out.due(block)) is not None:
                await self.sync_out.write(block, level, acq.last.seq, t_sent)
            if self.sync_in is not None:  # sync in (issue 17): an edge of the scanner's TTL in this block's DIGIN
                self.sync_in.after_block(block, acq.last.seq)
            if self._record is not None:
                self._record(acq.last.seq, payload)
            if block.ok:
                t_reply = block.t_mono_ns
                work, resume, build, put, rtt = (t_put - t_reply, t_resume - t_reply, t_built - t_resume,
                                                 t_put - t_built, t_reply - t_sent)
                link.fail_streak = 0
                link.last_ok_mono_ns = t_reply
            else:
                link.read_failed(block)
        else:
            t_put = self._tick_without_read(tick)
        # ---- slack work
        if acq.homing_mode or self.homing.watching:
            await self.homing.watch_index(block, self.pacer)
        fk = acq.last.fk_ns or -1
        if self.opt.publish_counts or acq.homing_mode:
            self.zenoh.publish_counts()
        while self._jobs:
            await self._run_job(self._jobs.popleft())
        self._tick_ends(t_put)
        tel.rows.append((woke - scheduled, wake, hop, rtt, resume, build, put, work, fk,
                         time.monotonic_ns() - woke))

    def _tick_without_read(self, tick: Tick) -> int:
        """A tick while the link is not ok: a flagged sample (NOT_CONNECTED or UNUSABLE), and identify when due."""
        link = self.link
        now = time.monotonic_ns()
        payload = self.acq.sample_from_failure(tick, link.failure, time.time_ns(), now)
        self._put(payload)
        t_put = time.monotonic_ns()
        if self._record is not None:
            self._record(self.acq.last.seq, payload)
        link.not_connected(now)  # the outage rule; identify when due
        return t_put

    def _tick_ends(self, t_put: int) -> None:
        """The tick's last slack work: a step of a stepped command, status when due, garbage collection."""
        tel = self.telemetry
        if self._stepped:
            # a step when half a period is left, or anyway after 20 ticks without room (e.g. at 5 kHz)
            self._step_wait += 1
            if self._step_wait >= 20 or self.pacer.slack_ns() > self.period_ns // 2:
                self._step_wait = 0
                self._step_jobs()
        if t_put >= tel.next_status_ns:
            self.zenoh.publish_status(tel.status(t_put))  # (flushes the ticks' rows first)
            tel.next_status_ns = t_put + int(1e9 / self.opt.status_rate_hz)
        elif len(tel.rows) >= FLUSH_ROWS:
            tel.flush()
        self._collect_garbage()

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
        tel = self.telemetry
        tel.gc_time_ns += time.perf_counter_ns() - t0
        tel.gc_collections += 1

    # ------------------------------------------------------------------ commands, applied between two ticks
    def on_loop(self, fn: Callable[[], Any], timeout_s: float = 3.0, board: bool = False) -> Any:
        """Run ``fn`` on the loop between two ticks; return its result (or raise what it raised). Any thread."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        loop = self._loop
        if loop is None or loop.is_closed():
            raise CommandError("the core is not running its loop (starting or stopping); retry in a second")
        loop.call_soon_threadsafe(self._jobs.append, (fn, fut, board))
        try:
            return fut.result(timeout_s)
        except concurrent.futures.TimeoutError:
            raise CommandError(f"the core's loop did not apply the command within {timeout_s} s; retry") from None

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


def _not_running(payload: bytes) -> None:
    raise RuntimeError("Core: a tick outside run() (nothing is declared on Zenoh)")


def _tune_process(opt: CoreOptions) -> RealtimeState:
    """CPU affinity, SCHED_FIFO and locked memory for the loop thread when configured and permitted (never required:
    a refusal is one warning that says how to grant it, and the status says ``realtime`` false)."""
    st = make_realtime(opt.realtime_priority, opt.cpu_affinity)
    log_outcome(log, "core loop thread", st)
    return st
