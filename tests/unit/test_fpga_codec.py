"""The board codec, byte for byte against hand-built packets.

The CRC values below were computed independently by compiling the host library's own crc32 and
BitReverse32 (jhu-cisst/mechatronics-software lib/code/EthBasePort.cpp) in a scratch directory and feeding
it the header bytes; they also match a bitwise MSB-first CRC-32 written here from the polynomial.
"""

from __future__ import annotations

import pytest

from stringpose.fpga import codec as c
from stringpose.fpga import registers as r


def crc32_msb_first(data: bytes) -> int:
    """Bitwise reference: CRC-32, poly 0x04C11DB7, MSB first, init/xorout 0xFFFFFFFF (CRC-32/BZIP2)."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte << 24
        for _ in range(8):
            crc = ((crc << 1) ^ 0x04C11DB7) & 0xFFFFFFFF if crc & 0x80000000 else (crc << 1) & 0xFFFFFFFF
    return crc ^ 0xFFFFFFFF


def h(s: str) -> bytes:
    return bytes.fromhex(s.replace(" ", ""))


# ------------------------------------------------------------------ CRC
def test_crc_catalogue_check_value():
    assert c.crc32_from_bytes(b"123456789") == 0xFC891918
    assert crc32_msb_first(b"123456789") == 0xFC891918


@pytest.mark.parametrize("data", [b"", b"\x00", b"\xff\xc0\x04\x40", bytes(range(256)), b"\x80" * 17])
def test_crc_matches_bitwise_reference(data):
    assert c.crc32_from_bytes(data) == crc32_msb_first(data)


def test_bitreverse32():
    assert c.bitreverse32(0x00000001) == 0x80000000
    assert c.bitreverse32(0x12345678) == 0x1E6A2C48
    assert c.bitreverse32(c.bitreverse32(0xDEADBEEF)) == 0xDEADBEEF


# ------------------------------------------------------------------ requests
def test_quadlet_read_request_bytes():
    # node 0, tl 1, address 4 (hardware version); CRC from the vendor's crc32: 0x9111E555
    pkt = c.encode_quadlet_read(0, 1, r.REG_HARDWARE_VERSION)
    assert pkt == h("01 00  FFC0 0440  FFD0 0000  0000 0004  9111 E555")
    assert len(pkt) == 18
    assert crc32_msb_first(pkt[2:14]) == 0x9111E555


def test_quadlet_read_request_flags_node_generation():
    pkt = c.encode_quadlet_read(5, 63, 0x1234, noforward=False, generation=7)
    assert pkt[:14] == h("00 07  FFC5 FC40  FFD0 0000  0000 1234")
    assert pkt[14:] == crc32_msb_first(pkt[2:14]).to_bytes(4, "big")


def test_block_read_request_bytes():
    # node 0, tl 2, address 0, 240 bytes (the 60-quadlet DQLA block); vendor CRC 0xB5CF7C4D
    pkt = c.encode_block_read(0, 2, 0, 240)
    assert pkt == h("01 00  FFC0 0850  FFD0 0000  0000 0000  00F0 0000  B5CF 7C4D")
    assert len(pkt) == 22


def test_quadlet_write_request_bytes():
    # preload channel 1 to position 0: write 0x800000 to 0x14; vendor CRC 0x3925547D
    pkt = c.encode_quadlet_write(0, 3, 0x14, 0x800000)
    assert pkt == h("01 00  FFC0 0C00  FFD0 0000  0000 0014  0080 0000  3925 547D")
    assert len(pkt) == 22


def test_block_write_request_bytes():
    data = h("0000 0001 DEAD BEEF")
    pkt = c.encode_block_write(2, 4, 0x10, data)
    head = h("FFC2 1010  FFD0 0000  0000 0010  0008 0000")
    assert pkt[:2] == b"\x01\x00"
    assert pkt[2:18] == head
    assert pkt[18:22] == crc32_msb_first(head).to_bytes(4, "big")
    assert pkt[22:30] == data
    assert pkt[30:] == crc32_msb_first(data).to_bytes(4, "big")
    assert len(pkt) == 26 + 8


def test_address_high_bits_go_to_q1():
    pkt = c.encode_quadlet_read(0, 0, 0xABCD_0000_0010)
    assert pkt[6:14] == h("FFD0 ABCD 0000 0010")


@pytest.mark.parametrize(
    "call",
    [
        lambda: c.encode_quadlet_read(64, 0, 0),
        lambda: c.encode_quadlet_read(0, 64, 0),
        lambda: c.encode_quadlet_read(0, 0, -1),
        lambda: c.encode_quadlet_read(0, 0, 1 << 48),
        lambda: c.encode_quadlet_read(0, 0, 0, generation=256),
        lambda: c.encode_quadlet_write(0, 0, 0, 1 << 32),
        lambda: c.encode_block_read(0, 0, 0, 6),
        lambda: c.encode_block_read(0, 0, 0, 0),
        lambda: c.encode_block_read(0, 0, 0, 0x10000),
        lambda: c.encode_block_write(0, 0, 0, b"abc"),
    ],
)
def test_bad_request_arguments_raise_codec_error(call):
    with pytest.raises(c.CodecError):
        call()


def test_decode_request_round_trip():
    q = c.decode_request(c.encode_quadlet_read(3, 9, 0x25, generation=2))
    assert (q.tcode, q.node, q.tl, q.address, q.noforward, q.generation, q.crc_ok) == (4, 3, 9, 0x25, True, 2, True)
    assert q.value is None and q.data is None and q.is_read
    w = c.decode_request(c.encode_quadlet_write(1, 10, 0x14, 0x00812345, noforward=False))
    assert (w.tcode, w.node, w.tl, w.address, w.value, w.noforward) == (0, 1, 10, 0x14, 0x00812345, False)
    b = c.decode_request(c.encode_block_read(0, 11, 0, 240))
    assert (b.tcode, b.nbytes, b.address) == (5, 240, 0)
    bw = c.decode_request(c.encode_block_write(0, 12, 0, b"\x01\x02\x03\x04" * 3))
    assert (bw.tcode, bw.nbytes, bw.data, bw.crc_ok) == (1, 12, b"\x01\x02\x03\x04" * 3, True)


def test_decode_request_flags_crc_mismatch_and_accepts_zero_crc():
    pkt = bytearray(c.encode_quadlet_read(0, 1, 4))
    pkt[14:18] = b"\x00\x00\x00\x00"
    assert c.decode_request(bytes(pkt)).crc_ok
    pkt[17] = 1
    assert not c.decode_request(bytes(pkt)).crc_ok


@pytest.mark.parametrize(
    "datagram",
    [
        b"",
        b"\x01\x00\xff\xc0",
        c.encode_quadlet_read(0, 1, 4) + b"\x00",  # one byte too long
        c.encode_quadlet_read(0, 1, 4)[:-1],
        c.encode_block_read(0, 1, 0, 240)[:-2],
        c.encode_block_write(0, 1, 0, b"\x00" * 8)[:-1],
        h("01 00  FFC0 0420  FFD0 0000  0000 0000  0000 0000"),  # tcode 2: write response, not a request
        h("01 00  FFC0 0450  FFD0 0000  0000 0000  0003 0000  0000 0000"),  # block read of 3 bytes
    ],
)
def test_decode_request_rejects(datagram):
    with pytest.raises(c.CodecError):
        c.decode_request(datagram)


# ------------------------------------------------------------------ responses
TRAILER = c.Trailer(flags=0x10, generation=3, error_count=2, time_receive=0x1234, time_now=0xABCD)
TRAILER_BYTES = h("10 03 00 02 1234 ABCD")


def test_trailer_bytes():
    assert TRAILER.encode() == TRAILER_BYTES
    assert c.Trailer.decode(TRAILER_BYTES) == TRAILER
    t = c.Trailer.decode(h("13 FF 05 09 0001 FFFF"))
    assert (t.flags, t.generation, t.state_invalid, t.error_count, t.time_receive, t.time_now) == (
        0x13, 255, 5, 9, 1, 0xFFFF)
    assert t.noforward and t.dropped
    assert not c.Trailer(flags=0x11).dropped
    assert c.Trailer(flags=c.FLAG_PACKET_DROPPED).dropped
    with pytest.raises(c.CodecError):
        c.Trailer.decode(b"\x00" * 7)
    with pytest.raises(c.CodecError):
        c.Trailer(time_now=70000).encode()


QRESP = h("FFD0 1460  FFC0 0000  0000 0000  4451 4C41  0000 0000") + TRAILER_BYTES  # tl 5, node 0, "DQLA"


def test_quadlet_response_bytes():
    assert c.encode_quadlet_response(0, 5, r.HW_DQLA, TRAILER) == QRESP
    assert len(QRESP) == 28
    assert c.decode_quadlet_response(QRESP, tl=5, node=0) == (r.HW_DQLA, TRAILER)


def test_quadlet_response_with_crc_is_accepted_and_checked():
    pkt = c.encode_quadlet_response(2, 7, 0x12345678, TRAILER, with_crc=True)
    assert pkt[16:20] == crc32_msb_first(pkt[:16]).to_bytes(4, "big")
    assert c.decode_quadlet_response(pkt, tl=7, node=2)[0] == 0x12345678
    bad = bytearray(pkt)
    bad[15] ^= 0x01  # flip a data bit: a nonzero CRC now disagrees
    with pytest.raises(c.CodecError, match="CRC"):
        c.decode_quadlet_response(bytes(bad), tl=7, node=2)


def test_quadlet_response_checks():
    with pytest.raises(c.TlMismatch) as e:
        c.decode_quadlet_response(QRESP, tl=6, node=0)
    assert e.value.tl_received == 5
    with pytest.raises(c.CodecError, match="source node"):
        c.decode_quadlet_response(QRESP, tl=5, node=1)
    assert c.decode_quadlet_response(QRESP, tl=5, node=r.NODE_BROADCAST)[0] == r.HW_DQLA  # broadcast: any node
    with pytest.raises(c.CodecError, match="28 bytes"):
        c.decode_quadlet_response(QRESP + b"\x00", tl=5, node=0)
    block_like = bytearray(QRESP)
    block_like[3] = 0x70  # tcode 7
    with pytest.raises(c.CodecError, match="tcode"):
        c.decode_quadlet_response(bytes(block_like), tl=5, node=0)


def test_dropped_reply():
    dropped = c.encode_dropped_reply(c.Trailer(flags=0x12, time_now=9))
    assert dropped == h("12 00 00 00 0000 0009")
    with pytest.raises(c.DroppedReply) as e:
        c.decode_quadlet_response(dropped, tl=0, node=0)
    assert e.value.trailer.time_now == 9
    with pytest.raises(c.DroppedReply):
        c.decode_block_response(dropped, tl=0, node=0, nbytes=8)
    assert isinstance(e.value, c.CodecError)


DATA = h("0000 0010  8000 0000")
BRESP = h("FFD0 2070  FFC1 0000  0000 0000  0008 0000  0000 0000") + DATA + h("0000 0000") + TRAILER_BYTES


def test_block_response_bytes():
    assert c.encode_block_response(1, 8, DATA, TRAILER) == BRESP  # tl 8 -> 0x2000, tcode 7 -> 0x70
    assert len(BRESP) == 20 + 8 + 4 + 8
    assert c.decode_block_response(BRESP, tl=8, node=1, nbytes=8) == (DATA, TRAILER)
    assert c.check_block_response(BRESP, tl=8, node=1, nbytes=8) == TRAILER


def test_block_response_with_crcs():
    pkt = c.encode_block_response(1, 8, DATA, TRAILER, with_crc=True)
    assert pkt[16:20] == crc32_msb_first(pkt[:16]).to_bytes(4, "big")
    assert pkt[28:32] == crc32_msb_first(DATA).to_bytes(4, "big")
    assert c.decode_block_response(pkt, tl=8, node=1, nbytes=8)[0] == DATA
    bad = bytearray(pkt)
    bad[21] ^= 0x40
    with pytest.raises(c.CodecError, match="data CRC"):
        c.decode_block_response(bytes(bad), tl=8, node=1, nbytes=8)


def test_block_response_checks():
    with pytest.raises(c.CodecError, match="exactly 36"):
        c.decode_block_response(BRESP, tl=8, node=1, nbytes=4)  # length differs from what was asked
    wrong_len_field = bytearray(BRESP)
    wrong_len_field[12:14] = b"\x00\x04"
    with pytest.raises(c.CodecError, match="length field"):
        c.decode_block_response(bytes(wrong_len_field), tl=8, node=1, nbytes=8)
    with pytest.raises(c.TlMismatch):
        c.decode_block_response(BRESP, tl=9, node=1, nbytes=8)
    with pytest.raises(c.CodecError, match="source node"):
        c.decode_block_response(BRESP, tl=8, node=0, nbytes=8)
    quadlet_tcode = bytearray(BRESP)
    quadlet_tcode[3] = 0x60
    with pytest.raises(c.CodecError, match="tcode"):
        c.decode_block_response(bytes(quadlet_tcode), tl=8, node=1, nbytes=8)


def test_response_tl_peek():
    assert c.response_tl(QRESP) == 5
    assert c.response_tl(BRESP) == 8
    assert c.response_tl(b"\x00") is None


def test_quadlet_helpers():
    assert c.quadlets_from_bytes(DATA) == (0x10, 0x80000000)
    assert c.bytes_from_quadlets([0x10, 0x80000000]) == DATA
    with pytest.raises(c.CodecError):
        c.quadlets_from_bytes(b"\x00" * 5)
    with pytest.raises(c.CodecError):
        c.bytes_from_quadlets([1 << 32])


# ------------------------------------------------------------------ registers
def test_register_helpers():
    assert r.address(1, r.OFF_ENC_DATA) == 0x15
    assert r.ADDR_LATCH_ID == 0x1E
    status = r.status_from_fields(8, 5, 0x1234)
    assert status == 0x85001234
    assert (r.channels_from_status(status), r.board_id_from_status(status)) == (8, 5)
    assert r.hardware_name(r.HW_DQLA) == "DQLA" and r.hardware_name(r.HW_QLA1) == "QLA1"
    assert r.hardware_name(0) == "0x00000000"
    assert r.block_quadlets(9, 8, 8) == 60 and r.block_quadlets(9, 4, 4) == 32
    lay = r.BlockLayout(8, 8)
    assert (lay.enc_data, lay.period, lay.run, lay.motor_status, lay.n_quadlets) == (12, 20, 44, 52, 60)
    assert lay.quadlets_through_enc_data(6) == 18
    assert r.position_from_enc_data(0x40800005) == 5
    assert r.position_from_enc_data(0x007FFFFF) == -1
    assert r.enc_data_from_position(-1, index=True) == 0x407FFFFF
    assert r.preload_from_position(0) == 0x800000
    with pytest.raises(ValueError):
        r.preload_from_position(1 << 23)
    assert r.latch_from_fields(3, 4000) == 0x03800FA0
    assert r.fields_from_latch(0x03800FA0) == (3, 4000)
    assert r.fields_from_latch(r.latch_from_fields(256 + 2, -5)) == (2, -5)
    assert r.fpga_major_from_eth_status(r.ETH_STATUS_FPGA_V3) == 3
    assert r.fpga_major_from_eth_status(0) == 1
