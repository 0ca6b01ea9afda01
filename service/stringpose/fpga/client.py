"""asyncio UDP client of the dVRK FPGA board (or of ``stringpose emulator``, which speaks the same protocol).

:class:`BoardClient` implements :class:`stringpose.fpga.board.Board` from these parts, each in its own module:

* :mod:`~stringpose.fpga.types` -- what a read gives (BlockRead, BoardInfo), why it failed (ReadFailure), the errors;
* :mod:`~stringpose.fpga.transport` -- one datagram endpoint serving every transaction: transaction labels (tl, 6
  bits), send/receive, expiry, stale and late replies;
* :mod:`~stringpose.fpga.decode` -- identify registers -> BoardInfo, the block's layout (requests pre-encoded per
  (board, tl) at identify time, so the 1 kHz path does no packet building), a reply's fields;
* :mod:`~stringpose.fpga.unwrap` -- the pure count unwrapper (24-bit counters -> continuous counts);
* :mod:`~stringpose.fpga.reset_detect` -- board reset detection (sentinel, zero jump, silence) and the block
  timestamp window.

What the caller gets (``read_block``) never raises for transport trouble: timeouts, dropped requests and
garbage come back as ``BlockRead(ok=False, error=ReadFailure...)`` and are counted in ``stats``. Only a fatal
misconfiguration raises :class:`BoardConfigError` (calling before ``identify``, a channel map the board
cannot serve, a board that is not a QLA/DQLA). Each read, identify and quadlet read takes the client's
``timeout_s``/``retries`` unless the call gives its own (the core's ticks, its identify and its homing-mode extra
reads each wait differently on one client).

Real-time block size
    By default (``read_mode="full"``) the client reads the whole real-time block the host library reads,
    4 + 2*NM + 5*NE quadlets for firmware rev 8+ (60 for a DQLA), so a real board sees exactly the request
    the dVRK software sends. ``read_mode="short"`` reads only quadlets 0 .. ENC_DATA of the highest mapped
    channel (18 quadlets for a DQLA with strings on channels 1-6): 70 % fewer bytes per read, which the
    emulator serves; use it only with boards known to answer short block reads.

Two QLA boards
    Legs map to (node, channel) pairs (``nodes``/``channels``). Each node gets its own block read per tick;
    both requests are sent back to back and awaited together. By default every node is reached at
    ``host:port`` (a hub board forwarding to the others needs ``noforward=False``); ``addresses`` maps a
    node to its own (host, port) when each board has its own IP (Ethernet-only, firmware rev 9+).

Counts
    Continuous int64 counts (:mod:`~stringpose.fpga.unwrap`), multiplied by the leg's ``direction`` (+1: a longer
    string counts up). A preload restarts the unwrapping of that leg at the preloaded value.

Board resets (:mod:`~stringpose.fpga.reset_detect` says what signals one)
    On a reset the client restarts unwrapping from the board's values, bumps ``stats['resets']``, sets
    ``BlockRead.reset`` on that reading and calls ``on_reset(node, reason)`` if given. Homing offsets are
    void after a reset: the caller must re-home. A reply whose block timestamp the host's clock rules out, or a
    first reset-sentinel mismatch, is discarded as MALFORMED (``bad_timestamps``, ``sentinel_glitches``).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from typing import Any, Literal

import numpy as np

from . import block_kernel, codec
from . import registers as reg
from .decode import (
    IDENTIFY_REGISTERS,
    board_info,
    check_channel_map,
    digital_word,
    plan_block,
    usable_channels,
)
from .index import IndexEdge, IndexEdgeDetector, IndexEdgeDetectors
from .reset_detect import (
    RESET_ZERO_TOL,
    ZERO_JUMP_REASON,
    ResetSentinels,
    Sentinel,
    Silence,
    TimestampWindow,
    identity_changed,
)
from .timing import CONTROL_TIMEOUT_S
from .transport import Transport, resolve_ipv4, split_host_port
from .types import MAX_LEGS, N_LEGS, BlockRead, BoardConfigError, BoardError, BoardInfo, LatchUnsupported, ReadFailure
from .unwrap import CountUnwrapper

__all__ = [
    "BoardClient", "BoardConfigError", "BoardError", "BoardInfo", "IndexEdge", "IndexEdgeDetector",
    "IndexEdgeDetectors", "LatchUnsupported", "N_LEGS", "ReadFailure",
]

_TIMEOUT, _MALFORMED = ReadFailure.TIMEOUT, ReadFailure.MALFORMED
_BRESPONSE = codec.TCODE_BRESPONSE
_HEADER = codec.BRESPONSE_HEADER
_U8 = np.uint8
_frombuffer = np.frombuffer
_apply_reply = block_kernel.apply_reply
_DISCARD, _LOST, _GLITCH = block_kernel.A_DISCARD, block_kernel.A_LOST, block_kernel.A_GLITCH
_BAD_TIMESTAMP = block_kernel.A_BAD_TIMESTAMP

StatsKeys = (
    "sent", "received", "block_reads", "quadlet_reads", "quadlet_writes", "ok_reads", "failed_reads",
    "timeouts", "retries", "malformed", "dropped", "stale_tl", "duplicates", "late", "foreign", "send_errors",
    "socket_errors", "resets", "jumps", "identify", "sentinel_glitches", "bad_timestamps",
)


class _Board:
    """Per-node state: address, identity (read by ``identify``), the block plan's requests and offsets (``prepare``),
    reset detection."""

    def __init__(self, node: int, legs: list[int], silence_s: float) -> None:
        self.node = node
        self.addr: tuple[str, int] = ("", 0)
        self.info: BoardInfo | None = None
        self.legs = legs  # leg indices on this board
        self.nbytes = 0
        self.block_requests: list[bytes] = []
        self.enc_offsets: list[tuple[int, int]] = []  # (leg, byte offset of its ENC_DATA in the reply)
        self.enc_legs = np.zeros(0, np.int64)
        self.enc_offs = np.zeros(0, np.int64)
        self.sentinel = Sentinel()
        self.window = TimestampWindow()
        self.silence = Silence(silence_s)

    async def identify(self, read_quadlet: Callable[..., Awaitable[int | None]], timeout_s: float, retries: int,
                       index_mode: str) -> BoardInfo:
        """Read the identify registers through ``read_quadlet(node, address, timeout_s, retries)`` -> BoardInfo;
        BoardError when a required one gets no reply, BoardConfigError for a board stringpose cannot read."""
        regs: list[int | None] = []
        for address, required in IDENTIFY_REGISTERS:
            v = await read_quadlet(self.node, address, timeout_s, retries)
            if v is None and required:
                raise BoardError(
                    f"no reply from board node {self.node} at {self.addr[0]}:{self.addr[1]} reading {required} "
                    f"(0x{address:X}) after {retries + 1} attempt(s) of {timeout_s * 1000:g} ms: is the board (or "
                    "`stringpose emulator`) running there, and are board.host/port/node right?")
            regs.append(v)
        return board_info(self.node, f"{self.addr[0]}:{self.addr[1]}", *regs, index_mode)  # type: ignore[arg-type]

    async def recheck(self, read_quadlet: Callable[..., Awaitable[int | None]], timeout_s: float, retries: int,
                      index_mode: str) -> str | None:
        """After a long silence: identify again -> why the board is another one now (a reset), None when it is the
        same or does not answer."""
        old = self.info
        try:
            new = await self.identify(read_quadlet, timeout_s, retries, index_mode)
        except (BoardError, BoardConfigError):
            return None
        if not identity_changed(old, new):
            return None
        self.info = new
        return f"board identity changed after a silence: {old} -> {new}"

    def prepare(self, channels: Sequence[int], reset_sentinel: bool, read_mode: str, noforward: bool) -> None:
        """After identify (``info``): check the channel map, choose the sentinel's channel, plan the block reads."""
        info = self.info
        assert info is not None
        check_channel_map(info, self.node, self.legs, channels)
        chans = [channels[i] for i in self.legs]
        spare = [c for c in range(1, usable_channels(info) + 1) if c not in chans] if reset_sentinel else []
        self.sentinel.choose(spare)  # keeps the channel over a re-identify (an armed marker lives there)
        plan = plan_block(info, self.node, self.legs, channels, self.sentinel.channel, read_mode, noforward)
        self.nbytes, self.block_requests, self.enc_offsets = plan.nbytes, plan.requests, plan.enc_offsets
        self.enc_legs = np.array([leg for leg, _ in plan.enc_offsets], np.int64)  # (the compiled decode's)
        self.enc_offs = np.array([off for _, off in plan.enc_offsets], np.int64)
        if self.sentinel.channel is not None:
            self.sentinel.offset = plan.sentinel_offset
        self.silence.last = time.monotonic()


