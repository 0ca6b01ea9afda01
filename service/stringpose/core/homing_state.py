"""Homing on the core's side: the reset sentinel of the homing command, the index latches, the index watch.

Homing itself is the control plane's job; the core applies its commands between two ticks and gives it the index
pulses (core/README.md, "Index pulses and homing mode").

The reset sentinel: a board power-cycled within a short outage comes back with every counter restarted at 0
wherever the strings were. Near the power-up pose nothing in the counts tells, and the old offsets would give valid
poses millimetres off. So homing arms a reset sentinel: the client writes a random marker into a spare encoder
channel (no string on it) and checks it in every real-time block; a reset puts it back to the power-up value, and
the client's ``on_reset`` clears the offsets before that very reading becomes a sample (core/board_link.py).
``homing enter`` arms a fresh marker and returns it; the control plane passes it back with ``set_offsets``
(refused if the board no longer reads it: it was reset during homing), and saves it with the offsets so a
restarted core verifies the board before trusting them. ``set_offsets`` without a marker arms a fresh one.

Index pulses: with the index-latch extension the ``counters`` command reads each channel's latch
(:meth:`Homing.read_latches`). A stock board has only the live I bit, so in homing mode every tick's reading feeds
a :class:`~stringpose.fpga.index_watch.FirstIndexWatch`, and on a stock board up to ``homing_extra_reads`` more
block reads per tick sample it faster, in the tick's slack, each with a short timeout of its own
(:meth:`Homing.watch_index`).
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ..fpga.index_watch import FirstIndexWatch
from ..fpga.timing import EXTRA_READ_GUARD_NS, EXTRA_READ_TIMEOUT_S, LATCH_TIMEOUT_S
from .acquisition import Acquisition
from .board import BlockRead, Board, BoardError
from .board_link import BoardLink
from .commands import CommandError, HomingRequest, apply_homing
from .pacer import Pacer

log = logging.getLogger("stringpose.core")



class Homing:
    """The homing command and the index pulses (loop thread; ``opt``: the core's CoreOptions)."""

    def __init__(self, acq: Acquisition, board: Board, link: BoardLink, opt: Any) -> None:
        self.acq = acq
        self.board = board
        self.link = link
        self.opt = opt
        n = acq.n_strings  # six, or seven or eight: every string's index pulse is watched
        self.index_watch = FirstIndexWatch(opt.index_spacing_counts, n=n)
        self.watching = False  # homing mode began and the watch has its readings since
        self.extra_reads = 0
        self.extra_failed = 0
        # the extra reads' (no allocation per read)
        self._block = BlockRead(counts=np.zeros(n, np.int64), index_live=np.zeros(n, bool),
                                enc_overflow=np.zeros(n, bool))  # fmt: skip

    # ------------------------------------------------------------------ the homing command and the reset sentinel
    def command(self, req: HomingRequest) -> Any:
        """Apply a homing command, arming or verifying the board's reset sentinel first (see the module docs) -> the
        reply, or a coroutine function that gives it (it needs the board: it runs beside the ticks).

        ``enter`` arms a fresh marker (the reply carries it as ``reset_sentinel``): a control plane that passes it
        back with ``set_offsets`` proves the board was not reset between entering homing and the offsets. A
        ``set_offsets`` with ``reset_sentinel`` is refused (nothing changed) when the board no longer reads that
        marker; without one a fresh marker is armed first (the caller vouches for the offsets as of now)."""
        acq, link, board = self.acq, self.link, self.board
        capable = board.reset_sentinel_capable
        if req.action not in ("enter", "set_offsets") or not capable:
            if req.reset_sentinel is not None and not capable:
                raise CommandError(
                    "homing: reset_sentinel given, but this board has no reset sentinel "
                    f"(link {link.state}, board.reset_sentinel off or no spare channel); send set_offsets without it"
                )
            r = apply_homing(acq, req, self.opt.range_mm)
            if req.action == "set_offsets":
                link.homing_lost_reason = ""
            return {**r, "reset_sentinel": board.reset_sentinel_marker}
        if link.state != "ok":
            raise CommandError(f"homing: the board link is {link.state}; the reset sentinel needs the board -- retry")

        async def run() -> dict[str, Any]:
            try:
                if req.action == "set_offsets" and req.reset_sentinel is not None:
                    why = await board.verify_reset_sentinel(req.reset_sentinel)
                    if why is not None:
                        raise CommandError(f"homing: {why}; these offsets are void -- home the encoders again")
                    marker = req.reset_sentinel
                else:
                    marker = await board.arm_reset_sentinel()
            except BoardError as exc:
                raise CommandError(f"homing: {exc}; nothing changed -- retry") from None
            r = apply_homing(acq, req, self.opt.range_mm)
            if req.action == "set_offsets":
                if marker is not None and board.reset_sentinel_marker != marker:
                    # the board reset while the command ran (a tick saw the sentinel change after it was checked)
                    acq.clear_offsets()
                    raise CommandError("homing: the board restarted while the offsets were applied; home again")
                link.homing_lost_reason = ""
            return {**r, "reset_sentinel": marker}

        return run

    # ------------------------------------------------------------------ index latches (latch extension)
    async def read_latches(self, attempts: int = 5, timeout_s: float = LATCH_TIMEOUT_S) -> dict[str, Any]:
        """The board's index latches, read beside the ticks (the client multiplexes transactions by tl).

        Six quadlet reads, each with a timeout of its own (at least ``timeout_s``: a loaded host answers later than
        the tick's read timeout); the block reads of the ticks keep theirs."""
        err = ""
        timeout_s = self.opt.timing.latch_timeout_s(timeout_s)
        for _ in range(attempts):
            if self.link.state != "ok":
                return {"latches_error": f"board link is {self.link.state}; no latches read"}
            try:
                r = await self.board.read_latches(timeout_s=timeout_s)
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

    # ------------------------------------------------------------------ index pulses from the live I bit
    def index_source(self) -> str | None:
        """'latch' (the latch extension), 'live' (a stock board: the live I bit), None (not known: no board link)."""
        src = self.board.index_source if self.link.state == "ok" else None
        return src if src in ("latch", "live") else None

    def index_state(self) -> dict[str, Any]:
        """``index_source`` and ``index_watch`` of the counters reply (see core/README.md)."""
        return {
            "index_source": self.index_source(),
            "index_watch": {
                **self.index_watch.as_dict(),
                "active": self.watching,
                "extra_reads": self.extra_reads,
                "extra_failed": self.extra_failed,
            },
        }

    async def watch_index(self, block: BlockRead | None, pacer: Pacer) -> None:
        """Homing mode (slack work of each tick): feed the first-index watch with the tick's reading, and on a stock
        board sample the I bit faster with up to ``homing_extra_reads`` more block reads while the tick's slack
        (``pacer``) allows. Samples are NOT_HOMED in homing mode, so these reads cost no valid pose; outside homing
        mode the watch keeps its last estimates for the counters reply."""
        if not self.acq.homing_mode:
            self.watching = False
            return
        if not self.watching:  # homing mode just began: start afresh
            self.watching = True
            self.index_watch.reset()
            self.extra_reads = self.extra_failed = 0
        if block is None or not block.ok:
            return
        try:
            if block.reset:
                self.index_watch.reset()
            self.index_watch.update(block.counts, block.index_live)
        except Exception as exc:  # nothing in the tick may raise: count it, forget what was seen
            self.extra_failed += 1
            self.index_watch.reset()
            log.warning("index watch: %s: %s", type(exc).__name__, exc)
            return
        if self.opt.homing_extra_reads > 0 and self.index_source() == "live":
            await self._extra_reads(self.opt.homing_extra_reads, pacer)

    async def _extra_reads(self, n: int, pacer: Pacer, timeout_s: float = EXTRA_READ_TIMEOUT_S) -> None:
        blk = self._block
        guard_ns = int(timeout_s * 1e9) + EXTRA_READ_GUARD_NS  # a read (or its timeout) must end before the next tick
        timeout_s = self.opt.timing.extra_read_timeout_s(timeout_s)
        try:
            for _ in range(n):
                if self.link.state != "ok" or pacer is None or pacer.slack_ns() < guard_ns:
                    break
                r = await self.board.read_block(blk, timeout_s=timeout_s, retries=0)
                self.extra_reads += 1
                if not r.ok:
                    self.extra_failed += 1
                    break
                if r.reset:
                    self.index_watch.reset()
                self.index_watch.update(r.counts, r.index_live)
        except Exception as exc:  # never let a diagnosis read stop the loop
            self.extra_failed += 1
            log.warning("extra index read failed: %s: %s", type(exc).__name__, exc)
