"""asyncio UDP client of the dVRK FPGA board (or of ``stringpose emulator``, which speaks the same protocol).

One datagram endpoint serves every transaction; each transaction has a transaction label (tl, 6 bits) and
a future, completed by the endpoint when the matching reply arrives or by a timer when it does not. Block
read requests are encoded once per (board, tl) at identify time, so the 1 kHz path does no packet building.

What the caller gets (``read_block``) never raises for transport trouble: timeouts, dropped requests and
garbage come back as ``BlockRead(ok=False, error=...)`` and are counted in ``stats``. Only a fatal
misconfiguration raises :class:`BoardConfigError` (calling before ``identify``, a channel map the board
cannot serve, a board that is not a QLA/DQLA).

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
    ENC_DATA holds a 24-bit counter (position + 0x800000). The client unwraps it into continuous int64 counts
    (a step is taken modulo 2^24 into [-2^23, 2^23)), multiplied by the leg's ``direction`` (+1: a longer
    string counts up). A preload restarts the unwrapping of that leg at the preloaded value.

Board reset detection (what signals it)
    1. The counters of a board jump back to the power-up value (every mapped channel within
       ``RESET_ZERO_TOL`` counts of 0) from a reading where some channel was more than ``max_step_counts`` away:
       strings do not move that far in one read, a board that restarted does.
    2. A reply after a silence longer than ``reset_silence_ms``: the board may have been power-cycled; the
       client re-identifies in the background and flags a reset if hardware, firmware, board id or channel
       count changed, or if (1) fires on the first reading.
    3. The reset sentinel (``arm_reset_sentinel``): a spare encoder channel of each board (one with no string
       on it; the highest free channel, 7-8 on a DQLA) is preloaded with a random marker far from the power-up
       value. Nothing moves that counter, and a board reset puts it back to the power-up value, so once armed,
       every real-time block (which carries every channel's ENC_DATA) proves the board was not reset since
       the marker was written -- on the very reading after a power cycle, however short the outage was and
       wherever the strings were. Checks (1) and (2) cannot see a fast power cycle near the power-up pose.
       A board with no spare channel (two QLAs with 4+2 legs on one) has no sentinel (``reset_sentinels``).
       A mismatch must be confirmed by the next reading: a reply with a flipped bit there (replies carry no
       CRC) is discarded as malformed (``sentinel_glitches``) instead of unhoming the rig for nothing.
    On a reset the client restarts unwrapping from the board's values, bumps ``stats['resets']``, sets
    ``BlockRead.reset`` on that reading and calls ``on_reset(node, reason)`` if given. Homing offsets are
    void after a reset: the caller must re-home.

Block timestamps (``timestamp_check``)
    The first quadlet of a real-time block is the board's clock since its previous block read. Summed, it is
    ``board_ticks``, the board's own dating of every sample -- so a flipped bit there (replies carry no CRC) would
    shift every later sample's board time for good (seen in the fault campaign: 21 ms, 1.4 s and 11 s shifts in
    one run of 10 % flipped replies). The host brackets that interval with hard bounds, no tuning: the board
    executed the previous read it counts from no earlier than the host sent the last request whose reply was
    accepted (``a``), and this one no later than its reply came back, so ``ts <= recv(k) - send(a)``; when no
    other block request went to the board in between, it executed ``a`` no later than its reply came back and this
    one no earlier than it was sent, so ``ts >= send(k) - recv(a)``. At 1 kHz that is a window of about 1 ms +-
    the round trip. A timestamp outside it (less ``TS_SLACK_NS`` and ``TS_RATE_TOL``) is a corrupted reply: it is
    discarded as malformed (``bad_timestamps``), like a reply that fails the codec, and changes nothing -- its
    interval is missing from ``board_ticks`` as a lost reply's is. A flip smaller than the window's width (the two
    round trips: ~0.1 ms on a quiet loopback, bits 0-12; more while the host stalls) passes.
    Another host reading the same board resets its timestamp counter too, which shows as bad timestamps: turn
    the check off (``timestamp_check=False``) only for such a setup.

Stale replies
    A reply whose tl is not awaited is discarded and counted (``stale_tl``; also ``duplicates`` when that tl
    already completed, ``late`` when it had timed out). A tl whose transaction timed out is not reused for
    ``TL_QUARANTINE_S`` (or until its late reply arrives), so a late reply cannot be taken for a new one.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import secrets
import socket
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from . import codec
from . import registers as reg
from .index import IndexEdge, IndexEdgeDetector, IndexEdgeDetectors

__all__ = [
    "BlockRead", "BoardClient", "BoardConfigError", "BoardError", "BoardInfo", "IndexEdge", "IndexEdgeDetector",
    "IndexEdgeDetectors", "LatchUnsupported", "N_LEGS",
]

N_LEGS = 6
_HALF = 1 << 23
_MASK24 = 0xFFFFFF
_MID = reg.ENC_MIDRANGE
_I_BIT = reg.ENC_I_BIT
_OVER_BIT = reg.ENC_OVERFLOW_BIT
_U32_FROM = struct.Struct(">I").unpack_from
_TS_STATUS = struct.Struct(">II")
TL_QUARANTINE_S = 0.5
RESET_ZERO_TOL = 2
# reset-sentinel markers: |marker| in [2^21, 2^21 + 2^22), far from the power-up value 0 and from the 24-bit wrap
SENTINEL_MIN_ABS = 1 << 21
SENTINEL_SPAN = 1 << 22
# block timestamp check (see "Block timestamps"): board clock vs host clock rate tolerance (a crystal is good to
# 50 ppm) and slack for the tick rounding and the host clock's granularity
TS_RATE_TOL = 1e-3
TS_SLACK_NS = 50_000
_NS_PER_TICK = 1e9 / reg.FPGA_CLOCK_HZ
# control-path transactions (arming and verifying the reset sentinel) wait at least this long for a reply: nothing
# waits on them at 1 kHz, and a loaded host answers later than the tick's read timeout (under a CPU hog the 0.6 ms
# of the core's ticks made arming fail three times in a row, and a homing with it)
CONTROL_TIMEOUT_S = 0.005

# tl states
_FREE, _PENDING, _DONE, _EXPIRED = 0, 1, 2, 3


class BoardConfigError(ValueError):
    """A fatal misconfiguration: the message says what, with the value, and what to change."""


class LatchUnsupported(BoardConfigError):
    """read_latches() on a board without the index-latch extension."""


class BoardError(RuntimeError):
    """A non-hot-path request (identify) failed after its retries."""


@dataclass(frozen=True)
class BoardInfo:
    """What identify() learned from one board.

    n_channels is STATUS bits 31:28; n_motors/n_encoders as the host library assigns them from the hardware;
    block_quadlets the full real-time block for this firmware; has_index_latch whether LATCH_ID (0x1E) read
    the extension's signature.
    """

    hardware: int
    firmware: int
    board_id: int
    n_channels: int
    has_index_latch: bool
    node: int = 0
    hardware_name: str = ""
    n_motors: int = 0
    n_encoders: int = 0
    block_quadlets: int = 0
    fpga_major: int = 0
    status: int = 0


@dataclass(slots=True)
class BlockRead:
    """One real-time read of the six strings (all arrays in leg order).

    ok:            True when every board answered; otherwise the arrays hold the last good values
    error:         None, or 'timeout' | 'malformed' | 'dropped' (the last failure seen)
    counts:        (6,) int64 continuous counts, sign per configured direction
    index_live:    (6,) bool live I levels
    enc_overflow:  (6,) bool sticky overflow bits
    board_ticks:   cumulative board clock (49.152 MHz ticks) of the first board: sum of (block timestamp + 1)
                   over the replies received (a lost reply loses its interval)
    timestamp_ticks: the block's raw timestamp quadlet (ticks since the board's previous block read)
    t_ns / t_mono_ns: time.time_ns() / time.monotonic_ns() when the (last) reply arrived, or at failure
    status:        STATUS quadlet of the first board
    reset:         a board reset was detected at this reading (counts restarted from the board's values)
    sentinel_lost: that reset was detected by the reset sentinel (its channel no longer reads the marker)
    attempts:      requests sent for this read (1 + retries used)
    """

    ok: bool = False
    error: str | None = None
    counts: np.ndarray = field(default_factory=lambda: np.zeros(N_LEGS, np.int64))
    index_live: np.ndarray = field(default_factory=lambda: np.zeros(N_LEGS, bool))
    enc_overflow: np.ndarray = field(default_factory=lambda: np.zeros(N_LEGS, bool))
    board_ticks: int = 0
    timestamp_ticks: int = 0
    t_ns: int = 0
    t_mono_ns: int = 0
    status: int = 0
    reset: bool = False
    sentinel_lost: bool = False
    attempts: int = 0


class _Slot:
    """The state of one transaction label (reused; no allocation per transaction)."""

    __slots__ = ("state", "fut", "kind", "node", "nbytes", "addr", "timer", "expired_at")

    def __init__(self) -> None:
        self.state = _FREE
        self.fut: asyncio.Future | None = None
        self.kind = 0  # codec.TCODE_QRESPONSE or TCODE_BRESPONSE
        self.node = 0
        self.nbytes = 0
        self.addr: tuple[str, int] | None = None
        self.timer: asyncio.TimerHandle | None = None
        self.expired_at = 0.0


class _Board:
    """Per-node state: address, layout, pre-encoded block requests, unwrap state."""

    def __init__(self, node: int, addr: tuple[str, int]) -> None:
        self.node = node
        self.addr = addr
        self.info: BoardInfo | None = None
        self.legs: list[int] = []  # leg indices on this board
        self.nbytes = 0
        self.block_requests: list[bytes] = []
        self.enc_offsets: list[tuple[int, int]] = []  # (leg, byte offset of its ENC_DATA in the reply)
        self.last_reply_mono = 0.0
        self.sentinel_channel: int | None = None  # spare channel holding the reset-sentinel marker
        self.sentinel_offset = 0  # byte offset of its ENC_DATA in the reply
        self.sentinel_marker: int | None = None  # armed marker (signed position), None when not armed
        self.sentinel_suspect = False  # the previous reading's sentinel did not match (confirm or forget)
        # block timestamp check: the block requests sent to this board (one at a time: a reply being applied is
        # always the latest one's), when the latest was sent, and the latest one whose reply came back
        self.block_sends = 0
        self.last_send_ns = 0
        self.ts_ref_index = -1  # block_sends number of that request (-1: none yet)
        self.ts_ref_send_ns = 0  # host monotonic time it was sent
        self.ts_ref_recv_ns = 0  # host monotonic time its reply arrived


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, client: BoardClient) -> None:
        self.client = client

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.client._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.client._stats["socket_errors"] += 1


StatsKeys = (
    "sent", "received", "block_reads", "quadlet_reads", "quadlet_writes", "ok_reads", "failed_reads",
    "timeouts", "retries", "malformed", "dropped", "stale_tl", "duplicates", "late", "foreign", "send_errors",
    "socket_errors", "resets", "jumps", "identify", "sentinel_glitches", "bad_timestamps",
)


class BoardClient:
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
    reset_sentinel: use a spare channel per board as a reset sentinel (see "Board reset detection")
    timestamp_check: discard replies whose block timestamp the host's own clock rules out (see "Block timestamps")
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
        if len(channels) != N_LEGS or len(directions) != N_LEGS or (nodes is not None and len(nodes) != N_LEGS):
            raise BoardConfigError(f"board channel map needs 6 channels, 6 directions and 6 nodes (or none); got "
                                   f"channels={list(channels)}, directions={list(directions)}, nodes={nodes}")
        if any(d not in (1, -1) for d in directions):
            raise BoardConfigError(f"board directions must be +1 or -1 per leg, got {list(directions)}")
        if any(not 1 <= c <= 15 for c in channels):
            raise BoardConfigError(f"board channels are 1-based encoder channels 1..15, got {list(channels)}")
        legs_nodes = tuple(nodes) if nodes is not None else (node,) * N_LEGS
        if any(not 0 <= n <= 62 for n in legs_nodes):
            raise BoardConfigError(f"board nodes must be 0..62 (63 is broadcast), got {list(legs_nodes)}")
        pairs = list(zip(legs_nodes, channels, strict=True))
        if len(set(pairs)) != N_LEGS:
            raise BoardConfigError(f"board channel map assigns two strings to one (node, channel): {pairs}")
        if timeout_ms <= 0 or not 0 <= retries <= 10:
            raise BoardConfigError(f"timeout_ms must be > 0 and retries 0..10, got {timeout_ms}, {retries}")
        if index_mode not in ("auto", "latch", "live") or read_mode not in ("full", "short"):
            raise BoardConfigError(f"index_mode must be auto|latch|live and read_mode full|short, got "
                                   f"{index_mode!r}, {read_mode!r}")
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
        self.reset_silence_s = reset_silence_ms / 1000.0
        self.on_reset = on_reset
        self.reset_sentinel = bool(reset_sentinel)
        self.timestamp_check = bool(timestamp_check)
        self._addresses = dict(addresses or {})

        order = list(dict.fromkeys(legs_nodes))  # nodes in order of first leg
        self._boards: list[_Board] = []
        self._board_by_node: dict[int, _Board] = {}
        for n in order:
            b = _Board(n, ("", 0))
            b.legs = [i for i in range(N_LEGS) if legs_nodes[i] == n]
            self._boards.append(b)
            self._board_by_node[n] = b
        self._known_addrs: set[tuple[str, int]] = set()

        self._slots = [_Slot() for _ in range(64)]
        self._next_tl = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._stats: dict[str, int] = dict.fromkeys(StatsKeys, 0)
        self._identified = False
        self._bg_tasks: set[asyncio.Task] = set()

        # unwrap state, leg order
        # (Python lists: six scalars per read are cheaper as ints than as numpy ops)
        self._raw = [0] * N_LEGS  # last signed 24-bit positions (board sign)
        self._cont = [0] * N_LEGS  # continuous counts (board sign)
        self._out = [0] * N_LEGS  # the counts of the latest reading (= _cont unless it was an unconfirmed jump)
        self._pend: list[tuple[int, int] | None] = [None] * N_LEGS  # (position, counts) of an unconfirmed jump
        self._have = [False] * N_LEGS  # unwrap initialized
        self._dirs = [int(d) for d in directions]
        self._board_ticks = 0
        self._send_seq = 0
        self._preload_seq = [-1] * N_LEGS  # send seq of the latest preload per leg
        self._last = BlockRead()

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_config(cls, board: Any, **kwargs: Any) -> BoardClient:
        """Build from a ``stringpose.config.BoardConfig`` (fields host, port, node, timeout_ms, retries, channels,
        nodes, directions, index_mode; optional addresses, noforward, read_mode); kwargs override."""
        params: dict[str, Any] = dict(host=board.host, port=board.port, node=board.node, timeout_ms=board.timeout_ms,
                                      retries=board.retries, channels=board.channels, nodes=board.nodes,
                                      directions=board.directions, index_mode=board.index_mode)
        for opt in ("noforward", "read_mode", "reset_sentinel", "timestamp_check"):
            if getattr(board, opt, None) is not None:
                params[opt] = getattr(board, opt)
        addrs = getattr(board, "addresses", None)
        if addrs:
            params["addresses"] = {int(n): _split_host_port(a, board.port) for n, a in addrs.items()}
        params.update(kwargs)
        return cls(**params)

    # ------------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        """Resolve addresses and open the datagram endpoint (bound to 127.0.0.1 when every board is loopback)."""
        if self._transport is not None:
            return
        loop = asyncio.get_running_loop()
        self._loop = loop
        loopback = True
        for b in self._boards:
            host, port = self._addresses.get(b.node, (self.host, self.port))
            ip = await _resolve_ipv4(loop, host)
            b.addr = (ip, int(port))
            loopback = loopback and ipaddress.ip_address(ip).is_loopback
        self._known_addrs = {b.addr for b in self._boards}
        local = ("127.0.0.1", 0) if loopback else ("0.0.0.0", 0)
        transport, _ = await loop.create_datagram_endpoint(lambda: _Endpoint(self), local_addr=local,
                                                           family=socket.AF_INET)
        self._transport = transport  # type: ignore[assignment]

    async def close(self) -> None:
        for t in list(self._bg_tasks):
            t.cancel()
        for t in list(self._bg_tasks):
            with contextlib.suppress(BaseException):
                await t
        for s in self._slots:
            if s.state == _PENDING and s.fut is not None and not s.fut.done():
                s.fut.set_result(None)
            if s.timer is not None:
                s.timer.cancel()
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    async def __aenter__(self) -> BoardClient:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ public API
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

    async def identify(self) -> BoardInfo:
        """Identify every board (STATUS, hardware, firmware, ETH_STATUS, latch probe), check the channel map and
        prepare the block reads. Returns the BoardInfo of the first leg's board (all: ``board_infos``).

        Raises BoardError if a board does not answer, BoardConfigError if the map does not fit the board."""
        self._require_open()
        for b in self._boards:
            b.info = await self._identify_board(b)
            self._prepare_board(b)
        self._identified = True
        self._stats["identify"] += 1
        return self._boards[0].info  # type: ignore[return-value]

    async def read_block(self, out: BlockRead | None = None) -> BlockRead:
        """One real-time read of the six strings. Never raises for timeouts or garbage (see BlockRead.ok/error).

        ``out``: a BlockRead to fill in place (no allocation); by default a new one is returned."""
        if not self._identified:
            raise BoardConfigError("read_block() before identify(): call `await client.identify()` after open()")
        if self._transport is None:
            raise BoardConfigError("read_block() on a closed BoardClient: call `await client.open()` first")
        res = out if out is not None else BlockRead(counts=self._last.counts.copy(),
                                                    index_live=self._last.index_live.copy(),
                                                    enc_overflow=self._last.enc_overflow.copy())
        res.reset = False
        res.sentinel_lost = False
        self._stats["block_reads"] += 1
        boards = self._boards
        if len(boards) == 1:
            b = boards[0]
            seq = self._send_seq
            reply, err, attempts = await self._block_with_retries(b)
            res.attempts = attempts
            if reply is None:
                return self._fail(res, err)
            ok = self._apply_block(b, reply, res, seq)
        else:
            seq = self._send_seq
            results = await asyncio.gather(*(self._block_with_retries(b) for b in boards))
            res.attempts = sum(r[2] for r in results)
            for _reply, err, _ in results:
                if _reply is None:
                    return self._fail(res, err)
            ok = True
            for b, (reply, _, _) in zip(boards, results, strict=True):
                ok = self._apply_block(b, reply, res, seq) and ok
        if not ok:
            return self._fail(res, "malformed")
        self._stats["ok_reads"] += 1
        res.ok = True
        res.error = None
        counts = res.counts
        cont, dirs = self._out, self._dirs
        for i in range(N_LEGS):
            counts[i] = cont[i] * dirs[i]
        last = self._last
        last.counts[:] = res.counts
        last.index_live[:] = res.index_live
        last.enc_overflow[:] = res.enc_overflow
        return res

    async def preload(self, leg_index: int, value_counts: int) -> None:
        """Set leg ``leg_index``'s counter to ``value_counts`` (continuous leg counts, |value| < 2^23): a quadlet
        write of (direction*value + 0x800000) to (channel << 4) | 4. The board does not answer writes; the next
        block read whose request follows this write restarts that leg's unwrapping at the board's value."""
        self._require_open()
        if not 0 <= leg_index < N_LEGS:
            raise BoardConfigError(f"leg index {leg_index} outside 0..5")
        board_value = int(self.directions[leg_index]) * int(value_counts)
        try:
            payload = reg.preload_from_position(board_value)
        except ValueError as exc:
            raise BoardConfigError(f"preload of leg {leg_index}: {exc}") from None
        node = self.leg_nodes[leg_index]
        addr = reg.address(self.channels[leg_index], reg.OFF_ENC_LOAD)
        self._preload_seq[leg_index] = self._send_seq
        self._have[leg_index] = False
        await self.write_quadlet(node, addr, payload)

    async def read_latches(self, timeout_s: float | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """Index latches of the six legs -> (latch_counter (6,) int64 edges seen mod 256, latched_counts (6,) int64).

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
            for i in range(N_LEGS)))
        if any(v is None for v in results):
            return None
        counter = np.empty(N_LEGS, np.int64)
        latched = np.empty(N_LEGS, np.int64)
        for i, q in enumerate(results):
            n, pos = reg.fields_from_latch(q)  # type: ignore[arg-type]
            counter[i] = n
            if self._have[i]:
                step = ((pos - self._raw[i] + _HALF) & _MASK24) - _HALF
                latched[i] = self._cont[i] + step
            else:
                latched[i] = pos
        return counter, latched * self.directions

    @property
    def reset_sentinels(self) -> dict[int, dict[str, int | None]]:
        """node -> {"channel": spare channel or None, "marker": armed marker or None} (after identify)."""
        return {b.node: {"channel": b.sentinel_channel, "marker": b.sentinel_marker} for b in self._boards}

    @property
    def reset_sentinel_marker(self) -> int | None:
        """The marker armed on every board, or None when some board has no armed sentinel."""
        markers = {b.sentinel_marker for b in self._boards}
        if len(markers) != 1:
            return None
        return next(iter(markers))

    @property
    def reset_sentinel_capable(self) -> bool:
        """Every board has a spare channel for a reset sentinel (after identify)."""
        return self._identified and all(b.sentinel_channel is not None for b in self._boards)

    async def _sentinel_positions(self) -> list[int]:
        """The position each board's sentinel channel reads now (quadlet reads); BoardError if one fails."""
        out = []
        for b in self._boards:
            assert b.sentinel_channel is not None
            q = await self.read_quadlet(b.node, reg.address(b.sentinel_channel, reg.OFF_ENC_DATA),
                                        timeout_s=max(self.timeout_s, CONTROL_TIMEOUT_S))
            if q is None:
                raise BoardError(f"no reply from board node {b.node} reading its reset-sentinel channel "
                                 f"{b.sentinel_channel}")
            out.append((q & _MASK24) - _MID)
        return out

    async def arm_reset_sentinel(self, attempts: int = 3) -> int | None:
        """Write a fresh random marker to every board's sentinel channel, confirm it reads back, and check every
        later block against it -> the marker; None when some board has no spare channel (nothing armed).

        From then on a reading whose sentinel is not the marker is a board reset (``on_reset``). Raises
        BoardError when the marker cannot be confirmed (the write is unacknowledged, so it is read back)."""
        self._require_open()
        if not self.reset_sentinel_capable:
            return None
        marker = SENTINEL_MIN_ABS + secrets.randbelow(SENTINEL_SPAN)
        if secrets.randbelow(2):
            marker = -marker
        for b in self._boards:
            b.sentinel_marker = None
        seen: list[int] = []
        for _ in range(attempts):
            for b in self._boards:
                assert b.sentinel_channel is not None
                await self.write_quadlet(b.node, reg.address(b.sentinel_channel, reg.OFF_ENC_LOAD),
                                         reg.preload_from_position(marker))
            try:
                seen = await self._sentinel_positions()
            except BoardError:
                continue
            if all(v == marker for v in seen):
                for b in self._boards:
                    b.sentinel_marker = marker
                    b.sentinel_suspect = False
                return marker
        raise BoardError(f"the reset-sentinel marker {marker} did not read back from the spare channel(s) "
                         f"{[b.sentinel_channel for b in self._boards]} after {attempts} attempts (read {seen}): "
                         "is something connected there? set board.reset_sentinel false if so")

    async def verify_reset_sentinel(self, marker: int) -> str | None:
        """Check that every board's sentinel channel still reads ``marker`` (written before, perhaps by an earlier
        client) -> None, and arm it; else the reason the board must be taken as reset (nothing armed).
        Raises BoardError when a board does not answer."""
        self._require_open()
        if not self.reset_sentinel_capable:
            return "the board has no spare encoder channel for a reset sentinel"
        seen = await self._sentinel_positions()
        bad = [(b, v) for b, v in zip(self._boards, seen, strict=True) if v != marker]
        if bad:
            b, v = bad[0]
            return (f"board node {b.node}'s reset sentinel (channel {b.sentinel_channel}) reads {v}, not the marker "
                    f"{marker}: the board restarted since the marker was written")
        for b in self._boards:
            b.sentinel_marker = marker
            b.sentinel_suspect = False
        return None

    async def read_quadlet(self, node: int, address: int, timeout_s: float | None = None) -> int | None:
        """Quadlet read with timeout (``timeout_s``, default the client's) and bounded retries -> value, or None
        (counted in stats)."""
        self._require_open()
        self._stats["quadlet_reads"] += 1
        addr = self._addr_of(node)
        for attempt in range(self.retries + 1):
            if attempt:
                self._stats["retries"] += 1
            tl = self._alloc_tl()
            pkt = codec.encode_quadlet_read(node, tl, address, noforward=self.noforward)
            r = await self._transact(tl, pkt, codec.TCODE_QRESPONSE, node, 0, addr, timeout_s)
            if isinstance(r, tuple):
                return r[0]
        return None

    async def write_quadlet(self, node: int, address: int, value: int) -> None:
        """Quadlet write (no reply). Send errors are counted, not raised."""
        self._require_open()
        tl = self._alloc_tl()
        self._slots[tl].state = _DONE
        pkt = codec.encode_quadlet_write(node, tl, address, value, noforward=self.noforward)
        self._stats["quadlet_writes"] += 1
        self._send(pkt, self._addr_of(node))

    # ------------------------------------------------------------------ internals: transactions
    def _require_open(self) -> None:
        if self._transport is None:
            raise BoardConfigError("BoardClient is not open: call `await client.open()` first")

    def _addr_of(self, node: int) -> tuple[str, int]:
        b = self._board_by_node.get(node)
        if b is not None:
            return b.addr
        return self._boards[0].addr

    def _alloc_tl(self) -> int:
        slots = self._slots
        now = time.monotonic()
        tl = self._next_tl
        for _ in range(64):
            tl = (tl + 1) & 63
            s = slots[tl]
            if s.state == _PENDING:
                continue
            if s.state == _EXPIRED and now - s.expired_at < TL_QUARANTINE_S:
                continue
            break
        else:  # everything pending or quarantined: take the oldest quarantined, never a pending one
            cands = [i for i in range(64) if slots[i].state != _PENDING]
            tl = min(cands, key=lambda i: slots[i].expired_at) if cands else (self._next_tl + 1) & 63
        self._next_tl = tl
        return tl

    def _send(self, pkt: bytes, addr: tuple[str, int]) -> bool:
        self._send_seq += 1
        try:
            self._transport.sendto(pkt, addr)  # type: ignore[union-attr]
        except (OSError, AttributeError, RuntimeError):
            self._stats["send_errors"] += 1
            return False
        self._stats["sent"] += 1
        return True

    async def _transact(self, tl: int, pkt: bytes, kind: int, node: int, nbytes: int,
                        addr: tuple[str, int], timeout_s: float | None = None) -> tuple | str:
        """Send one request, await its reply -> (payload, t_ns, t_mono_ns) or an error string."""
        s = self._slots[tl]
        fut = self._loop.create_future()  # type: ignore[union-attr]
        s.state = _PENDING
        s.fut = fut
        s.kind = kind
        s.node = node
        s.nbytes = nbytes
        s.addr = addr
        if not self._send(pkt, addr):
            s.state = _DONE
            s.fut = None
            return "timeout"
        s.timer = self._loop.call_later(  # type: ignore[union-attr]
            self.timeout_s if timeout_s is None else timeout_s, self._expire, tl, fut)
        try:
            r = await fut
        finally:
            if s.timer is not None:
                s.timer.cancel()
                s.timer = None
            if s.fut is fut:
                s.fut = None
                if s.state == _PENDING:
                    if fut.cancelled():  # the caller gave up: its reply may still come, so quarantine the tl
                        s.state = _EXPIRED
                        s.expired_at = time.monotonic()
                    else:
                        s.state = _DONE
        return r if r is not None else "timeout"

    def _expire(self, tl: int, fut: asyncio.Future) -> None:
        s = self._slots[tl]
        if fut.done():
            return
        self._stats["timeouts"] += 1
        s.state = _EXPIRED
        s.expired_at = time.monotonic()
        s.timer = None
        fut.set_result("timeout")

    async def _block_with_retries(self, b: _Board) -> tuple[tuple | None, str | None, int]:
        err = "timeout"
        for attempt in range(self.retries + 1):
            if attempt:
                self._stats["retries"] += 1
            tl = self._alloc_tl()
            b.block_sends += 1
            b.last_send_ns = time.monotonic_ns()
            r = await self._transact(tl, b.block_requests[tl], codec.TCODE_BRESPONSE, b.node, b.nbytes, b.addr)
            if isinstance(r, tuple):
                return r, None, attempt + 1
            err = r
        return None, err, self.retries + 1

    def _on_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        t_ns = time.time_ns()
        t_mono_ns = time.monotonic_ns()
        st = self._stats
        st["received"] += 1
        if addr not in self._known_addrs:
            st["foreign"] += 1
            return
        slots = self._slots
        if len(data) == codec.TRAILER_SIZE:  # "request dropped": no tl; charge a pending request to that addr
            st["dropped"] += 1
            for s in slots:
                if s.state == _PENDING and s.addr == addr and s.fut is not None and not s.fut.done():
                    s.state = _DONE
                    s.fut.set_result("dropped")
                    return
            return
        tl = codec.response_tl(data)
        if tl is None:
            st["malformed"] += 1
            return
        s = slots[tl]
        if s.state != _PENDING or s.fut is None or s.fut.done() or s.addr != addr:
            st["stale_tl"] += 1
            if s.state == _DONE:
                st["duplicates"] += 1
            elif s.state == _EXPIRED:
                st["late"] += 1
                s.state = _DONE  # its late reply came: the tl is safe to reuse
            return
        try:
            if s.kind == codec.TCODE_BRESPONSE:
                codec.check_block_response(data, tl=tl, node=s.node, nbytes=s.nbytes)
                payload: Any = data
            else:
                payload, _ = codec.decode_quadlet_response(data, tl=tl, node=s.node)
        except codec.CodecError:
            st["malformed"] += 1
            s.state = _DONE
            s.fut.set_result("malformed")
            return
        s.state = _DONE
        s.fut.set_result((payload, t_ns, t_mono_ns))

    # ------------------------------------------------------------------ internals: identify and blocks
    async def _read_or_raise(self, b: _Board, address: int, what: str) -> int:
        v = await self.read_quadlet(b.node, address)
        if v is None:
            raise BoardError(
                f"no reply from board node {b.node} at {b.addr[0]}:{b.addr[1]} reading {what} (0x{address:X}) after "
                f"{self.retries + 1} attempt(s) of {self.timeout_s * 1000:g} ms: is the board (or `stringpose "
                f"emulator`) running there, and are board.host/port/node right?")
        return v

    async def _identify_board(self, b: _Board) -> BoardInfo:
        status = await self._read_or_raise(b, reg.REG_STATUS, "STATUS")
        hw = await self._read_or_raise(b, reg.REG_HARDWARE_VERSION, "HARDWARE_VERSION")
        fw = await self._read_or_raise(b, reg.REG_FIRMWARE_VERSION, "FIRMWARE_VERSION")
        eth = await self.read_quadlet(b.node, reg.REG_ETH_STATUS)
        probe = await self.read_quadlet(b.node, reg.ADDR_LATCH_ID)
        if hw not in reg.STRING_ENCODER_HARDWARE:
            raise BoardConfigError(f"board node {b.node} at {b.addr[0]}:{b.addr[1]} reports hardware "
                                   f"{reg.hardware_name(hw)} (0x{hw:08X}); stringpose reads encoders from a QLA1 or "
                                   "DQLA board: check board.host/port/node")
        if fw < reg.FIRMWARE_MIN_BLOCK_V8:
            raise BoardConfigError(f"board node {b.node} runs firmware rev {fw}; stringpose needs rev 8+ (the "
                                   "4 + 2*NM + 5*NE block with live A/B/I bits): update the board firmware")
        nm, ne = reg.motors_encoders_from_hardware(hw)
        n_ch = reg.channels_from_status(status) or ne
        has_latch = probe == reg.LATCH_EXTENSION_ID
        if self.index_mode == "latch" and not has_latch:
            raise BoardConfigError(f"board.index_mode is 'latch' but board node {b.node} has no index-latch extension "
                                   f"(0x1E read {probe!r}); use index_mode 'auto' or 'live' for a stock board")
        return BoardInfo(hardware=hw, firmware=fw, board_id=reg.board_id_from_status(status), n_channels=n_ch,
                         has_index_latch=has_latch, node=b.node, hardware_name=reg.hardware_name(hw), n_motors=nm,
                         n_encoders=ne, block_quadlets=reg.block_quadlets(fw, nm, ne),
                         fpga_major=reg.fpga_major_from_eth_status(eth) if eth is not None else 0, status=status)

    def _prepare_board(self, b: _Board) -> None:
        info = b.info
        assert info is not None
        usable = min(info.n_channels, info.n_encoders)
        chans = [self.channels[i] for i in b.legs]
        if max(chans) > usable:
            raise BoardConfigError(f"board.channels maps legs {[i + 1 for i in b.legs]} to channels {chans} of board "
                                   f"node {b.node}, a {info.hardware_name} with {usable} encoder channels: fix "
                                   "board.channels (or board.nodes for two QLA boards)")
        layout = reg.BlockLayout(info.n_motors, info.n_encoders)
        spare = [c for c in range(1, usable + 1) if c not in chans] if self.reset_sentinel else []
        if b.sentinel_channel not in spare:  # keep the channel over a re-identify (an armed marker lives there)
            b.sentinel_channel = spare[-1] if spare else None
            b.sentinel_marker = None
        last = max(chans + ([b.sentinel_channel] if b.sentinel_channel else []))
        quads = info.block_quadlets if self.read_mode == "full" else layout.quadlets_through_enc_data(last)
        b.nbytes = 4 * quads
        b.block_requests = [codec.encode_block_read(b.node, tl, 0, b.nbytes, noforward=self.noforward)
                            for tl in range(64)]
        b.enc_offsets = [(leg, codec.BRESPONSE_HEADER + 4 * layout.enc_data_index(self.channels[leg]))
                         for leg in b.legs]
        if b.sentinel_channel is not None:
            b.sentinel_offset = codec.BRESPONSE_HEADER + 4 * layout.enc_data_index(b.sentinel_channel)
        b.last_reply_mono = time.monotonic()

    def _apply_block(self, b: _Board, reply: tuple, res: BlockRead, seq: int) -> bool:
        """Decode one validated block reply into ``res`` and advance the unwrap state of its legs.

        False for a reply whose contents are implausible: a timestamp the host clock rules out (nothing changed),
        or a first reset-sentinel mismatch (its timestamp, plausible, still counts in ``board_ticks``; no counts
        changed). The reply is the one to the latest block request sent to ``b``."""
        data, t_ns, t_mono_ns = reply
        sent_ns, index = b.last_send_ns, b.block_sends
        ts, status = _TS_STATUS.unpack_from(data, codec.BRESPONSE_HEADER)
        bad_ts = False
        if self.timestamp_check and b.ts_ref_index >= 0:
            ts_ns = (ts + 1) * _NS_PER_TICK
            hi = (t_mono_ns - b.ts_ref_send_ns) * (1.0 + TS_RATE_TOL) + TS_SLACK_NS
            lo = ((sent_ns - b.ts_ref_recv_ns) * (1.0 - TS_RATE_TOL) - TS_SLACK_NS
                  if index == b.ts_ref_index + 1 else 0.0)
            bad_ts = not lo <= ts_ns <= hi
        # whatever its contents, this reply proves the board executed this request between its send and now
        b.ts_ref_index, b.ts_ref_send_ns, b.ts_ref_recv_ns = index, sent_ns, t_mono_ns
        if bad_ts:
            self._stats["bad_timestamps"] += 1
            return False
        res.t_ns = t_ns
        res.t_mono_ns = t_mono_ns
        if b is self._boards[0]:
            self._board_ticks += ts + 1
            res.timestamp_ticks = ts
            res.board_ticks = self._board_ticks
            res.status = status
        raw, cont, have, pseq = self._raw, self._cont, self._have, self._preload_seq
        live, over = res.index_live, res.enc_overflow
        unpack = _U32_FROM
        max_step = self.max_step_counts
        n_big = 0
        all_zero = True
        any_have = False
        lost = ""
        marker = b.sentinel_marker
        if marker is not None:
            (q,) = unpack(data, b.sentinel_offset)
            if (q & _MASK24) - _MID != marker:
                if not b.sentinel_suspect:  # maybe a corrupted reply: discard it, the next reading decides
                    b.sentinel_suspect = True
                    return False
                lost = (f"its reset sentinel (channel {b.sentinel_channel}) reads {(q & _MASK24) - _MID}, not the "
                        f"marker {marker} written to it, twice: the board restarted")
                b.sentinel_marker = None
                for leg in b.legs:  # restart the unwrapping at the board's values
                    have[leg] = False
            elif b.sentinel_suspect:
                self._stats["sentinel_glitches"] += 1
            b.sentinel_suspect = False
        new: list[tuple[int, int, int, bool]] = []  # (leg, pos, step, restart)
        for leg, off in b.enc_offsets:
            (q,) = unpack(data, off)
            pos = (q & _MASK24) - _MID
            live[leg] = (q & _I_BIT) != 0
            over[leg] = (q & _OVER_BIT) != 0
            if have[leg]:
                any_have = True
                step = ((pos - raw[leg] + _HALF) & _MASK24) - _HALF
                if step > max_step or step < -max_step:
                    n_big += 1
                new.append((leg, pos, step, False))
            else:
                # restart at the board's value, unless a preload was sent after this read's request
                new.append((leg, pos, 0, pseq[leg] < seq))
            if pos > RESET_ZERO_TOL or pos < -RESET_ZERO_TOL:
                all_zero = False
        now = time.monotonic()
        silent = now - b.last_reply_mono > self.reset_silence_s
        b.last_reply_mono = now
        reset = False
        if n_big:
            self._stats["jumps"] += n_big
            reset = all_zero and any_have
        out, pend = self._out, self._pend
        for leg, pos, step, restart in new:
            if reset or restart:
                cont[leg] = pos
                have[leg] = True
                pend[leg] = None
            elif -max_step <= step <= max_step:
                cont[leg] += step  # legs still waiting for their preload keep their old unwrap
                pend[leg] = None
            else:
                # A jump. Report it as read (the core flags it), but make it the unwrap reference only once the
                # next reading confirms it: a one-read glitch of exactly 2^23 (a flipped bit 23) would otherwise
                # unwrap as -2^23 twice and leave the counts 2^24 off for good.
                p = pend[leg]
                if p is None or not -max_step <= ((pos - p[0] + _HALF) & _MASK24) - _HALF <= max_step:
                    pend[leg] = (pos, cont[leg] + step)
                    out[leg] = cont[leg] + step
                    continue
                cont[leg] = p[1] + ((pos - p[0] + _HALF) & _MASK24) - _HALF
                pend[leg] = None
            raw[leg] = pos
            out[leg] = cont[leg]
        if lost:
            res.sentinel_lost = True
            self._mark_reset(b, lost, res)
        elif reset:
            self._mark_reset(b, "counters jumped back to the power-up value", res)
        elif silent:
            self._spawn(self._recheck_identity(b))
        return True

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
        old = b.info
        try:
            new = await self._identify_board(b)
        except (BoardError, BoardConfigError):
            return
        if old is not None and (new.hardware, new.firmware, new.board_id, new.n_channels) != (
                old.hardware, old.firmware, old.board_id, old.n_channels):
            b.info = new
            for leg in b.legs:
                self._have[leg] = False
            self._mark_reset(b, f"board identity changed after a silence: {old} -> {new}", None)

    def _fail(self, res: BlockRead, err: str | None) -> BlockRead:
        self._stats["failed_reads"] += 1
        res.ok = False
        res.error = err or "timeout"
        res.t_ns = time.time_ns()
        res.t_mono_ns = time.monotonic_ns()
        if res is not self._last:
            res.counts[:] = self._last.counts
            res.index_live[:] = self._last.index_live
            res.enc_overflow[:] = self._last.enc_overflow
        return res


def _split_host_port(text: str, default_port: int) -> tuple[str, int]:
    host, sep, port = str(text).rpartition(":")
    if not sep:
        return str(text), int(default_port)
    try:
        return host, int(port)
    except ValueError:
        raise BoardConfigError(f"board address {text!r} must be 'host' or 'host:port'") from None


async def _resolve_ipv4(loop: asyncio.AbstractEventLoop, host: str) -> str:
    try:
        ipaddress.IPv4Address(host)
        return host
    except ValueError:
        pass
    try:
        infos = await loop.getaddrinfo(host, None, family=socket.AF_INET, type=socket.SOCK_DGRAM)
    except OSError as exc:
        raise BoardConfigError(
            f"board host {host!r} does not resolve to an IPv4 address ({exc}): fix board.host") from None
    ip = infos[0][4][0]
    addr = ipaddress.IPv4Address(ip)
    if addr.is_multicast or ip == "255.255.255.255":
        raise BoardConfigError(f"board host {host!r} resolves to {ip}, a broadcast/multicast address; "
                               "stringpose only talks unicast")
    return ip
