"""A tiny in-process fake FPGA board for the client's unit tests (asyncio UDP on 127.0.0.1, free port).

Not the emulator: it has no rig behind it; tests set encoder positions and misbehaviours directly.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field

from stringpose.fpga import codec
from stringpose.fpga import registers as reg


@dataclass
class FakeBoardState:
    hardware: int = reg.HW_DQLA
    firmware: int = 9
    board_id: int = 3
    n_channels: int = 8
    latch: bool = True
    positions: list[int] = field(default_factory=lambda: [0] * 16)  # signed, index = channel (1-based)
    index: list[bool] = field(default_factory=lambda: [False] * 16)
    overflow: list[bool] = field(default_factory=lambda: [False] * 16)
    latch_counter: list[int] = field(default_factory=lambda: [0] * 16)
    latched: list[int] = field(default_factory=lambda: [0] * 16)
    # block timestamp: ticks since the previous block read, minus one, from the host's clock as a board would
    # count (None); an int: that value in every block (a corrupted or foreign-read timestamp)
    timestamp: int | None = None
    timestamp_xor: int = 0  # flip these bits of the next block's timestamp only (a corrupted reply)
    # misbehaviour: None | silent | dropped | wrong_tl | stale_then_ok | malformed | duplicate | corrupt_node
    mode: str | None = None
    mode_count: int | None = None  # apply the mode to this many replies, then behave (None: forever)
    delay_s: float = 0.0
    nodes: tuple[int, ...] = (0,)  # nodes this endpoint answers for (a hub forwards to several)
    preload_applies: bool = False  # an ENC_LOAD write sets that channel's position (else tests set it by hand)
    digin: int = 0  # the block's DIGIN quadlet (home inputs in bits 0-3)


class FakeBoard(asyncio.DatagramProtocol):
    def __init__(self, state: FakeBoardState | None = None) -> None:
        self.s = state or FakeBoardState()
        self.requests: list[codec.Request] = []
        self.writes: list[tuple[int, int, int]] = []  # (node, address, value)
        self.block_reads: list[tuple[int, int]] = []  # (node, nbytes)
        self.transport: asyncio.DatagramTransport | None = None
        self.port = 0
        self._prev_block_ticks: int | None = None

    @classmethod
    async def start(cls, state: FakeBoardState | None = None) -> FakeBoard:
        loop = asyncio.get_running_loop()
        board = cls(state)
        transport, _ = await loop.create_datagram_endpoint(lambda: board, local_addr=("127.0.0.1", 0))
        board.transport = transport
        board.port = transport.get_extra_info("sockname")[1]
        return board

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    # ---- register file
    def quadlet(self, node: int, address: int) -> int:
        s = self.s
        ch, off = (address >> 4) & 0xF, address & 0xF
        if ch == 0:
            return {reg.REG_STATUS: reg.status_from_fields(s.n_channels, s.board_id + node),
                    reg.REG_HARDWARE_VERSION: s.hardware, reg.REG_FIRMWARE_VERSION: s.firmware,
                    reg.REG_ETH_STATUS: reg.ETH_STATUS_FPGA_V3}.get(off, 0)
        if off == reg.OFF_ENC_DATA:
            return reg.enc_data_from_position(s.positions[ch], index=s.index[ch], overflow=s.overflow[ch])
        if off == reg.OFF_LATCH and s.latch:
            return reg.latch_from_fields(s.latch_counter[ch], s.latched[ch])
        if address == reg.ADDR_LATCH_ID and s.latch:
            return reg.LATCH_EXTENSION_ID
        return 0

    def block(self, node: int, nbytes: int) -> bytes:
        s = self.s
        nm, ne = reg.motors_encoders_from_hardware(s.hardware)
        lay = reg.BlockLayout(nm, ne)
        q = [0] * lay.n_quadlets
        now_ticks = int(time.monotonic_ns() * reg.FPGA_CLOCK_HZ / 1e9)
        prev, self._prev_block_ticks = self._prev_block_ticks, now_ticks
        if s.timestamp is not None:
            q[0] = s.timestamp
        else:  # since the previous block read (a board just up counts from power-up: here, 1 s)
            q[0] = max(0, now_ticks - (prev if prev is not None else now_ticks - 49_152_000) - 1)
        q[0] ^= s.timestamp_xor
        s.timestamp_xor = 0
        q[1] = reg.status_from_fields(s.n_channels, s.board_id + node)
        q[reg.BlockLayout.DIGIN] = s.digin
        for ch in range(1, ne + 1):
            q[lay.enc_data_index(ch)] = reg.enc_data_from_position(s.positions[ch], index=s.index[ch],
                                                                   overflow=s.overflow[ch])
        return codec.bytes_from_quadlets(q[: nbytes // 4])

    # ---- protocol
    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            req = codec.decode_request(data)
        except codec.CodecError:
            return
        self.requests.append(req)
        if req.node not in self.s.nodes:
            return
        if req.tcode == codec.TCODE_QWRITE:
            self.writes.append((req.node, req.address, req.value))
            ch, off = (req.address >> 4) & 0xF, req.address & 0xF
            if self.s.preload_applies and ch and off == reg.OFF_ENC_LOAD:
                self.s.positions[ch] = reg.position_from_enc_data(req.value)
            return
        if req.tcode == codec.TCODE_BWRITE:
            return
        trailer = codec.Trailer(flags=codec.FLAG_NOFORWARD if req.noforward else 0, time_now=123)
        if req.tcode == codec.TCODE_QREAD:
            reply = codec.encode_quadlet_response(req.node, req.tl, self.quadlet(req.node, req.address), trailer)
        else:
            self.block_reads.append((req.node, req.nbytes))
            reply = codec.encode_block_response(req.node, req.tl, self.block(req.node, req.nbytes), trailer)
        mode = self.s.mode
        if mode is not None and self.s.mode_count is not None:
            if self.s.mode_count <= 0:
                mode = None
            else:
                self.s.mode_count -= 1
        out: list[bytes] = []
        if mode is None:
            out = [reply]
        elif mode == "silent":
            out = []
        elif mode == "dropped":
            out = [codec.encode_dropped_reply()]
        elif mode == "wrong_tl":
            out = [_with_tl(reply, (req.tl + 1) & 63)]
        elif mode == "stale_then_ok":
            out = [_with_tl(reply, (req.tl - 1) & 63), reply]
        elif mode == "malformed":
            out = [reply[:-3]]
        elif mode == "duplicate":
            out = [reply, reply]
        elif mode == "corrupt_node":
            bad = bytearray(reply)
            bad[5] ^= 0x01
            out = [bytes(bad)]
        else:
            raise AssertionError(f"unknown fake-board mode {mode}")
        for pkt in out:
            if self.s.delay_s > 0:
                asyncio.get_running_loop().call_later(self.s.delay_s, self._send, pkt, addr)
            else:
                self._send(pkt, addr)

    def _send(self, pkt: bytes, addr: tuple[str, int]) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(pkt, addr)


def _with_tl(reply: bytes, tl: int) -> bytes:
    b = bytearray(reply)
    q0 = int.from_bytes(b[0:4], "big")
    q0 = (q0 & ~(0x3F << 10)) | (tl << 10)
    b[0:4] = q0.to_bytes(4, "big")
    return bytes(b)


class FakeBoardThread:
    """A :class:`FakeBoard` served by its own event loop in a thread, for a client that blocks its own thread
    while it waits (``BoardClient.read_block_now``): a board in the client's loop could never answer it.

    ``board`` is the FakeBoard (its ``s``, ``requests``, ... as usual; set its state between reads). ``close()``
    stops the loop and joins the thread."""

    def __init__(self, state: FakeBoardState | None = None) -> None:
        import threading

        self.loop = asyncio.new_event_loop()
        started = threading.Event()
        holder: list[FakeBoard] = []

        def run() -> None:
            asyncio.set_event_loop(self.loop)
            holder.append(self.loop.run_until_complete(FakeBoard.start(state)))
            started.set()
            self.loop.run_forever()

        self._thread = threading.Thread(target=run, name="fake-board", daemon=True)
        self._thread.start()
        if not started.wait(10.0):
            raise RuntimeError("the fake board's thread did not start")
        self.board = holder[0]

    @property
    def port(self) -> int:
        return self.board.port

    def close(self) -> None:
        if not self.loop.is_closed():
            self.loop.call_soon_threadsafe(self.board.close)
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(10.0)
            self.loop.close()
