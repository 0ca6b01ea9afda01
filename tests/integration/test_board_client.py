"""BoardClient against the real emulator process on loopback: identify, block read, preload, index latch,
live-I index edges, counts across the 24-bit wrap, reply faults seen as what they are, board reset."""

from __future__ import annotations

import asyncio
import time

import msgpack
import numpy as np
import pytest

from stringpose.fpga import registers as reg
from stringpose.fpga.client import BoardClient
from stringpose.fpga.index import IndexEdgeDetectors
from stringpose.fpga.types import BlockRead
from stringpose_client.messages import Keys
from stringpose_client.session import open_session
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration

RIG = "fpgatest"
BOARD_ID = 7


class Emu:
    def __init__(self, proc, udp_port: int, session) -> None:
        self.proc = proc
        self.udp_port = udp_port
        self.session = session
        self.keys = Keys(RIG)

    def cmd(self, verb: str, **payload) -> dict:
        key = f"{self.keys.emulator_cmd}/{verb}"
        for reply in self.session.get(key, payload=msgpack.packb(payload), timeout=5.0):
            if reply.ok is not None:
                out = msgpack.unpackb(reply.ok.payload.to_bytes())
                assert out.get("ok"), f"emulator {verb} refused: {out}"
                return out
        raise AssertionError(f"no reply from {key}\n{self.proc.log()[-3000:]}")

    def client(self, **kw) -> BoardClient:
        kw.setdefault("timeout_ms", 20.0)
        return BoardClient("127.0.0.1", self.udp_port, node=BOARD_ID, **kw)  # node = board id (Ethernet-only)


@pytest.fixture(scope="module")
def emu(tmp_path_factory):
    udp = free_udp_port()
    zport = free_tcp_port()
    ep = f"tcp/127.0.0.1:{zport}"
    log_dir = tmp_path_factory.mktemp("emu")
    args = stringpose_cmd("emulator", "--host", "127.0.0.1", "--port", str(udp), "--rig", RIG, "--seed", "3",
                          "--board-id", str(BOARD_ID), "--zenoh-mode", "peer", "--zenoh-listen", ep)
    with spawn(args, log_dir, "emulator") as proc:
        wait_until(lambda: "on udp" in proc.log(), 30.0, "emulator start", proc)
        session = open_session(mode="peer", connect=[ep], listen=[])
        try:
            e = Emu(proc, udp, session)
            deadline = time.monotonic() + 20.0
            while True:
                try:
                    e.cmd("state")
                    break
                except AssertionError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.2)
            yield e
        finally:
            session.close()
        assert proc.alive(), f"emulator died\n{proc.log()[-3000:]}"


async def _read_for(c: BoardClient, seconds: float, sleep_s: float = 0.0005) -> list[BlockRead]:
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        out.append(await c.read_block())
        if sleep_s:
            await asyncio.sleep(sleep_s)
    return out


async def test_identify_and_block_read(emu):
    async with emu.client() as c:
        info = await c.identify()
        assert (info.hardware, info.hardware_name, info.firmware, info.board_id, info.n_channels) == (
            reg.HW_DQLA, "DQLA", 9, BOARD_ID, 8)
        assert info.has_index_latch and info.fpga_major == 3 and c.block_nbytes == {BOARD_ID: 240}
        emu.cmd("motion", kind="hold")
        reads = [await c.read_block() for _ in range(200)]
        assert all(r.ok for r in reads), c.stats
        state = emu.cmd("state")
        exact = np.array(state["board"]["positions_exact"])
        last = reads[-1].counts
        assert np.all(np.abs(last - exact) <= 2), (last, exact)  # counts = noiseless position +- noise
        assert all(r.timestamp_ticks > 0 for r in reads[1:])  # board ticks since the previous block read
        assert reads[-1].board_ticks == reads[0].board_ticks + sum(r.timestamp_ticks + 1 for r in reads[1:])
        st = c.stats
        assert st["timeouts"] == st["malformed"] == st["stale_tl"] == 0 and st["ok_reads"] == 200


async def test_short_read_mode(emu):
    async with emu.client(read_mode="short") as c:
        await c.identify()
        assert c.block_nbytes == {BOARD_ID: 4 * 20}  # through channel 8's ENC_DATA: the reset sentinel
        r = await c.read_block()
        assert r.ok
    async with emu.client(read_mode="short", reset_sentinel=False) as c:
        await c.identify()
        assert c.block_nbytes == {BOARD_ID: 4 * 18}  # through channel 6's ENC_DATA, the last string
        r = await c.read_block()
        assert r.ok


async def test_preload(emu):
    async with emu.client() as c:
        await c.identify()
        emu.cmd("motion", kind="hold")
        await c.read_block()
        for leg, value in ((0, 12345), (3, -54321)):
            await c.preload(leg, value)
        reads = [await c.read_block() for _ in range(20)]
        assert abs(int(reads[-1].counts[0]) - 12345) <= 2 and abs(int(reads[-1].counts[3]) + 54321) <= 2
        assert all(r.ok for r in reads)


