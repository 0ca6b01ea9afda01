"""The emulated board's packet path: one request datagram -> its reply, the real-time block in one compiled call.

Part of ``board.DqlaBoard`` (``board.replies``): the board keeps the register file, the real-time block's
template and the power state; this object decodes a request (``board_wire.BoardWire``), counts it and builds the
reply bytes.

Two ways to the same bytes for a read of the real-time block (address 0, at most its 60 quadlets -- what a
client sends every millisecond):

* **The specification** (``block_reply_spec``, plain Python): ``DqlaBoard._fill_block`` (the timestamp latch,
  ``EncoderBank.enc_words`` for ENC_DATA, the DIGIN word, PERIOD when the twin's knots moved), the cached header,
  a zero data CRC and ``BoardWire.trailer_into``. It answers everything the compiled path hands back.
* **The compiled path** (``_fill_reply``, numba): the same arithmetic -- the twin's interpolated lengths
  (``RigTwin.lengths_now``), the reading's noise, count, quadrature phase, overflow and index levels per string
  (``EncoderBank.enc_words``), the timestamp and the trailer -- written straight into a reply template kept per
  request datagram (header, zero CRC, the trailer's flags and timeReceive already in it), from a mirror of the
  state those functions read. One Python check per read compares that state with the mirror (the twin's knots
  and their version, the counters' origins, overflow bits, idle channels and constants, the block template) and
  rebuilds the mirror when anything moved, so a preload, a slip, a power cycle or a new knot is seen by the next
  read. It never changes the model's state itself: it returns the new block-timestamp latch and the caller
  commits it and the noise index, as ``enc_words`` would.

The compiled path declines (and the specification answers, so the model still decides every count) whenever
the specification would do something it does not reproduce: a count glitch fault active (its draws come from
Python's ``random``), the twin's knots invalid, stale or ahead (the twin evaluates its model on the spot), a time
before the twin's start or the board's power-up (both counted), or a reading that would newly set a string's
overflow bit. ``tests/unit/test_emulator_reply_path.py`` runs both paths on the same recorded requests and
states (walk, homing, detach, preloads, slips, power cycles, overflow, glitches) and requires byte equality.
"""

from __future__ import annotations

import struct

import numpy as np
from numba import njit

from ..fpga import codec
from ..fpga import registers as R
from .board_encoders import N_CHANNELS
from .board_wire import TICKS_PER_NS

BLOCK_QUADLETS = R.block_quadlets(R.FIRMWARE_CURRENT, N_CHANNELS, N_CHANNELS)  # 60
BLOCK_BYTES = 4 * BLOCK_QUADLETS
MAX_READ_BYTES = 2024  # the host library's limit: 2048 - 24 (header and CRC)
_LAYOUT = R.BlockLayout(N_CHANNELS, N_CHANNELS)
_ZERO4 = bytes(4)
_U32 = struct.Struct(">I")
_HEAD = codec.BRESPONSE_HEADER
_REPLY_EXTRA = _HEAD + 4 + codec.TRAILER_SIZE  # header, data CRC, trailer around the block's n bytes
_FAST_CACHE = 4096  # request datagrams with a reply template (a client sends 64, one per label)

# the mirror: int64 state (rows of MAX_LEGS per string) and float64 state
MAX_LEGS = 8
S_EPOCH, S_STALE, S_TA, S_TB, S_BOOT, S_NLEGS, S_HALFWIDTH = range(7)
S_CH0, S_FIRST, S_SGN, S_SPACING, S_NIDX, S_ORIGIN, S_OVF = (8 + MAX_LEGS * k for k in range(7))
S_IDLE = 8 + 7 * MAX_LEGS  # ENC_DATA of the channels without a string (channels 1..8)
S_SIZE = S_IDLE + N_CHANNELS
F_LA, F_SLOPE, F_KCPM = 0, MAX_LEGS, 2 * MAX_LEGS
F_NOISE = 3 * MAX_LEGS

_ENC_BYTE = 4 * _LAYOUT.enc_data
_DIGIN_BYTE = 4 * _LAYOUT.DIGIN
_HALF = R.ENC_MIDRANGE
_MASK24 = R.ENC_COUNT_MASK
_I_BIT = R.ENC_I_BIT
_OVF_BIT = R.ENC_OVERFLOW_BIT
_A_BIT = R.ENC_A_BIT
_B_BIT = R.ENC_B_BIT


@njit(cache=True, nogil=True)
def _put_u32(buf, off, v):
    buf[off] = (v >> 24) & 0xFF
    buf[off + 1] = (v >> 16) & 0xFF
    buf[off + 2] = (v >> 8) & 0xFF
    buf[off + 3] = v & 0xFF


