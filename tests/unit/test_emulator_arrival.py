"""The emulated board applies an output write at the datagram's arrival (the kernel's receive stamp), not when its loop
got round to it: what a real board does, and what the sync-out edge's time (the clock sync with a scanner) depends
on."""

from __future__ import annotations

import socket
import time

from stringpose.emulator.arrival import ArrivalStamps
from stringpose.emulator.board_dio import DigitalIO
from stringpose.fpga import registers as R


def _pair():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    return rx, tx


def test_the_arrival_is_between_the_send_and_the_handling():
    rx, tx = _pair()
    try:
        st = ArrivalStamps(rx)
        assert st.fd >= 0
        t0 = time.monotonic_ns()
        tx.sendto(b"x" * 24, rx.getsockname())
        rx.recvfrom(64)
        t1 = time.monotonic_ns()
        a = st.arrival_ns(t1)
        assert t0 - 1_000_000 <= a <= t1  # (the wall clock's and the monotonic clock's reads are not atomic)
        # a handling delay the wall clock says is 3 ms longer comes off the emulator's clock as such
        late = ArrivalStamps(rx, wall_ns=lambda: time.time_ns() + 3_000_000)
        b = late.arrival_ns(t1)
        assert b <= t1 - 3_000_000 and late.max_delay_ns >= 3_000_000 and late.late == 1
    finally:
        rx.close()
        tx.close()


def test_without_a_socket_or_a_plausible_stamp_the_handling_time_is_used():
    assert ArrivalStamps(None).arrival_ns(123) == 123
    rx, tx = _pair()
    try:
        tx.sendto(b"y", rx.getsockname())
        rx.recvfrom(8)
        stale = ArrivalStamps(rx, wall_ns=lambda: time.time_ns() + 5_000_000_000)  # 5 s: not this datagram's
        assert stale.arrival_ns(777) == 777
    finally:
        rx.close()
        tx.close()


def test_an_output_write_takes_effect_at_its_arrival():
    from stringpose.emulator.board import DqlaBoard

    edges = []
    dio = DigitalIO()
    dio.edge_listeners.append(lambda t, line, level: edges.append((t, line, level)))
    board = DqlaBoard.__new__(DqlaBoard)  # only the register path of the write is exercised
    board.dio = dio
    board.stats = {}
    board.write_quadlet(R.REG_DOUT, R.dout_write_value(1, True), t_ns=5_000_000, t_arrival_ns=4_200_000)
    board.write_quadlet(R.REG_DOUT, R.dout_write_value(1, False), t_ns=9_000_000)  # no stamp: handling time
    assert edges == [(4_200_000, 1, True), (9_000_000, 1, False)]
