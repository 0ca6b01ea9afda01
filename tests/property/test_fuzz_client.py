"""The board client's receive path fuzzed over real loopback UDP: a test-driven "board" socket answers each request
with mutated replies, random bytes, replies with other transaction labels, late replies of earlier transactions,
"request dropped" trailers and datagrams from a foreign port, before (or instead of) the valid reply.

Properties, per datagram and per scenario:
* every datagram is counted in exactly one way, the one the protocol reference predicts (foreign, dropped,
  malformed, stale_tl, or accepted): ``received == foreign + dropped + malformed + stale_tl + accepted``;
* read_block / read_quadlet never raise: a read is ok iff a datagram the reference accepts arrived for one of
  its attempts, else ok=False with the error of its last attempt ('dropped' | 'malformed' | 'timeout');
* no state corruption: after the garbage the client holds exactly the state of a clean client that received only
  the accepted datagrams (same counts, index/overflow bits, board ticks, status, reset flags), and a valid reply
  is still accepted;
* no hang: every wait is bounded (and pytest-timeout bounds the whole test).
"""

from __future__ import annotations

import asyncio
import socket
from collections import Counter

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from stringpose.fpga import codec
from stringpose.fpga import registers as reg
from stringpose.fpga.client import BoardClient
from stringpose.fpga.types import BlockRead
from tests.property.fuzz_support import apply_mutations, mutations, ref_response
from tests.support.fake_board import FakeBoard, FakeBoardState, _with_tl

pytestmark = pytest.mark.timeout(60)

WAIT_S = 5.0  # bound on any single wait for a datagram (a healthy loopback takes microseconds)
QUADLET_ADDR = reg.address(1, reg.OFF_ENC_DATA)
CATEGORIES = ("foreign", "dropped", "malformed", "stale_tl")


class WireBoard:
    """The board end of a loopback UDP pair, driven step by step by the test; FakeBoard supplies the registers."""

    def __init__(self, node: int) -> None:
        self.fake = FakeBoard(FakeBoardState(nodes=(node,)))
        self.node = node
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.foreign.bind(("127.0.0.1", 0))
        self.client_addr: tuple[str, int] | None = None
        self.requests = 0

    def close(self) -> None:
        self.sock.close()
        self.foreign.close()

    async def next_request(self, task: asyncio.Future) -> codec.Request | None:
        """The client's next request, or None once ``task`` (the client call) is done. Bounded by WAIT_S."""
        loop = asyncio.get_running_loop()
        recv = asyncio.ensure_future(loop.sock_recvfrom(self.sock, 65536))
        done, _ = await asyncio.wait({task, recv}, timeout=WAIT_S, return_when=asyncio.FIRST_COMPLETED)
        if recv in done:
            data, self.client_addr = recv.result()
            self.requests += 1
            return codec.decode_request(data)
        recv.cancel()
        assert task in done, "the client neither sent a request nor finished (hang)"
        return None

    def valid_reply(self, req: codec.Request) -> bytes | None:
        trailer = codec.Trailer(flags=codec.FLAG_NOFORWARD, time_now=77)
        if req.tcode == codec.TCODE_QREAD:
            return codec.encode_quadlet_response(req.node, req.tl, self.fake.quadlet(req.node, req.address), trailer)
        if req.tcode == codec.TCODE_BREAD:
            return codec.encode_block_response(req.node, req.tl, self.fake.block(req.node, req.nbytes), trailer)
        return None

    async def serve(self, task: asyncio.Future, answer=None) -> None:
        """Answer every request validly (or with ``answer(req)``) until ``task`` is done."""
        while (req := await self.next_request(task)) is not None:
            reply = answer(req) if answer is not None else self.valid_reply(req)
            if reply is not None:
                self.sock.sendto(reply, self.client_addr)

    async def deliver(self, client: BoardClient, data: bytes, foreign: bool = False) -> str:
        """Send one datagram to the client and wait until it has been counted -> how it was counted."""
        before = client.stats
        (self.foreign if foreign else self.sock).sendto(data, self.client_addr)

        async def counted() -> dict[str, int]:
            spins = 0
            while True:  # a few bare yields, then real sleeps (a spinning loop can starve loopback delivery)
                await asyncio.sleep(0 if spins < 3 else 1e-4)
                spins += 1
                now = client.stats
                if now["received"] != before["received"]:
                    return now

        after = await asyncio.wait_for(counted(), WAIT_S)
        assert after["received"] == before["received"] + 1
        moved = [k for k in CATEGORIES if after[k] != before[k]]
        assert len(moved) <= 1 and all(after[k] == before[k] + 1 for k in moved), (before, after)
        return moved[0] if moved else "accepted"


