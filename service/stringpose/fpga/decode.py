"""Decoding what the board says: identify registers -> BoardInfo, the real-time block's layout, a block's fields.

Pure: no I/O, no clock, no state between calls (a :class:`BlockPlan` is computed once per identify).

* :func:`board_info` -- the identify registers (STATUS, hardware and firmware versions, ETH_STATUS, the latch
  probe) -> :class:`~stringpose.fpga.types.BoardInfo`, or BoardConfigError for a board stringpose cannot read.
* :data:`IDENTIFY_REGISTERS` -- what identify reads, in :func:`board_info`'s order (and which must answer).
* :func:`check_channel_map`, :func:`plan_block` -- whether the legs' channels are on the board; which bytes to
  request per block read (``read_mode``), the requests pre-encoded per tl (so the 1 kHz path does no packet
  building) and where each leg's ENC_DATA (and the reset sentinel's) sits in a reply.
* :func:`decode_block` -- a block reply checked by the codec -> (timestamp quadlet, STATUS quadlet, the sentinel
  channel's position) and, per leg, the signed 24-bit position, the live I level and the overflow bit (written into
  the caller's lists and arrays: no allocation).
* :func:`position` -- an ENC_DATA quadlet -> the signed 24-bit position (ENC_DATA holds position + 0x800000).
* :func:`digital_word`, :func:`home_inputs`, :func:`output_levels` -- the DIGIN quadlet of a block reply (index 2,
  after timestamp and STATUS; also address 10) and its fields on a QLA: bits 0-3 the home inputs, 12-15 the
  digital outputs' state (inverted in hardware: returned here as 1 = pin high).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

from . import codec
from . import registers as reg
from .types import BoardConfigError, BoardInfo

__all__ = [
    "IDENTIFY_REGISTERS", "MASK24", "BlockPlan", "board_info", "check_channel_map", "decode_block", "digital_word",
    "home_inputs", "output_levels", "plan_block", "position", "usable_channels",
]

MASK24 = 0xFFFFFF
_MID = reg.ENC_MIDRANGE
_I_BIT = reg.ENC_I_BIT
_OVER_BIT = reg.ENC_OVERFLOW_BIT
_U32_FROM = struct.Struct(">I").unpack_from
_TS_STATUS_FROM = struct.Struct(">II").unpack_from
_HEADER = codec.BRESPONSE_HEADER


def position(q: int) -> int:
    """An ENC_DATA quadlet -> the signed 24-bit position."""
    return (q & MASK24) - _MID


# (address, name when a reply is required, else "") of the registers identify reads, in board_info's order
IDENTIFY_REGISTERS = (
    (reg.REG_STATUS, "STATUS"), (reg.REG_HARDWARE_VERSION, "HARDWARE_VERSION"),
    (reg.REG_FIRMWARE_VERSION, "FIRMWARE_VERSION"), (reg.REG_ETH_STATUS, ""), (reg.ADDR_LATCH_ID, ""),
)


def board_info(node: int, where: str, status: int, hw: int, fw: int, eth: int | None, probe: int | None,
               index_mode: str) -> BoardInfo:
    """The identify registers of board ``node`` (at ``where``, for messages) -> its BoardInfo.

    Raises BoardConfigError for hardware that is not a QLA1/DQLA, firmware before rev 8 (no 4 + 2*NM + 5*NE block
    with live A/B/I bits), or ``index_mode`` 'latch' on a board without the index-latch extension."""
    if hw not in reg.STRING_ENCODER_HARDWARE:
        raise BoardConfigError(f"board node {node} at {where} reports hardware {reg.hardware_name(hw)} "
                               f"(0x{hw:08X}); stringpose reads encoders from a QLA1 or DQLA board: check "
                               "board.host/port/node")
    if fw < reg.FIRMWARE_MIN_BLOCK_V8:
        raise BoardConfigError(f"board node {node} runs firmware rev {fw}; stringpose needs rev 8+ (the "
                               "4 + 2*NM + 5*NE block with live A/B/I bits): update the board firmware")
    nm, ne = reg.motors_encoders_from_hardware(hw)
    n_ch = reg.channels_from_status(status) or ne
    has_latch = probe == reg.LATCH_EXTENSION_ID
    if index_mode == "latch" and not has_latch:
        raise BoardConfigError(f"board.index_mode is 'latch' but board node {node} has no index-latch extension "
                               f"(0x1E read {probe!r}); use index_mode 'auto' or 'live' for a stock board")
    return BoardInfo(hardware=hw, firmware=fw, board_id=reg.board_id_from_status(status), n_channels=n_ch,
                     has_index_latch=has_latch, node=node, hardware_name=reg.hardware_name(hw), n_motors=nm,
                     n_encoders=ne, block_quadlets=reg.block_quadlets(fw, nm, ne),
                     fpga_major=reg.fpga_major_from_eth_status(eth) if eth is not None else 0, status=status)


def usable_channels(info: BoardInfo) -> int:
    """Encoder channels the board has (STATUS and the hardware's count agree on at most this many)."""
    return min(info.n_channels, info.n_encoders)


@dataclass(frozen=True)
class BlockPlan:
    """How one board's block reads are made and read.

    nbytes: bytes requested; requests: the block read request for each tl (64); enc_offsets: (leg, byte offset of
    its ENC_DATA in the reply) for the legs on this board; sentinel_offset: that of the sentinel channel (0: none)."""

    nbytes: int
    requests: list[bytes]
    enc_offsets: list[tuple[int, int]]
    sentinel_offset: int


def check_channel_map(info: BoardInfo, node: int, legs: Sequence[int], channels: Sequence[int]) -> None:
    """BoardConfigError unless every leg of ``legs`` (``channels``: every leg's channel) is a channel of this board."""
    usable = usable_channels(info)
    chans = [channels[i] for i in legs]
    if max(chans) > usable:
        raise BoardConfigError(f"board.channels maps legs {[i + 1 for i in legs]} to channels {chans} of board "
                               f"node {node}, a {info.hardware_name} with {usable} encoder channels: fix "
                               "board.channels (or board.nodes for two QLA boards)")


def plan_block(info: BoardInfo, node: int, legs: Sequence[int], channels: Sequence[int],
               sentinel_channel: int | None, read_mode: str, noforward: bool) -> BlockPlan:
    """The block reads of board ``node`` serving ``legs`` (``channels``: every leg's channel, leg order; checked
    by :func:`check_channel_map`). read_mode 'full': the host library's whole block; 'short': quadlets 0 .. ENC_DATA
    of the highest channel read (a leg's or the sentinel's)."""
    layout = reg.BlockLayout(info.n_motors, info.n_encoders)
    last = max([channels[i] for i in legs] + ([sentinel_channel] if sentinel_channel else []))
    quads = info.block_quadlets if read_mode == "full" else layout.quadlets_through_enc_data(last)
    nbytes = 4 * quads
    requests = [codec.encode_block_read(node, tl, 0, nbytes, noforward=noforward) for tl in range(64)]
    enc_offsets = [(leg, _HEADER + 4 * layout.enc_data_index(channels[leg])) for leg in legs]
    sentinel_offset = 0 if sentinel_channel is None else _HEADER + 4 * layout.enc_data_index(sentinel_channel)
    return BlockPlan(nbytes, requests, enc_offsets, sentinel_offset)


def decode_block(data: bytes, enc_offsets: list[tuple[int, int]], sentinel_offset: int, pos: list[int], live,
                 over) -> tuple[int, int, int]:
    """A block reply -> (timestamp quadlet: board clock ticks since its previous block read, STATUS quadlet, the
    position the sentinel channel reads at ``sentinel_offset``, 0 when there is none). Each leg's ENC_DATA: its
    position into ``pos[leg]`` (signed 24-bit), its live I level into ``live[leg]``, its overflow bit into
    ``over[leg]``."""
    unpack = _U32_FROM
    for leg, off in enc_offsets:
        (q,) = unpack(data, off)
        pos[leg] = (q & MASK24) - _MID
        live[leg] = (q & _I_BIT) != 0
        over[leg] = (q & _OVER_BIT) != 0
    ts, status = _TS_STATUS_FROM(data, _HEADER)
    if sentinel_offset:
        (q,) = unpack(data, sentinel_offset)
        return ts, status, (q & MASK24) - _MID
    return ts, status, 0


_DIGIN_OFFSET = _HEADER + 4 * reg.BlockLayout.DIGIN


def digital_word(data: bytes) -> int:
    """The DIGIN quadlet of a block reply (checked by the codec)."""
    return _U32_FROM(data, _DIGIN_OFFSET)[0]


def home_inputs(word: int) -> int:
    """DIGIN -> the four home inputs (bit i: input i high), the inputs a scanner's TTL is wired to."""
    return word & 0xF


def output_levels(word: int) -> int:
    """DIGIN -> the four digital outputs as the board drives them (bit i: output i high)."""
    return (~word >> 12) & 0xF
