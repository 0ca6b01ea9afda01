"""atheris (libFuzzer) harness for the board client's receive path, over real loopback UDP.

    .venv/bin/python fuzz/fuzz_client_parser.py -runs=20000 [-seed=1] [-max_len=1200 -len_control=0] [CORPUS_DIR]

Needs the optional extra ``fuzz``. One BoardClient and one test-driven board socket live for the whole session.
Per input: the client starts a block read (or a quadlet read); the board receives the request, sends up to four
datagrams the input describes (raw bytes, or the valid reply XOR-ed with input bytes, truncated, extended or
relabelled), then the valid reply if the attempt is still open. Properties: each datagram is counted exactly as
the protocol reference predicts (foreign/dropped/malformed/stale_tl/accepted), the read is ok iff one was
accepted, nothing raises, nothing hangs (every wait is bounded), and the counters add up over the session.
"""

from __future__ import annotations

import asyncio
import socket
import sys
from pathlib import Path

import atheris

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for tests.*

with atheris.instrument_imports(include=["stringpose"]):
    from stringpose.fpga import registers as reg
# the compiled kernels uninstrumented: numba compiles from the bytecode and cannot type atheris's branch probes
# (the client's decode and unwrap are block_kernel.decode_into / unwrap_update)
from stringpose.fpga import block_kernel  # noqa: E402, F401

with atheris.instrument_imports(include=["stringpose"]):
    from stringpose.fpga import codec
    from stringpose.fpga.client import BoardClient
    from stringpose.fpga.types import BlockRead

from tests.property.fuzz_support import ref_response  # noqa: E402

WAIT_S = 5.0
CATEGORIES = ("foreign", "dropped", "malformed", "stale_tl")


