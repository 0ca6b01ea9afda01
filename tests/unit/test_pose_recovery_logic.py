"""Ordering and recovery logic without processes: SeqJudge, Recovery against a fake history (the core's own
PoseHistory ring behind a fake Zenoh session), PoseHistory itself, and PoseSubscriber's live path fed directly
(a recovered or old sample never becomes latest, never fresh)."""

from __future__ import annotations

import threading
import time

import msgpack
import pytest

from stringpose.core.history import CHUNK, PoseHistory
from stringpose_client.messages import Keys, decode_pose, encode_map, encode_pose_fields
from stringpose_client.recovery import FIRST, GAP, NEXT, OLD, RESTART, Lost, Recovery, SeqJudge, _holes, _merge
from stringpose_client.subscriber import PoseSubscriber


def payload(seq: int, t_ns: int | None = None, t_mono_ns: int | None = None, valid: bool = True) -> bytes:
    t_ns = 1_700_000_000_000_000_000 + seq * 1_000_000 if t_ns is None else t_ns
    t_mono_ns = 5_000_000_000 + seq * 1_000_000 if t_mono_ns is None else t_mono_ns
    return encode_pose_fields(seq, t_ns, t_mono_ns, seq, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                              [40.0] * 6, 1e-4, 1, valid, 0, "cal")  # fmt: skip


# ------------------------------------------------------------------------------------------------ SeqJudge
def test_judge_accepts_only_newer_samples_of_one_core():
    j = SeqJudge()
    assert j.judge(10, 100, 1000) == FIRST
    assert j.judge(11, 101, 1001) == NEXT
    assert j.judge(15, 105, 1005) == GAP
    assert j.judge(12, 102, 1002) == OLD  # out of order (e.g. a late arrival): rejected
    assert j.judge(15, 105, 1005) == OLD  # duplicate
    assert j.judge(16, 104, 1000) == OLD  # higher seq but older in both clocks: not believed
    assert j.last_seq == 15 and j.last_t_mono_ns == 1005  # rejected ones changed nothing
    assert j.judge(16, 106, 1006) == NEXT


def test_judge_takes_a_restarted_core_by_its_later_wall_clock():
    j = SeqJudge()
    j.judge(5000, 100, 1000)
    assert j.judge(0, 200, 2000) == RESTART  # seq back to 0, wall clock forward: a new core run
    assert j.last_seq == 0
    assert j.judge(1, 201, 2001) == NEXT
    # another host's core: its monotonic clock is unrelated (lower), the wall clock is later
    assert j.judge(7, 300, 50) == RESTART
    assert j.judge(3, 250, 3000) == OLD  # an old one of the previous run


def test_judge_never_goes_back_in_seq_or_time_property():
    """A seeded random mix of fresh, duplicate, late and reordered arrivals: the accepted stream is increasing."""
    import random

    rnd = random.Random(7)
    arrivals = []
    for q in range(2000):
        arrivals.append(q)
        if rnd.random() < 0.1:
            arrivals.append(rnd.randint(max(0, q - 50), q))  # a duplicate or a late one
    rnd.shuffle(arrivals[500:600])  # a reordered stretch
    j = SeqJudge()
    accepted = [q for q in arrivals if j.judge(q, 10_000 + q, 20_000 + q) != OLD]
    assert all(b > a for a, b in zip(accepted, accepted[1:], strict=False))
    assert accepted[-1] == 1999


# ------------------------------------------------------------------------------------------------ PoseHistory
def test_history_ring_returns_kept_samples_and_says_which_ticks_were_skipped():
    h = PoseHistory(100)
    published = [q for q in range(0, 250) if q % 7 != 3]  # every 7th tick skipped by the core
    for q in published:
        h.record(q, payload(q))
    samples, skipped, first_retained, last = h.lookup(120, 260)
    assert last == 249 and first_retained == 150
    got = [decode_pose(p).seq for p in samples]
    # everything of the window, in order; older ones only where no newer tick overwrote their slot (e.g. 120:
    # 220 was skipped) -- a payload is only ever given for its own seq
    assert [q for q in got if q >= 150] == [q for q in published if 150 <= q <= 249]
    assert got == sorted(got) and set(got) <= set(published) and 120 in got and 121 not in got
    assert skipped == [q for q in range(150, 250) if q % 7 == 3]  # 120..149 overwritten: neither kept nor skipped
    assert h.lookup(300, 310) == ([], [], 150, 249)  # not published yet: nothing


def test_history_rejects_a_nonpositive_capacity():
    with pytest.raises(ValueError, match="capacity"):
        PoseHistory(0)


# ------------------------------------------------------------------------------------------------ Recovery
class _Reply:
    def __init__(self, body: bytes, ok: bool = True) -> None:
        self.ok = _Payload(body) if ok else None
        self.err = None if ok else _Payload(body)


