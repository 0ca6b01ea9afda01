"""The emulated DQLA board: register file, encoder counters, index latches, request -> reply.

What it is: an FPGA1394Eth V3 + DQLA, hardware "DQLA" (0x44514C41), firmware 9, 8 encoder channels, board id
from the config; node number = board id (FPGA V3, firmware 9, Ethernet-only). It answers requests addressed
to its node or to the broadcast node 0x3F. Wire format: ``stringpose.fpga.codec`` (one contract for client
and emulator).

Registers (main space, ``address = channel << 4 | offset``; other spaces read as 0):

* channel 0: STATUS (8 channels << 28 | board id << 24), HARDWARE_VERSION, FIRMWARE_VERSION, DIGIN (the digital
  I/O word, ``board_dio.py``; also quadlet 2 of the block), DOUT (address 6, write: the digital outputs),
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

Faults that act on the counts live here (in the encoder channels): glitch spikes (a read shows a count jump on a
string) and slips (a persistent jump). Faults on the replies (drop, delay, ...) are applied by the server.

Layout: this class is the register file (identify block, IP, the LATCH extension), the real-time block and the
power state; it composes ``board_encoders.EncoderBank`` (the counters, index pulses and latches, glitches),
``board_wire.BoardWire`` (request decoding, reply headers, the trailer) and ``board_reply.BoardReplies`` (the
packet path: request -> reply, the real-time block's reply in one compiled call with the Python version as its
specification).
"""

from __future__ import annotations

import socket
import struct
import time

from ..fpga import registers as R
from ..rig.model import EncoderSpec
from .board_dio import DigitalIO
from .board_encoders import N_CHANNELS, N_LEGS, PER_STILL, EncoderBank
from .board_reply import MAX_READ_BYTES, BoardReplies
from .board_wire import TICKS_PER_NS, BoardWire, wire_ticks
from .twin import RigTwin

__all__ = ["BLOCK_QUADLETS", "MAX_READ_BYTES", "N_CHANNELS", "N_LEGS", "TEMP_VALUE", "TICKS_PER_NS", "DqlaBoard",
           "wire_ticks"]

BLOCK_QUADLETS = R.block_quadlets(R.FIRMWARE_CURRENT, N_CHANNELS, N_CHANNELS)  # 60
TEMP_VALUE = 0x00002C2C  # two QLA temperature bytes, constant
_BLOCK = struct.Struct(f">{BLOCK_QUADLETS}I")
_LAYOUT = R.BlockLayout(N_CHANNELS, N_CHANNELS)
_ENC_DATA_BYTE = 4 * _LAYOUT.enc_data
_DIGIN_BYTE = 4 * _LAYOUT.DIGIN
_PERIOD_OFFSETS = (_LAYOUT.period, _LAYOUT.qtr1, _LAYOUT.qtr5)  # PERIOD, QTR1, QTR5 carry the same words here
_U32 = struct.Struct(">I")
_Q8 = struct.Struct(">8I")


class _Part:
    """A board attribute that lives on one of its parts (``DqlaBoard.encoders``): read and written there."""

    def __init__(self, part: str, name: str | None = None) -> None:
        self.part = part
        self.name = name

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = self.name or name

    def __get__(self, obj, owner=None):
        return self if obj is None else getattr(getattr(obj, self.part), self.name)

    def __set__(self, obj, value) -> None:
        setattr(getattr(obj, self.part), self.name, value)