def predict(d: bytes, foreign: bool, tl: int, node: int, nbytes: int | None) -> tuple[str, bool]:
    """(how the client must count datagram ``d`` while awaiting ``tl``, whether it ends that attempt)."""
    if foreign:
        return "foreign", False
    if len(d) == codec.TRAILER_SIZE:
        return "dropped", True
    if len(d) < 4:
        return "malformed", False
    if codec.response_tl(d) != tl:
        return "stale_tl", False
    ok = ref_response(d, tl=tl, node=node, nbytes=nbytes)[0] == "ok"
    return ("accepted" if ok else "malformed"), True


def relabel(d: bytes, tl: int) -> bytes:
    """An accepted reply with another transaction label (and a zero header CRC, which every decoder accepts)."""
    b = bytearray(_with_tl(d, tl))
    b[16:20] = bytes(4)
    return bytes(b)


async def open_client(board: WireBoard, **kw) -> BoardClient:
    kw.setdefault("timeout_ms", 10_000.0)  # attempts end by the datagrams the test sends, never by a timer
    kw.setdefault("reset_silence_ms", 1e9)
    # the receive path under test is the codec-level one; the semantic check of block timestamps against the
    # host clock (tests/unit/test_fpga_timestamp_check.py) would refuse bit-rotted timestamps the reference accepts
    kw.setdefault("timestamp_check", False)
    client = BoardClient("127.0.0.1", board.port, node=board.node, **kw)
    await client.open()
    task = asyncio.ensure_future(client.identify())
    await board.serve(task)
    await task
    return client


def fields(r: BlockRead) -> tuple:
    return (r.ok, r.counts.tolist(), r.index_live.tolist(), r.enc_overflow.tolist(), r.board_ticks,
            r.timestamp_ticks, r.status, r.reset)


action = st.one_of(
    st.tuples(st.just("mutant"), mutations),
    st.tuples(st.just("bitrot"), st.lists(st.integers(0, 1 << 16), min_size=1, max_size=3)),
    st.tuples(st.just("random"), st.binary(max_size=300)),
    st.tuples(st.just("stale"), st.integers(1, 63)),
    st.tuples(st.just("late"), st.integers(0, 1000)),
    st.tuples(st.just("foreign"), st.booleans()),
    st.tuples(st.just("dropped"), st.integers(0, 255)),
    st.tuples(st.just("valid"), st.none()),
)
attempt_plan = st.lists(action, max_size=5)
read_op = st.tuples(st.sampled_from(("block", "block", "quadlet")),
                    st.lists(st.integers(-3000, 3000), min_size=6, max_size=6),
                    st.lists(st.booleans(), min_size=6, max_size=6),
                    st.lists(attempt_plan, min_size=1, max_size=3))


def build(act: tuple, valid: bytes, req: codec.Request, history: list[bytes]) -> tuple[bytes, bool]:
    kind, arg = act
    if kind == "mutant":
        pool = [*history[-3:], codec.encode_dropped_reply(), codec.encode_quadlet_response(req.node, req.tl, 5)]
        return apply_mutations(valid, arg, pool), False
    if kind == "bitrot":  # bits flipped where no check looks (data, trailer): accepted, wrong values and all
        b = bytearray(valid)
        for i in arg:
            pos = 20 + i % (len(b) - 20)
            if len(b) - 12 <= pos < len(b) - 8:  # not the block data CRC (a nonzero one is checked)
                continue
            b[pos] ^= 1 << ((i >> 13) & 7)
        return bytes(b), False
    if kind == "random":
        return arg, False
    if kind == "stale":
        return _with_tl(valid, (req.tl + arg) & 63), False
    if kind == "late":
        return (history[arg % len(history)] if history else _with_tl(valid, (req.tl - 1) & 63)), False
    if kind == "foreign":
        return (valid if arg else codec.encode_dropped_reply()), True
    if kind == "dropped":
        return codec.Trailer(flags=arg).encode(), False
    return valid, False