class _Payload:
    def __init__(self, body: bytes) -> None:
        self.payload = self

        self._b = body

    def to_bytes(self) -> bytes:
        return self._b


class FakeHistorySession:
    """Answers ``get`` the way the core's HistoryServer does, from a PoseHistory; can drop chunks, be silent, or
    hold every answer until ``gate`` is set (a slow core)."""

    def __init__(self, history: PoseHistory | None, drop_chunks: int = 0,
                 gate: threading.Event | None = None) -> None:
        self.history = history
        self.drop_chunks = drop_chunks  # the first N chunk replies are "lost on the way"
        self.gate = gate
        self.queries: list[tuple[int, int]] = []

    def get(self, key, payload=None, consolidation=None, timeout=None):
        if self.gate is not None:
            self.gate.wait(5)
        m = msgpack.unpackb(payload)
        first, last = m["from"], m["to"]
        self.queries.append((first, last))
        if self.history is None:
            return []
        out = []
        for a in range(first, last + 1, CHUNK):
            b = min(last, a + CHUNK - 1)
            samples, skipped, fr, ls = self.history.lookup(a, b)
            if self.drop_chunks > 0:
                self.drop_chunks -= 1
                continue
            out.append(_Reply(msgpack.packb({"v": 1, "ok": True, "from": a, "to": b, "samples": samples,
                                             "skipped": skipped, "first_retained": fr, "last": ls,
                                             "capacity": self.history.capacity})))  # fmt: skip
        return out


def make_recovery(session, **kw):
    got: list[int] = []
    lost: list[Lost] = []
    rec = Recovery(session, Keys("t").pose_history, lambda p, s: got.append(s.seq), lost.append, delay_s=0.0, **kw)
    return rec, got, lost


def filled_history(n: int, capacity: int = 10_000, skip=lambda q: False) -> PoseHistory:
    h = PoseHistory(capacity)
    for q in range(n):
        if not skip(q):
            h.record(q, payload(q))
    return h


def test_recovery_delivers_each_missing_seq_once_and_counts_skipped_ticks():
    h = filled_history(1000, skip=lambda q: q in (505, 506))
    rec, got, lost = make_recovery(FakeHistorySession(h))
    try:
        rec.missing(500, 520)
        rec.missing(530, 531)  # close to the first: one query for both
        assert rec.wait_idle(5)
        assert sorted(got) == [q for q in range(500, 521) if q not in (505, 506)] + [530, 531]
        assert len(got) == len(set(got))
        st = rec.stats
        assert st["recovered"] == 21 and st["skipped"] == 2 and st["lost"] == 0 and not lost
        assert rec.pending == 0
    finally:
        rec.close()


def test_recovery_counts_what_the_core_no_longer_keeps_as_lost():
    h = filled_history(1000, capacity=100)  # keeps 900..999
    rec, got, lost = make_recovery(FakeHistorySession(h))
    try:
        rec.missing(850, 920)
        assert rec.wait_idle(5)
        assert sorted(got) == list(range(900, 921))
        assert rec.stats["lost"] == 50 and lost == [Lost(850, 899, 50, "no longer kept by the core")]
    finally:
        rec.close()


def test_recovery_without_any_history_reply_reports_everything_lost_never_skipped():
    rec, got, lost = make_recovery(FakeHistorySession(None), attempts=2)
    try:
        rec.missing(10, 19)
        assert rec.wait_idle(5)
        assert not got and rec.stats["lost"] == 10 and rec.stats["skipped"] == 0
        assert len(lost) == 1 and lost[0].count == 10 and lost[0].reason.startswith("no history reply")
    finally:
        rec.close()


def test_a_silent_history_is_not_asked_again_during_the_backoff():
    sess = FakeHistorySession(None)
    rec, got, lost = make_recovery(sess, backoff_s=60.0)
    try:
        rec.missing(10, 19)
        assert rec.wait_idle(5)
        rec.missing(30, 31)
        assert rec.wait_idle(5)
        assert len(sess.queries) == 1  # the second gap was not asked for: reported lost at once
        assert rec.stats["lost"] == 12 and "not asked again" in lost[-1].reason
    finally:
        rec.close()


def test_recovery_asks_again_for_chunks_lost_on_the_way():
    h = filled_history(2000)
    sess = FakeHistorySession(h, drop_chunks=1)
    rec, got, lost = make_recovery(sess)
    try:
        rec.missing(1000, 1000 + 2 * CHUNK - 1)
        assert rec.wait_idle(5)
        assert sorted(got) == list(range(1000, 1000 + 2 * CHUNK)) and not lost
        assert sess.queries[1] == (1000, 1000 + CHUNK - 1)  # only the hole was asked again
    finally:
        rec.close()


