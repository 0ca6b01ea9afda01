"""Address map and bit fields of the dVRK FPGA board (FPGA1394Eth + QLA/DQLA), plus stringpose's
index-latch extension.

Facts are the board's UDP protocol as the public host library jhu-cisst/mechatronics-software implements it
(lib/BoardIO.h, lib/AmpIO.h, lib/code/AmpIO.cpp); this module is the project's own statement of them.
Everything here is a constant or a small pure function on ints, shared by the client and the emulator.

Addresses
---------
Main address space: ``address = channel << 4 | offset``. Channel 0 holds the board registers; channels
1..N the encoder channels (a QLA has 4, a DQLA 8). The board decodes the low 16 bits of the address.

Index-latch extension (stringpose; not in stock firmware)
---------------------------------------------------------
The paper's rig ran modified firmware that captures the encoder index pulse; stock firmware exposes only
the live I level (ENC_DATA bit 30). stringpose defines the capture as two extra encoder-channel registers:

* ``(channel << 4) | 0xD`` — LATCH, per channel, read-only:
    bits 31:24  latch counter: number of index edges seen since power-up (mod 256)
    bits 23:0   the 24-bit encoder counter (same encoding as ENC_DATA bits 23:0, i.e. position + 0x800000)
                latched at the most recent index edge; 0 while the latch counter is 0.
  An "index edge" is the rising edge of the I level, in either direction of travel. A preload (ENC_LOAD
  write) changes the counter but not a value already latched, and does not clear the latch counter.
* ``(1 << 4) | 0xE`` = 0x1E — LATCH_ID, read-only: the constant ``LATCH_EXTENSION_ID`` (0x49445831, ASCII
  "IDX1") when the extension is present. It is read at channel 1 only.

How a client detects support: quadlet-read address 0x1E. The extension is present if and only if the read
succeeds and returns exactly ``LATCH_EXTENSION_ID``. A stock board either answers something else at that
unmapped offset (commonly 0) or does not answer; neither can be mistaken for the 32-bit signature, so a
client never trusts latch values from a board that merely answers 0 at offset 0xD.

Offsets 0xB (motor config) and 0xC (motor status) are used by stock firmware; 0xD and 0xE are not.
"""

from __future__ import annotations

from typing import Final

# ------------------------------------------------------------------ transport facts
UDP_PORT: Final = 1394
NODE_BROADCAST: Final = 0x3F  # FireWire broadcast node; never used by stringpose's client
NODE_MASK: Final = 0x3F
TL_MASK: Final = 0x3F
MAX_BOARDS: Final = 16
FPGA_CLOCK_HZ: Final = 49.152e6  # board clock: trailer times, block timestamp, encoder periods

# ------------------------------------------------------------------ board registers (channel 0)
REG_STATUS: Final = 0  # bits 31:28 number of channels, 27:24 board id (rotary switch)
REG_FW_PHY_REQ: Final = 1
REG_FW_PHY_RESP: Final = 2
REG_HARDWARE_VERSION: Final = 4
REG_DOUT: Final = 6  # digital outputs (write): (mask << 8) | (~bits & mask), see dout_write_value
REG_FIRMWARE_VERSION: Final = 7
REG_DIGIN: Final = 10
REG_IP_ADDR: Final = 11
REG_ETH_STATUS: Final = 12
REG_GIT_DESC: Final = 15

N_DIGITAL_OUTPUTS: Final = 4  # a QLA's


def dout_write_value(line: int, level: bool) -> int:
    """The address-6 write that sets digital output ``line`` (0..3) to ``level`` (True: pin high) and leaves the
    others: the outputs are inverted in hardware, so the value carries ``~bits`` under the mask (firmware 5+)."""
    if not 0 <= line < N_DIGITAL_OUTPUTS:
        raise ValueError(f"digital output {line} outside 0..{N_DIGITAL_OUTPUTS - 1}")
    mask = 1 << line
    bits = mask if level else 0
    return (mask << 8) | (~bits & mask)


def dout_from_write(value: int) -> tuple[int, int]:
    """An address-6 write -> (mask, levels) of the outputs it sets (levels: 1 = pin high)."""
    mask = (value >> 8) & 0xF
    return mask, (~value) & mask


STATUS_CHANNELS_SHIFT: Final = 28
STATUS_CHANNELS_MASK: Final = 0xF0000000
STATUS_BOARD_ID_SHIFT: Final = 24
STATUS_BOARD_ID_MASK: Final = 0x0F000000

# ETH_STATUS tells the FPGA generation (BoardIO::GetFpgaVersionMajorFromStatus): V1 all zero, V2 bit 31,
# V3 bits 31:30 = 01. The host library only talks Ethernet-only (no FireWire bridge) to V3 boards, rev 9+.
ETH_STATUS_FPGA_V2: Final = 0x80000000
ETH_STATUS_FPGA_V3: Final = 0x40000000

