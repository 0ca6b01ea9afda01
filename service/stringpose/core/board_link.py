"""The core's board link: identification, outages, board resets, and when they void the homing.

The loop starts publishing at once; identification runs as a task beside the ticks (no reads are made meanwhile,
so the client is never used concurrently) and is retried every ``identify_retry_ms`` until the board answers (ten
times slower for a board that is not usable). A run of failed reads longer than ``reconnect_after_ms`` drops the
link back to "connecting" and re-identifies. States (``BoardLink.state``): "connecting" (no read is made: samples
are BOARD_TIMEOUT), "ok", "error" (the board is not usable as configured: BOARD_ERROR).

When the homing offsets stop being trustworthy the link clears them and says why (``homing_lost_reason``):
* the board was silent for longer than ``outage_unhome_ms``, or identifies differently after an outage;
* the client saw the board restart (``on_reset``: its reset sentinel, or the counters back at the power-up value);
* homed with no armed reset sentinel (``board.reset_sentinel`` off, or no spare channel), a read outage longer
  than ``unverified_outage_unhome_ms`` (a power cycle cannot be ruled out).
Started homed (``--homing-offsets``), the link arms the reset sentinel at the first identification.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any

from .acquisition import Acquisition
from .board import BlockRead, Board, ReadFailure, board_info_dict

log = logging.getLogger("stringpose.core")


class BoardLink:
    """The link to one board (loop thread only). ``opt``: the core's CoreOptions; ``period_ns``: the tick period."""

    def __init__(self, board: Board, acq: Acquisition, opt: Any, period_ns: int) -> None:
        self.board = board
        self.acq = acq
        self.opt = opt
        self.period_ns = period_ns
        self.state = "connecting"
        self.info: dict[str, Any] = {}
        self.homing_lost_reason = ""
        self.fail_streak = 0
        self.last_ok_mono_ns = 0
        self._identify_task: asyncio.Task | None = None
        self._next_identify_ns = 0
        self._identify_error = ""
        self._tasks: set[asyncio.Task] = set()
        board.on_reset = self.on_board_reset

    @property
    def failure(self) -> ReadFailure:
        """Why a tick makes no read while the link is not ok."""
        return ReadFailure.NOT_CONNECTED if self.state == "connecting" else ReadFailure.UNUSABLE

    async def close(self) -> None:
        """Stop identifying (and arming): the core is stopping."""
        for t in list(self._tasks):
            t.cancel()
        if self._identify_task is not None:
            self._identify_task.cancel()
            with contextlib.suppress(BaseException):
                await self._identify_task

    # ------------------------------------------------------------------ what the ticks report
    def read_raised(self, exc: Exception) -> BlockRead:
        """A read raised (only a misconfiguration does): re-identify; the tick's sample is BOARD_ERROR."""
        log.error("board read failed: %s: %s; re-identifying", type(exc).__name__, exc)
        self.state = "error"
        self.acq.board_identified = False
        return BlockRead(error=ReadFailure.UNUSABLE, t_ns=time.time_ns(), t_mono_ns=time.monotonic_ns())

    def read_failed(self, block: BlockRead) -> None:
        """A tick's read failed: an outage long enough voids an unverified homing, a longer one the link."""
        self.fail_streak += 1
        self.unhome_if_unverified_outage(block.t_mono_ns)
        if self.fail_streak * self.period_ns > self.opt.reconnect_after_ms * 1e6:
            self.state = "connecting"
            self.acq.board_identified = False
            log.warning("board link lost after %d failed reads (%s); re-identifying", self.fail_streak, block.error)

    def not_connected(self, now_ns: int) -> None:
        """A tick without a read (the link is not ok): the outage rule, and identify when it is time."""
        self.unhome_if_unverified_outage(now_ns)
        if (self._identify_task is None or self._identify_task.done()) and now_ns >= self._next_identify_ns:
            self._identify_task = asyncio.get_running_loop().create_task(self._identify())

    def unhome_if_unverified_outage(self, now_mono_ns: int) -> None:
        """Homed with no armed reset sentinel: a read outage long enough to hide a power cycle voids the homing."""
        last = self.last_ok_mono_ns
        if not self.acq.homed or not last or self.board.reset_sentinel_marker is not None:
            return
        gap_ms = (now_mono_ns - last) / 1e6
        if gap_ms > self.opt.unverified_outage_unhome_ms:
            self.homing_lost(
                f"the board did not answer for {gap_ms:.0f} ms (> unverified_outage_unhome_ms "
                f"{self.opt.unverified_outage_unhome_ms:g}) and has no armed reset sentinel, so a power cycle "
                "cannot be ruled out -- home the encoders again"
            )

    def homing_lost(self, reason: str) -> None:
        """Clear the homing offsets (samples are NOT_HOMED until homed again) and say why."""
        self.acq.clear_offsets()
        self.homing_lost_reason = reason
        log.warning("homing cleared: %s", reason)

    def on_board_reset(self, node: int, reason: str) -> None:
        """The client saw the board restart (loop thread): its counters restarted, the homing offsets are void."""
        if self.acq.homed:
            self.homing_lost(f"board node {node} was reset ({reason}) -- home the encoders again")
        else:
            self.acq.reset_references()

    # ------------------------------------------------------------------ identification
    async def _identify(self) -> None:
        opt = self.opt
        try:  # identify is not in the tick: it may wait as long as the config says
            info = await self.board.identify(timeout_s=opt.timing.control_timeout_s, retries=opt.identify_retries)
        except Exception as exc:  # the board did not answer (-> BOARD_TIMEOUT), or is not usable (-> BOARD_ERROR)
            unusable = isinstance(exc, ValueError)
            self.state = "error" if unusable else "connecting"
            self.acq.board_identified = False
            self._next_identify_ns = time.monotonic_ns() + int(opt.identify_retry_ms * 1e6 * (10 if unusable else 1))
            msg = f"{type(exc).__name__}: {exc}"
            if msg != self._identify_error:
                self._identify_error = msg
                (log.error if unusable else log.warning)("board identify failed (will retry): %s", msg)
            return
        self._identified(board_info_dict(info))

    def _identified(self, new_info: dict[str, Any]) -> None:
        now = time.monotonic_ns()
        reasons = []
        if self.info and new_info != self.info:
            reasons.append(f"the board identifies differently now ({new_info} vs {self.info})")
        if self.last_ok_mono_ns and now - self.last_ok_mono_ns > self.opt.outage_unhome_ms * 1e6:
            reasons.append(
                f"the board was silent for {(now - self.last_ok_mono_ns) / 1e9:.1f} s "
                f"(> {self.opt.outage_unhome_ms:.0f} ms): it may have been power-cycled"
            )
        if reasons and self.acq.homed:
            self.homing_lost("; ".join(reasons) + " -- home the encoders again")
        n_ch = new_info.get("n_channels")
        if isinstance(n_ch, int) and n_ch < 6:
            self.state = "error"
            self.acq.board_identified = False
            self._next_identify_ns = now + int(2e9)
            log.error("board has %d encoder channels; six strings need a DQLA (8) or two QLA boards", n_ch)
            return
        first = not self.info
        self.info = new_info
        b = self.board
        if first and self.acq.homed and b.reset_sentinel_capable and b.reset_sentinel_marker is None:
            task = asyncio.get_running_loop().create_task(self._arm_sentinel_at_start())
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        self.acq.board_identified = True
        self.acq.reset_references(keep_latch=True, keep_trust=True)
        self.fail_streak = 0
        self._identify_error = ""
        self.state = "ok"
        log.info("board identified: %s", new_info)
        if first and not getattr(b, "reset_sentinel_capable", True):
            # every channel wired (eight strings on a DQLA) or board.reset_sentinel off: said once, not silently
            log.warning("no reset sentinel (no spare encoder channel, or board.reset_sentinel false): a read outage "
                        "> %g ms unhomes, and a board reset is otherwise seen only by the zero jump or a silence",
                        self.opt.unverified_outage_unhome_ms)  # fmt: skip

    async def _arm_sentinel_at_start(self) -> None:
        """Started homed (--homing-offsets): arm the reset sentinel at the first identification."""
        try:
            marker = await self.board.arm_reset_sentinel()
        except Exception as exc:  # noqa: BLE001 -- reported; the outage rule covers an unarmed homing
            log.warning("could not arm the reset sentinel (%s); outages > %g ms will unhome", exc,
                        self.opt.unverified_outage_unhome_ms)
            return
        log.info("reset sentinel armed (marker %s)", marker)
