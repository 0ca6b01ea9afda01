"""`stringpose emulator` as a real process on free loopback ports: UDP board + Zenoh commands and truth."""

from __future__ import annotations

import socket
import threading
import time

import msgpack
import numpy as np
import pytest

from stringpose.fpga import codec
from stringpose.fpga import registers as R
from stringpose.fpga.client import BoardClient
from stringpose.positioner.emulated import EmulatedPositioner, EmulatorCommandError, EmulatorCommands
from stringpose_client.messages import Keys
from stringpose_client.session import open_session
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration
RIG = "emutest"


class Rig:
    def __init__(self, proc, udp_port: int, zenoh_ep: str) -> None:
        self.proc = proc
        self.udp_port = udp_port
        self.zenoh_ep = zenoh_ep
        self.session = open_session("peer", [zenoh_ep], [])
        self.cmd = EmulatorCommands(RIG, self.session)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.connect(("127.0.0.1", udp_port))
        self.tl = 0

    def next_tl(self) -> int:
        self.tl = (self.tl + 1) & 0x3F
        return self.tl

    def recv_all(self, quiet_s: float = 0.1, limit: int = 10_000) -> list[bytes]:
        out = []
        self.sock.settimeout(quiet_s)
        try:
            while len(out) < limit:
                out.append(self.sock.recv(4096))
        except TimeoutError:
            pass
        return out

    def block(self, nbytes: int = 240) -> tuple[int, tuple[int, ...]]:
        tl = self.next_tl()
        self.sock.send(codec.encode_block_read(0, tl, 0, nbytes))
        self.sock.settimeout(2.0)
        data, _ = codec.decode_block_response(self.sock.recv(4096), tl=tl, node=0, nbytes=nbytes)
        return tl, codec.quadlets_from_bytes(data)

    def positions(self) -> np.ndarray:
        _, q = self.block()
        lay = R.BlockLayout(8, 8)
        return np.array([R.position_from_enc_data(q[lay.enc_data_index(c)]) for c in range(1, 7)])

    def state(self) -> dict:
        return self.cmd.call("state")


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    udp, zport = free_udp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{zport}"
    log_dir = tmp_path_factory.mktemp("emulator")
    args = stringpose_cmd("emulator", "--port", str(udp), "--rig", RIG, "--zenoh-listen", ep, "--seed", "7")
    with spawn(args, log_dir, "emulator") as proc:
        def answers() -> bool:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.settimeout(0.1)
                s.sendto(codec.encode_quadlet_read(0, 1, 4), ("127.0.0.1", udp))
                try:
                    return len(s.recv(64)) == 28
                except TimeoutError:
                    return False

        wait_until(answers, 30.0, "emulator answering on UDP", proc)
        r = Rig(proc, udp, ep)
        wait_until(lambda: _try_state(r), 20.0, "emulator answering Zenoh commands", proc)
        try:
            yield r
        finally:
            r.sock.close()
            r.session.close()
        assert proc.alive(), proc.log()


def _try_state(r: Rig) -> bool:
    try:
        r.cmd.call("state", timeout_s=0.5)
        return True
    except EmulatorCommandError:
        return False


@pytest.fixture(autouse=True)
def clean(rig):
    yield
    rig.cmd.call("fault", {"kind": "clear"})
    rig.cmd.call("motion", {"kind": "hold"})
    rig.cmd.call("move", {"pose": [0, 0, 0, 0, 0, 0], "speed_mm_s": 200})
    rig.recv_all(0.02)


async def _client(rig: Rig, **kw) -> BoardClient:
    c = BoardClient(port=rig.udp_port, **kw)
    await c.open()
    await c.identify()
    return c


# ---------------------------------------------------------------- the board
async def test_identify_and_block_reads_with_the_fpga_client(rig):
    c = BoardClient(port=rig.udp_port)
    await c.open()
    try:
        info = await c.identify()
        assert (info.hardware_name, info.firmware, info.board_id, info.n_channels) == ("DQLA", 9, 0, 8)
        assert info.has_index_latch and info.fpga_major == 3 and info.block_quadlets == 60
        for _ in range(20):
            r = await c.read_block()
            assert r.ok and r.error is None
        assert np.abs(r.counts).max() < 10_000
        assert c.stats["timeouts"] == 0 and c.stats["malformed"] == 0
    finally:
        await c.close()


def test_block_reads_of_any_length(rig):
    full = None
    for n in range(4, 241, 4):
        _, q = rig.block(n)
        assert len(q) == n // 4
        if n == 240:
            full = q
    assert full[1] >> 28 == 8  # STATUS


