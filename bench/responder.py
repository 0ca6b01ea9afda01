"""The minimal responder: a board that answers the same bytes as the emulator with no model behind it.

A baseline server for the benches (issue 15): the core's figures against it are the core's own, with nothing of
the emulator's physical model (twin, strings, noise, truth publishing, its 1 kHz tick) in the reply path.

At start it builds an emulated board in-process (``stringpose.emulator.app.Emulator``, never started: no socket,
no tick, no Zenoh) and takes from it, once, what a client needs to see: the register file (identify, the latch
extension) and one real-time block of the rig at rest at its start pose. After that a block read is answered from
that frozen block with only what a real board changes per read patched in: the transaction label (the header is
cached per tl), the block timestamp (board clock ticks since the previous block read, from CLOCK_MONOTONIC) and the
trailer. Quadlet reads are answered from the board's register file (the control path, not timed); a quadlet write
(a preload, the reset sentinel's marker) goes to that board and the frozen block is taken again, so the sentinel
and preloads read back as on a real board.

One blocking socket, one thread, no event loop: ``recvfrom`` -> ``sendto``.

Run: ``python bench/responder.py --port 0`` prints one JSON line (``port``, ``homing_offsets_counts``) when ready
and serves until SIGTERM/SIGINT (or ``--seconds``).
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import struct
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stringpose.config import Settings  # noqa: E402
from stringpose.emulator.app import Emulator  # noqa: E402
from stringpose.fpga import codec  # noqa: E402
from stringpose.fpga import registers as R  # noqa: E402

_U32 = struct.Struct(">I")
_TICKS_PER_NS = R.FPGA_CLOCK_HZ * 1e-9


class Responder:
    """Frozen replies from one emulated board taken at start (see the module docstring)."""

    def __init__(self, seed: int = 3) -> None:
        self.emu = Emulator(Settings.model_validate({"emulator": {"motion": "hold", "noise_mm": 0.0}}), seed=seed)
        self.board = self.emu.board
        self.t_frozen_ns = self.board.boot_ns
        self.boot_ns = time.monotonic_ns()
        self.prev_ticks = 0
        self.node = self.board.node
        self._requests: dict[bytes, codec.Request] = {}
        self._replies: dict[tuple[int, int], bytearray] = {}  # (tl, nbytes) -> the whole reply, patched per read
        self._block = b""
        self.freeze()
        self.stats = {"block_reads": 0, "quadlet_reads": 0, "quadlet_writes": 0, "ignored": 0}

    @property
    def homing_offsets_counts(self) -> list[int]:
        return self.emu.cmd_state({})["true_homing_offsets_counts"]

    def freeze(self) -> None:
        """Take the real-time block again (after a write) and forget the replies built from the old one."""
        self._block = self.board.block_bytes(self.t_frozen_ns, 4 * R.BlockLayout(*R.motors_encoders_from_hardware(
            R.HW_DQLA)).n_quadlets)
        self._replies.clear()

    def _block_reply(self, tl: int, nbytes: int) -> bytearray:
        key = (tl, nbytes)
        r = self._replies.get(key)
        if r is None:
            data = (self._block + bytes(max(0, nbytes - len(self._block))))[:nbytes]
            r = bytearray(codec.encode_block_response(self.node, tl, data, codec.Trailer(flags=codec.FLAG_NOFORWARD)))
            self._replies[key] = r
        return r

    def respond(self, datagram: bytes) -> bytes | bytearray | None:
        req = self._requests.get(datagram)
        if req is None:
            try:
                req = codec.decode_request(datagram)
            except codec.CodecError:
                self.stats["ignored"] += 1
                return None
            if req.is_read:
                self._requests[bytes(datagram)] = req
        if req.tcode == codec.TCODE_BREAD and (req.address & 0xFFFF) == 0:
            self.stats["block_reads"] += 1
            reply = self._block_reply(req.tl, req.nbytes)
            ticks = int((time.monotonic_ns() - self.boot_ns) * _TICKS_PER_NS)
            prev = self.prev_ticks
            _U32.pack_into(reply, codec.BRESPONSE_HEADER, (ticks - prev - 1) & 0xFFFFFFFF if ticks > prev else 0)
            if ticks > prev:
                self.prev_ticks = ticks
            return reply
        if req.tcode == codec.TCODE_QREAD:
            self.stats["quadlet_reads"] += 1
            value = self.board.read_quadlet(req.address, self.t_frozen_ns)
            return codec.encode_quadlet_response(self.node, req.tl, value & 0xFFFFFFFF,
                                                 codec.Trailer(flags=codec.FLAG_NOFORWARD))
        if req.tcode == codec.TCODE_QWRITE:
            self.stats["quadlet_writes"] += 1
            self.board.write_quadlet(req.address, req.value or 0, self.t_frozen_ns)
            self.freeze()
            return None
        self.stats["ignored"] += 1
        return None


def serve(port: int, seconds: float | None, seed: int) -> int:
    resp = Responder(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.2)
    stop = [False]

    def on_signal(*_a: object) -> None:
        stop[0] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(json.dumps({"port": sock.getsockname()[1], "homing_offsets_counts": resp.homing_offsets_counts}),
          flush=True)
    end = None if seconds is None else time.monotonic() + seconds
    recvfrom, sendto, respond = sock.recvfrom, sock.sendto, resp.respond
    while not stop[0] and (end is None or time.monotonic() < end):
        try:
            data, addr = recvfrom(4096)
        except TimeoutError:
            continue
        reply = respond(data)
        if reply is not None:
            sendto(reply, addr)
    sock.close()
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=None, help="stop by itself after this long")
    ap.add_argument("--seed", type=int, default=3)
    a = ap.parse_args()
    return serve(a.port, a.seconds, a.seed)


if __name__ == "__main__":
    sys.exit(main())