class Session:
    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.foreign.bind(("127.0.0.1", 0))
        self.client = BoardClient("127.0.0.1", self.sock.getsockname()[1], timeout_ms=10_000.0, retries=1,
                                  read_mode="short", reset_silence_ms=1e12,
                                  timestamp_check=False)  # codec-level path; timestamps: their own unit test
        self.client_addr: tuple[str, int] | None = None
        self.accepted = 0
        self.positions = [0] * 8
        self.loop.run_until_complete(self._identify())
        self.base = self.client.stats  # counters from here on; accepted counts replies accepted from here on
        self.accepted = 0

    def quadlet(self, address: int) -> int:
        ch, off = (address >> 4) & 0xF, address & 0xF
        if ch == 0:
            return {reg.REG_STATUS: reg.status_from_fields(8, 0), reg.REG_HARDWARE_VERSION: reg.HW_DQLA,
                    reg.REG_FIRMWARE_VERSION: 9, reg.REG_ETH_STATUS: reg.ETH_STATUS_FPGA_V3}.get(off, 0)
        if off == reg.OFF_ENC_DATA and 1 <= ch <= 8:
            return reg.enc_data_from_position(self.positions[ch - 1])
        return 0

    def valid_reply(self, req: codec.Request) -> bytes:
        if req.tcode == codec.TCODE_QREAD:
            return codec.encode_quadlet_response(req.node, req.tl, self.quadlet(req.address))
        lay = reg.BlockLayout(8, 8)
        q = [0] * lay.n_quadlets
        q[0], q[1] = 49151, reg.status_from_fields(8, 0)
        for ch in range(1, 9):
            q[lay.enc_data_index(ch)] = reg.enc_data_from_position(self.positions[ch - 1])
        return codec.encode_block_response(req.node, req.tl, codec.bytes_from_quadlets(q[: req.nbytes // 4]))

    async def next_request(self, task: asyncio.Future) -> codec.Request | None:
        recv = asyncio.ensure_future(self.loop.sock_recvfrom(self.sock, 65536))
        done, _ = await asyncio.wait({task, recv}, timeout=WAIT_S, return_when=asyncio.FIRST_COMPLETED)
        if recv in done:
            data, self.client_addr = recv.result()
            return codec.decode_request(data)
        recv.cancel()
        if task not in done:
            raise AssertionError("the client neither sent a request nor finished: hang")
        return None

    async def deliver(self, data: bytes, foreign: bool) -> str:
        before = self.client.stats
        (self.foreign if foreign else self.sock).sendto(data, self.client_addr)
        for spins in range(50_000):  # bounded: a few bare yields, then real sleeps (up to ~5 s)
            await asyncio.sleep(0 if spins < 3 else 1e-4)
            after = self.client.stats
            if after["received"] != before["received"]:
                moved = [k for k in CATEGORIES if after[k] != before[k]]
                if len(moved) > 1 or after["received"] != before["received"] + 1:
                    raise AssertionError(f"one datagram counted as {moved}: {before} -> {after}")
                return moved[0] if moved else "accepted"
        raise AssertionError("a datagram sent to the client was never counted")

    async def _identify(self) -> None:
        await self.client.open()
        task = asyncio.ensure_future(self.client.identify())
        while (req := await self.next_request(task)) is not None:
            self.sock.sendto(self.valid_reply(req), self.client_addr)
        await task

    async def one_read(self, quadlet: bool, recipes: list[tuple]) -> None:
        client = self.client
        task = asyncio.ensure_future(
            client.read_quadlet(0, reg.address(1, reg.OFF_ENC_DATA)) if quadlet else client.read_block())
        accepted = None
        attempt = 0
        while (req := await self.next_request(task)) is not None:
            valid = self.valid_reply(req)
            nbytes = req.nbytes if req.tcode == codec.TCODE_BREAD else None
            recipes_now = recipes if attempt == 0 else recipes[len(recipes) // 2:]
            attempt += 1
            ended = False
            for kind, arg, foreign in recipes_now:
                d = _build(kind, arg, valid, req.tl)
                want, ends = _predict(d, foreign, req.tl, nbytes)
                got = await self.deliver(d, foreign)
                if got != want:
                    raise AssertionError(f"datagram {d.hex()} counted as {got}, the reference says {want}")
                if ends:
                    ended = True
                    if got == "accepted":
                        accepted = d
                        self.accepted += 1
                    break
            if not ended:
                if await self.deliver(valid, False) != "accepted":
                    raise AssertionError("the valid reply was not accepted")
                accepted = valid
                self.accepted += 1
        result = await task
        if quadlet:
            want_value = None if accepted is None else ref_response(accepted, tl=codec.response_tl(accepted), node=0,
                                                                    nbytes=None)[1]
            if result != want_value:
                raise AssertionError(f"read_quadlet returned {result!r}, expected {want_value!r}")
        else:
            if not isinstance(result, BlockRead) or result.ok != (accepted is not None):
                raise AssertionError(f"read_block ok={getattr(result, 'ok', None)} but accepted={accepted!r}")
        st = client.stats
        d = {k: st[k] - self.base[k] for k in st}
        total = sum(d[k] for k in CATEGORIES)
        if d["received"] != total + self.accepted:
            raise AssertionError(f"counters do not add up: {d}, accepted {self.accepted}")


def _build(kind: int, arg: bytes, valid: bytes, tl: int) -> bytes:
    if kind == 0:
        return arg
    if kind == 1:  # XOR onto the valid reply
        out = bytearray(valid)
        for i, m in enumerate(arg[: len(out)]):
            out[i] ^= m
        return bytes(out) + arg[len(out):]
    if kind == 2:  # truncated
        return valid[: len(arg) % (len(valid) + 1)]
    b = bytearray(valid)  # relabelled
    q0 = int.from_bytes(b[0:4], "big")
    b[0:4] = ((q0 & ~(0x3F << 10)) | (((tl + (arg[0] if arg else 1)) & 63) << 10)).to_bytes(4, "big")
    return bytes(b)


def _predict(d: bytes, foreign: bool, tl: int, nbytes: int | None) -> tuple[str, bool]:
    if foreign:
        return "foreign", False
    if len(d) == codec.TRAILER_SIZE:
        return "dropped", True
    if len(d) < 4:
        return "malformed", False
    if codec.response_tl(d) != tl:
        return "stale_tl", False
    return ("accepted" if ref_response(d, tl=tl, node=0, nbytes=nbytes)[0] == "ok" else "malformed"), True


SESSION: Session | None = None


def test_one_input(data: bytes) -> None:
    global SESSION
    if SESSION is None:
        SESSION = Session()
    fdp = atheris.FuzzedDataProvider(data)
    quadlet = fdp.ConsumeIntInRange(0, 3) == 0
    for i in range(8):
        SESSION.positions[i] += fdp.ConsumeIntInRange(-3000, 3000)
    recipes = []
    for _ in range(fdp.ConsumeIntInRange(0, 4)):
        kind = fdp.ConsumeIntInRange(0, 3)
        foreign = fdp.ConsumeIntInRange(0, 15) == 0
        recipes.append((kind, fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 300)), foreign))
    SESSION.loop.run_until_complete(SESSION.one_read(quadlet, recipes))


def main() -> None:
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