async def test_preload_and_counts_follow_the_helmet(rig):
    c = await _client(rig)
    try:
        await c.preload(0, 5000)
        r = await c.read_block()
        assert abs(r.counts[0] - 5000) <= 2
        rig.cmd.call("move", {"pose": [-5.0, 0, 0, 0, 0, 0], "speed_mm_s": 100})
        time.sleep(0.4)
        t = rig.state()["truth"]
        r = await c.read_block()
        assert abs(r.counts[0] - 5000 - (t["positions_exact"][0] - 0)) < 5_000  # it moved ...
        assert r.counts[0] > 5000 + 60  # ... longer by more than a mm
    finally:
        await c.close()


async def test_homing_gesture_latches_every_first_index(rig):
    c = await _client(rig)
    try:
        before, _ = await c.read_latches()
        g = rig.cmd.call("gesture", {"kind": "homing", "speed_mm_s": 60})
        seen_live = np.zeros(6, bool)
        t_end = time.monotonic() + g["duration_s"] + 0.1
        while time.monotonic() < t_end:
            r = await c.read_block()
            seen_live |= r.index_live
        st = rig.state()
        counter, latched = await c.read_latches()
        assert np.all((counter - before) % 256 == 2)
        first = np.array([row[0] for row in st["board"]["index_abs_counts"]])
        offsets = np.array(st["true_homing_offsets_counts"])
        assert np.array_equal(latched + offsets, first)  # latched count at the first index, in leg counts
        assert seen_live.all()  # the live I level is visible to a 1 kHz-ish poller too
    finally:
        await c.close()


def test_malformed_and_random_datagrams_are_dropped_and_counted(rig):
    rng = np.random.default_rng(11)
    before = rig.state()["board"]["stats"].get("malformed", 0)
    invalid = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for k in range(400):
            data = rng.bytes(int(rng.integers(0, 120)))
            if k % 4 == 0:  # also near-valid ones: a real request with a byte changed
                data = bytearray(codec.encode_block_read(0, 1, 0, 240))
                data[int(rng.integers(0, 22))] ^= 0xFF
                data = bytes(data)
            try:
                codec.decode_request(data)
            except codec.CodecError:
                invalid += 1
            s.sendto(data, ("127.0.0.1", rig.udp_port))
    time.sleep(0.2)
    rig.recv_all(0.05)
    assert rig.proc.alive()
    assert rig.state()["board"]["stats"]["malformed"] - before == invalid
    assert rig.positions() is not None  # still answering


# ---------------------------------------------------------------- reply faults, seen on the wire
def test_drop_fault_loses_a_fraction_of_replies(rig):
    rig.cmd.call("fault", {"kind": "drop", "fraction": 0.5})
    for _ in range(300):
        rig.sock.send(codec.encode_quadlet_read(0, rig.next_tl(), 4))
        time.sleep(0.0005)
    got = len(rig.recv_all(0.3))
    assert 100 < got < 200


async def test_delay_fault_replies_late(rig):
    c = await _client(rig, timeout_ms=20, retries=0)
    rig.cmd.call("fault", {"kind": "delay", "delay_ms": 300})
    tl = rig.next_tl()
    rig.sock.send(codec.encode_quadlet_read(0, tl, 4))
    assert rig.recv_all(0.05) == []  # not within 50 ms ...
    late = rig.recv_all(2.0, limit=1)  # ... but it does come
    assert codec.decode_quadlet_response(late[0], tl=tl, node=0)[0] == R.HW_DQLA
    try:
        r = await c.read_block()
        assert not r.ok and r.error == "timeout"
    finally:
        await c.close()


async def test_corrupt_fault_replies_fail_the_codec_checks(rig):
    rig.cmd.call("fault", {"kind": "corrupt", "mode": "header"})
    for _ in range(20):
        tl = rig.next_tl()
        rig.sock.send(codec.encode_block_read(0, tl, 0, 240))
        [reply] = rig.recv_all(0.5, limit=1)
        with pytest.raises(codec.CodecError):
            codec.decode_block_response(reply, tl=tl, node=0, nbytes=240)
    rig.cmd.call("fault", {"kind": "clear"})
    c = await _client(rig, timeout_ms=20, retries=0)
    try:
        rig.cmd.call("fault", {"kind": "corrupt", "mode": "truncate"})
        r = await c.read_block()
        assert not r.ok and r.error in ("malformed", "timeout")
        assert c.stats["malformed"] >= 1
    finally:
        await c.close()


def test_duplicate_fault_sends_two_replies(rig):
    rig.cmd.call("fault", {"kind": "duplicate"})
    tl = rig.next_tl()
    rig.sock.send(codec.encode_quadlet_read(0, tl, 7))
    replies = rig.recv_all(0.2)
    assert len(replies) == 2 and replies[0] == replies[1]
    assert codec.decode_quadlet_response(replies[1], tl=tl, node=0)[0] == 9


async def test_silent_fault_stops_answering(rig):
    rig.cmd.call("fault", {"kind": "silent"})
    rig.sock.send(codec.encode_quadlet_read(0, rig.next_tl(), 4))
    assert rig.recv_all(0.2) == []
    rig.cmd.call("fault", {"kind": "clear", "what": "silent"})
    assert rig.positions() is not None