async def test_counts_across_the_24_bit_wrap(emu):
    """Preload near +2^23 (and then -2^23), move the helmet: the board's counters wrap, the client's don't."""
    async with emu.client() as c:
        await c.identify()
        emu.cmd("motion", kind="hold")
        pose0 = emu.cmd("state")["truth"]["pose"]
        crossed_up = np.zeros(6, bool)
        crossed_down = np.zeros(6, bool)
        # on this rig the helmet moving +z shortens every string (about 160 counts for 4 mm), -z lengthens them
        for start, dz_mm in (((1 << 23) - 60, -4.0), (-(1 << 23) + 60, 4.0)):
            await c.read_block()
            for leg in range(6):
                await c.preload(leg, start)
            await _read_for(c, 0.05)
            moved = list(pose0)
            moved[2] += dz_mm  # 4 mm in z changes every string by more than 60 counts (1 mm)
            emu.cmd("move", pose=moved, speed_mm_s=40.0)
            reads = await _read_for(c, 0.6)
            emu.cmd("move", pose=list(pose0), speed_mm_s=40.0)
            reads += await _read_for(c, 0.6)
            ok = [r for r in reads if r.ok]
            assert len(ok) > 100
            counts = np.array([r.counts for r in ok])
            steps = np.abs(np.diff(counts, axis=0))
            assert steps.max() < 200, steps.max()  # continuous: no 2^24 jump anywhere
            crossed_up |= counts.max(axis=0) >= (1 << 23)
            crossed_down |= counts.min(axis=0) < -(1 << 23)
            assert np.all(np.abs(counts[-1] - start) <= 3), (counts[-1], start)  # back where it started
        assert np.all(crossed_up) and np.all(crossed_down), (crossed_up, crossed_down)
        assert c.stats["jumps"] == 0 and c.stats["resets"] == 0


async def test_index_latch_and_live_edges(emu):
    """Homing gesture: every string passes its first index pulse. The latch extension captures it; the
    live-I detector (what a stock board allows) finds the same pulse within the pulse's width."""
    async with emu.client() as c:
        await c.identify()
        assert c.index_source == "latch"
        emu.cmd("motion", kind="hold")
        await c.read_block()
        before, _ = await c.read_latches()
        g = emu.cmd("gesture", kind="homing", speed_mm_s=20.0, hold_s=0.1)
        det = IndexEdgeDetectors(6)
        edges = []
        t_end = time.monotonic() + g["duration_s"] + 0.3
        while time.monotonic() < t_end:
            r = await c.read_block()
            if r.ok:
                edges += det.update(r.counts, r.index_live)
            await asyncio.sleep(0)
        counter, latched = await c.read_latches()
        board = emu.cmd("state")["board"]
        origin = np.array(board["origin_abs_counts"])
        index_abs = [np.array(x) for x in board["index_abs_counts"]]
        for leg in range(6):
            assert (counter[leg] - before[leg]) % 256 >= 2, (leg, before, counter)  # down past the pulse and back
            assert latched[leg] + origin[leg] in index_abs[leg], (leg, latched[leg] + origin[leg], index_abs[leg])
            centres = [e.centre_count for e in edges if e.leg == leg]
            assert len(centres) >= 2, (leg, edges)
            assert min(abs(centres[0] + origin[leg] - i) for i in index_abs[leg]) <= 2.5


async def test_reply_faults_seen_as_what_they_are(emu):
    async with emu.client(retries=0, timeout_ms=20.0) as c:
        await c.identify()
        try:
            emu.cmd("fault", kind="drop", notify=True)
            r = await c.read_block()
            assert not r.ok and r.error == "dropped"
            emu.cmd("fault", kind="clear")
            emu.cmd("fault", kind="drop")
            r = await c.read_block()
            assert not r.ok and r.error == "timeout"
            emu.cmd("fault", kind="clear")
            emu.cmd("fault", kind="corrupt", mode="header")
            rs = [await c.read_block() for _ in range(10)]
            assert not any(r.ok for r in rs)
            assert {r.error for r in rs} <= {"malformed", "timeout"}  # a corrupted tl is a stale reply: timeout
            assert c.stats["malformed"] + c.stats["stale_tl"] == 10
            emu.cmd("fault", kind="clear")
            emu.cmd("fault", kind="duplicate")
            rs = [await c.read_block() for _ in range(10)]
            assert all(r.ok for r in rs)
            await asyncio.sleep(0.02)
            assert c.stats["duplicates"] >= 9
            emu.cmd("fault", kind="clear")
            emu.cmd("fault", kind="delay", delay_ms=40)
            r = await c.read_block()
            assert not r.ok and r.error == "timeout"
            emu.cmd("fault", kind="clear")
            await asyncio.sleep(0.06)
            r = await c.read_block()
            assert r.ok and c.stats["late"] >= 1
            emu.cmd("fault", kind="silent")
            r = await c.read_block()
            assert not r.ok and r.error == "timeout"
        finally:
            emu.cmd("fault", kind="clear")
        assert (await c.read_block()).ok


async def test_power_cycle_is_detected_as_reset(emu):
    resets = []
    async with emu.client(on_reset=lambda node, why: resets.append(why)) as c:
        await c.identify()
        emu.cmd("motion", kind="hold")
        await c.read_block()
        for leg in range(6):
            await c.preload(leg, 20000 + 1000 * leg)
        await _read_for(c, 0.02)
        emu.cmd("power_cycle")
        reads = await _read_for(c, 0.05)
        assert any(r.reset for r in reads) and c.stats["resets"] == 1, c.stats
        assert resets and "power-up" in resets[0]
        assert np.all(np.abs(reads[-1].counts) <= 3)  # counting again from the power-up value
