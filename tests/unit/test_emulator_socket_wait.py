"""The emulator's reader waiting for the next request on the socket itself (``BoardEndpoint.wait_next``).

With the board loop real-time the reader does not go back through the event loop between requests: after a reply
it waits in ``poll`` on the socket and the tick's timer. What must hold: every request still gets its reply, the
tick is never kept waiting behind the wait, a reply fault (whose delays are the loop's timers) stops the waiting,
and with the wait off the reader drains the socket as it always did.
"""

from __future__ import annotations

import asyncio
import os
import socket
import threading

import pytest

from stringpose.config import Settings
from stringpose.emulator import endpoint as ep_mod
from stringpose.emulator.app import Emulator
from stringpose.emulator.cli import socket_wait
from stringpose.emulator.endpoint import BoardEndpoint, bind_udp
from stringpose.fpga import codec

NBYTES = 240


class RecordingPoll:
    """A poll object that records the timeouts asked for and passes through to a real one."""

    def __init__(self, real) -> None:
        self.real = real
        self.timeouts: list[float] = []

    def poll(self, timeout):
        self.timeouts.append(timeout)
        return self.real.poll(timeout)


@pytest.fixture
def served():
    """An endpoint serving a real socket (its loop never run: the test calls the reader itself), a client socket
    connected to it and a pipe standing in for the tick's timer."""
    emu = Emulator(Settings(), seed=3)
    loop = asyncio.new_event_loop()
    emu.loop = loop  # the delayed replies of a fault are its timers
    tick_r, tick_w = os.pipe()
    sock = bind_udp("127.0.0.1", 0)
    ep = BoardEndpoint(emu)
    ep.serve(sock, loop, tick_fd=tick_r)
    ep._poll = RecordingPoll(ep._poll)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.connect(sock.getsockname())
    client.settimeout(5.0)
    try:
        yield emu, ep, client, tick_w
    finally:
        client.close()
        ep.close()
        loop.close()
        os.close(tick_r)
        os.close(tick_w)


def _wait_queued(ep: BoardEndpoint) -> None:
    """Until the kernel has queued the datagram just sent on the endpoint's socket (loopback: at once)."""
    assert ep._poll.real.poll(5000), "the datagram never reached the endpoint's socket"


def test_the_wait_follows_the_board_loops_real_time_unless_forced():
    assert socket_wait("auto", True) is True  # real-time: the default waits
    assert socket_wait("auto", False) is False  # refused (no CAP_SYS_NICE) or configured off: the loop as before
    assert socket_wait("on", False) is True and socket_wait("off", True) is False


def test_wait_off_drains_the_socket_without_polling(served):
    emu, ep, client, _ = served
    assert ep.wait_next is False  # off by default: a loop shared with its clients never waits
    for tl in range(3):
        client.send(codec.encode_block_read(0, tl, 0, NBYTES))
    _wait_queued(ep)
    ep.on_readable()
    assert ep.stats.replies == 3 and ep._poll.timeouts == []
    for tl in range(3):
        codec.check_block_response(client.recv(4096), tl=tl, node=0, nbytes=NBYTES)


def test_wait_on_answers_each_queued_request_then_waits_bounded(served):
    emu, ep, client, _ = served
    ep.wait_next = True
    for tl in range(3):
        client.send(codec.encode_block_read(0, tl, 0, NBYTES))
    _wait_queued(ep)
    ep.on_readable()
    assert ep.stats.replies == 3
    for tl in range(3):
        codec.check_block_response(client.recv(4096), tl=tl, node=0, nbytes=NBYTES)
    # after each reply it looked for the next request, waiting at most WAIT_NEXT_MS; the last wait found nothing
    assert ep._poll.timeouts == [ep_mod.WAIT_NEXT_MS] * 3


def test_a_due_tick_ends_the_wait_before_the_next_request(served):
    emu, ep, client, tick_w = served
    ep.wait_next = True
    os.write(tick_w, b"t")  # the tick's timer readable: the loop must run the tick first
    for tl in range(2):
        client.send(codec.encode_block_read(0, tl, 0, NBYTES))
    _wait_queued(ep)
    ep.on_readable()
    assert ep.stats.replies == 1  # one answered, then back to the loop (the second waits for the next callback)
    ep.on_readable()  # the loop's next call (the socket is still readable)
    assert ep.stats.replies == 2
    for tl in range(2):
        codec.check_block_response(client.recv(4096), tl=tl, node=0, nbytes=NBYTES)


def test_a_reply_fault_stops_the_waiting(served):
    emu, ep, client, _ = served
    ep.wait_next = True
    assert emu.handle_command("fault", {"kind": "delay", "delay_ms": 5.0})["ok"]
    client.send(codec.encode_block_read(0, 0, 0, NBYTES))
    _wait_queued(ep)
    ep.on_readable()
    assert ep.stats.replies == 1 and ep._poll.timeouts == [0]  # looked, did not wait: the delayed reply is a timer
    assert emu.faults.counts["delayed"] == 1


def test_started_emulator_with_the_wait_keeps_ticking_and_answers_commands():
    """The emulator on its own loop (a thread, as the process runs it) with the wait on: a client's stream of
    block reads is answered in full, the tick runs meanwhile and a command handed to the loop from another thread
    (as the Zenoh link does) is answered during the stream."""
    started = threading.Event()
    box: dict = {}

    async def run() -> None:
        emu = Emulator(Settings.model_validate({"emulator": {"motion": "walk"}}), seed=5)
        host, port = await emu.start("127.0.0.1", 0)
        emu.endpoint.wait_next = True
        box.update(emu=emu, addr=(host, port), loop=asyncio.get_running_loop(), stop=asyncio.Event())
        started.set()
        try:
            await box["stop"].wait()
        finally:
            emu.stop()

    th = threading.Thread(target=lambda: asyncio.run(run()), daemon=True)
    th.start()
    assert started.wait(30.0), "the emulator did not start"
    emu, loop = box["emu"], box["loop"]
    answered = threading.Event()
    reply: dict = {}

    def command() -> None:
        reply.update(emu.handle_command("state", {}))
        answered.set()

    n = 400
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(box["addr"])
            s.settimeout(5.0)
            for i in range(n):
                if i == n // 2:
                    loop.call_soon_threadsafe(command)
                tl = i & 63
                s.send(codec.encode_block_read(0, tl, 0, NBYTES))
                codec.check_block_response(s.recv(4096), tl=tl, node=0, nbytes=NBYTES)
        assert answered.wait(5.0), "a command handed to the loop during the stream was never run"
    finally:
        loop.call_soon_threadsafe(box["stop"].set)
        th.join(10.0)
    assert reply["ok"] and reply["tick"]["ticks"] > 0
    st = emu.endpoint.stats
    assert st.replies == n and st.internal_errors == 0, st.last_error
