"""The pose recorder: round trip, drop counting with a slow writer, a crash mid-write, damaged files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from stringpose_client.messages import encode_pose_fields
from stringpose_client.recorder import (
    COLUMNS,
    MAGIC,
    Recorder,
    Recording,
    RecordingError,
)

REPO = Path(__file__).resolve().parents[2]


def payload(seq: int, valid: bool = True, flags: int = 0) -> bytes:
    return encode_pose_fields(
        seq, 1_700_000_000_000_000_000 + seq * 1_000_000, 5_000_000_000 + seq * 1_000_000, 49152 * seq,
        [0.1 * seq, -0.2, 0.3], [1.0, 0.0, 0.0, 0.0], [0.001 * seq, 0.0, -0.002], [40.0 + 0.01 * seq] * 6,
        1e-9, 2, valid, flags, "paper-table2",
    )  # fmt: skip


def test_round_trip_every_sample_with_its_timestamps(tmp_path):
    path = tmp_path / "a.sprec"
    rec = Recorder(path, "rigA", subscribe=False, meta={"scan": "s1"})
    seqs = [s for s in range(300) if s not in (100, 101, 102)]  # a gap upstream
    for s in seqs:
        assert rec.feed(payload(s, valid=s % 10 != 0, flags=0 if s % 10 else 1), rx_t_ns=10 * s, rx_mono_ns=20 * s)
    st = rec.close()
    assert st["written"] == len(seqs) and st["dropped"] == 0 and st["received"] == len(seqs)

    r = Recording(path)
    assert r.header["rig"] == "rigA" and r.header["meta"] == {"scan": "s1"}
    got = list(r)
    assert [g.sample.seq for g in got] == seqs
    assert [g.rx_t_ns for g in got] == [10 * s for s in seqs]
    assert [g.rx_mono_ns for g in got] == [20 * s for s in seqs]
    assert got[5].sample.t_ns == 1_700_000_000_000_000_000 + 5_000_000 and got[5].sample.board_ticks == 49152 * 5
    assert r.trailer["written"] == len(seqs) and r.trailer["dropped"] == 0

    cols = r.to_columns()
    assert set(cols) == set(COLUMNS) and all(len(v) == len(seqs) for v in cols.values())
    assert cols["x_mm"][7] == pytest.approx(0.7) and cols["L6_mm"][7] == pytest.approx(40.07)
    valid_cols = r.to_columns(valid_only=True)
    assert len(valid_cols["seq"]) == sum(1 for s in seqs if s % 10) and all(valid_cols["valid"])

    s = r.summary()
    assert s["samples"] == len(seqs) and s["seq_gaps"] == 1 and s["missed_upstream"] == 3
    assert s["complete"] and s["truncated_bytes"] == 0 and s["dropped_by_recorder"] == 0
    assert s["first_seq"] == 0 and s["last_seq"] == 299

    n = r.to_csv(tmp_path / "a.csv")
    lines = (tmp_path / "a.csv").read_text().splitlines()
    assert n == len(seqs) and lines[0].split(",") == list(COLUMNS) and len(lines) == n + 1


def test_numpy_columns_when_asked(tmp_path):
    np = pytest.importorskip("numpy")
    rec = Recorder(tmp_path / "n.sprec", subscribe=False)
    for s in range(10):
        rec.feed(payload(s))
    rec.close()
    cols = Recording(tmp_path / "n.sprec").to_columns(numpy=True)
    assert isinstance(cols["t_ns"], np.ndarray) and cols["t_ns"].dtype == np.int64 and cols["x_mm"].shape == (10,)


class SlowRecorder(Recorder):
    """A writer slower than the producer: the queue fills and samples must be dropped and counted."""

    def _write_sample(self, item):
        time.sleep(0.002)
        super()._write_sample(item)


def test_slow_writer_drops_are_counted_never_silent(tmp_path):
    path = tmp_path / "slow.sprec"
    rec = SlowRecorder(path, subscribe=False, queue_size=8, flush_interval_s=0.01)
    accepted = sum(rec.feed(payload(s)) for s in range(400))
    live = rec.stats
    st = rec.close()
    assert st["dropped"] > 0, "a slow writer with an 8-sample queue must drop"
    assert st["dropped"] + st["written"] == 400 == st["received"]
    assert accepted == st["written"] and live["dropped"] <= st["dropped"]

    r = Recording(path)
    got = [g.sample.seq for g in r]
    assert len(got) == st["written"] and got == sorted(got)
    assert r.trailer["dropped"] == st["dropped"] and r.dropped == st["dropped"]
    assert r.drops, "drops are also written as D frames while recording"
    assert r.drops[-1]["dropped"] <= st["dropped"]
    s = r.summary()
    assert s["dropped_by_recorder"] == st["dropped"]
    # the dropped samples show as seq gaps too (they never reached the file)
    assert s["missed_upstream"] == 400 - len(got) - (got[0] - 0) - (399 - got[-1])


def test_a_torn_last_frame_is_ignored_and_reported(tmp_path):
    path = tmp_path / "t.sprec"
    rec = Recorder(path, subscribe=False)
    for s in range(20):
        rec.feed(payload(s))
    rec.close()
    data = path.read_bytes()
    full = list(Recording(path))
    assert len(full) == 20
    # cut inside every byte of the trailer and of the last sample frame: never an error, never a wrong sample
    trailer_len = len(data) - _offset_of_last_frame(data)
    boundaries = _frame_offsets(data)
    for cut in range(1, trailer_len + 400):
        p = tmp_path / f"cut{cut}.sprec"
        p.write_bytes(data[: len(data) - cut])
        r = Recording(p)
        got = list(r)
        assert [g.sample for g in got] == [f.sample for f in full[: len(got)]]
        assert len(got) >= 18
        at_boundary = len(data) - cut in boundaries
        assert r.trailer is None and (r.truncated_bytes > 0) != at_boundary
        assert not r.summary()["complete"]
    # zeros after a crash (preallocated blocks) are a torn tail too
    p = tmp_path / "zeros.sprec"
    p.write_bytes(data[: _offset_of_last_frame(data)] + b"\0" * 4096)
    r = Recording(p)
    assert len(list(r)) == 20 and r.truncated_bytes == 4096


def _frame_offsets(data: bytes) -> set[int]:
    off = len(MAGIC)
    out = {off}
    while off < len(data):
        off += 8 + int.from_bytes(data[off : off + 4], "big")
        out.add(off)
    return out


def _offset_of_last_frame(data: bytes) -> int:
    return sorted(_frame_offsets(data))[-2]


def test_damage_in_the_middle_is_an_error_with_the_offset(tmp_path):
    path = tmp_path / "d.sprec"
    rec = Recorder(path, subscribe=False)
    for s in range(20):
        rec.feed(payload(s))
    rec.close()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="fails its CRC"):
        list(Recording(path))
    (tmp_path / "x.sprec").write_bytes(b"not a recording at all")
    with pytest.raises(RecordingError, match="not a stringpose recording"):
        Recording(tmp_path / "x.sprec")


def test_never_overwrites(tmp_path):
    path = tmp_path / "o.sprec"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="never overwritten"):
        Recorder(path, subscribe=False)
    assert path.read_bytes() == b"precious"


def test_feed_after_close_is_refused(tmp_path):
    rec = Recorder(tmp_path / "c.sprec", subscribe=False)
    rec.feed(payload(1))
    rec.close()
    assert rec.feed(payload(2)) is False
    assert rec.close()["written"] == 1  # idempotent


WRITER = textwrap.dedent(
    """
    import sys, time
    from stringpose_client.messages import encode_pose_fields
    from stringpose_client.recorder import Recorder
    rec = Recorder(sys.argv[1], subscribe=False, flush_interval_s=0.01)
    seq = 0
    while True:
        for _ in range(50):
            rec.feed(encode_pose_fields(seq, seq, seq, seq, [0.0] * 3, [1.0, 0, 0, 0], [0.0] * 3, [40.0] * 6,
                                        0.0, 1, True, 0, "c"))
            seq += 1
        if seq == 1000:
            print("WRITING", flush=True)
        time.sleep(0.001)
    """
)


def test_survives_kill_9_mid_write(tmp_path):
    path = tmp_path / "k.sprec"
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert p.stdout.readline().strip() == "WRITING"
        time.sleep(0.3)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
    r = Recording(path)
    seqs = [g.sample.seq for g in r]
    assert len(seqs) > 500 and seqs == list(range(len(seqs)))  # a prefix, in order, nothing invented
    assert r.trailer is None and not r.summary()["complete"]
