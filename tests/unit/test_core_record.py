"""tests/support/core_record.py: a window read back from the core's pose history (the core's own answer, through a
session that loses replies), and the invalid samples counted by their flags."""

from __future__ import annotations

from types import SimpleNamespace

from stringpose.core.history import HistoryServer, PoseHistory
from stringpose_client.messages import Flags, PoseSample, encode_pose
from tests.support.core_record import InvalidReasons, fetch_history

KEY = "stringpose/rig1/pose/history"


def _sample(seq: int, flags: int = 0) -> PoseSample:
    return PoseSample(seq=seq, t_ns=seq, t_mono_ns=seq * 1_000_000, board_ticks=seq, pos_mm=[0.0, 0.0, 0.0],
                      quat_wxyz=[1.0, 0.0, 0.0, 0.0], euler_zyx_rad=[0.0, 0.0, 0.0], lengths_mm=[40.0] * 6,
                      residual_mm=0.0, iterations=1, valid=flags == 0, flags=flags, calibration="truth")  # fmt: skip


class _Query:
    def __init__(self) -> None:
        self.bodies: list[bytes] = []

    def reply(self, key, body, **_kw) -> None:
        self.bodies.append(body)

    def reply_err(self, body) -> None:
        raise AssertionError(f"the history refused the query: {body!r}")


class _Session:
    """Answers history queries from the core's own server; the first ``lose`` replies of each query are lost."""

    def __init__(self, server: HistoryServer, lose: int = 0) -> None:
        self.server, self.lose, self.asked = server, lose, []

    def get(self, key, payload, consolidation=None, timeout=None):
        assert key == KEY
        q = _Query()
        self.server._answer(q, payload)
        self.asked.append(len(q.bodies))
        kept = q.bodies[self.lose :]
        self.lose = 0
        return [SimpleNamespace(ok=SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda b=b: b))) for b in kept]


def _history(published: list[int], capacity: int = 10_000) -> HistoryServer:
    h = PoseHistory(capacity)
    for seq in published:
        h.record(seq, encode_pose(_sample(seq, Flags.AFTER_GAP if seq % 7 == 0 else 0)))
    return HistoryServer(h, KEY)


def test_every_tick_of_the_window_is_published_or_skipped_and_lost_replies_are_asked_again():
    skipped = {13, 14, 250, 251, 252}
    published = [s for s in range(1, 400) if s not in skipped]
    session = _Session(_history(published), lose=2)  # the first two chunks of the first query never arrive
    rec = fetch_history(session, KEY, 5, 390)
    assert rec.ticks == 386
    assert [s.seq for s in rec.samples] == [s for s in published if 5 <= s <= 390]
    assert rec.skipped == {13, 14, 250, 251, 252}
    assert rec.missing == []
    assert len(session.asked) == 2  # the holes asked for again


def test_seqs_the_core_no_longer_keeps_are_reported_missing_never_dropped():
    session = _Session(_history(list(range(1, 301)), capacity=100))  # seqs 201..300 kept
    rec = fetch_history(session, KEY, 150, 300, attempts=2)
    assert [s.seq for s in rec.samples] == list(range(201, 301))
    assert rec.missing == list(range(150, 201))
    assert not rec.skipped


def test_invalid_samples_by_their_invalidating_flags():
    samples = [_sample(1), _sample(2, Flags.AFTER_GAP), _sample(3, Flags.BOARD_TIMEOUT | Flags.LATE),
               _sample(4, Flags.AFTER_GAP)]  # fmt: skip
    r = InvalidReasons(samples).as_dict()
    assert r["invalid"] == 3
    assert r["by_flag"] == {"AFTER_GAP": 2, "BOARD_TIMEOUT": 1}  # LATE is not invalidating
    assert r["by_combination"] == {"AFTER_GAP": 2, "BOARD_TIMEOUT": 1}