class DqlaBoard:
    """Register file and real-time block of the emulated board, driven by a RigTwin (see module docstring)."""

    # the encoder channels' state and settings (EncoderBank), as attributes of the board
    cpm = _Part("encoders")
    channels = _Part("encoders")
    directions = _Part("encoders")
    index_abs = _Part("encoders")
    index_halfwidth = _Part("encoders")
    origin = _Part("encoders")
    overflow = _Part("encoders")
    latch_n = _Part("encoders")
    latch_pos = _Part("encoders")
    enc_load = _Part("encoders")
    spike_probability = _Part("encoders")
    spike_jump = _Part("encoders")
    spike_legs = _Part("encoders")
    _leg_consts = _Part("encoders", "leg_consts")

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
        n = len(channels)  # six strings, or seven or eight on the DQLA's spare channels
        if not N_LEGS <= n <= N_CHANNELS or len(set(channels)) != n or not all(1 <= c <= N_CHANNELS for c in channels):
            raise ValueError(f"emulator channel map needs 6 to 8 distinct channels in 1..8, got {channels}")
        if len(directions) != n or any(d not in (1, -1) for d in directions):
            raise ValueError(f"emulator directions must be one +1/-1 per channel, got {directions}")
        if not 0 <= board_id <= 15:
            raise ValueError(f"board id {board_id} outside 0..15 (the rotary switch)")
        self.twin = twin
        self.encoder = encoder
        self.board_id = board_id
        self.node = board_id if node is None else node
        self._status = R.status_from_fields(N_CHANNELS, board_id)
        self.has_index_latch = bool(has_index_latch)
        self.clock_ns = clock_ns
        self.stats: dict[str, int] = {}
        self.encoders = EncoderBank(twin, encoder, channels, directions, noise_mm=noise_mm,
                                    index_halfwidth_counts=index_halfwidth_counts, seed=seed, stats=self.stats)
        self._wire = BoardWire(self.node, clock_ns)
        self.dio = DigitalIO()  # outputs (address 6), home inputs, the DIGIN word (board_dio.py)
        self.ip_default = struct.unpack(">I", socket.inet_aton(ip_address))[0]
        self.generation = 0
        self.power_cycles = -1
        self.power_on(clock_ns())
        self.replies = BoardReplies(self)  # request -> reply (board_reply.py)

    # ---------------------------------------------------------------- power
    def power_on(self, t_ns: int) -> None:
        """Board reset: every counter reads 0 at the current string lengths; latches, preloads, IP cleared."""
        self.encoders.power_on(t_ns)
        self.dio.out_bits = 0  # outputs low after a reset
        self.boot_ns = t_ns
        # the real-time block, kept as bytes: constant parts written once, the rest patched per read
        blk = [0] * BLOCK_QUADLETS
        blk[_LAYOUT.STATUS] = self._status
        blk[_LAYOUT.TEMP] = TEMP_VALUE
        for off in _PERIOD_OFFSETS:
            blk[off:off + N_CHANNELS] = [PER_STILL] * N_CHANNELS
        self._blk = bytearray(_BLOCK.pack(*blk))
        self._per = [PER_STILL] * N_CHANNELS
        self._per_version = -1
        self.ip_addr = self.ip_default
        self.prev_block_ticks = 0
        self.generation = (self.generation + 1) & 0xFF
        self.power_cycles += 1

    def board_ticks(self, t_ns: int) -> int:
        """Board clock (49.152 MHz ticks) since power-up; 0 for a time before it."""
        dt = t_ns - self.boot_ns
        return int(dt * TICKS_PER_NS) if dt > 0 else 0

    # ---------------------------------------------------------------- counts (the encoder channels)
    def update_latches(self, t_ns: int, exact: list[float] | None = None) -> None:
        """Latch every index crossing of the noiseless positions since the previous update."""
        self.encoders.update_latches(t_ns, exact)

    def positions_exact(self, t_ns: int, exact: list[float] | None = None) -> list[int]:
        """Noiseless board positions (counts, unwrapped) of the six strings — ground truth for tests."""
        return self.encoders.positions_exact(t_ns, exact)

    def _period_words(self) -> list[int]:
        """PERIOD of channels 1..8 from the twin's current velocities (they change only at a knot: cached, and
        written into the block buffer at PERIOD, QTR1 and QTR5)."""
        version = self.twin.knot_version
        if self._per_version == version:
            return self._per
        per = self.encoders.period_words(self.twin.slope_mm_per_ns())
        for off in _PERIOD_OFFSETS:
            _Q8.pack_into(self._blk, 4 * off, *per)
        self._per = per
        self._per_version = version
        return per

    def _channel_words(self, t_ns: int) -> tuple[list[int], list[int]]:
        """-> (ENC_DATA x8, PERIOD x8) of the board's channels 1..8 now."""
        return self.encoders.enc_words(t_ns), self._period_words()

    # ---------------------------------------------------------------- the real-time block
    def _fill_block(self, t_ns: int) -> None:
        """The real-time block buffer now: timestamp latched, ENC_DATA and PERIOD of every channel."""
        dt = t_ns - self.boot_ns
        ticks = int(dt * TICKS_PER_NS) if dt > 0 else 0
        prev = self.prev_block_ticks
        buf = self._blk
        if ticks > prev:
            _U32.pack_into(buf, 0, (ticks - prev - 1) & 0xFFFFFFFF)
            self.prev_block_ticks = ticks
        else:
            _U32.pack_into(buf, 0, 0)
        _Q8.pack_into(buf, _ENC_DATA_BYTE, *self.encoders.enc_words(t_ns))
        _U32.pack_into(buf, _DIGIN_BYTE, self.dio.word(t_ns))
        if self._per_version != self.twin.knot_version:
            self._period_words()

    def block_bytes(self, t_ns: int, nbytes: int) -> bytes:
        """The first ``nbytes`` of the real-time block now (zeros past its 60 quadlets); latches the timestamp
        (0 if no tick has passed since the previous block read: the board clock never goes back)."""
        self._fill_block(t_ns)
        buf = self._blk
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
            if off == R.REG_DIGIN:
                return self.dio.word(t_ns)
            return 0
        if ch > N_CHANNELS:
            return 0
        enc = self.encoders
        if off == R.OFF_ENC_LOAD:
            return enc.enc_load[ch]
        if off in (R.OFF_ENC_DATA, R.OFF_PERIOD, R.OFF_QTR1, R.OFF_QTR5):
            words, per = self._channel_words(t_ns)
            return words[ch - 1] if off == R.OFF_ENC_DATA else per[ch - 1]
        if off == R.OFF_LATCH:
            leg = enc.leg_of_channel[ch]
            if leg is None or not self.has_index_latch:
                return 0
            enc.update_latches(t_ns)
            if enc.latch_n[leg] == 0:
                return 0
            return R.latch_from_fields(enc.latch_n[leg], enc.latch_pos[leg])
        if off == R.OFF_LATCH_ID:
            return R.LATCH_EXTENSION_ID if ch == 1 and self.has_index_latch else 0
        return 0

    def write_quadlet(self, address: int, value: int, t_ns: int, t_arrival_ns: int | None = None) -> None:
        """A quadlet write handled at ``t_ns``; an output write (address 6) takes effect at ``t_arrival_ns``, when
        the datagram arrived (the board sets its pins on arrival: emulator/arrival.py), if given."""
        a = address & 0xFFFF
        if a & 0xFF00:
            return
        ch, off = a >> 4, a & 0xF
        if ch == 0:
            if off == R.REG_IP_ADDR:
                self.ip_addr = value & 0xFFFFFFFF
                self._count("ip_writes")
            elif off == R.REG_DOUT:
                self.dio.write(value, t_ns if t_arrival_ns is None else min(t_arrival_ns, t_ns))
                self._count("dout_writes")
            return
        if ch > N_CHANNELS or off != R.OFF_ENC_LOAD:
            return
        self.preload(ch, value, t_ns)

    def preload(self, channel: int, value: int, t_ns: int) -> None:
        """ENC_LOAD write: the channel's counter reads ``value & 0xFFFFFF`` from now on (position value - 0x800000)."""
        self._count("preloads")
        self.encoders.preload(channel, value, t_ns)

    def slip(self, legs: tuple[int, ...], jump_counts: int) -> None:
        """A persistent count jump (lost/extra counts) on the given strings."""
        self.encoders.slip(legs, jump_counts)
        self._count("glitch_slips", len(legs))

    # ---------------------------------------------------------------- request -> reply
    def _count(self, key: str, n: int = 1) -> None:
        self.stats[key] = self.stats.get(key, 0) + n

    def respond(self, datagram: bytes, t_ns: int, t_arrival_ns: int) -> bytes | None:
        """One request datagram -> its reply (None for writes, for other nodes, and for malformed input).

        The reply bytes are what ``codec.encode_block_response`` / ``encode_quadlet_response`` produce (headers
        come from them, cached; a unit test checks byte equality); the real-time block in one compiled call
        (``board_reply.py``). Never raises for any input: malformed datagrams are counted in
        ``stats['malformed']``, a time before the power-up is answered as at the power-up
        (``stats['before_power_up']``, see the module docstring)."""
        return self.replies.respond(datagram, t_ns, t_arrival_ns)

    # ---------------------------------------------------------------- introspection
    def describe(self, t_ns: int) -> dict:
        enc = self.encoders
        enc.update_latches(t_ns)
        return {
            "hardware": R.hardware_name(R.HW_DQLA),
            "firmware": R.FIRMWARE_CURRENT,
            "board_id": self.board_id,
            "node": self.node,
            "n_channels": N_CHANNELS,
            "channels": list(enc.channels),
            "ip_addr": self.ip_addr,
            "generation": self.generation,
            "power_cycles": self.power_cycles,
            "board_ticks": self.board_ticks(t_ns),
            "origin_abs_counts": list(enc.origin),
            "positions_exact": enc.positions_exact(t_ns),
            "latch_counter": list(enc.latch_n),
            "latched_positions": list(enc.latch_pos),
            "index_abs_counts": enc.index_abs,
            "has_index_latch": self.has_index_latch,
            "index_halfwidth_counts": self.index_halfwidth,
            "overflow": list(enc.overflow),
            "stats": dict(self.stats),
        }