async def fuzz_scenario(node: int, retries: int, read_mode: str, ops: list) -> None:
    board, clean_board = WireBoard(node), WireBoard(node)
    client = clean = None
    try:
        client = await open_client(board, retries=retries, read_mode=read_mode)
        clean = await open_client(clean_board, retries=retries, read_mode=read_mode)
        base = client.stats
        tally: Counter[str] = Counter()
        history: list[bytes] = []
        reads = {"ok": 0, "failed": 0, "attempts": 0, "block": 0}
        clean_last = fields(BlockRead())
        for kind, deltas, index_bits, plans in ops:
            s = board.fake.s
            for leg in range(6):
                s.positions[leg + 1] = ((s.positions[leg + 1] + deltas[leg] + (1 << 23)) % (1 << 24)) - (1 << 23)
                s.index[leg + 1] = index_bits[leg]
            task = asyncio.ensure_future(
                client.read_block() if kind == "block" else client.read_quadlet(node, QUADLET_ADDR))
            accepted: bytes | None = None
            last_end = "timeout"
            n_attempts = 0
            nbytes = None
            while (req := await board.next_request(task)) is not None:
                n_attempts += 1
                valid = board.valid_reply(req)
                assert valid is not None
                nbytes = req.nbytes if req.tcode == codec.TCODE_BREAD else None
                ended = False
                for act in plans[(n_attempts - 1) % len(plans)]:
                    d, foreign = build(act, valid, req, history)
                    want, ends = predict(d, foreign, req.tl, node, nbytes)
                    got = await board.deliver(client, d, foreign)
                    assert got == want, (act, d.hex(), req)
                    tally[got] += 1
                    event(f"datagram {got}" + (f" ({act[0]})" if got == "accepted" else ""))
                    if ends:
                        ended, last_end = True, got
                        if got == "accepted":
                            accepted = d
                        break
                history.append(valid)
                if not ended:
                    assert await board.deliver(client, valid) == "accepted"
                    tally["accepted"] += 1
                    accepted = valid
            result = await task
            event(f"{kind} read " + ("failed" if accepted is None else "ok"))
            assert n_attempts <= retries + 1
            reads["attempts"] += n_attempts
            if kind == "quadlet":
                if accepted is None:
                    assert result is None and last_end in ("dropped", "malformed")
                else:
                    assert result == ref_response(accepted, tl=codec.response_tl(accepted), node=node, nbytes=None)[1]
                continue
            reads["block"] += 1
            assert isinstance(result, BlockRead) and result.attempts == n_attempts
            if accepted is None:
                reads["failed"] += 1
                assert not result.ok and result.error == last_end and n_attempts == retries + 1
                assert fields(result)[1:4] == clean_last[1:4]  # the last good values, flagged not ok
                continue
            reads["ok"] += 1
            ctask = asyncio.ensure_future(clean.read_block())
            await clean_board.serve(ctask, lambda r, acc=accepted: relabel(acc, r.tl))
            clean_result = await ctask
            clean_last = fields(clean_result)
            assert fields(result) == clean_last and result.ok and result.error is None

        # a valid reply is still accepted, and leaves both clients in the same state
        task = asyncio.ensure_future(client.read_block())
        replies: list[bytes] = []

        def answer(req):
            replies.append(board.valid_reply(req))
            return replies[-1]

        await board.serve(task, answer)
        final = await task
        ctask = asyncio.ensure_future(clean.read_block())
        await clean_board.serve(ctask, lambda r: relabel(replies[-1], r.tl))
        assert final.ok and fields(final) == fields(await ctask)
        tally["accepted"] += 1
        reads["ok"] += 1
        reads["block"] += 1
        reads["attempts"] += 1

        st_ = client.stats
        delta = {k: st_[k] - base[k] for k in st_}
        assert delta["received"] == sum(tally.values())  # every datagram accounted for, exactly once
        assert delta["received"] == (delta["foreign"] + delta["dropped"] + delta["malformed"] + delta["stale_tl"]
                                     + tally["accepted"])
        for k in CATEGORIES:
            assert delta[k] == tally[k], k
        assert delta["ok_reads"] == reads["ok"] and delta["failed_reads"] == reads["failed"]
        assert delta["block_reads"] == reads["block"]
        assert delta["sent"] == board.requests - 5 == reads["attempts"]  # identify sent 5 quadlet reads
        assert delta["retries"] == reads["attempts"] - len(ops) - 1
        assert delta["timeouts"] == 0 and delta["send_errors"] == 0 and delta["socket_errors"] == 0
    finally:
        for c in (client, clean):
            if c is not None:
                await c.close()
        board.close()
        clean_board.close()


