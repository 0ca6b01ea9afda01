"""The core process's tick loop: pacing, the tick, and applying commands between two ticks.

One thread owns everything that changes per tick: the thread of the asyncio loop, which runs ``Core.run``. The
ticks do not go through the event loop: per tick, in order,

1. ``tick = pacer.next_tick_now()``       (``poll`` on the timerfd and the board's socket in this thread; absolute
   schedule, overruns skip, counted as missed). A datagram on the board's socket before the tick is due is handed
   to ``board.take_replies()`` (a late or foreign reply: counted, discarded) and the wait goes on.
2. ``block = board.read_block_now()``     (the board's socket waited on directly, for at most the read timeout: no
   future and no loop iteration between the reply and the sample. A late reply is discarded by the client's tl
   check and never attributed to a later tick). While the board is not identified no read is made and the
   sample is flagged BOARD_TIMEOUT (or BOARD_ERROR for an incompatible board).
3. ``payload = acquisition.sample_from_block(tick, block)`` and ``publisher.put(payload)`` -- nothing else runs
   between the board's reply and the put.
4. Slack work: raw counts on ``/counts`` (when enabled or in homing mode), commands waiting to be applied (so a
   command always takes effect between two ticks), status when due, garbage collection when there is room.

The asyncio loop runs only when it has work: while any task is alive beside the ticks (identifying the board, a
command that needs the board, a re-check of the board's identity) the tick is awaited instead (``await
pacer.next_tick()``: the timerfd's reader wakes a future, and the loop serves the task's replies and timers
between ticks), and otherwise one loop iteration every ``HOUSEKEEPING_NS`` between two ticks lets its signal
handlers (SIGTERM) and any timer of whoever shares the loop run. In homing mode the extra block reads of a stock
board are awaited in the tick's slack (core/homing_state.py).

The rest of the core is in its own modules, each driven from here:

* core/board_link.py (``Core.link``) -- identification beside the ticks, outages, board resets, and when they void
  the homing offsets;
* core/homing_state.py (``Core.homing``) -- the homing command's reset sentinel, the index latches, the homing-mode
  watch of the live I bit (with its extra reads in the tick's slack);
* core/zenoh_side.py (``Core.zenoh``) -- the declarations, the queryables and the command worker, which hands
  each command to the tick loop (``Core.on_loop``) to be applied between two ticks;
* core/telemetry.py (``Core.telemetry``) -- histograms, the loop's counters, status and the run stats.

Commands arrive on Zenoh threads; a worker thread decodes and validates them (including building the new
calibration's FK), then queues a closure for the tick loop, which applies it between two ticks and replies. A
closure may return a generator (stepped: one step per tick, in slack time) or a coroutine (it needs the board: a
task beside the ticks, during which asyncio runs as said above).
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
from ..fpga.types import BlockRead
from ..kinematics.geometry import Geometry
from ..realtime import RealtimeState, log_outcome, make_normal, make_realtime
from .acquisition import Acquisition
from .board import Board, ReadFailure
from .board_link import BoardLink
from .commands import CommandError
from .history import HistoryServer, PoseHistory
from .homing_state import Homing
from .pacer import Pacer, Tick
from .reply_tick import OneCall
from .reply_tick import warm_up as reply_tick_warm_up
from .sync_in import SyncIn
from .sync_out import SyncOut
from .telemetry import FLUSH_ROWS, Telemetry
from .zenoh_side import ZenohSide

log = logging.getLogger("stringpose.core")

_STALE = ReadFailure.STALE
_UNMEASURED = (-1, -1, -1, -1, -1)  # the ROW timings of a tick without an answered read
# with nothing for asyncio to do, the tick loop still lets it run one iteration this often (signal handlers, the
# timers of whoever shares the loop): 10 ms, about 2 us per tick on average
HOUSEKEEPING_NS = 10_000_000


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
    one_call: bool = True  # a good reply to its sample in one compiled call (core/reply_tick.py); False: two calls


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
        self.commands = _Commands()
        self._next_gc1_ns = 0
        self._next_housekeeping_ns = 0
        n = acquisition.n_strings
        # the ticks' (read_block_now fills it in place: no allocation per tick)
        self._block = BlockRead(counts=np.zeros(n, np.int64), index_live=np.zeros(n, bool),
                                enc_overflow=np.zeros(n, bool))  # fmt: skip
        self._read_now: Callable[[BlockRead], BlockRead] = board.read_block_now  # bound once: every tick calls it
        # the reply to the sample in one compiled call where the board and the strings allow it (six, one board)
        self._one_call = OneCall(board, acquisition) if options.one_call and OneCall.supported(board, acquisition) \
            else None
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
        self.telemetry.one_call = self._one_call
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
            if self._one_call is not None:  # compiled (or loaded from numba's cache) before real time and the ticks
                reply_tick_warm_up()
            # after the Zenoh threads and the command worker started: they stay at normal priority
            self.realtime = _tune_process(self.opt)
            self.telemetry.set_realtime(self.realtime)
            self._bind(zs)
            gc.collect()
            gc.freeze()
            gc.disable()
            t_start = self._start_pacer()
            end_ns = None if self.opt.duration_s is None else t_start + int(self.opt.duration_s * 1e9)
            log.info(
                "core running: rig %s, %.0f Hz, calibration %s", self.opt.rig, self.opt.rate_hz, self.acq.calibration.id
            )
            await self._ticks(end_ns)
        finally:
            gc.enable()
            if self.realtime is not None:
                make_normal(self.realtime)  # the thread may live on (a test's): not real-time outside the loop
            if self.pacer is not None:
                self.pacer.stop()
            zs.stop_worker()
            self.commands.cancel()
            await self.link.close()
            self.telemetry.write_stats()
            if self.sync_out is not None or self.sync_in is not None:  # what the sync lines did, for the log
                log.info("sync: out %s, in %s", self.sync_out and self.sync_out.stats(),
                         self.sync_in and self.sync_in.stats())
            zs.undeclare()
            with contextlib.suppress(Exception):
                await self.board.close()
        return 0

    def _bind(self, zs: ZenohSide) -> None:
        """Bind once what every tick calls (the publisher's put, the history's record)."""
        self._put = zs.pose_pub.put
        if self.sync_in is not None:
            self.sync_in.put = zs.declare_sync_in()
        if self.sync_out is not None:
            self.sync_out.put = zs.declare_sync_out()
        self._record = self.history.record if self.history is not None else None

    def _start_pacer(self) -> int:
        """Arm the tick timer (and watch the board's socket beside it) -> the start time (monotonic ns)."""
        self.pacer = pacer = self._pacer_factory(self.period_ns)
        pacer.start()
        fd = self.board.fileno()
        if fd >= 0:
            pacer.watch(fd)
        t_start = time.monotonic_ns()
        self.telemetry.start(pacer, t_start)
        self._next_gc1_ns = t_start + 1_000_000_000
        self._next_housekeeping_ns = t_start + HOUSEKEEPING_NS
        return t_start

    async def _ticks(self, end_ns: int | None) -> None:
        """Tick until stopped (or ``end_ns``): without the event loop while it has nothing to do (module docs)."""
        pacer, loop, take_replies = self.pacer, self._loop, self.board.take_replies
        assert pacer is not None and loop is not None
        tasks = _TaskWatch(loop, asyncio.current_task())
        alive = tasks.alive
        try:
            while not self._stop.is_set():
                if alive:  # a task beside this one: asyncio runs between the ticks
                    tick = await pacer.next_tick()
                    self.telemetry.ticks_awaited += 1
                else:
                    tick = pacer.next_tick_now()
                    if tick is None:  # a datagram on the board's socket before the tick: nobody waits for it
                        take_replies()
                        continue
                await self._tick(tick)
                if end_ns is not None and tick.woke_ns >= end_ns:
                    break
                if tick.woke_ns >= self._next_housekeeping_ns:
                    # one loop iteration: signal handlers, the timers of whoever shares the loop
                    self._next_housekeeping_ns = tick.woke_ns + HOUSEKEEPING_NS
                    await asyncio.sleep(0)
        finally:
            tasks.close()

    def stop(self) -> None:
        self._stop.set()

    async def _tick(self, tick: Tick) -> None:
        """One tick: the read, the sample and its put, then the slack work. Awaits (the event loop runs) only for
        what needs the board beside the read: a sync-out edge's write, the homing-mode extra reads."""
        acq, tel = self.acq, self.telemetry
        tel.tick_started(tick.index)
        scheduled, woke = tick.scheduled_ns, tick.woke_ns
        fired = self.pacer.fired_ns
        wake = hop = -1  # telemetry.ROW: -1 where not measured
        if fired >= scheduled:
            wake, hop = fired - scheduled, woke - fired
        block = None
        if self.link.state == "ok":
            block, payload, t_sent, t_put, timings = self._read_and_put(tick)
            # sync out: the code's edge, if one is due, written now -- after the put, so nothing comes between the
            # reply and the put
            if self.sync_out is not None and (level := self.sync_out.due(block)) is not None:
                await self.sync_out.write(block, level, acq.last.seq, t_sent)
            self._after_read(block, payload)
        else:
            t_put = self._tick_without_read(tick)
            timings = _UNMEASURED
        # ---- slack work
        if acq.homing_mode or self.homing.watching:
            await self.homing.watch_index(block, self.pacer)
        fk = acq.last.fk_ns or -1
        if self.opt.publish_counts or acq.homing_mode:
            self.zenoh.publish_counts()
        if self.commands.queue:
            self.commands.apply_queued(self._loop)
        self._tick_ends(t_put)
        tel.add_row((woke - scheduled, wake, hop, *timings, fk, time.monotonic_ns() - woke))

    def _read_and_put(self, tick: Tick) -> tuple[BlockRead, bytes, int, int, tuple[int, ...]]:
        """The tick's read, its sample and the put -> (block, payload, t_sent, t_put, the ROW timings rtt,
        resume, build, put, work: -1 each for a failed read)."""
        t_sent = time.monotonic_ns()
        payload = None
        try:
            if self._one_call is not None:  # the reply's bytes to the sample's in one compiled call (reply_tick.py)
                block, payload, t_resume = self._one_call.read_and_build(tick, self._block, t_sent,
                                                                         self.stale_reply_ns)
            else:
                block = self._read_now(self._block)
                t_resume = time.monotonic_ns()
        except Exception as exc:  # only a misconfiguration raises here; keep ticking, flagged
            block = self.link.read_raised(exc)
            t_resume = time.monotonic_ns()
        if payload is None:  # (else an ordinary reply in time, its sample built by the one call)
            payload = self._two_call_sample(tick, block, t_sent, t_resume)
        t_built = time.monotonic_ns()
        self._put(payload)
        t_put = time.monotonic_ns()
        if not block.ok:
            return block, payload, t_sent, t_put, _UNMEASURED
        t_reply = block.t_mono_ns
        return block, payload, t_sent, t_put, (t_reply - t_sent, t_resume - t_reply, t_built - t_resume,
                                               t_put - t_built, t_put - t_reply)

    def _two_call_sample(self, tick: Tick, block: BlockRead, t_sent: int, t_resume: int) -> bytes:
        """The sample of a read the board client finished (``read_block_now``'s reading, or the one call's reply
        that was not ordinary): its failure, a reply after the timeout, or a reading."""
        acq = self.acq
        if block.ok and block.t_mono_ns - t_sent > self.stale_reply_ns:
            # The reply arrived after the read's timeout (``t_mono_ns`` is its arrival: the kernel's receive stamp
            # where there is one, else when it was read): the board answered late or the stamp could not be
            # trusted, so when the board sampled is unknown by up to that delay. It is a timed-out read:
            # BOARD_TIMEOUT, never a fresh pose.
            self.telemetry.stale_reply()
            payload = acq.sample_from_failure(tick, _STALE, block.t_ns, block.t_mono_ns, block.board_ticks)
        else:
            # arrived in time: judged by its arrival, dated by it (t_ns/t_mono_ns); read after the timeout (a
            # stalled thread), so published late: LATE says so
            payload = acq.sample_from_block(tick, block, t_resume - t_sent > self.stale_reply_ns)
        return payload

    def _after_read(self, block: BlockRead, payload: bytes) -> None:
        """After the put: the sync-in edge of the block's DIGIN, the history, the link's outage bookkeeping."""
        if self.sync_in is not None:  # sync in: an edge of the scanner's TTL in this block's DIGIN
            self.sync_in.after_block(block, self.acq.last.seq)
        if self._record is not None:
            self._record(self.acq.last.seq, payload)
        if block.ok:
            self.link.read_ok(block.t_mono_ns)
        else:
            self.link.read_failed(block)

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
        if self.commands.stepped:
            self.commands.step(self.pacer, self.period_ns)
        if tel.status_due(t_put):
            self.zenoh.publish_status(tel.status(t_put))  # (flushes the ticks' rows first)
            tel.status_sent(t_put)
        elif len(tel.rows) >= FLUSH_ROWS:
            tel.flush()
        self._collect_garbage()

    def _collect_garbage(self) -> None:
        """Young-generation collections in slack time only; a fuller one about once a second when there is room."""
        now = time.monotonic_ns()
        full = now >= self._next_gc1_ns
        if not full and gc.get_count()[0] <= 500:  # nothing to collect (most ticks): no slack to work out
            return
        if self.pacer.slack_ns() < self.opt.gc_slack_fraction * self.period_ns:
            return  # no room before the next tick
        if full:
            gen = 1
            self._next_gc1_ns = now + 1_000_000_000
        else:
            gen = 0
        t0 = time.perf_counter_ns()
        gc.collect(gen)
        self.telemetry.gc_ran(time.perf_counter_ns() - t0)

    # ------------------------------------------------------------------ commands, applied between two ticks
    def on_loop(self, fn: Callable[[], Any], timeout_s: float = 3.0, board: bool = False) -> Any:
        """Run ``fn`` on the tick loop between two ticks; return its result (or raise what it raised). Any thread.

        The job is queued for the ticks directly (a deque's append is atomic): the tick loop takes it at its next
        tick whether or not the event loop runs."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        loop = self._loop
        if loop is None or loop.is_closed():
            raise CommandError("the core is not running its loop (starting or stopping); retry in a second")
        self.commands.queue.append((fn, fut, board))
        try:
            return fut.result(timeout_s)
        except concurrent.futures.TimeoutError:
            raise CommandError(f"the core's loop did not apply the command within {timeout_s} s; retry") from None


class _TaskWatch:
    """The tasks alive on the loop beside the tick loop's own (``alive``: a set), kept as they are created -- the
    loop's task factory, wrapped -- and as they end (their done callbacks): what ``asyncio.all_tasks`` would say,
    without its cost per tick (~9 us on the 2-core VMs). ``close`` gives the loop its factory back."""

    def __init__(self, loop: asyncio.AbstractEventLoop, own: asyncio.Task | None) -> None:
        self.loop = loop
        self.alive: set[asyncio.Task] = set()
        for t in asyncio.all_tasks(loop):
            if t is not own:
                self._add(t)
        self._factory = loop.get_task_factory()
        loop.set_task_factory(self._create)

    def _add(self, task: asyncio.Task) -> None:
        if not task.done():
            self.alive.add(task)
            task.add_done_callback(self.alive.discard)

    def _create(self, loop: asyncio.AbstractEventLoop, coro: Any, **kwargs: Any) -> asyncio.Task:
        factory = self._factory
        task = factory(loop, coro, **kwargs) if factory is not None else asyncio.Task(coro, loop=loop, **kwargs)
        self._add(task)
        return task

    def close(self) -> None:
        if self.loop.get_task_factory() == self._create:
            self.loop.set_task_factory(self._factory)


class _Commands:
    """The commands queued for the ticks and those under way (the tick loop's; ``queue`` is appended to from the
    command worker's thread). Each is ``(fn, future, board)``: ``fn()`` applies it and gives the reply, or a
    generator (stepped: one step per tick, in slack time), or a coroutine (it needs the board: a task beside the
    ticks, during which the tick loop lets asyncio run)."""

    def __init__(self) -> None:
        self.queue: deque = deque()
        self.stepped: list = []
        self.board_tasks: set[asyncio.Task] = set()
        self._step_wait = 0

    def apply_queued(self, loop: asyncio.AbstractEventLoop) -> None:
        while self.queue:
            self._apply(self.queue.popleft(), loop)

    def _apply(self, job, loop: asyncio.AbstractEventLoop) -> None:
        fn, fut, _board = job
        try:
            result = fn()
            if callable(result):
                result = result()
            if inspect.isgenerator(result):  # stepped: one step per tick, in slack time (see step)
                self.stepped.append((result, fut))
                return
            if asyncio.iscoroutine(result):
                task = loop.create_task(result)
                self.board_tasks.add(task)
                task.add_done_callback(lambda t: self._finish_board_job(t, fut))
                return
            fut.set_result(result)
        except BaseException as exc:
            fut.set_exception(exc)

    def step(self, pacer: Pacer, period_ns: int) -> None:
        """A step of each stepped command when half a period is left, or anyway after 20 ticks without room (e.g.
        at 5 kHz); each step is well under 0.2 ms."""
        self._step_wait += 1
        if self._step_wait < 20 and pacer.slack_ns() <= period_ns // 2:
            return
        self._step_wait = 0
        for item in list(self.stepped):
            gen, fut = item
            try:
                next(gen)
            except StopIteration as stop:
                self.stepped.remove(item)
                fut.set_result(stop.value)
            except BaseException as exc:
                self.stepped.remove(item)
                fut.set_exception(exc)

    def cancel(self) -> None:
        """The core stops: the commands' tasks end (their callers get an error)."""
        for t in list(self.board_tasks):
            t.cancel()

    def _finish_board_job(self, task: asyncio.Task, fut: concurrent.futures.Future) -> None:
        self.board_tasks.discard(task)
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