@njit(cache=True, nogil=True)
def _enc_word(L, kcpm, nz, origin, ovf, ch_first, sgn, sp, n_idx, w):
    """One string's ENC_DATA word (``EncoderBank.enc_words``), or -1 where the overflow bit would newly set."""
    f = np.int64(np.floor(L * kcpm + nz))  # the shaft position this reading reports (absolute, board sign)
    p = f - origin
    ph = (p + origin) & 3
    q = ((p + _HALF) & _MASK24) | (0 if ph == 0 else (_A_BIT if ph == 1 else (_A_BIT | _B_BIT if ph == 2 else _B_BIT)))
    if (p < -_HALF or p >= _HALF) and not ovf:
        return -1  # the sticky overflow bit would set: the specification sets it
    if ovf:
        q |= _OVF_BIT
    u = (f - ch_first) * sgn
    k = (u + (sp >> 1)) // sp
    d = u - (0 if k < 0 else (n_idx - 1 if k >= n_idx else k)) * sp
    if -w <= d <= w:
        q |= _I_BIT
    return q


@njit(cache=True, nogil=True)
def _fill_reply(out, blk, st, fl, t_ns, now_ns, arrival_ns, prev_ticks, j, digin, generation, errors):
    """The reply to a real-time block read, into ``out`` (its template: header, zero CRC, the trailer's flags and
    timeReceive written); ``blk`` the board's block template (its timestamp, DIGIN and ENC_DATA updated here as
    ``DqlaBoard._fill_block`` does). -> the new block-timestamp latch, or -1 (nothing to commit: the
    specification answers this read)."""
    if t_ns < st[S_EPOCH]:
        return -1
    t_a = st[S_TA]
    stale = st[S_STALE]
    if t_ns - st[S_TB] > stale or t_ns < t_a - stale:
        return -1
    dt = t_ns - t_a
    w = st[S_HALFWIDTH]
    for c in range(N_CHANNELS):
        _put_u32(blk, _ENC_BYTE + 4 * c, st[S_IDLE + c])
    for i in range(st[S_NLEGS]):
        L = fl[F_LA + i] + fl[F_SLOPE + i] * dt
        q = _enc_word(
            L,
            fl[F_KCPM + i],
            fl[F_NOISE + j + i],
            st[S_ORIGIN + i],
            st[S_OVF + i],
            st[S_FIRST + i],
            st[S_SGN + i],
            st[S_SPACING + i],
            st[S_NIDX + i],
            w,
        )
        if q < 0:
            return -1
        _put_u32(blk, _ENC_BYTE + 4 * st[S_CH0 + i], q)
    dtb = t_ns - st[S_BOOT]
    ticks = np.int64(dtb * TICKS_PER_NS) if dtb > 0 else np.int64(0)
    if ticks > prev_ticks:
        _put_u32(blk, 0, (ticks - prev_ticks - 1) & 0xFFFFFFFF)
    else:
        _put_u32(blk, 0, 0)
        ticks = prev_ticks
    _put_u32(blk, _DIGIN_BYTE, digin)
    n = out.shape[0] - _REPLY_EXTRA
    out[_HEAD : _HEAD + n] = blk[:n]
    tr = _HEAD + n + 4
    rx = (np.int64(out[tr + 4]) << 8) | np.int64(out[tr + 5])
    de = now_ns - arrival_ns
    elapsed = np.int64(de * TICKS_PER_NS) if de > 0 else np.int64(0)
    out[tr + 1] = generation & 0xFF
    out[tr + 3] = errors & 0xFF
    tn = (rx + elapsed) & 0xFFFF
    out[tr + 6] = tn >> 8
    out[tr + 7] = tn & 0xFF
    return ticks


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernel before a socket is served: the first compiled reply would
    otherwise wait for it (seconds on a loaded host; a client's reads time out meanwhile)."""
    st = np.zeros(S_SIZE, np.int64)
    st[S_EPOCH] = 1  # a time before the twin's start: declined after the compile, nothing computed
    _fill_reply(
        np.zeros(_REPLY_EXTRA + 4, np.uint8),
        np.zeros(BLOCK_BYTES, np.uint8),
        st,
        np.zeros(F_NOISE + MAX_LEGS, np.float64),
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
    )


class BoardReplies:
    """Request -> reply for one ``DqlaBoard`` (see the module docstring)."""

    def __init__(self, board) -> None:
        self.board = board
        self._spec_bufs: dict[int, bytearray] = {}  # block reply size -> its buffer (block_reply_spec)
        self._templates: dict[bytes, tuple[bytearray, np.ndarray]] = {}  # request -> its reply template
        self._st = np.zeros(S_SIZE, np.int64)
        self._fl = np.zeros(F_NOISE, np.float64)
        self._blk_np = np.zeros(0, np.uint8)
        self._blk_src: bytearray | None = None
        self._token: tuple | None = None
        self._counters: tuple | None = None
        self._noise_src: list | None = None
        self._n_legs = 0
        self.compiled = True  # False: every read answered by the specification (the tests' reference)

    # ---------------------------------------------------------------- request -> reply
    def respond(self, datagram: bytes, t_ns: int, t_arrival_ns: int) -> bytes | None:
        """One request datagram -> its reply (``DqlaBoard.respond``)."""
        tpl = self._templates.get(datagram)
        if tpl is not None and t_ns >= self.board.boot_ns:
            reply = self._compiled_block(tpl, t_ns, t_arrival_ns)
            if reply is not None:
                return reply
        return self._respond(datagram, t_ns, t_arrival_ns)

    def _respond(self, datagram: bytes, t_ns: int, t_arrival_ns: int) -> bytes | None:
        b = self.board
        if t_ns < b.boot_ns:
            b._count("before_power_up")
            t_ns = b.boot_ns
        wire = b._wire
        try:
            req = wire.decode(datagram)
        except codec.CodecError:
            b._count("malformed")
            return None
        if req.node != b.node and req.node != R.NODE_BROADCAST:
            b._count("not_for_us")
            return None
        if not req.crc_ok:
            b._count("crc_mismatch")  # the firmware does not check CRCs: answer anyway
        tc = req.tcode
        if tc == codec.TCODE_BREAD:
            return self._block_read(req, datagram, t_ns, t_arrival_ns)
        if tc == codec.TCODE_QREAD:
            b._count("quadlet_reads")
            value = b.read_quadlet(req.address, t_ns)
            return b"".join(
                (
                    wire.head(codec.TCODE_QRESPONSE, req.tl, 0),
                    _U32.pack(value & 0xFFFFFFFF),
                    _ZERO4,
                    self._trailer(req, datagram, t_arrival_ns),
                )
            )
        if tc == codec.TCODE_QWRITE:
            b._count("quadlet_writes")
            b.write_quadlet(req.address, req.value or 0, t_ns, t_arrival_ns)
            return None
        b._count("block_writes")  # accepted and ignored (real-time motor block etc.)
        return None

    def _trailer(self, req: codec.Request, datagram: bytes, t_arrival_ns: int) -> bytes:
        b = self.board
        return b._wire.trailer(req.noforward, len(datagram), t_arrival_ns, b.generation, b.stats.get("malformed", 0))

    def _block_read(self, req: codec.Request, datagram: bytes, t_ns: int, t_arrival_ns: int) -> bytes | None:
        b = self.board
        n = req.nbytes
        if n > MAX_READ_BYTES:
            b._count("oversize_reads")
            return None
        a = req.address & 0xFFFF
        if a == 0 and n <= BLOCK_BYTES:  # the real-time block
            if req.crc_ok and self.compiled:
                self._add_template(req, datagram)
            b._count("block_reads")
            return self.block_reply_spec(req.tl, n, req.noforward, len(datagram), t_ns, t_arrival_ns)
        b._count("block_reads")
        if a == 0:
            data = b.block_bytes(t_ns, n)
        else:
            data = struct.pack(f">{n // 4}I", *(b.read_quadlet(a + k, t_ns) for k in range(n // 4)))
        return b"".join(
            (b._wire.head(codec.TCODE_BRESPONSE, req.tl, n), data, _ZERO4, self._trailer(req, datagram, t_arrival_ns))
        )

    def block_reply_spec(self, tl: int, n: int, noforward: bool, nbytes_in: int, t_ns: int, t_arrival_ns: int) -> bytes:
        """The reply to a real-time block read of ``n`` bytes in plain Python (the specification): header
        (cached), the block as ``block_bytes`` gives it, a zero data CRC and the trailer, written into one buffer
        per size -- the same bytes as ``b"".join((head, block_bytes(t_ns, n), zero CRC, trailer))``."""
        b = self.board
        buf = self._spec_bufs.get(n)
        if buf is None:
            buf = self._spec_bufs[n] = bytearray(_REPLY_EXTRA + n)
        wire = b._wire
        buf[:_HEAD] = wire.head(codec.TCODE_BRESPONSE, tl, n)
        b._fill_block(t_ns)
        buf[_HEAD : _HEAD + n] = memoryview(b._blk)[:n]
        wire.trailer_into(
            buf, _HEAD + n + 4, noforward, nbytes_in, t_arrival_ns, b.generation, b.stats.get("malformed", 0)
        )
        return bytes(buf)

    # ---------------------------------------------------------------- the compiled path
    def _add_template(self, req: codec.Request, datagram: bytes) -> None:
        if len(self._templates) >= _FAST_CACHE:
            self._templates.clear()
        n = req.nbytes
        buf = bytearray(_REPLY_EXTRA + n)
        buf[:_HEAD] = self.board._wire.head(codec.TCODE_BRESPONSE, req.tl, n)
        self.board._wire.trailer_into(buf, _HEAD + n + 4, req.noforward, len(datagram), 0, 0, 0)  # flags, rx
        self._templates[bytes(datagram)] = (buf, np.frombuffer(buf, np.uint8))

    def _state_token(self) -> tuple:
        b = self.board
        enc = b.encoders
        tw = b.twin
        # the twin's knots, a glitch fault, PERIOD's knot; then (from index 4) the counters: the block template (a
        # power cycle makes a new one), origins, overflow bits and idle channels (lists, compared by value against
        # the mirror's copies), the constants
        return (tw._valid, tw.knot_version, enc.spike_probability, b._per_version, id(b._blk), enc.origin,
                enc.overflow, enc._enc_idle, enc.index_halfwidth, enc.leg_consts, enc._noise, b.boot_ns, tw.epoch_ns,
                tw.stale_ns)  # fmt: skip

    def _compiled_block(self, tpl: tuple[bytearray, np.ndarray], t_ns: int, t_arrival_ns: int) -> bytes | None:
        b = self.board
        enc = b.encoders
        if self._state_token() != self._token and not self._sync():
            return None
        j = enc._noise_i
        stats = b.stats
        ticks = _fill_reply(
            tpl[1],
            self._blk_np,
            self._st,
            self._fl,
            t_ns,
            b.clock_ns(),
            t_arrival_ns,
            b.prev_block_ticks,
            j,
            b.dio.word(t_ns),
            b.generation,
            stats.get("malformed", 0),
        )
        if ticks < 0:
            return None
        b.prev_block_ticks = ticks
        enc._noise_i = (j + self._n_legs) % len(enc._noise)
        stats["block_reads"] = stats.get("block_reads", 0) + 1
        return bytes(tpl[0])

    def _sync(self) -> bool:
        """Bring the mirror up to the board's state (the knots always, the counters when they moved); False where
        the compiled path must not answer now."""
        b = self.board
        enc = b.encoders
        tw = b.twin
        self._token = None
        if not self.compiled or not tw._valid or enc.spike_probability:
            return False
        if b._per_version != tw.knot_version:
            b._period_words()  # PERIOD follows the knots: the block template's PERIOD, QTR1 and QTR5 words
        nl = len(enc.leg_consts)
        if not 1 <= nl <= MAX_LEGS or len(tw._LA) != nl or len(enc._noise) < nl:
            return False
        tok = self._state_token()
        counters = tok[4:5] + (list(enc.origin), list(enc.overflow), list(enc._enc_idle)) + tok[8:]
        if counters != self._counters:
            self._sync_counters(nl)
            self._counters = counters
        st = self._st
        st[S_TA], st[S_TB] = tw._tA, tw._tB
        fl = self._fl
        fl[F_LA : F_LA + nl] = tw._LA
        fl[F_SLOPE : F_SLOPE + nl] = tw._slope
        self._token = tok[:4] + counters
        return True

    def _sync_counters(self, nl: int) -> None:
        b = self.board
        enc = b.encoders
        tw = b.twin
        st = self._st
        st[S_EPOCH], st[S_STALE], st[S_BOOT], st[S_NLEGS], st[S_HALFWIDTH] = (tw.epoch_ns, tw.stale_ns, b.boot_ns, nl,
                                                                             enc.index_halfwidth)  # fmt: skip
        if self._noise_src is not enc._noise:  # the noise table (fixed at construction): copied once
            self._fl = np.zeros(F_NOISE + len(enc._noise), np.float64)
            self._fl[F_NOISE:] = enc._noise
            self._noise_src = enc._noise
        fl = self._fl
        for i, (k_cpm, _, ch0, first, sgn, sp, n_idx) in enumerate(enc.leg_consts):
            st[S_CH0 + i], st[S_FIRST + i], st[S_SGN + i], st[S_SPACING + i], st[S_NIDX + i] = (ch0, first, sgn, sp,
                                                                                                 n_idx)  # fmt: skip
            st[S_ORIGIN + i], st[S_OVF + i] = enc.origin[i], bool(enc.overflow[i])
            fl[F_KCPM + i] = k_cpm
        st[S_IDLE : S_IDLE + N_CHANNELS] = enc._enc_idle
        if self._blk_src is not b._blk:
            self._blk_src = b._blk  # kept: its id stays unique while the mirror refers to it
            self._blk_np = np.frombuffer(b._blk, np.uint8)
        self._n_legs = nl
