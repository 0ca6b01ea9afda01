"""The emulated DQLA board: register file, encoder counters, index latches, request -> reply.

What it is: an FPGA1394Eth V3 + DQLA, hardware "DQLA" (0x44514C41), firmware 9, 8 encoder channels, board id
from the config; node number = board id (FPGA V3, firmware 9, Ethernet-only). It answers requests addressed
to its node or to the broadcast node 0x3F. Wire format: ``stringpose.fpga.codec`` (one contract for client
and emulator).

Registers (main space, ``address = channel << 4 | offset``; other spaces read as 0):

* channel 0: STATUS (8 channels << 28 | board id << 24), HARDWARE_VERSION, FIRMWARE_VERSION, DIGIN (0),
  IP_ADDR (writes stored; starts as the bound address), ETH_STATUS (0x40000000: FPGA V3), GIT_DESC (0);
  other offsets 0; writes other than IP_ADDR accepted and ignored.
* channels 1..8: ENC_LOAD (write: preload; read: the last value written), ENC_DATA, PERIOD, QTR1, QTR5
  (same encoding as PERIOD here), RUN (0), LATCH 0xD and LATCH_ID 0xE (stringpose extension, see
  ``stringpose.fpga.registers``). Channels not wired to a string hold their preload value and never index.
* Real-time block (block read at address 0, any whole number of quadlets; past the 60-quadlet DQLA block
  the data is 0, up to 2024 bytes): timestamp (board ticks since the previous block read, minus one, as the
  firmware latches it), STATUS, DIGIN, TEMP, ADC x8, ENC_DATA x8, PERIOD x8, QTR1 x8, QTR5 x8, RUN x8,
  MOTOR_STATUS x8. A block read elsewhere returns the quadlet registers from that address on.
* Trailer: NOFORWARD echo, bus generation (1, +1 at every power cycle), packet error count (malformed
  datagrams seen, mod 256), timeReceive = the request's time on a 100 Mb/s wire, timeNow = ticks from its
  arrival to the reply (both u16 at 49.152 MHz, relative to the start of the request, as the firmware's
  EthernetIO.v and the host library's FPGA_RecvTime / FPGA_TotalTime have them).

Counters: for each string, absolute count = floor(true raw length x 60 + noise) (the rig model's
quantization), board position = absolute count - origin, where the origin is the absolute count at power-up
(the counter reads 0 there) or moved by a preload. ENC_DATA carries ``(position + 0x800000) mod 2^24``, the
live levels A/B (from the count's quadrature phase) and I, and the sticky overflow bit (position outside the
24-bit range since the last preload).

Index pulses (rig model: 3 per encoder, 4000 counts apart, first at ``first_index_mm``): the live I level is
high while the count the reading reports (the shaft position, noise included -- A, B and I come from the same
disc) is within ``index_halfwidth_counts`` of an index count (``EncoderSpec.index_live_from_abs_counts``): a
pulse 2 w + 1 counts wide, centred on the index count, high or low for a given count and never both, so a
stock-mode poller sees it at homing speeds (a read lands in every pulse up to (2 w + 1) counts per read: 83 mm/s
at 1 kHz with w = 2).
(Until 2026-12 I followed the noiseless count, so a reading could show I high at a count outside the pulse.)
The latch captures the board position *at the index count itself* each
time the noiseless position crosses it (either direction) — what firmware with a one-count-wide gated index
pulse latches on its rising edge — so the latched value does not depend on the direction of travel.
Crossings are checked over every interval between evaluations (each 1 kHz tick, each latch read, before each
preload), so none is missed however fast the string moves.
``has_index_latch=False`` (config ``emulator.index_latch: false``, ``stringpose emulator --stock-board``) makes
a stock board: LATCH_ID and LATCH read 0, as stock firmware's unmapped channel offsets do; only the live I bit
shows the index pulses.

Time: every ``t_ns`` is the board's clock ``clock_ns`` -- the emulator's clock, which also stamps the datagrams
(``BoardEndpoint``) and the ticks, so a test with a fake clock has one clock everywhere (the trailer's timeNow
counts on it too). A request stamped before the board's power-up is answered as at the power-up (counted in
``stats['before_power_up']``; the twin likewise answers a time before its start with its start state), and the
board clock never goes back: a block read at or before the previous one has timestamp 0 (one tick, the least a
firmware latches). With one clock neither happens; a time from another clock once made the endpoint record
internal errors (docs/reliability.md, bug 16).

Faults that act on the counts live here: glitch spikes (a read shows a count jump on a string) and slips
(a persistent jump). Faults on the replies (drop, delay, ...) are applied by the server.
"""