# ---------------------------------------------------------------- string faults, seen in the counts
def test_detach_fault_collapses_that_string(rig):
    before = rig.positions()
    rig.cmd.call("fault", {"kind": "detach", "leg": 3})
    time.sleep(0.3)
    after = rig.positions()
    assert after[3] < before[3] - 25 * 60
    others = [0, 1, 2, 4, 5]
    assert np.all(np.abs(after[others] - before[others]) <= 3)
    assert rig.state()["truth"]["raw_lengths_mm"][3] == pytest.approx(0.5)


def test_glitch_fault_makes_count_jumps(rig):
    base = rig.positions()
    rig.cmd.call("fault", {"kind": "glitch", "leg": 5, "jump_counts": 777, "probability": 0.5})
    jumps = [abs(rig.positions()[5] - base[5]) for _ in range(60)]
    assert sum(j > 700 for j in jumps) > 10
    assert all(j < 3 or 770 < j < 785 for j in jumps)


def test_power_cycle_restarts_the_counters(rig):
    rig.cmd.call("move", {"pose": [4.0, 3.0, 0, 0, 0, 0], "speed_mm_s": 200})
    time.sleep(0.5)
    assert np.abs(rig.positions()).max() > 60
    r = rig.cmd.call("power_cycle", {})
    assert r["power_cycles"] >= 1
    assert np.abs(rig.positions()).max() <= 2


# ---------------------------------------------------------------- Zenoh: truth and the positioner
def test_truth_is_published_every_tick(rig):
    got: list[dict] = []
    lock = threading.Lock()

    def on(sample) -> None:
        with lock:
            got.append(msgpack.unpackb(sample.payload.to_bytes(), raw=False))

    sub = rig.session.declare_subscriber(Keys(RIG).emulator_truth, on)
    try:
        wait_until(lambda: len(got) >= 300, 20.0, "300 truth messages", rig.proc)
    finally:
        sub.undeclare()
    with lock:
        seqs = [m["seq"] for m in got]
        m = got[-1]
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False))
    # consecutive messages one tick apart (the board clock and the host clock agree on the spacing)
    gaps = np.diff([g["t_mono_ns"] for g in got[-200:]])
    assert np.median(gaps) == pytest.approx(1e6, rel=0.05)
    for key in ("v", "t_ns", "t_mono_ns", "board_ticks", "pose", "raw_lengths_mm", "robot_pose"):
        assert key in m
    assert len(m["pose"]) == 6 and len(m["raw_lengths_mm"]) == 6 and len(m["robot_pose"]) == 6


async def test_emulated_positioner(rig):
    pos = EmulatedPositioner(RIG, session=rig.session)
    await pos.connect()
    try:
        T_R_B = await pos.register_at_nominal()
        assert T_R_B.shape == (4, 4)
        target = np.array([6.0, -4.0, 3.0, 0.03, -0.02, 0.01])
        settle_s = await pos.move_to(target, speed_mm_s=100)
        assert settle_s > 0
        assert not await pos.wait_settled(timeout_s=0.0) or settle_s < 0.05
        assert await pos.wait_settled(timeout_s=10.0)
        x_r = await pos.read_pose_ring_frame()
        assert np.linalg.norm(x_r[0:3] - target[0:3]) < 0.6  # robot error ~0.1 mm (+ registration error)
        truth = rig.state()["truth"]["pose"]
        assert np.allclose(truth, target, atol=1e-9)  # the helmet is exactly where the robot put it
        robot_frame = await pos.read_pose_robot_frame()
        assert np.linalg.norm(robot_frame[0:3] - target[0:3]) > 50  # a different frame
        with pytest.raises(ValueError, match="workspace"):
            await pos.move_to(np.array([40.0, 0, 0, 0, 0, 0]))
    finally:
        await pos.close()


def test_walking_motion_over_zenoh(rig):
    rig.cmd.call("motion", {"kind": "walk", "bob_mm": 3.0, "sway_mm": 4.0})
    poses = []
    for _ in range(40):
        poses.append(rig.state()["truth"]["pose"])
        time.sleep(0.02)
    p = np.array(poses)
    assert np.ptp(p[:, 2]) > 0.5 and np.abs(p[:, 0:3]).max() <= 15.0
    with pytest.raises(EmulatorCommandError, match="clearance"):
        rig.cmd.call("motion", {"kind": "walk", "sway_mm": 40.0})


def test_bad_command_payloads_get_clear_errors(rig):
    with pytest.raises(EmulatorCommandError, match="pose"):
        rig.cmd.call("move", {})
    with pytest.raises(EmulatorCommandError, match="unknown emulator command"):
        rig.cmd.call("teleport", {})