# ------------------------------------------------------------------ hardware / firmware versions
HW_QLA1: Final = 0x514C4131  # "QLA1"
HW_DQLA: Final = 0x44514C41  # "DQLA"
HW_DRA1: Final = 0x64524131  # "dRA1" (not a string-encoder board; listed so it is named, not guessed)
FIRMWARE_CURRENT: Final = 9
FIRMWARE_MIN_BLOCK_V8: Final = 8  # rev 8+: 4 + 2*NM + 5*NE quadlet real-time block

# (motors NM, encoders NE) per hardware, as AmpIO::InitBoard assigns them (anything else: 4, 4)
CHANNELS_BY_HARDWARE: Final[dict[int, tuple[int, int]]] = {HW_QLA1: (4, 4), HW_DQLA: (8, 8), HW_DRA1: (10, 7)}
STRING_ENCODER_HARDWARE: Final = (HW_QLA1, HW_DQLA)

# ------------------------------------------------------------------ encoder channel offsets (channels 1..N)
OFF_ENC_LOAD: Final = 4  # write: preload the counter (value + 0x800000)
OFF_ENC_DATA: Final = 5  # counter and live A/B/I levels
OFF_PERIOD: Final = 6  # encoder period (velocity)
OFF_QTR1: Final = 7
OFF_QTR5: Final = 9
OFF_RUN: Final = 10
OFF_MOTOR_CONFIG: Final = 11  # stock, motor channels
OFF_MOTOR_STATUS: Final = 12  # stock, motor channels
OFF_LATCH: Final = 0xD  # stringpose extension: latch counter | latched 24-bit counter
OFF_LATCH_ID: Final = 0xE  # stringpose extension: LATCH_EXTENSION_ID, read at channel 1

LATCH_EXTENSION_ID: Final = 0x49445831  # "IDX1"
LATCH_COUNTER_SHIFT: Final = 24
LATCH_COUNTER_MASK: Final = 0xFF000000

# ENC_DATA bits
ENC_I_BIT: Final = 1 << 30  # live index level
ENC_B_BIT: Final = 1 << 29
ENC_A_BIT: Final = 1 << 28
ENC_OVERFLOW_BIT: Final = 1 << 24  # sticky overflow
ENC_COUNT_MASK: Final = 0x00FFFFFF
ENC_MIDRANGE: Final = 0x00800000  # the counter starts here; position = (q & mask) - midrange
ENC_BITS: Final = 24

# PERIOD bits
PERIOD_OVERFLOW_BIT: Final = 1 << 31  # stationary
PERIOD_DIR_BIT: Final = 1 << 30
PERIOD_DIR_CHANGE_BIT: Final = 1 << 29
PERIOD_ENC_ERROR_BIT: Final = 1 << 28
PERIOD_TICKS_MASK: Final = 0x03FFFFFF


def address(channel: int, offset: int) -> int:
    """(channel 0..15, offset 0..15) -> main-space address ``channel << 4 | offset``."""
    if not (0 <= channel <= 15 and 0 <= offset <= 15):
        raise ValueError(f"register address needs channel 0..15 and offset 0..15, got channel {channel}, "
                         f"offset {offset}")
    return (channel << 4) | offset


ADDR_LATCH_ID: Final = (1 << 4) | OFF_LATCH_ID  # 0x1E


def channels_from_status(status: int) -> int:
    """STATUS register -> number of channels (bits 31:28)."""
    return (status & STATUS_CHANNELS_MASK) >> STATUS_CHANNELS_SHIFT


def board_id_from_status(status: int) -> int:
    """STATUS register -> board id (bits 27:24, the rotary switch)."""
    return (status & STATUS_BOARD_ID_MASK) >> STATUS_BOARD_ID_SHIFT


def fpga_major_from_eth_status(eth_status: int) -> int:
    """ETH_STATUS -> FPGA major version 1, 2, 3 (0 unknown), as the host library decides it."""
    if eth_status == 0:
        return 1
    if eth_status & ETH_STATUS_FPGA_V2:
        return 2
    if eth_status & ETH_STATUS_FPGA_V3:
        return 3
    return 0


def hardware_name(hardware: int) -> str:
    """Hardware version quadlet -> its 4 ASCII characters ('QLA1', 'DQLA'), or hex if not printable."""
    raw = (hardware & 0xFFFFFFFF).to_bytes(4, "big")
    return raw.decode("ascii") if all(0x20 <= b < 0x7F for b in raw) else f"0x{hardware:08X}"


def motors_encoders_from_hardware(hardware: int) -> tuple[int, int]:
    """Hardware version -> (NM motor channels, NE encoder channels) as the host library assigns them."""
    return CHANNELS_BY_HARDWARE.get(hardware, (4, 4))