from __future__ import annotations

import math
import random
import socket
import struct
import time

from ..fpga import codec
from ..fpga import registers as R
from ..rig.model import EncoderSpec
from .twin import RigTwin

N_CHANNELS = 8
N_LEGS = 6
BLOCK_QUADLETS = R.block_quadlets(R.FIRMWARE_CURRENT, N_CHANNELS, N_CHANNELS)  # 60
MAX_READ_BYTES = 2024  # the host library's limit: 2048 - 24 (header and CRC)
TICKS_PER_NS = R.FPGA_CLOCK_HZ * 1e-9
TEMP_VALUE = 0x00002C2C  # two QLA temperature bytes, constant
_BLOCK = struct.Struct(f">{BLOCK_QUADLETS}I")
_LAYOUT = R.BlockLayout(N_CHANNELS, N_CHANNELS)
_NOISE_ROWS = 4096
_NOISE_LEN = _NOISE_ROWS * N_LEGS
_HALF = R.ENC_MIDRANGE
_MASK24 = R.ENC_COUNT_MASK
_I_BIT = R.ENC_I_BIT
_OVF_BIT = R.ENC_OVERFLOW_BIT
_AB = (0, R.ENC_A_BIT, R.ENC_A_BIT | R.ENC_B_BIT, R.ENC_B_BIT)  # quadrature phase of the count (0..3)
_CLK = R.FPGA_CLOCK_HZ
_PER_MASK = R.PERIOD_TICKS_MASK
_DIR_BIT = R.PERIOD_DIR_BIT
_PER_STILL = R.PERIOD_OVERFLOW_BIT | R.PERIOD_TICKS_MASK
_TRAILER = struct.Struct(">BBBBHH")  # flags, generation, state_invalid, error count, timeReceive, timeNow
_U32 = struct.Struct(">I")
_Q8 = struct.Struct(">8I")
_ZERO4 = bytes(4)


def wire_ticks(nbytes: int) -> int:
    """Board ticks a UDP datagram of ``nbytes`` takes on 100 Mb/s Ethernet (with 42 bytes of headers)."""
    return int((nbytes + 42) * 8 / 100e6 * R.FPGA_CLOCK_HZ)


_WIRE_TICKS = [wire_ticks(n) for n in range(2200)]


