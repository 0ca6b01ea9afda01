"""A board reply is dated by when it reached the host (the kernel's receive stamp), not by when a thread read it;
and where the stamp cannot be trusted, by its read -- never fresher than that."""

from __future__ import annotations

import select
import struct
import time

import pytest

from stringpose.fpga import codec, rx_stamp
from stringpose.fpga.client import BoardClient
from stringpose.fpga.rx_stamp import RxStamps
from tests.support.fake_board import FakeBoardThread

MS = 1_000_000


class Clocks:
    """Fake monotonic and wall clocks; ``wall = mono + offset``; each read of the monotonic one advances it 1 us."""

    def __init__(self, mono_ns: int = 10_000 * MS, offset_ns: int = 1_700_000_000 * 10**9) -> None:
        self.mono_ns = mono_ns
        self.offset_ns = offset_ns
        self.gap_ns = 0  # extra time between the two monotonic reads of one arrival (a preemption)
        self._reads = 0

    def mono(self) -> int:
        self._reads += 1
        if self._reads % 2 == 0:
            self.mono_ns += self.gap_ns
        self.mono_ns += 1_000
        return self.mono_ns

    def wall(self) -> int:
        return self.mono_ns + self.offset_ns


@pytest.fixture
def clocks(monkeypatch):
    c = Clocks()
    monkeypatch.setattr(rx_stamp, "_mono", c.mono)
    monkeypatch.setattr(rx_stamp, "_wall", c.wall)
    return c


def _anc(wall_ns: int) -> list:
    sec, nsec = divmod(wall_ns, 1_000_000_000)
    return [(rx_stamp._SOL_SOCKET, rx_stamp.SO_TIMESTAMPNS, struct.pack("@ll", sec, nsec))]


def test_a_stamped_datagram_is_dated_by_its_arrival(clocks):
    rx = RxStamps()
    arrived_wall = clocks.wall() - 3 * MS  # it waited 3 ms in the socket
    t_ns, t_mono = rx.arrival(_anc(arrived_wall))
    assert t_ns == arrived_wall
    assert abs(t_mono - (arrived_wall - clocks.offset_ns)) <= 2_000  # the mapping's error: the fake clocks' 1 us
    assert (rx.stamped, rx.unstamped) == (1, 0) and rx.max_wait_ns >= 3 * MS - 2_000


@pytest.mark.parametrize("case", ["none", "future", "ancient", "preempted"])
def test_an_untrusted_stamp_dates_the_datagram_by_its_read(clocks, case):
    rx = RxStamps()
    rx.arrival(_anc(clocks.wall()))  # a first datagram: the clocks' offset is known
    anc = {"none": [], "future": _anc(clocks.wall() + 5 * MS), "ancient": _anc(clocks.wall() - 2_000 * MS),
           "preempted": _anc(clocks.wall() - 3 * MS)}[case]  # fmt: skip
    if case == "preempted":
        clocks.gap_ns = 100_000
    before = clocks.mono_ns
    t_ns, t_mono = rx.arrival(anc)
    assert t_mono > before and rx.unstamped == 1  # now: never earlier than the read


def test_a_wall_clock_step_distrusts_stamps_for_a_while(clocks):
    rx = RxStamps()
    rx.arrival(_anc(clocks.wall() - MS))
    clocks.mono_ns += MS
    clocks.offset_ns -= 40 * MS  # the wall clock stepped back 40 ms (a datagram stamped before it looks younger)
    stamped_before_step = clocks.wall() + 40 * MS - 2 * MS
    before = clocks.mono_ns
    _, t_mono = rx.arrival(_anc(stamped_before_step))
    assert rx.steps == 1 and t_mono > before  # its true age (2 ms) is unknown: dated by its read
    clocks.mono_ns += 500 * MS
    before = clocks.mono_ns
    _, t_mono = rx.arrival(_anc(clocks.wall() - MS))
    assert t_mono > before and rx.unstamped == 2  # within a second of the step: still by the read
    clocks.mono_ns += 600 * MS
    arrived = clocks.wall() - MS
    _, t_mono = rx.arrival(_anc(arrived))
    assert abs(t_mono - (arrived - clocks.offset_ns)) <= 2_000 and rx.stamped == 2


def test_an_ntp_slew_is_not_a_step(clocks):
    rx = RxStamps()
    rx.arrival(_anc(clocks.wall()))
    clocks.mono_ns += 1_000 * MS
    clocks.offset_ns += 400_000  # 400 us over a second: within the 500 ppm a slew may do
    rx.arrival(_anc(clocks.wall() - MS))
    assert rx.steps == 0 and rx.stamped == 2


async def test_a_reply_read_late_carries_its_arrival():
    """The reply waits in the socket (the thread reading it is busy); read 5 ms later, it is dated by its arrival,
    so the tick's staleness rule judges when the board answered, not when the thread got to it."""
    served = FakeBoardThread()
    c = BoardClient("127.0.0.1", served.port, timeout_ms=20.0)
    try:
        await c.open()
        await c.identify()
        tr = c._transport
        tl = tr.alloc_tl()
        b = c._boards[0]
        t_sent = time.monotonic_ns()
        tr.begin(tl, b.block_requests[tl], codec.TCODE_BRESPONSE, b.node, b.nbytes, b.addr)
        ready = select.select([tr._fd], (), (), 5.0)[0]  # the reply is in the socket now ...
        t_queued = time.monotonic_ns()
        assert ready
        time.sleep(0.005)  # ... and the thread does something else for 5 ms (the loop does not run)
        t_read = time.monotonic_ns()
        r = tr.wait_one(tl, t_read + 20 * MS)
        assert isinstance(r, tuple)
        _, t_ns, t_mono = r
        assert t_sent <= t_mono <= t_queued < t_read - 4 * MS
        assert abs((time.time_ns() - t_ns) - (time.monotonic_ns() - t_mono)) < MS  # the same instant on both clocks
        assert tr.rx.stamped >= 1
    finally:
        await c.close()
        served.close()
