"""The core's telemetry: per-tick histograms and windows, the loop's counters, the status message, the run stats.

Per tick, the loop appends ONE tuple of its timings to ``rows`` (see ``ROW``; -1 where a figure does not apply) and
bumps a few counters: no call through this module and no histogram work in the tick (fourteen ``Histogram.add``
calls were 4.4-6.5 us of every tick, one tuple 0.1 us). ``flush`` bins the rows into the histograms with one
``np.add.at`` for all the columns (``stats.HistogramSet``: per-column ``add_many`` calls were ~70 numpy calls, twice
the CPU of a flush) and into the two windows; it runs before every status (so the status's percentiles include the
tick just before it), before the run stats, and in the tick's slack whenever ``rows`` reaches ``FLUSH_ROWS``.
The rest runs in slack time or at exit:

* :meth:`Telemetry.status` -- ``stringpose/<rig>/status`` (messages.Status, ``status_rate_hz``): rates since the
  previous status, lateness and FK percentiles of the window since then, the acquisition's, the loop's and the
  board's counters, the board link;
* :meth:`Telemetry.loop_counters`, :meth:`Telemetry.board_counters` -- also in the ``counters`` command's reply;
* :meth:`Telemetry.run_stats` / :meth:`Telemetry.write_stats` -- whole-run histograms (``--stats-file``).

Histograms (whole run): lateness (wake-up minus the scheduled time), FK, reply -> put returned, wake -> end of tick
work, reply -> the tick's read returns, sample build, put, board RTT (read_block_now called -> reply arrived),
timer wake (scheduled -> the timer's expiry seen), timer -> tick (from then to the tick: a poll's return without
the event loop, the event-loop hop while asyncio runs beside the ticks).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from stringpose_client.messages import Status

from .acquisition import Acquisition
from .board import Board
from .board_link import BoardLink
from .history import HistoryServer
from .pacer import Pacer
from .stats import HistogramSet, Window

log = logging.getLogger("stringpose.core")

# the columns of a tick's row (ns; -1: not measured this tick)
ROW = ("lateness", "wake", "hop", "rtt", "resume", "build", "put", "work", "fk", "tick")
FLUSH_ROWS = 2048


class Telemetry:
    """What the core measures and counts (loop thread; the command counters also from the command worker)."""

    def __init__(self, acq: Acquisition, board: Board, link: BoardLink, opt: Any,
                 history_server: HistoryServer | None) -> None:
        self.acq = acq
        self.board = board
        self.link = link
        self.opt = opt
        self.history_server = history_server
        self.realtime: Any = None  # stringpose.realtime.RealtimeState of the loop thread, once it runs
        self.pacer: Pacer | None = None
        self.lateness_win = Window()
        self.fk_win = Window()
        # the histogram of each ROW column, in order, binned together (stats.HistogramSet: one pass per flush)
        self._row_hists = HistogramSet(len(ROW))
        (self.lateness_hist,
         self.wake_hist,  # scheduled -> the timer's expiry seen (OS wake-up)
         self.hop_hist,  # expiry seen -> the tick runs (poll return, or the event-loop hop)
         self.rtt_hist,  # read_block_now called -> reply arrived
         self.resume_hist,  # board reply -> the tick's read returns
         self.build_hist,  # sample_from_block
         self.put_hist,  # publisher.put
         self.work_hist,  # board reply -> put returned
         self.fk_hist,
         self.tick_hist,  # wake -> end of tick work
         ) = self._row_hists.hists  # fmt: skip
        self.rows: list[tuple[int, ...]] = []  # one per tick since the last flush, columns ROW
        self.ticks = 0
        self.first_tick_index = 0
        self.last_tick_index = -1
        self.commands_ok = 0
        self.commands_refused = 0
        self.stale_replies = 0
        self.ticks_awaited = 0  # ticks waited for through the event loop (a task was alive beside the ticks)
        self.one_call = None  # the core's reply_tick.OneCall when the ticks use it (its counts in loop_counters)
        self.gc_collections = 0
        self.gc_time_ns = 0
        self.t_start_ns = 0
        self.next_status_ns = 0
        self._cpu_start = (0, 0)  # process and loop-thread CPU time when the loop started (ns)
        self._status_seq_mark = 0
        self._status_time_mark = 0
        self._status_valid_mark = 0

    def start(self, pacer: Pacer, now_ns: int) -> None:
        """The loop starts at ``now_ns``, paced by ``pacer``: the first status is due now."""
        self.pacer = pacer
        self.t_start_ns = self.next_status_ns = self._status_time_mark = now_ns
        self._cpu_start = (time.process_time_ns(), time.thread_time_ns())

    def set_realtime(self, state: Any) -> None:
        """What the loop thread obtained (stringpose.realtime.RealtimeState): the status's realtime fields."""
        self.realtime = state

    # ------------------------------------------------------------------ per tick (the loop's)
    def tick_started(self, index: int) -> None:
        """A tick with this index (its sample's seq) begins."""
        if self.ticks == 0:
            self.first_tick_index = index
        self.ticks += 1
        self.last_tick_index = index

    def stale_reply(self) -> None:
        """The tick's reply came after its read timeout: its sample is a timed-out read (``stale_replies``)."""
        self.stale_replies += 1

    def add_row(self, row: tuple[int, ...]) -> None:
        """One tick's timings (columns ``ROW``), binned at the next flush."""
        self.rows.append(row)

    def status_due(self, now_ns: int) -> bool:
        return now_ns >= self.next_status_ns

    def status_sent(self, now_ns: int) -> None:
        """A status went out at ``now_ns``: the next is due one status period later."""
        self.next_status_ns = now_ns + int(1e9 / self.opt.status_rate_hz)

    def gc_ran(self, duration_ns: int) -> None:
        """A garbage collection in the tick's slack took ``duration_ns``."""
        self.gc_time_ns += duration_ns
        self.gc_collections += 1

    def flush(self) -> None:
        """Bin the ticks' rows into the histograms and the status windows (lateness, FK)."""
        rows = self.rows
        if not rows:
            return
        self.rows = []
        a = np.array(rows, dtype=np.int64)
        self._row_hists.add_rows(a)  # each column's values >= 0 into its histogram
        self.lateness_win.add_many(a[:, 0])
        fk = a[:, 8]
        self.fk_win.add_many(fk[fk > 0])

    def _missed(self) -> int:
        sched = self.pacer.schedule if self.pacer else None
        return sched.missed if sched else 0

    def board_counters(self) -> dict[str, int]:
        try:
            stats = self.board.stats
        except Exception:  # noqa: BLE001 -- a board's counters never take the status down
            return {}
        if isinstance(stats, dict):
            return {str(k): int(v) for k, v in stats.items() if isinstance(v, int | float)}
        return {}

    def loop_counters(self) -> dict[str, int]:
        return {
            "ticks": self.ticks,
            "missed_ticks": self._missed(),
            "commands_ok": self.commands_ok,
            "commands_refused": self.commands_refused,
            "gc_collections": self.gc_collections,
            "gc_time_us": self.gc_time_ns // 1000,
            "stale_replies": self.stale_replies,
            "ticks_awaited": self.ticks_awaited,
            # good replies whose sample the one compiled call built, and those the two-call path finished
            "one_call_samples": self.one_call.calls if self.one_call is not None else 0,
            "two_call_replies": self.one_call.two_calls if self.one_call is not None else 0,
            **(self.history_server.counters() if self.history_server is not None else {}),
        }

    def status(self, now_ns: int | None = None) -> Status:
        """The status message; starts the next status's window."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        self.flush()
        acq, link = self.acq, self.link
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
            missed_ticks=self._missed(),
            late_ticks=c.late,
            board_timeouts=c.board_timeouts,
            board_errors=c.board_errors,
            fk_failures=c.fk_failures,
            valid_fraction=dvalid / dseq if dseq > 0 else 0.0,
            homed=acq.homed,
            homing_mode=acq.homing_mode,
            calibration=acq.calibration.id,
            board_link=link.state,
            board_info=link.info,
            counters={
                **c.as_dict(),
                **self.loop_counters(),
                **{f"board_{k}": v for k, v in self.board_counters().items()},
            },
            uncalibrated=acq.calibration.uncalibrated,
            tared=acq.tare is not None,
            length_jump_latched=acq.jump_latched,
            homing_lost_reason=link.homing_lost_reason,
            fk_p50_us=fk50,
            fk_p99_us=fk99,
            last_flags=acq.last.flags,
            **self._realtime_fields(),
        )
        self._status_time_mark = now_ns
        self._status_seq_mark = c.samples
        self._status_valid_mark = c.valid
        self.lateness_win.reset()
        self.fk_win.reset()
        return st

    def _realtime_fields(self) -> dict[str, Any]:
        """Status's realtime fields: what the loop thread obtained (stringpose.realtime); not yet known: refused."""
        rt = self.realtime
        if rt is None:
            return {"realtime": False, "realtime_priority": 0, "realtime_reason": "the loop has not started"}
        return rt.as_status()

    def run_stats(self) -> dict[str, Any]:
        self.flush()
        now = time.monotonic_ns()
        elapsed = (now - self.t_start_ns) / 1e9 if self.t_start_ns else 0.0
        scheduled = self.last_tick_index - self.first_tick_index + 1 if self.ticks else 0
        return {
            "rate_hz_target": self.opt.rate_hz,
            "elapsed_s": elapsed,
            "ticks": self.ticks,
            "scheduled_ticks": scheduled,
            "missed_ticks": self._missed(),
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
            # CPU time per second of the run: the whole process (Zenoh's threads too) and the loop thread alone
            # (run_stats runs on the loop thread)
            "cpu": {"process_fraction": (time.process_time_ns() - self._cpu_start[0]) / 1e9 / elapsed
                    if elapsed > 0 else 0.0,
                    "loop_thread_fraction": (time.thread_time_ns() - self._cpu_start[1]) / 1e9 / elapsed
                    if elapsed > 0 else 0.0},
            "loop": self.loop_counters(),
            "board": self.board_counters(),
            **self._realtime_fields(),
        }

    def write_stats(self) -> None:
        """The run stats to ``stats_file`` (when set)."""
        if self.opt.stats_file is None:
            return
        try:
            Path(self.opt.stats_file).write_text(json.dumps(self.run_stats(), indent=1))
        except OSError as exc:
            log.error("could not write stats file %s: %s", self.opt.stats_file, exc)