def test_a_late_live_arrival_fills_its_gap_once_and_a_duplicate_is_only_counted():
    gate = threading.Event()
    rec, got, lost = make_recovery(FakeHistorySession(filled_history(100), gate=gate))
    try:
        rec.missing(40, 44)
        s42 = decode_pose(payload(42))
        assert rec.late(payload(42), s42) is True  # arrived late on its own: delivered (as recovered)
        assert rec.late(payload(42), s42) is False  # and not twice
        gate.set()
        assert rec.wait_idle(5)
        assert sorted(got) == [40, 41, 42, 43, 44] and got.count(42) == 1
        assert rec.stats["duplicates"] == 1
    finally:
        gate.set()
        rec.close()


def test_reset_on_a_core_restart_reports_pending_gaps_lost():
    gate = threading.Event()
    rec, got, lost = make_recovery(FakeHistorySession(filled_history(100), gate=gate))
    try:
        rec.missing(10, 12)
        time.sleep(0.05)
        rec.reset("core restarted")
        gate.set()
        assert rec.wait_idle(5)
        assert not got  # the old run's answer is ignored
        assert lost == [Lost(10, 12, 3, "core restarted")] and rec.stats["lost"] == 3
    finally:
        gate.set()
        rec.close()


def test_a_huge_gap_is_asked_only_for_its_newest_part():
    rec, got, lost = make_recovery(FakeHistorySession(filled_history(50_000, capacity=50_000)), max_gap=1000)
    try:
        rec.missing(0, 29_999)
        assert rec.wait_idle(10)
        assert sorted(got) == list(range(29_000, 30_000))
        assert lost[0] == Lost(0, 28_999, 29_000, "gap longer than 1000 samples: not asked for")
    finally:
        rec.close()


def test_merge_and_holes():
    assert _merge([(10, 12, 0), (14, 20, 0), (200, 201, 0), (5, 6, 1)]) == [(10, 20, 0), (200, 201, 0), (5, 6, 1)]
    assert _holes(0, 9, [(2, 3), (6, 7)]) == [(0, 1), (4, 5), (8, 9)]
    assert _holes(0, 9, [(0, 9)]) == [] and _holes(0, 9, []) == [(0, 9)]


# ------------------------------------------------------------------------------------------------ PoseSubscriber
class _Z:
    def __init__(self, body: bytes) -> None:
        self.payload = _Payload(body)


class _NullSession:
    def declare_subscriber(self, *a, **kw):
        return self

    def liveliness(self):
        return self

    def undeclare(self):
        pass

    def get(self, *a, **kw):  # no history: gaps are reported lost
        return []


def test_subscriber_latest_never_goes_back_and_recovered_samples_are_never_fresh():
    recovered: list[int] = []
    lost: list[Lost] = []
    live: list[int] = []
    sub = PoseSubscriber("t", session=_NullSession(), stale_after_ms=10_000, on_sample=lambda s: live.append(s.seq),
                         on_recovered=lambda s: recovered.append(s.seq), on_lost=lost.append)  # fmt: skip
    try:
        for q in (1, 2, 3, 7, 8):
            sub._on_pose(_Z(payload(q)))
        assert sub.latest().seq == 8 and sub.latest_valid().seq == 8
        sub._on_pose(_Z(payload(5)))  # arrives late (after 8): not latest, not on_sample
        sub._on_pose(_Z(payload(8)))  # a duplicate
        assert sub.latest().seq == 8 and live == [1, 2, 3, 7, 8]
        assert sub.wait_recovered(5)
        st = sub.stats
        assert st["out_of_order"] == 2 and st["seq_gaps"] == 1 and st["missed"] == 3
        # 5 arrived on its own while missing: given to on_recovered (late), 4 and 6 could not be fetched: lost
        assert recovered == [5] and st["recovered"] == 1 and st["lost"] == 2
        assert sorted(q for ev in lost for q in range(ev.first_seq, ev.last_seq + 1)) == [4, 6]
        # a restarted core (seq back to 0, later wall clock) is accepted as the new latest
        sub._on_pose(_Z(payload(0, t_ns=1_800_000_000_000_000_000, t_mono_ns=9_000_000_000)))
        assert sub.latest().seq == 0 and sub.stats["restarts"] == 1
    finally:
        sub.close()


def test_subscriber_without_recovery_keeps_its_old_behaviour_for_gaps():
    sub = PoseSubscriber("t", session=_NullSession(), stale_after_ms=10_000)
    try:
        for q in (1, 2, 6):
            sub._on_pose(_Z(payload(q)))
        st = sub.stats
        assert st["seq_gaps"] == 1 and st["missed"] == 3 and "recovered" not in st
        assert sub.wait_recovered(0.1) is False
    finally:
        sub.close()


def test_history_query_payload_is_a_msgpack_map():
    assert msgpack.unpackb(encode_map({"from": 1, "to": 2})) == {"v": 1, "from": 1, "to": 2}