class DqlaBoard:
    """Register file and counters of the emulated board, driven by a RigTwin (see module docstring)."""

    def __init__(
        self,
        twin: RigTwin,
        encoder: EncoderSpec,
        *,
        channels: tuple[int, ...] = (1, 2, 3, 4, 5, 6),
        directions: tuple[int, ...] = (1, 1, 1, 1, 1, 1),
        board_id: int = 0,
        node: int | None = None,
        noise_mm: float = 0.0,
        index_halfwidth_counts: int | None = None,
        has_index_latch: bool = True,
        ip_address: str = "127.0.0.1",
        seed: int = 0,
        clock_ns=time.monotonic_ns,
    ) -> None:
        if len(channels) != N_LEGS or len(set(channels)) != N_LEGS or not all(1 <= c <= N_CHANNELS for c in channels):
            raise ValueError(f"emulator channel map needs 6 distinct channels in 1..8, got {channels}")
        if len(directions) != N_LEGS or any(d not in (1, -1) for d in directions):
            raise ValueError(f"emulator directions must be six of +1/-1, got {directions}")
        if not 0 <= board_id <= 15:
            raise ValueError(f"board id {board_id} outside 0..15 (the rotary switch)")
        self.twin = twin
        self.encoder = encoder
        self.cpm = float(encoder.counts_per_mm)
        self.board_id = board_id
        self.node = board_id if node is None else node
        self._status = R.status_from_fields(N_CHANNELS, board_id)
        self.channels = tuple(channels)
        self.directions = tuple(directions)
        self._leg_of_channel: list[int | None] = [None] * (N_CHANNELS + 1)
        for leg, ch in enumerate(channels):
            self._leg_of_channel[ch] = leg
        self.index_abs = [list(map(int, row)) for row in encoder.index_counts_abs()]
        self.index_halfwidth = int(encoder.index_halfwidth_counts if index_halfwidth_counts is None
                                   else index_halfwidth_counts)
        self.has_index_latch = bool(has_index_latch)
        sp = int(encoder.index_spacing_counts)
        # per leg: (counts per mm x direction, counts/s per mm/ns x direction, channel-1, first index count in
        # board direction, direction, index spacing (counts), number of index pulses)
        self._leg_consts = tuple(
            (self.cpm * d, self.cpm * 1e9 * d, ch - 1, idx[0] if d > 0 else -idx[0] - 1, d, sp, len(idx))
            for d, ch, idx in zip(directions, channels, self.index_abs, strict=True))
        self.clock_ns = clock_ns
        self._rng = random.Random(seed)
        sigma = noise_mm * self.cpm
        nrng = random.Random(seed + 1)
        self._noise = [nrng.gauss(0.0, sigma) if sigma > 0 else 0.0 for _ in range(_NOISE_LEN)]
        self._noise_i = 0
        self.ip_default = struct.unpack(">I", socket.inet_aton(ip_address))[0]
        self.generation = 0
        self.power_cycles = -1
        self.stats: dict[str, int] = {}
        self._req_cache: dict[bytes, codec.Request] = {}
        self._head_cache: dict[tuple[int, int, int], bytes] = {}
        self.spike_probability = 0.0
        self.spike_jump = 0
        self.spike_legs: tuple[int, ...] = ()
        self.power_on(clock_ns())

    # ---------------------------------------------------------------- power
    def power_on(self, t_ns: int) -> None:
        """Board reset: every counter reads 0 at the current string lengths; latches, preloads, IP cleared."""
        exact = self._exact_counts(t_ns)
        self.boot_ns = t_ns
        self.origin = [math.floor(e) for e in exact]
        self.overflow = [False] * N_LEGS
        self.latch_n = [0] * N_LEGS
        self.latch_pos = [0] * N_LEGS
        self._last_exact = exact
        self.enc_load = [R.ENC_MIDRANGE] * (N_CHANNELS + 1)
        self._enc_idle = [R.ENC_MIDRANGE] * N_CHANNELS  # channels without a string: their preload value
        self._per_idle = [_PER_STILL] * N_CHANNELS
        # the real-time block, kept as bytes: constant parts written once, the rest patched per read
        blk = [0] * BLOCK_QUADLETS
        blk[_LAYOUT.STATUS] = self._status
        blk[_LAYOUT.TEMP] = TEMP_VALUE
        for off in (_LAYOUT.period, _LAYOUT.qtr1, _LAYOUT.qtr5):
            blk[off:off + N_CHANNELS] = self._per_idle
        self._blk = bytearray(_BLOCK.pack(*blk))
        self._per = self._per_idle[:]
        self._per_version = -1
        self.ip_addr = self.ip_default
        self.prev_block_ticks = 0
        self.generation = (self.generation + 1) & 0xFF
        self.power_cycles += 1

    def board_ticks(self, t_ns: int) -> int:
        """Board clock (49.152 MHz ticks) since power-up; 0 for a time before it."""
        dt = t_ns - self.boot_ns
        return int(dt * TICKS_PER_NS) if dt > 0 else 0

    # ---------------------------------------------------------------- counts
    def _exact_counts(self, t_ns: int) -> list[float]:
        """Noiseless absolute counts (float) of the six strings at ``t_ns``, in counting direction."""
        L = self.twin.lengths_now(t_ns)
        c = self.cpm
        d = self.directions
        return [L[i] * c * d[i] for i in range(N_LEGS)]

    def update_latches(self, t_ns: int, exact: list[float] | None = None) -> None:
        """Latch every index crossing of the noiseless positions since the previous update."""
        if exact is None:
            exact = self._exact_counts(t_ns)
        last = self._last_exact
        for i in range(N_LEGS):
            a, b = last[i], exact[i]
            if a == b:
                continue
            lo, hi = (a, b) if a < b else (b, a)
            crossed = []
            up = self.directions[i] > 0
            for idx in self.index_abs[i]:
                c = idx + 0.5 if up else -idx - 0.5  # the centre of the index count's cell
                if lo < c <= hi:
                    crossed.append(idx if up else -idx - 1)  # the count there
            if crossed:
                crossed.sort(reverse=b < a)  # order of travel: the last one crossed is latched
                self.latch_n[i] += len(crossed)
                self.latch_pos[i] = crossed[-1] - self.origin[i]
        self._last_exact = exact

    def positions_exact(self, t_ns: int, exact: list[float] | None = None) -> list[int]:
        """Noiseless board positions (counts, unwrapped) of the six strings — ground truth for tests."""
        if exact is None:
            exact = self._exact_counts(t_ns)
        return [math.floor(e) - o for e, o in zip(exact, self.origin, strict=True)]

    def _enc_words(self, t_ns: int) -> list[int]:
        """ENC_DATA of the board's channels 1..8 now (the hot path: plain Python, inlined)."""
        L = self.twin.lengths_now(t_ns)
        j = self._noise_i
        self._noise_i = (j + N_LEGS) % _NOISE_LEN
        nz = self._noise
        enc = self._enc_idle[:]
        origin = self.origin
        overflow = self.overflow
        w = self.index_halfwidth
        floor = math.floor
        spike = self.spike_probability
        for i, (k_cpm, _, ch0, first, sgn, sp, n_idx) in enumerate(self._leg_consts):
            e = L[i] * k_cpm
            f = floor(e + nz[j + i])  # the shaft position this reading reports (absolute, board sign)
            p = f - origin[i]
            if spike and i in self.spike_legs and self._rng.random() < spike:
                p += self.spike_jump if self._rng.random() < 0.5 else -self.spike_jump
                self.stats["glitch_spikes"] = self.stats.get("glitch_spikes", 0) + 1
            if p < -_HALF or p >= _HALF:
                overflow[i] = True
            q = ((p + _HALF) & _MASK24) | _AB[(p + origin[i]) & 3]
            # live I: the count read (before any glitch: that is on the wire, not the shaft) within w of an index
            u = (f - first) * sgn
            k = (u + (sp >> 1)) // sp
            k = 0 if k < 0 else (n_idx - 1 if k >= n_idx else k)
            d = u - k * sp
            if -w <= d <= w:
                q |= _I_BIT
            if overflow[i]:
                q |= _OVF_BIT
            enc[ch0] = q
        return enc

    def _period_words(self) -> list[int]:
        """PERIOD of channels 1..8 from the twin's current velocities (they change only at a knot: cached, and
        written into the block buffer at PERIOD, QTR1 and QTR5)."""
        if self._per_version == self.twin.knot_version:
            return self._per
        slope = self.twin.slope_mm_per_ns()
        per = self._per_idle[:]
        for i, (_, k_vel, ch0, *_rest) in enumerate(self._leg_consts):
            v = slope[i] * k_vel  # counts/s, board sign
            if v >= 1.0:
                t = int(_CLK / v)
                per[ch0] = (t if t < _PER_MASK else _PER_MASK) | _DIR_BIT
            elif v <= -1.0:
                t = int(_CLK / -v)
                per[ch0] = t if t < _PER_MASK else _PER_MASK
        for off in (_LAYOUT.period, _LAYOUT.qtr1, _LAYOUT.qtr5):
            _Q8.pack_into(self._blk, 4 * off, *per)
        self._per = per
        self._per_version = self.twin.knot_version
        return per

    def _channel_words(self, t_ns: int) -> tuple[list[int], list[int]]:
        """-> (ENC_DATA x8, PERIOD x8) of the board's channels 1..8 now."""
        return self._enc_words(t_ns), self._period_words()

    def block_bytes(self, t_ns: int, nbytes: int) -> bytes:
        """The first ``nbytes`` of the real-time block now (zeros past its 60 quadlets); latches the timestamp
        (0 if no tick has passed since the previous block read: the board clock never goes back)."""
        dt = t_ns - self.boot_ns
        ticks = int(dt * TICKS_PER_NS) if dt > 0 else 0
        prev = self.prev_block_ticks
        buf = self._blk
        if ticks > prev:
            _U32.pack_into(buf, 0, (ticks - prev - 1) & 0xFFFFFFFF)
            self.prev_block_ticks = ticks
        else:
            _U32.pack_into(buf, 0, 0)
        _Q8.pack_into(buf, 4 * _LAYOUT.enc_data, *self._enc_words(t_ns))
        if self._per_version != self.twin.knot_version:
            self._period_words()
        if nbytes <= 4 * BLOCK_QUADLETS:
            return bytes(buf[:nbytes])
        return bytes(buf) + bytes(nbytes - 4 * BLOCK_QUADLETS)

    def block_quadlets(self, t_ns: int) -> list[int]:
        """The full 60-quadlet real-time block now, as integers (latches the timestamp)."""
        return list(_BLOCK.unpack(self.block_bytes(t_ns, 4 * BLOCK_QUADLETS)))

    def status(self) -> int:
        return self._status

    # ---------------------------------------------------------------- registers
    def read_quadlet(self, address: int, t_ns: int) -> int:
        a = address & 0xFFFF
        if a & 0xFF00:
            return 0  # other address spaces (hub, PROM, Ethernet, data buffers): nothing emulated
        ch, off = a >> 4, a & 0xF
        if ch == 0:
            if off == R.REG_STATUS:
                return self.status()
            if off == R.REG_HARDWARE_VERSION:
                return R.HW_DQLA
            if off == R.REG_FIRMWARE_VERSION:
                return R.FIRMWARE_CURRENT
            if off == R.REG_IP_ADDR:
                return self.ip_addr
            if off == R.REG_ETH_STATUS:
                return R.ETH_STATUS_FPGA_V3
            return 0
        if ch > N_CHANNELS:
            return 0
        if off == R.OFF_ENC_LOAD:
            return self.enc_load[ch]
        if off in (R.OFF_ENC_DATA, R.OFF_PERIOD, R.OFF_QTR1, R.OFF_QTR5):
            enc, per = self._channel_words(t_ns)
            return enc[ch - 1] if off == R.OFF_ENC_DATA else per[ch - 1]
        if off == R.OFF_LATCH:
            leg = self._leg_of_channel[ch]
            if leg is None or not self.has_index_latch:
                return 0
            self.update_latches(t_ns)
            if self.latch_n[leg] == 0:
                return 0
            return R.latch_from_fields(self.latch_n[leg], self.latch_pos[leg])
        if off == R.OFF_LATCH_ID:
            return R.LATCH_EXTENSION_ID if ch == 1 and self.has_index_latch else 0
        return 0

    def write_quadlet(self, address: int, value: int, t_ns: int) -> None:
        a = address & 0xFFFF
        if a & 0xFF00:
            return
        ch, off = a >> 4, a & 0xF
        if ch == 0:
            if off == R.REG_IP_ADDR:
                self.ip_addr = value & 0xFFFFFFFF
                self._count("ip_writes")
            return
        if ch > N_CHANNELS or off != R.OFF_ENC_LOAD:
            return
        self.preload(ch, value, t_ns)

    def preload(self, channel: int, value: int, t_ns: int) -> None:
        """ENC_LOAD write: the channel's counter reads ``value & 0xFFFFFF`` from now on (position value - 0x800000)."""
        self.enc_load[channel] = value & 0xFFFFFFFF
        self._count("preloads")
        leg = self._leg_of_channel[channel]
        if leg is None:
            self._enc_idle[channel - 1] = value & R.ENC_COUNT_MASK
            return
        exact = self._exact_counts(t_ns)
        self.update_latches(t_ns, exact)  # crossings before the preload belong to the old origin
        self.origin[leg] = math.floor(exact[leg]) - ((value & R.ENC_COUNT_MASK) - R.ENC_MIDRANGE)
        self.overflow[leg] = False

    def slip(self, legs: tuple[int, ...], jump_counts: int) -> None:
        """A persistent count jump (lost/extra counts) on the given strings."""
        for i in legs:
            self.origin[i] -= jump_counts
        self._count("glitch_slips", len(legs))

    # ---------------------------------------------------------------- request -> reply
    def _count(self, key: str, n: int = 1) -> None:
        self.stats[key] = self.stats.get(key, 0) + n

    def _trailer_bytes(self, req: codec.Request, nbytes_in: int, t_arrival_ns: int) -> bytes:
        """The 8-byte trailer (layout of ``codec.Trailer``; a test checks they are identical)."""
        rx = _WIRE_TICKS[nbytes_in] if nbytes_in < len(_WIRE_TICKS) else wire_ticks(nbytes_in)
        dt = self.clock_ns() - t_arrival_ns  # the board's clock, the one that stamped the arrival
        elapsed = int(dt * TICKS_PER_NS) if dt > 0 else 0
        return _TRAILER.pack(codec.FLAG_NOFORWARD if req.noforward else 0, self.generation, 0,
                             self.stats.get("malformed", 0) & 0xFF, rx & 0xFFFF, (rx + elapsed) & 0xFFFF)

    def _decode(self, datagram: bytes) -> codec.Request:
        """codec.decode_request, memoized for read requests (a client sends the same 64 block-read datagrams,
        one per transaction label, over and over). Raises codec.CodecError."""
        req = self._req_cache.get(datagram)
        if req is None:
            req = codec.decode_request(datagram)
            if req.is_read:
                if len(self._req_cache) >= 4096:
                    self._req_cache.clear()
                self._req_cache[bytes(datagram)] = req
        return req

    def _head(self, kind: int, tl: int, nbytes: int) -> bytes:
        """Reply header bytes for (kind, tl, nbytes), built once by the fpga codec and cached:
        block: the 20-byte header; quadlet: the first 12 bytes (value, CRC and trailer follow)."""
        key = (kind, tl, nbytes)
        h = self._head_cache.get(key)
        if h is None:
            if kind == codec.TCODE_BRESPONSE:
                h = codec.encode_block_response(self.node, tl, bytes(nbytes))[: codec.BRESPONSE_HEADER]
            else:
                h = codec.encode_quadlet_response(self.node, tl, 0)[:12]
            if len(self._head_cache) >= 8192:
                self._head_cache.clear()
            self._head_cache[key] = h
        return h

    def respond(self, datagram: bytes, t_ns: int, t_arrival_ns: int) -> bytes | None:
        """One request datagram -> its reply (None for writes, for other nodes, and for malformed input).

        The reply bytes are what ``codec.encode_block_response`` / ``encode_quadlet_response`` produce (headers
        come from them, cached; a unit test checks byte equality). Never raises for any input: malformed
        datagrams are counted in ``stats['malformed']``, a time before the power-up is answered as at the power-up
        (``stats['before_power_up']``, see the module docstring)."""
        if t_ns < self.boot_ns:
            self._count("before_power_up")
            t_ns = self.boot_ns
        try:
            req = self._decode(datagram)
        except codec.CodecError:
            self._count("malformed")
            return None
        if req.node != self.node and req.node != R.NODE_BROADCAST:
            self._count("not_for_us")
            return None
        if not req.crc_ok:
            self._count("crc_mismatch")  # the firmware does not check CRCs: answer anyway
        tc = req.tcode
        if tc == codec.TCODE_BREAD:
            n = req.nbytes
            if n > MAX_READ_BYTES:
                self._count("oversize_reads")
                return None
            self._count("block_reads")
            a = req.address & 0xFFFF
            if a == 0:
                data = self.block_bytes(t_ns, n)
            else:
                data = struct.pack(f">{n // 4}I", *(self.read_quadlet(a + k, t_ns) for k in range(n // 4)))
            return b"".join((self._head(codec.TCODE_BRESPONSE, req.tl, n), data, _ZERO4,
                             self._trailer_bytes(req, len(datagram), t_arrival_ns)))
        if tc == codec.TCODE_QREAD:
            self._count("quadlet_reads")
            value = self.read_quadlet(req.address, t_ns)
            return b"".join((self._head(codec.TCODE_QRESPONSE, req.tl, 0), _U32.pack(value & 0xFFFFFFFF), _ZERO4,
                             self._trailer_bytes(req, len(datagram), t_arrival_ns)))
        if tc == codec.TCODE_QWRITE:
            self._count("quadlet_writes")
            self.write_quadlet(req.address, req.value or 0, t_ns)
            return None
        self._count("block_writes")  # accepted and ignored (real-time motor block etc.)
        return None

    # ---------------------------------------------------------------- introspection
    def describe(self, t_ns: int) -> dict:
        self.update_latches(t_ns)
        return {
            "hardware": R.hardware_name(R.HW_DQLA),
            "firmware": R.FIRMWARE_CURRENT,
            "board_id": self.board_id,
            "node": self.node,
            "n_channels": N_CHANNELS,
            "channels": list(self.channels),
            "ip_addr": self.ip_addr,
            "generation": self.generation,
            "power_cycles": self.power_cycles,
            "board_ticks": self.board_ticks(t_ns),
            "origin_abs_counts": list(self.origin),
            "positions_exact": self.positions_exact(t_ns),
            "latch_counter": list(self.latch_n),
            "latched_positions": list(self.latch_pos),
            "index_abs_counts": self.index_abs,
            "has_index_latch": self.has_index_latch,
            "index_halfwidth_counts": self.index_halfwidth,
            "overflow": list(self.overflow),
            "stats": dict(self.stats),
        }