def block_quadlets(firmware: int, n_motors: int, n_encoders: int) -> int:
    """Quadlets of the full real-time block (AmpIO::GetReadNumBytes): rev 8+: 4 + 2*NM + 5*NE;
    rev 7: 4 + 6*NE; older: 4 + 4*NE. A DQLA at rev 9: 60."""
    if firmware >= FIRMWARE_MIN_BLOCK_V8:
        return 4 + 2 * n_motors + 5 * n_encoders
    if firmware == 7:
        return 4 + 6 * n_encoders
    return 4 + 4 * n_encoders


class BlockLayout:
    """Quadlet offsets in the rev 8+ real-time block read at address 0.

    timestamp, STATUS, DIGIN, TEMP, ADC x NM, ENC_DATA x NE, PERIOD x NE, QTR1 x NE, QTR5 x NE, RUN x NE,
    MOTOR_STATUS x NM. Encoder channel c (1-based) is at ``enc_data + c - 1`` etc.
    """

    TIMESTAMP = 0
    STATUS = 1
    DIGIN = 2
    TEMP = 3
    ADC = 4

    def __init__(self, n_motors: int, n_encoders: int) -> None:
        if not (0 <= n_motors <= 15 and 1 <= n_encoders <= 15):
            raise ValueError(f"block layout needs 0..15 motors and 1..15 encoders, got {n_motors}, {n_encoders}")
        self.n_motors = n_motors
        self.n_encoders = n_encoders
        self.enc_data = 4 + n_motors
        self.period = self.enc_data + n_encoders
        self.qtr1 = self.period + n_encoders
        self.qtr5 = self.qtr1 + n_encoders
        self.run = self.qtr5 + n_encoders
        self.motor_status = self.run + n_encoders
        self.n_quadlets = self.motor_status + n_motors

    def enc_data_index(self, channel: int) -> int:
        """Quadlet index of ENC_DATA of encoder channel ``channel`` (1-based)."""
        if not 1 <= channel <= self.n_encoders:
            raise ValueError(f"encoder channel {channel} outside 1..{self.n_encoders}")
        return self.enc_data + channel - 1

    def quadlets_through_enc_data(self, max_channel: int) -> int:
        """Shortest block (quadlets from address 0) that still holds ENC_DATA of channels 1..max_channel."""
        return self.enc_data_index(max_channel) + 1

    def __repr__(self) -> str:
        return f"BlockLayout(n_motors={self.n_motors}, n_encoders={self.n_encoders}, n_quadlets={self.n_quadlets})"


# ------------------------------------------------------------------ pure value helpers
def position_from_enc_data(q: int) -> int:
    """ENC_DATA quadlet -> signed 24-bit position (counts): ``(q & 0xFFFFFF) - 0x800000``."""
    return (q & ENC_COUNT_MASK) - ENC_MIDRANGE


def preload_from_position(position: int) -> int:
    """Signed position (counts, -2^23 <= p < 2^23) -> the ENC_LOAD value ``p + 0x800000``."""
    if not -ENC_MIDRANGE <= position < ENC_MIDRANGE:
        raise ValueError(f"encoder preload {position} outside the 24-bit range [-8388608, 8388607]")
    return position + ENC_MIDRANGE


def enc_data_from_position(position: int, *, index: bool = False, a: bool = False, b: bool = False,
                           overflow: bool = False) -> int:
    """Signed position (any int; wraps mod 2^24) and live levels -> ENC_DATA quadlet (for emulators/tests)."""
    q = (position + ENC_MIDRANGE) & ENC_COUNT_MASK
    if index:
        q |= ENC_I_BIT
    if a:
        q |= ENC_A_BIT
    if b:
        q |= ENC_B_BIT
    if overflow:
        q |= ENC_OVERFLOW_BIT
    return q


def latch_from_fields(latch_counter: int, latched_position: int) -> int:
    """(index edges seen, position at the latest edge) -> LATCH register value (counter mod 256)."""
    return ((latch_counter & 0xFF) << LATCH_COUNTER_SHIFT) | ((latched_position + ENC_MIDRANGE) & ENC_COUNT_MASK)


def fields_from_latch(q: int) -> tuple[int, int]:
    """LATCH register -> (latch counter 0..255, latched signed 24-bit position)."""
    return (q & LATCH_COUNTER_MASK) >> LATCH_COUNTER_SHIFT, (q & ENC_COUNT_MASK) - ENC_MIDRANGE


def status_from_fields(n_channels: int, board_id: int, low_bits: int = 0) -> int:
    """(channels, board id, other bits 23:0) -> STATUS register value (for emulators/tests)."""
    return ((n_channels & 0xF) << STATUS_CHANNELS_SHIFT) | ((board_id & 0xF) << STATUS_BOARD_ID_SHIFT) | (
        low_bits & 0x00FFFFFF)
