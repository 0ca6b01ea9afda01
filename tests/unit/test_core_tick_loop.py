"""The core's tick loop (core/runtime.py): the ticks without the event loop, asyncio only when it has work.

A real core (Core.run) against the in-process fake board served from its own thread, with a stand-in for the
Zenoh session that keeps what is published. Checked: the ticks are taken with ``Pacer.next_tick_now`` (a poll in
the loop thread) and not through the event loop once the board is identified; every tick publishes one sample, fresh
reads are not flagged BOARD_TIMEOUT; a command is applied between two ticks though the event loop does not run; and
whatever else shares the loop still runs -- a task beside the ticks, a bare timer (the once-per-10-ms iteration).
"""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from stringpose.config import designed_geometry
from stringpose.core.acquisition import Acquisition, ActiveCalibration
from stringpose.core.pacer import Pacer, timerfd_available
from stringpose.core.runtime import Core, CoreOptions
from stringpose.fpga.client import BoardClient
from stringpose_client.messages import Flags, Keys, decode_pose
from tests.support.fake_board import FakeBoardThread

pytestmark = pytest.mark.skipif(not timerfd_available(), reason="needs Linux timerfd")


class _Declared:
    def __init__(self) -> None:
        self.payloads: list[bytes] = []

    def put(self, payload, **_kw) -> None:
        self.payloads.append(bytes(payload))

    def undeclare(self) -> None:
        pass


class _Session:
    """What ZenohSide declares on a session, kept in memory (no Zenoh: nothing leaves the process)."""

    def __init__(self) -> None:
        self.pubs: dict[str, _Declared] = {}

    def declare_publisher(self, key, **_kw) -> _Declared:
        return self.pubs.setdefault(str(key), _Declared())

    def declare_queryable(self, key, _cb, **_kw) -> _Declared:
        return _Declared()

    def liveliness(self) -> _Session:
        return self

    def declare_token(self, _key) -> _Declared:
        return _Declared()


class _CountingPacer(Pacer):
    """A pacer that counts how each tick was waited for."""

    def __init__(self, period_ns: int) -> None:
        super().__init__(period_ns)
        self.now_ticks = 0
        self.awaited_ticks = 0
        self.ways = ""  # per tick: "n" (next_tick_now) or "a" (awaited)

    def next_tick_now(self):
        t = super().next_tick_now()
        if t is not None:
            self.now_ticks += 1
            self.ways += "n"
        return t

    async def next_tick(self):
        self.awaited_ticks += 1
        self.ways += "a"
        return await super().next_tick()


@pytest.fixture(scope="module", autouse=True)
def _compiled():
    """The compiled kernels loaded before any core runs (as `stringpose core` does before its loop)."""
    from stringpose.core import acquisition
    from stringpose.fpga import block_kernel

    block_kernel.warm_up()
    acquisition.warm_up()


@pytest.fixture
def fake_board():
    fb = FakeBoardThread()
    yield fb
    fb.close()


def _core(port: int, duration_s: float | None) -> tuple[Core, _Session, list[_CountingPacer]]:
    acq = Acquisition(ActiveCalibration.from_geometry("designed", designed_geometry(), uncalibrated=True))
    board = BoardClient(port=port, timeout_ms=20.0)
    session = _Session()
    pacers: list[_CountingPacer] = []

    def factory(period_ns: int) -> _CountingPacer:
        pacers.append(_CountingPacer(period_ns))
        return pacers[-1]

    opts = CoreOptions(rig="ticks", rate_hz=1000.0, duration_s=duration_s, history_samples=0)
    return Core(acq, board, session, opts, designed_geometry(), pacer_factory=factory), session, pacers


def test_the_ticks_do_not_go_through_the_event_loop_and_each_publishes_a_fresh_sample(fake_board):
    core, session, pacers = _core(fake_board.port, duration_s=1.0)
    asyncio.run(core.run())
    pacer = pacers[0]
    samples = [decode_pose(p) for p in session.pubs[Keys("ticks").pose].payloads]
    ticks = core.telemetry.ticks
    assert len(samples) == ticks > 100
    assert pacer.now_ticks + pacer.awaited_ticks == ticks
    # the board's identification is a task beside the first ticks (awaited then); after it, no tick is awaited
    after_identify = pacer.ways.lstrip("n").lstrip("a")
    assert "a" not in after_identify and len(after_identify) >= 100, pacer.ways
    fresh = [s for s in samples[-50:] if not s.flags & Flags.BOARD_TIMEOUT]
    # the fast path's reads are answered (the fake board is a thread of this process: a loaded host starves it)
    assert len(fresh) >= 25, [s.flags for s in samples[-50:]]
    assert [s.seq for s in samples] == sorted({s.seq for s in samples})


def _watchdog(core: Core, after_s: float = 10.0) -> threading.Timer:
    """Stop the core from another thread should the test's own stop never come (a starved loop)."""
    t = threading.Timer(after_s, core.stop)
    t.daemon = True
    t.start()
    return t


def test_a_command_is_applied_between_two_ticks_without_the_event_loop(fake_board):
    core, _session, pacers = _core(fake_board.port, duration_s=None)
    replies: list = []

    def send() -> None:
        try:
            time.sleep(0.3)  # the board identified: the ticks run without the event loop
            awaited = pacers[0].awaited_ticks
            replies.append((core.on_loop(lambda: ("applied", core.telemetry.ticks)), awaited))
            time.sleep(0.05)
            replies.append(pacers[0].awaited_ticks)
        finally:
            core.stop()

    threading.Thread(target=send, daemon=True).start()
    asyncio.run(core.run())  # the only task on its loop (as in `stringpose core`)
    (reply, awaited_before), awaited_after = replies
    assert reply[0] == "applied" and reply[1] > 0
    assert awaited_after == awaited_before  # no tick was awaited for it: the event loop did not run the command


def test_a_bare_timer_on_the_loop_still_fires(fake_board):
    """Nothing pending for asyncio: the tick loop still gives it an iteration every 10 ms (signals, timers)."""
    core, _session, pacers = _core(fake_board.port, duration_s=None)
    dog = _watchdog(core)
    stopped_by: list[str] = []

    def by_timer() -> None:
        stopped_by.append("timer")
        core.stop()

    async def main() -> None:
        loop = asyncio.get_running_loop()

        def arm() -> None:  # (another thread) once the ticks run without the event loop: a timer on the loop
            deadline = time.monotonic() + 8.0
            while time.monotonic() < deadline and (not pacers or pacers[0].now_ticks < 100):
                time.sleep(0.01)
            loop.call_soon_threadsafe(loop.call_later, 0.05, by_timer)

        threading.Thread(target=arm, daemon=True).start()
        await core.run()

    asyncio.run(main())
    dog.cancel()
    assert stopped_by == ["timer"] and pacers[0].now_ticks >= 100


def test_a_task_beside_the_ticks_is_served_between_them(fake_board):
    """A task of whoever shares the loop: asyncio runs between the ticks while it lives (ticks awaited)."""
    core, _session, pacers = _core(fake_board.port, duration_s=None)
    dog = _watchdog(core)
    woke: list[int] = []

    async def other() -> None:
        for _ in range(20):
            await asyncio.sleep(0.005)
            woke.append(core.telemetry.ticks)
        core.stop()

    async def main() -> None:
        task = asyncio.get_running_loop().create_task(other())
        await core.run()
        await task

    t0 = time.monotonic()
    asyncio.run(main())
    dog.cancel()
    assert time.monotonic() - t0 < 5.0
    assert len(woke) == 20 and pacers[0].awaited_ticks > 50
