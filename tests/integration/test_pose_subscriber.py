"""PoseSubscriber against a bare Zenoh publisher on a free loopback port: callback, latest(), async iterator,
seq gaps, decode errors, and the staleness watchdog (no valid sample for N ms; the core's token gone)."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from stringpose_client.messages import ENCODING, Keys, encode_pose_fields
from stringpose_client.session import open_session
from stringpose_client.subscriber import PoseSubscriber, StaleEvent
from tests.support.processes import free_tcp_port, wait_until

pytestmark = pytest.mark.integration

RIG = "subtest"


def payload(seq: int, valid: bool = True, flags: int = 0) -> bytes:
    return encode_pose_fields(
        seq, time.time_ns(), time.monotonic_ns(), seq * 49152, [1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0], [40.0] * 6, 1e-4, 1, valid, flags, "cal",
    )  # fmt: skip


class Publisher:
    def __init__(self, endpoint: str) -> None:
        self.session = open_session("peer", [], [endpoint])
        self.keys = Keys(RIG)
        self.pub = self.session.declare_publisher(self.keys.pose, encoding=ENCODING)
        self.token = self.session.liveliness().declare_token(self.keys.alive)
        self.seq = 0

    def send(self, n: int = 1, valid: bool = True, flags: int = 0, skip: int = 0) -> None:
        self.seq += skip
        for _ in range(n):
            self.pub.put(payload(self.seq, valid, flags))
            self.seq += 1
            time.sleep(0.0005)

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def rig():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = Publisher(ep)
    events: dict[str, list] = {"stale": [], "fresh": [], "samples": []}
    sub = PoseSubscriber(
        RIG,
        [ep],
        stale_after_ms=40,
        on_stale=events["stale"].append,
        on_fresh=events["fresh"].append,
        on_sample=events["samples"].append,
    )
    wait_until(lambda: sub.core_alive is True, 10, "the publisher's liveliness token")
    # the subscription needs a moment to propagate: send until the first sample arrives
    wait_until(lambda: (pub.send(1), sub.latest() is not None)[1], 10, "a first sample")
    yield pub, sub, events
    sub.close()
    pub.close()


def test_callback_latest_and_freshness(rig):
    pub, sub, ev = rig
    n0 = sub.stats["received"]
    pub.send(30)
    wait_until(lambda: sub.stats["received"] >= n0 + 30, 10, "30 samples")
    assert sub.latest().seq == pub.seq - 1
    assert sub.latest_valid() is sub.latest() and not sub.stale
    assert ev["samples"][-1].seq == pub.seq - 1
    assert sub.stats["decode_errors"] == 0 and sub.stats["seq_gaps"] == 0


def test_watchdog_reports_stale_then_fresh_and_invalid_samples_do_not_count(rig):
    pub, sub, ev = rig
    pub.send(5)
    wait_until(lambda: not sub.stale, 10, "fresh")
    n_stale = len(ev["stale"])
    # stop sending valid samples: only invalid ones (board timeout) keep coming
    stop = threading.Event()

    def invalid_stream():
        while not stop.is_set():
            pub.send(1, valid=False, flags=16)
            time.sleep(0.002)

    t = threading.Thread(target=invalid_stream)
    t.start()
    try:
        wait_until(lambda: len(ev["stale"]) > n_stale, 10, "a stale event")
        e = ev["stale"][-1]
        assert isinstance(e, StaleEvent) and e.reason == "no valid sample" and e.age_ms >= 40
        assert sub.stale and sub.latest_valid() is None
        assert sub.latest() is not None and not sub.latest().valid  # latest() still shows what arrives
        n_fresh = len(ev["fresh"])
    finally:
        stop.set()
        t.join()
    assert len(ev["fresh"]) == n_fresh  # invalid samples never made it fresh
    pub.send(3)
    wait_until(lambda: len(ev["fresh"]) > n_fresh, 10, "a fresh event")
    assert ev["fresh"][-1].valid and not sub.stale
    assert len(ev["stale"]) == n_stale + 1  # one event per transition


def test_seq_gaps_and_garbage_are_counted(rig):
    pub, sub, _ = rig
    pub.send(2)
    pub.send(1, skip=4)
    pub.pub.put(b"\x93\x01\x02\x03")
    pub.send(1)
    wait_until(lambda: sub.stats["decode_errors"] == 1 and sub.latest().seq == pub.seq - 1, 10, "gap and garbage")
    st = sub.stats
    assert st["seq_gaps"] == 1 and st["missed"] == 4


def test_the_core_going_away_is_stale_at_once(rig):
    pub, sub, ev = rig
    pub.send(3)
    wait_until(lambda: not sub.stale, 10, "fresh")
    n = len(ev["stale"])
    pub.token.undeclare()
    wait_until(lambda: sub.core_alive is False, 10, "liveliness token deleted")
    assert sub.stale and sub.latest_valid() is None
    wait_until(lambda: len(ev["stale"]) > n, 10, "stale event")
    assert ev["stale"][-1].reason == "core gone"


def test_wait_valid_times_out_with_what_was_seen(rig):
    pub, sub, _ = rig
    time.sleep(0.06)
    pub.send(1, valid=False, flags=1)
    with pytest.raises(TimeoutError, match="flags 1"):
        sub.wait_valid(timeout_s=0.2)
    pub.send(1)
    assert sub.wait_valid(timeout_s=5).valid


async def test_async_iterator_yields_every_sample_in_order(rig):
    pub, sub, _ = rig
    stream = sub.stream(maxsize=100)
    first = pub.seq
    await asyncio.to_thread(pub.send, 20)
    got = []
    async with asyncio.timeout(10):
        async for s in stream:
            if s.seq < first:
                continue
            got.append(s.seq)
            if len(got) == 20:
                break
    stream.close()
    assert got == list(range(first, first + 20)) and stream.dropped == 0


def test_a_subscriber_waits_for_its_endpoint_then_gives_a_clear_error():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with pytest.raises(ConnectionError, match="is `stringpose core`"):
        PoseSubscriber(RIG, [ep], open_timeout_s=0.5)
    with pytest.raises(ValueError, match="stale_after_ms"):
        PoseSubscriber(RIG, [ep], stale_after_ms=0)