@settings(derandomize=True, max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(node=st.sampled_from((0, 3)), retries=st.integers(0, 2), read_mode=st.sampled_from(("full", "short")),
       ops=st.lists(read_op, min_size=1, max_size=4))
def test_client_receive_path_under_mutated_and_stale_datagrams(node, retries, read_mode, ops):
    asyncio.run(fuzz_scenario(node, retries, read_mode, ops))


# ---------------------------------------------------------------- timeouts, then garbage and late replies
async def silence_scenario(plan: list[tuple[bool, list[tuple]]]) -> None:
    """Attempts that time out (the board stays silent), each followed by garbage that can never be accepted
    (foreign, too short, wrong length, wrong label, late replies to timed-out requests). Timing decides only
    which attempt a datagram meets, not how it is counted, so only order-free properties are checked."""
    board = WireBoard(0)
    client = None
    try:
        client = await open_client(board, retries=1, timeout_ms=20.0)
        base = client.stats
        history: list[bytes] = []
        sent_junk = 0
        n_reads = n_ok = 0
        for silent, junk in plan:
            for leg in range(6):
                board.fake.s.positions[leg + 1] += 7 * (leg + 1)
            task = asyncio.ensure_future(client.read_block())
            n_reads += 1
            while (req := await board.next_request(task)) is not None:
                valid = board.valid_reply(req)
                for kind, arg in junk:
                    d = {"short": arg[:3], "long": valid + arg[:1] + b"\x00", "tl": _with_tl(valid, (req.tl + 9) & 63),
                         "late": history[-1] if history else arg[:2]}[kind]
                    (board.foreign if kind == "long" and len(arg) % 2 else board.sock).sendto(d, board.client_addr)
                    sent_junk += 1
                history.append(valid)
                if not silent:
                    board.sock.sendto(valid, board.client_addr)
            r = await task
            if r.ok:
                n_ok += 1
                assert r.counts.tolist() == board.fake.s.positions[1:7]  # never garbage, never a stale value
            else:
                assert r.error in ("timeout", "malformed") and r.attempts == 2
        # let the last late datagrams land, then a valid read still works (a few tries: a 20 ms timeout on a
        # loaded machine may expire before a valid reply is read)
        await asyncio.sleep(0.05)
        for _ in range(5):
            task = asyncio.ensure_future(client.read_block())
            await board.serve(task)
            r = await task
            n_reads += 1
            if r.ok:
                break
        assert r.ok and r.counts.tolist() == board.fake.s.positions[1:7]
        n_ok += 1
        st_ = client.stats
        d = {k: st_[k] - base[k] for k in st_}
        # every datagram the board sent got counted once: garbage/late as such, the rest accepted by a read
        assert d["received"] == d["foreign"] + d["dropped"] + d["malformed"] + d["stale_tl"] + d["ok_reads"]
        assert d["ok_reads"] == n_ok and d["block_reads"] == n_reads
        assert d["late"] <= d["timeouts"] and d["stale_tl"] >= d["late"]
    finally:
        if client is not None:
            await client.close()
        board.close()


junk = st.tuples(st.sampled_from(("short", "long", "tl", "late")), st.binary(min_size=3, max_size=8))


@settings(derandomize=True, max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=st.lists(st.tuples(st.booleans(), st.lists(junk, max_size=4)), min_size=1, max_size=3))
def test_client_after_timeouts_counts_late_and_garbage_and_recovers(plan):
    asyncio.run(silence_scenario(plan))