class _BlockReader:
    """The real-time block reads: the attempts (with retries) and how one block reply becomes part of a reading.

    A reply: its timestamp against the host's clock and the reset sentinel (fpga.reset_detect), each leg's ENC_DATA
    (fpga.decode), the unwrap (fpga.unwrap), then the zero jump and the silence (fpga.reset_detect). A detected reset
    goes to ``on_reset(board, reason, reading)``, a reply after a long silence to ``on_silence(board)``."""

    def __init__(self, transport: Transport, directions: Sequence[int], max_step_counts: int, first: _Board,
                 timestamp_check: bool, on_reset: Callable[[_Board, str, BlockRead], None],
                 on_silence: Callable[[_Board], None]) -> None:
        self.stats = transport.stats
        self.transport = transport
        self.alloc_tl = transport.alloc_tl  # bound once: the per-tick path calls them
        self.transact = transport.transact
        self.unwrap = CountUnwrapper(directions, max_step_counts, RESET_ZERO_TOL)
        n = len(directions)
        self.pos = np.zeros(n, np.int64)  # the positions of the reply being applied (leg order, board sign)
        self.board_ticks = 0  # of the first board
        # the last good reading
        self.last = BlockRead(counts=np.zeros(n, np.int64), index_live=np.zeros(n, bool),
                              enc_overflow=np.zeros(n, bool))  # fmt: skip
        self.first = first
        self.timestamp_check = timestamp_check
        self.on_reset = on_reset
        self.on_silence = on_silence

    async def attempts(self, b: _Board, timeout_s: float, retries: int) -> tuple[tuple | None, ReadFailure, int]:
        """Block read requests to ``b`` until one is answered -> (reply, None, attempts) or (None, why, attempts)."""
        err = _TIMEOUT
        for attempt in range(retries + 1):
            if attempt:
                self.stats["retries"] += 1
            tl = self.alloc_tl()
            w = b.window
            w.sends += 1
            w.last_send_ns = time.monotonic_ns()
            r = await self.transact(tl, b.block_requests[tl], codec.TCODE_BRESPONSE, b.node, b.nbytes, b.addr,
                                    timeout_s)
            if isinstance(r, tuple):
                return r, None, attempt + 1
            err = r
        return None, err, retries + 1

    def attempts_now(self, boards: list[_Board], timeout_ns: int, retries: int) -> tuple[list | None, ReadFailure,
                                                                                          int]:
        """The blocking counterpart of ``attempts`` for every board at once (the real-time path, ``read_block_now``):
        one request to each board, then wait on the socket until all are answered or ``timeout_ns`` has passed;
        an unanswered board is asked again, ``retries`` times at most -> (replies in ``boards`` order, None,
        attempts) or (None, why, attempts)."""
        transport, stats, clock = self.transport, self.stats, time.monotonic_ns
        if len(boards) == 1:  # the usual rig (one DQLA): no lists
            b = boards[0]
            w = b.window
            begin, wait_one, alloc_tl = transport.begin, transport.wait_one, self.alloc_tl
            requests, node, nbytes, addr = b.block_requests, b.node, b.nbytes, b.addr
            r: tuple | ReadFailure = _TIMEOUT
            for attempt in range(retries + 1):
                if attempt:
                    stats["retries"] += 1
                tl = alloc_tl()
                w.sends += 1
                t_send = w.last_send_ns = clock()
                begin(tl, requests[tl], _BRESPONSE, node, nbytes, addr)
                r = wait_one(tl, t_send + timeout_ns)
                if r.__class__ is tuple:
                    return [r], None, attempt + 1
            return None, r, retries + 1  # type: ignore[return-value]
        replies: list = [None] * len(boards)
        todo = list(range(len(boards)))
        err = _TIMEOUT
        attempts = 0
        for attempt in range(retries + 1):
            if attempt:
                stats["retries"] += len(todo)
            tls = []
            for k in todo:
                b = boards[k]
                tl = self.alloc_tl()
                w = b.window
                w.sends += 1
                w.last_send_ns = clock()
                transport.begin(tl, b.block_requests[tl], codec.TCODE_BRESPONSE, b.node, b.nbytes, b.addr)
                tls.append(tl)
            attempts += len(todo)
            transport.wait(tls, clock() + timeout_ns)
            left = []
            for k, tl in zip(todo, tls, strict=True):
                r = transport.result(tl)
                if isinstance(r, tuple):
                    replies[k] = r
                else:
                    err = r
                    left.append(k)
            if not left:
                return replies, None, attempts
            todo = left
        return None, err, attempts

    def apply(self, b: _Board, reply: tuple, res: BlockRead, seq: int) -> bool:
        """Decode one validated block reply into ``res`` and advance the unwrap state of its legs.

        False for a reply whose contents are implausible: a timestamp the host clock rules out (nothing changed),
        or a first reset-sentinel mismatch (its timestamp, plausible, still counts in ``board_ticks``; no counts
        changed). The reply is the one to the latest block request sent to ``b``. The decode, the timestamp
        window, the sentinel's verdict and the unwrap are one compiled call (``block_kernel.apply_reply``, whose
        specification is fpga.decode, fpga.reset_detect and fpga.unwrap's Python); a reply found implausible
        changes no counts (the caller restores the reading's arrays)."""
        return self.applied(b, reply, res, *_apply_reply(*self.kernel_args(b, reply, res, seq)))

    def kernel_args(self, b: _Board, reply: tuple, res: BlockRead, seq: int) -> tuple:
        """``apply_reply``'s arguments for ``reply`` of ``b`` into ``res`` (the caller makes the compiled call, or a
        compiled call that makes it, then hands what it found to ``applied``)."""
        unwrap = self.unwrap
        return (_frombuffer(reply[0], _U8), b.enc_legs, b.enc_offs, _HEADER, b.window.a, b.sentinel.a,
                self.timestamp_check, reply[2], unwrap.state, seq, unwrap.max_step, unwrap.reset_zero_tol, self.pos,
                res.index_live, res.enc_overflow)

    def applied(self, b: _Board, reply: tuple, res: BlockRead, verdict: int, ts: int, status: int, got: int,
                n_big: int, reset: bool) -> bool:
        """What ``apply_reply`` found in ``reply`` -> the reading's fields, the counters and the callbacks (a reset
        to ``on_reset``, a reply after a long silence to ``on_silence``); False for a reply ruled out."""
        data, t_ns, t_mono_ns = reply
        unwrap = self.unwrap
        if verdict == _BAD_TIMESTAMP:
            self.stats["bad_timestamps"] += 1
            return False
        res.t_ns = t_ns
        res.t_mono_ns = t_mono_ns
        if b is self.first:
            self.board_ticks += ts + 1
            res.timestamp_ticks = ts
            res.board_ticks = self.board_ticks
            res.status = status
            res.digital_word = digital_word(data)  # the DIGIN quadlet (sync in: core/sync_in.py)
        if verdict == _DISCARD:  # maybe a corrupted reply: the next reading decides
            return False
        sentinel = b.sentinel
        if verdict == _LOST:  # (the kernel disarmed it and restarted the legs at the board's values)
            sentinel.lost(got)
        elif verdict == _GLITCH:
            self.stats["sentinel_glitches"] += 1
        unwrap.reset = reset
        if n_big:  # rare: was it the board restarting? (the unwrap asked reset_detect.at_power_up's question)
            self.stats["jumps"] += n_big
        silent = b.silence.reply(t_mono_ns * 1e-9)  # (the reply's arrival: the same clock as time.monotonic)
        if verdict == _LOST:
            res.sentinel_lost = True
            self.on_reset(b, sentinel.lost_reason, res)
        elif reset:
            self.on_reset(b, ZERO_JUMP_REASON, res)
        elif silent:
            self.on_silence(b)
        return True

    def start(self, out: BlockRead | None) -> BlockRead:
        """A real-time read begins: the BlockRead to fill (``out``, or a new one with the last good values)."""
        last = self.last
        res = out if out is not None else BlockRead(counts=last.counts.copy(), index_live=last.index_live.copy(),
                                                    enc_overflow=last.enc_overflow.copy())
        res.reset = False
        res.sentinel_lost = False
        self.stats["block_reads"] += 1
        return res

    def apply_all(self, boards: list[_Board], replies: Sequence[tuple], res: BlockRead, seq: int) -> BlockRead:
        """Every board's reply (in ``boards`` order) into ``res`` -> the finished reading, or MALFORMED when a
        reply's contents were ruled out (``apply``)."""
        if len(boards) == 1:
            ok = self.apply(boards[0], replies[0], res, seq)
        else:
            ok = True
            for b, reply in zip(boards, replies, strict=True):
                ok = self.apply(b, reply, res, seq) and ok
        return self.finish(res) if ok else self.fail(res, _MALFORMED)

    def fail(self, res: BlockRead, err: ReadFailure) -> BlockRead:
        """A read that failed with ``err``: flagged, with the last good reading's values."""
        self.stats["failed_reads"] += 1
        res.ok = False
        res.error = err
        res.t_ns = time.time_ns()
        res.t_mono_ns = time.monotonic_ns()
        last = self.last
        if res is not last:
            res.counts[:] = last.counts
            res.index_live[:] = last.index_live
            res.enc_overflow[:] = last.enc_overflow
        return res

    def latched(self, quadlets: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """Every leg's LATCH quadlet -> (latch counters, latched counts unwrapped against the latest reading)."""
        counter = np.empty(len(quadlets), np.int64)
        latched = np.empty(len(quadlets), np.int64)
        for i, q in enumerate(quadlets):
            counter[i], pos = reg.fields_from_latch(q)
            latched[i] = self.unwrap.unwrap_near(i, pos)
        return counter, latched

    def finish(self, res: BlockRead) -> BlockRead:
        """A read every board answered: the continuous counts in leg sign; it becomes the last good reading."""
        self.stats["ok_reads"] += 1
        res.ok = True
        res.error = None
        counts = res.counts
        counts[:] = self.unwrap.out
        last = self.last
        last.counts[:] = counts
        last.index_live[:] = res.index_live
        last.enc_overflow[:] = res.enc_overflow
        return res


class _ControlPath:
    """The board client's control path beside the real-time reads: preloads, index latches, the reset sentinels,
    quadlet reads and writes (each a transaction of its own on the client's transport). A part of
    :class:`BoardClient`, which sets the attributes below."""

    _transport: Transport
    _reader: _BlockReader
    _sentinels: ResetSentinels
    _boards: list[_Board]
    _board_by_node: dict[int, _Board]
    _identified: bool
    channels: tuple[int, ...]
    leg_nodes: tuple[int, ...]
    directions: np.ndarray
    n_legs: int
    timeout_s: float
    retries: int
    noforward: bool
    has_index_latch: bool

    async def preload(self, leg_index: int, value_counts: int) -> None:
        """Set leg ``leg_index``'s counter to ``value_counts`` (continuous leg counts, |value| < 2^23): a quadlet
        write of (direction*value + 0x800000) to (channel << 4) | 4. The board does not answer writes; the next
        block read whose request follows this write restarts that leg's unwrapping at the board's value."""
        self._require_open()
        if not 0 <= leg_index < self.n_legs:
            raise BoardConfigError(f"leg index {leg_index} outside 0..{self.n_legs - 1}")
        board_value = int(self.directions[leg_index]) * int(value_counts)
        try:
            payload = reg.preload_from_position(board_value)
        except ValueError as exc:
            raise BoardConfigError(f"preload of leg {leg_index}: {exc}") from None
        node = self.leg_nodes[leg_index]
        addr = reg.address(self.channels[leg_index], reg.OFF_ENC_LOAD)
        self._reader.unwrap.preloaded(leg_index, self._transport.send_seq)
        await self.write_quadlet(node, addr, payload)

    async def read_latches(self, timeout_s: float | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """Index latches of every leg -> (latch_counter (n,) int64 edges seen mod 256, latched_counts (n,) int64).

        ``timeout_s``: per quadlet read (default the client's); a control path beside 1 kHz block reads can wait
        longer than a tick's read without touching the block reads' timeout.

        latched_counts are continuous leg counts (sign per direction), unwrapped against the latest block read
        (valid while the string stayed within 2^23 counts of the edge and no preload came between); where a
        latch counter is 0 nothing was latched and the count is meaningless. None if a read failed (counted).
        Raises LatchUnsupported on a board without the extension (use the live I bit: IndexEdgeDetectors)."""
        self._require_open()
        if not self._identified:
            raise BoardConfigError("read_latches() before identify()")
        if not self.has_index_latch:
            raise LatchUnsupported("the board has no index-latch extension (LATCH_ID at 0x1E did not read "
                                   f"0x{reg.LATCH_EXTENSION_ID:08X}); detect index pulses from the live I bit "
                                   "with IndexEdgeDetectors, or set board.index_mode to 'live'")
        results = await asyncio.gather(*(
            self.read_quadlet(self.leg_nodes[i], reg.address(self.channels[i], reg.OFF_LATCH), timeout_s)
            for i in range(self.n_legs)))
        if any(v is None for v in results):
            return None
        return self._reader.latched(results)  # type: ignore[arg-type]

    @property
    def reset_sentinels(self) -> dict[int, dict[str, int | None]]:
        """node -> {"channel": spare channel or None, "marker": armed marker or None} (after identify)."""
        return self._sentinels.as_dict()

    @property
    def reset_sentinel_marker(self) -> int | None:
        """The marker armed on every board, or None when some board has no armed sentinel."""
        return self._sentinels.marker

    @property
    def reset_sentinel_capable(self) -> bool:
        """Every board has a spare channel for a reset sentinel (after identify)."""
        return self._identified and self._sentinels.have_channels

    async def arm_reset_sentinel(self, attempts: int = 3) -> int | None:
        """Write a fresh random marker to every board's sentinel channel, confirm it reads back, and check every
        later block against it -> the marker; None when some board has no spare channel (nothing armed).

        From then on a reading whose sentinel is not the marker is a board reset (``on_reset``). Raises
        BoardError when the marker cannot be confirmed (the write is unacknowledged, so it is read back)."""
        self._require_open()
        if not self.reset_sentinel_capable:
            return None
        return await self._sentinels.arm(attempts, max(self.timeout_s, CONTROL_TIMEOUT_S))

    async def verify_reset_sentinel(self, marker: int) -> str | None:
        """Check that every board's sentinel channel still reads ``marker`` (written before, perhaps by an earlier
        client) -> None, and arm it; else the reason the board must be taken as reset (nothing armed).
        Raises BoardError when a board does not answer."""
        self._require_open()
        if not self.reset_sentinel_capable:
            return "the board has no spare encoder channel for a reset sentinel"
        return await self._sentinels.verify(marker, max(self.timeout_s, CONTROL_TIMEOUT_S))

    async def read_quadlet(self, node: int, address: int, timeout_s: float | None = None,
                           retries: int | None = None) -> int | None:
        """Quadlet read with timeout (``timeout_s``, default the client's) and bounded retries (``retries``, default
        the client's) -> value, or None (counted in stats)."""
        self._require_open()
        return await self._transport.read_quadlet(
            node, address, self._addr_of(node), self.timeout_s if timeout_s is None else timeout_s,
            self.retries if retries is None else retries, self.noforward)

    async def write_quadlet(self, node: int, address: int, value: int) -> None:
        """Quadlet write (no reply). Send errors are counted, not raised."""
        self._require_open()
        self._transport.write_quadlet(node, address, value, self._addr_of(node), self.noforward)

    def _require_open(self) -> None:
        if not self._transport.is_open:
            raise BoardConfigError("BoardClient is not open: call `await client.open()` first")

    def _addr_of(self, node: int) -> tuple[str, int]:
        b = self._board_by_node.get(node)
        return b.addr if b is not None else self._boards[0].addr


class BoardClient(_ControlPath):
    """asyncio UDP client of one or two boards serving six string encoders.

    host, port:    board address (default 127.0.0.1:1394); a name is resolved once, at open()
    node:          board node when all strings are on one board
    timeout_ms:    reply timeout per attempt (host library: 20 ms); retries: extra attempts (bounded)
    channels:      board channel (1-based) of each leg; nodes: node of each leg (two QLA boards) or None
    directions:    +1/-1 per leg; index_mode: 'auto' | 'latch' | 'live'
    addresses:     node -> (host, port) for boards at their own addresses; noforward: the NOFORWARD bit
    read_mode:     'full' (the host library's block) or 'short' (through the last mapped ENC_DATA)
    max_step_counts: a per-read step larger than this counts as a jump (and feeds reset detection)
    reset_silence_ms: re-identify after a reply follows this long a silence
    on_reset:      callback(node, reason) on a detected board reset
    reset_sentinel: use a spare channel per board as a reset sentinel (see fpga.reset_detect)
    timestamp_check: discard replies whose block timestamp the host's own clock rules out (see fpga.reset_detect)
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = reg.UDP_PORT,
        node: int = 0,
        timeout_ms: float = 20.0,
        retries: int = 1,
        channels: Sequence[int] = (1, 2, 3, 4, 5, 6),
        nodes: Sequence[int] | None = None,
        directions: Sequence[int] = (1, 1, 1, 1, 1, 1),
        index_mode: Literal["auto", "latch", "live"] = "auto",
        *,
        addresses: Mapping[int, tuple[str, int]] | None = None,
        noforward: bool = True,
        read_mode: Literal["full", "short"] = "full",
        max_step_counts: int = 2000,
        reset_silence_ms: float = 1000.0,
        on_reset: Callable[[int, str], None] | None = None,
        reset_sentinel: bool = True,
        timestamp_check: bool = True,
    ) -> None:
        legs_nodes = _checked_map(node, timeout_ms, retries, channels, nodes, directions, index_mode, read_mode)
        self.host, self.port = host, int(port)
        self.timeout_s = timeout_ms / 1000.0
        self.retries = int(retries)
        self.channels = tuple(int(c) for c in channels)
        self.leg_nodes = legs_nodes
        self.directions = np.asarray(directions, np.int64)
        self.index_mode = index_mode
        self.noforward = noforward
        self.read_mode = read_mode
        self.max_step_counts = int(max_step_counts)
        self.on_reset = on_reset
        self.reset_sentinel = bool(reset_sentinel)
        self.timestamp_check = bool(timestamp_check)
        self._addresses = dict(addresses or {})
        silence_s = reset_silence_ms / 1000.0
        order = list(dict.fromkeys(legs_nodes))  # nodes in order of first leg
        self.n_legs = len(legs_nodes)  # six strings, or seven or eight on one DQLA
        self._boards = [_Board(n, [i for i in range(self.n_legs) if legs_nodes[i] == n], silence_s) for n in order]
        self._board_by_node = {b.node: b for b in self._boards}
        self._stats: dict[str, int] = dict.fromkeys(StatsKeys, 0)
        self._transport = Transport(self._stats)
        self._identified = False
        self._reply_seq = 0  # the send sequence number before wait_reply_now's request(s)
        self._bg_tasks: set[asyncio.Task] = set()
        self._reader = _BlockReader(self._transport, directions, max_step_counts, self._boards[0],
                                    self.timestamp_check, self._mark_reset,
                                    lambda b: self._spawn(self._recheck_identity(b)))
        self._sentinels = ResetSentinels([(b.node, b.sentinel) for b in self._boards], self.read_quadlet,
                                         self.write_quadlet)

    @classmethod
    def from_config(cls, board: Any, **kwargs: Any) -> BoardClient:
        """Build from a ``stringpose.config.BoardConfig`` (fields host, port, node, timeout_ms, retries, channels,
        nodes, directions, index_mode; optional addresses, noforward, read_mode); kwargs override."""
        return cls(**_params_from_config(board, kwargs))

    # ------------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        """Resolve addresses and open the datagram endpoint (bound to 127.0.0.1 when every board is loopback)."""
        if self._transport.is_open:
            return
        loop = asyncio.get_running_loop()
        for b in self._boards:
            host, port = self._addresses.get(b.node, (self.host, self.port))
            b.addr = (await resolve_ipv4(loop, host), int(port))
        await self._transport.open({b.addr for b in self._boards})

    async def close(self) -> None:
        for t in list(self._bg_tasks):
            t.cancel()
        for t in list(self._bg_tasks):
            with contextlib.suppress(BaseException):
                await t
        self._transport.close()

    async def __aenter__(self) -> BoardClient:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ what the board is
    @property
    def stats(self) -> dict[str, int]:
        """A copy of the counters (sent, received, timeouts, retries, malformed, dropped, stale_tl, ...)."""
        return dict(self._stats)

    @property
    def identified(self) -> bool:
        return self._identified

    @property
    def board_infos(self) -> dict[int, BoardInfo]:
        """node -> BoardInfo of every board (after identify)."""
        return {b.node: b.info for b in self._boards if b.info is not None}

    @property
    def has_index_latch(self) -> bool:
        """Every board has the index-latch extension (after identify)."""
        return self._identified and all(b.info is not None and b.info.has_index_latch for b in self._boards)

    @property
    def index_source(self) -> Literal["latch", "live"]:
        """Where index pulses come from: the latch extension, or the live I bit (IndexEdgeDetectors)."""
        if self.index_mode == "live":
            return "live"
        return "latch" if self.has_index_latch else "live"

    @property
    def block_nbytes(self) -> dict[int, int]:
        """node -> bytes requested by each real-time block read."""
        return {b.node: b.nbytes for b in self._boards}

    async def identify(self, *, timeout_s: float | None = None, retries: int | None = None) -> BoardInfo:
        """Identify every board (STATUS, hardware, firmware, ETH_STATUS, latch probe), check the channel map and
        prepare the block reads. Returns the BoardInfo of the first leg's board (all: ``board_infos``).
        ``timeout_s``/``retries``: per quadlet read (default the client's).

        Raises BoardError if a board does not answer, BoardConfigError if the map does not fit the board."""
        self._require_open()
        for b in self._boards:
            b.info = await b.identify(self.read_quadlet, self.timeout_s if timeout_s is None else timeout_s,
                                      self.retries if retries is None else retries, self.index_mode)
            b.prepare(self.channels, self.reset_sentinel, self.read_mode, self.noforward)
        self._identified = True
        self._stats["identify"] += 1
        return self._boards[0].info  # type: ignore[return-value]

    # ------------------------------------------------------------------ the real-time read
    async def read_block(self, out: BlockRead | None = None, *, timeout_s: float | None = None,
                         retries: int | None = None) -> BlockRead:
        """One real-time read of the six strings. Never raises for timeouts or garbage (see BlockRead.ok/error).

        ``out``: a BlockRead to fill in place (no allocation); by default a new one is returned.
        ``timeout_s``/``retries``: per attempt and extra attempts of this read (default the client's)."""
        self._check_readable("read_block")
        rd = self._reader
        res = rd.start(out)
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        retries = self.retries if retries is None else retries
        boards = self._boards
        seq = self._transport.send_seq
        if len(boards) == 1:  # the usual rig (one DQLA): no task per read
            reply, err, res.attempts = await rd.attempts(boards[0], timeout_s, retries)
            return rd.fail(res, err) if reply is None else rd.apply_all(boards, (reply,), res, seq)
        results = await asyncio.gather(*(rd.attempts(b, timeout_s, retries) for b in boards))
        res.attempts = sum(r[2] for r in results)
        for reply, err, _ in results:
            if reply is None:
                return rd.fail(res, err)
        return rd.apply_all(boards, [r[0] for r in results], res, seq)

    def wait_reply_now(self, out: BlockRead, timeout_s: float | None = None,
                       retries: int | None = None) -> tuple | None:
        """``read_block_now`` up to the reply, for a caller that makes the reply's compiled call itself (the core's
        one call from the reply's bytes to the sample's, core/reply_tick.py): one board only (``single_board``).

        -> the reply ``(data, t_ns, t_mono_ns)``, with ``out`` begun; None when the read failed (``out`` is then the
        failed reading, as ``read_block_now`` returns it). Then ``reply_kernel_args(reply, out)`` gives the
        arguments of ``block_kernel.apply_reply`` and ``finish_reply(reply, out, found)`` turns what it found
        into the reading, with every counter and callback of ``read_block_now``; ``complete_reply(reply, out)``
        does both (``read_block_now`` itself)."""
        self._check_readable("wait_reply_now")
        rd = self._reader
        res = rd.start(out)
        self._reply_seq = self._transport.send_seq
        replies, err, res.attempts = rd.attempts_now(
            self._boards, int((self.timeout_s if timeout_s is None else timeout_s) * 1e9),
            self.retries if retries is None else retries)
        if replies is None:
            rd.fail(res, err)
            return None
        return replies[0]

    @property
    def board_ticks_now(self) -> int:
        """The first board's clock (ticks) as of the latest reading: a reply adds its timestamp + 1."""
        return self._reader.board_ticks

    @property
    def single_board(self) -> bool:
        """Every string on one board (``wait_reply_now`` serves only that)."""
        return len(self._boards) == 1

    def reply_kernel_args(self, reply: tuple, out: BlockRead) -> tuple:
        """``block_kernel.apply_reply``'s arguments for the reply ``wait_reply_now`` gave, into ``out``."""
        return self._reader.kernel_args(self._boards[0], reply, out, self._reply_seq)

    def finish_reply(self, reply: tuple, out: BlockRead, found: Sequence[int]) -> BlockRead:
        """What ``apply_reply`` found in ``reply`` (its six results) -> the finished reading (or MALFORMED), as
        ``read_block_now`` finishes it."""
        rd = self._reader
        verdict, ts, status, got, n_big, reset = found.tolist() if hasattr(found, "tolist") else found
        ok = rd.applied(self._boards[0], reply, out, verdict, ts, status, got, n_big, bool(reset))
        return rd.finish(out) if ok else rd.fail(out, _MALFORMED)

    def complete_reply(self, reply: tuple, out: BlockRead) -> BlockRead:
        """``apply_reply`` and ``finish_reply`` for the reply ``wait_reply_now`` gave: the reading ``read_block_now``
        would have returned."""
        return self._reader.apply_all(self._boards, (reply,), out, self._reply_seq)

    def read_block_now(self, out: BlockRead | None = None, *, timeout_s: float | None = None,
                       retries: int | None = None) -> BlockRead:
        """``read_block`` without the event loop, for the core's tick (the real-time path; docs/performance.md).

        Sends the request(s) and waits on the client's socket itself, for at most ``timeout_s`` per attempt: the
        caller's thread blocks (and releases the GIL) until the reply is read, so nothing runs between the reply's
        arrival and the return but its checks and decoding. Datagrams for other transactions read meanwhile are
        handled as the loop would (their awaiting tasks resume after this returns). The checks are the same as
        ``read_block``'s: transaction labels, sender, stale and late replies, the codec, timestamps, the reset
        sentinel, the unwrap. Never call it from a loop that must answer the request itself (a board served in
        the same event loop would never get to reply)."""
        self._check_readable("read_block_now")
        rd = self._reader
        res = rd.start(out)
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        retries = self.retries if retries is None else retries
        seq = self._transport.send_seq
        replies, err, res.attempts = rd.attempts_now(self._boards, int(timeout_s * 1e9), retries)
        if replies is None:
            return rd.fail(res, err)
        return rd.apply_all(self._boards, replies, res, seq)

    def fileno(self) -> int:
        """The descriptor the boards' replies arrive on (-1 when closed): readable when one waits for
        ``take_replies``."""
        return self._transport.fileno()

    def take_replies(self) -> None:
        """Handle every datagram queued on the socket, as the event loop's reader does (a caller that runs without
        the loop between its reads: the core's tick loop)."""
        self._transport.drain()

    def _check_readable(self, what: str) -> None:
        """A real-time read needs an identified, open client: BoardConfigError otherwise."""
        if not self._identified:
            raise BoardConfigError(f"{what}() before identify(): call `await client.identify()` after open()")
        if not self._transport.is_open:
            raise BoardConfigError(f"{what}() on a closed BoardClient: call `await client.open()` first")

    # ------------------------------------------------------------------ internals
    def _mark_reset(self, b: _Board, reason: str, res: BlockRead | None) -> None:
        self._stats["resets"] += 1
        if res is not None:
            res.reset = True
        if self.on_reset is not None:
            with contextlib.suppress(Exception):
                self.on_reset(b.node, reason)

    def _spawn(self, coro: Any) -> None:
        t = asyncio.ensure_future(coro)
        self._bg_tasks.add(t)
        t.add_done_callback(self._bg_tasks.discard)

    async def _recheck_identity(self, b: _Board) -> None:
        """After a long silence: re-identify; a changed identity is a reset."""
        why = await b.recheck(self.read_quadlet, self.timeout_s, self.retries, self.index_mode)
        if why is not None:
            self._reader.unwrap.forget(b.legs)
            self._mark_reset(b, why, None)

def _params_from_config(board: Any, kwargs: dict[str, Any]) -> dict[str, Any]:
    params: dict[str, Any] = dict(host=board.host, port=board.port, node=board.node, timeout_ms=board.timeout_ms,
                                  retries=board.retries, channels=board.channels, nodes=board.nodes,
                                  directions=board.directions, index_mode=board.index_mode)
    for opt in ("noforward", "read_mode", "reset_sentinel", "timestamp_check"):
        if getattr(board, opt, None) is not None:
            params[opt] = getattr(board, opt)
    addrs = getattr(board, "addresses", None)
    if addrs:
        params["addresses"] = {int(n): split_host_port(a, board.port) for n, a in addrs.items()}
    params.update(kwargs)
    return params


def _checked_map(node: int, timeout_ms: float, retries: int, channels: Sequence[int], nodes: Sequence[int] | None,
                 directions: Sequence[int], index_mode: str, read_mode: str) -> tuple[int, ...]:
    """BoardConfigError unless the client's settings make sense -> the node of each leg."""
    n = len(channels)
    if not N_LEGS <= n <= MAX_LEGS or len(directions) != n or (nodes is not None and len(nodes) != n):
        raise BoardConfigError(f"board channel map needs 6 to 8 channels (one per string), as many directions and "
                               f"nodes (or none); got channels={list(channels)}, directions={list(directions)}, "
                               f"nodes={nodes}")  # fmt: skip
    if any(d not in (1, -1) for d in directions):
        raise BoardConfigError(f"board directions must be +1 or -1 per leg, got {list(directions)}")
    if any(not 1 <= c <= 15 for c in channels):
        raise BoardConfigError(f"board channels are 1-based encoder channels 1..15, got {list(channels)}")
    legs_nodes = tuple(nodes) if nodes is not None else (node,) * n
    if any(not 0 <= n <= 62 for n in legs_nodes):
        raise BoardConfigError(f"board nodes must be 0..62 (63 is broadcast), got {list(legs_nodes)}")
    pairs = list(zip(legs_nodes, channels, strict=True))
    if len(set(pairs)) != n:
        raise BoardConfigError(f"board channel map assigns two strings to one (node, channel): {pairs}")
    if timeout_ms <= 0 or not 0 <= retries <= 10:
        raise BoardConfigError(f"timeout_ms must be > 0 and retries 0..10, got {timeout_ms}, {retries}")
    if index_mode not in ("auto", "latch", "live") or read_mode not in ("full", "short"):
        raise BoardConfigError(f"index_mode must be auto|latch|live and read_mode full|short, got "
                               f"{index_mode!r}, {read_mode!r}")
    return legs_nodes
