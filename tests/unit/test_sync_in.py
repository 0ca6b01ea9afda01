"""Sync in (the scanner's TTL into a board input, for the clock sync): the core's edge detector on the blocks'
DIGIN words, the recorded edges, the fit of the board's edge times against the scanner's own log of the TTL edges
it drove, and `stringpose sync --wiring in`."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest

from stringpose.cli import main as cli
from stringpose.emulator.scanner import EmulatedScanner, ScannerModel, simulate_sync_in, write_tags_csv
from stringpose.export.samples import read_samples
from stringpose.sync.code import BOARD_TICKS_PER_S, SyncCode
from stringpose.sync.match import SyncError
from stringpose.sync.recording_fit import fit_sync_in, to_mapping
from stringpose.sync.sync_in import EdgeDetector, check_line, rising_edge_times
from stringpose_client.messages import (
    DecodeError,
    SyncInEdge,
    SyncOutWrite,
    decode_sync_in_edge,
    encode_sync_in_edge,
    encode_sync_out_write,
)
from stringpose_client.recorder import Recorder
from stringpose_client.recording import Recording
from stringpose_client.recording_format import T_SYNC_IN, T_SYNC_OUT
from tests.support.recordings import write_recording


class _Blk:
    def __init__(self, ok, word, bt):
        self.ok, self.digital_word, self.board_ticks = ok, word, bt


def _detect(line, reads):
    """reads: (seq, ok, word, board_ticks) -> the edges the detector reported."""
    got = []
    det = EdgeDetector(line, lambda *e: got.append(e))
    for seq, ok, word, bt in reads:
        det.after_block(_Blk(ok, word, bt), seq)
    return got


def test_edges_of_the_configured_input_only_with_their_read_interval():
    P = 49_152
    # line 2; other home inputs, limit bits and the outputs' bits (12-15) toggle too and must be ignored
    reads = [
        (1, True, 0b0000, 1 * P),  # first read: the level, no edge
        (2, True, 0b0001, 2 * P),
        (3, True, 0b0100 | 0xF000, 3 * P),  # rising on line 2
        (4, True, 0b0110, 4 * P),
        (5, True, 0b0010 | 0x30, 5 * P),  # falling
    ]
    assert _detect(2, reads) == [(1, 3, 3 * P, 2 * P, True), (2, 5, 5 * P, 4 * P, False)]


def test_a_failed_read_between_makes_the_interval_unknown_and_missed_ticks_widen_it():
    P = 49_152
    reads = [
        (1, True, 0, P),
        (2, False, 0, P),  # failed: the level before the next edge is not known for this read
        (3, True, 1, 3 * P),  # edge: interval unknown (prev 0)
        (4, True, 1, 4 * P),
        # ticks 5, 6 skipped by the pacer (no read made): the board's previous read is seq 4's
        (7, True, 0, 7 * P),
    ]
    assert _detect(0, reads) == [(1, 3, 3 * P, 0, True), (2, 7, 7 * P, 4 * P, False)]


def test_board_ticks_past_32_bits_do_not_wrap():
    # board_ticks are the core's int64 sum of 32-bit block timestamps: an edge after 2^32 ticks (87 s) is plain
    base = 2**32 - 10_000
    reads = [(1, True, 0, base), (2, True, 1, base + 49_152), (3, True, 0, base + 2 * 49_152)]
    got = _detect(0, reads)
    assert got[0] == (1, 2, base + 49_152, base, True) and got[1][2] - got[1][3] == 49_152
    et = rising_edge_times(*zip(*[(n, s, b, p, lv) for n, s, b, p, lv in got], strict=True),
                           [1, 2, 3], [r[3] for r in reads], [True] * 3)  # fmt: skip
    assert et.ticks.tolist() == [base + 49_152 / 2] and et.half_width_ticks.tolist() == [49_152 / 2]


def test_recorded_edges_left_out_when_their_sample_is_missing_failed_or_inconsistent():
    seq = np.arange(1, 11)
    bt = seq * 1000
    ok = np.ones(10, bool)
    ok[5] = False  # seq 6
    n = [1, 2, 3, 4, 5, 7]  # edge 6 lost on the way
    eseq = [2, 4, 6, 8, 9, 12]  # 6: a failed read; 12: not in the recording
    ebt = [2000, 4000, 6000, 8000, 9001, 12000]  # 9001: not its sample's board time
    prev = [1000, 3000, 5000, 0, 8000, 11000]  # edge 4: interval unknown
    lev = [True, False, True, True, True, True]
    et = rising_edge_times(n, eseq, ebt, prev, lev, seq, bt, ok)
    assert et.ticks.tolist() == [1500.0] and et.sample_index.tolist() == [1]
    assert (et.edges, et.unusable, et.lost) == (5, 4, 1)


def test_the_wire_message_round_trips_and_bad_ones_are_refused():
    e = SyncInEdge(n=3, seq=1234, board_ticks=5_000_000, prev_board_ticks=4_950_848, level=True, line=1)
    assert decode_sync_in_edge(encode_sync_in_edge(e)) == e
    m = msgpack.unpackb(encode_sync_in_edge(e))
    m["prev_board_ticks"] = 6_000_000  # after its own read
    with pytest.raises(DecodeError):
        decode_sync_in_edge(msgpack.packb(m))
    del m["line"]
    with pytest.raises(DecodeError):
        decode_sync_in_edge(msgpack.packb(m))


def _errors(sim, model, fit, et):
    m = to_mapping(fit, recording="x", recording_created_t_ns=0, code=None, wiring="in")
    est = m.scanner_ms(sim.board_ticks, sim.seq)
    timed = sim.ok & np.isfinite(est)
    truth = model.scanner_s(sim.true_board_ticks / BOARD_TICKS_PER_S) * 1e3
    return np.abs(est[timed] - truth[timed]) * 1e3, timed


@pytest.mark.parametrize("read_failure", [0.0, 0.001])
def test_fit_from_input_edges_with_losses_and_extras_meets_the_target(read_failure):
    model = ScannerModel(offset_s=-6.5, drift_ppm=100.0, seed=3)
    sim = simulate_sync_in(120, model, edge_loss=0.02, glitch_hz=0.5, read_failure=read_failure, seed=4)
    assert sim.edges_lost > 0 and sim.glitches > 0
    fit, et = fit_sync_in(sim.seq, sim.board_ticks, sim.ok, sim.t_mono_ns, sim.edges, sim.scanner_edges_ms)
    # 120 s of edges quantised to the reads; with failed reads each stretch's offset is its own
    assert abs(fit.result.drift_ppm - 100.0) < (1.0 if read_failure == 0 else 5.0)
    assert 0 < et.lost <= sim.edges_lost  # (a lost last edge is no gap in n)
    # the scanner's log holds every edge it drove; the board's lost ones are tags without a pair
    assert fit.result.n_matched >= 0.9 * len(sim.scanner_edges_ms) * (1 - 0.02) - 20
    err_us, timed = _errors(sim, model, fit, et)
    assert timed.mean() > 0.8
    assert err_us.max() <= 500.0  # the target, on every sample with a scanner time
    if read_failure == 0:
        assert np.median(err_us) <= 50.0


def test_no_match_is_an_error():
    model = ScannerModel(offset_s=-2.0, drift_ppm=50.0, seed=5)
    sim = simulate_sync_in(30, model, seed=6)
    other = EmulatedScanner(ScannerModel(offset_s=-2.0, ttl_code=SyncCode(seed=99))).ttl_rising_scanner_ms(30)
    with pytest.raises(SyncError):
        fit_sync_in(sim.seq, sim.board_ticks, sim.ok, sim.t_mono_ns, sim.edges, other)
    periodic = np.arange(100.0, 30_000.0, 40.0)  # a frame TTL: every 40 ms
    with pytest.raises(SyncError, match="two offsets|not found"):
        fit_sync_in(sim.seq, sim.board_ticks, sim.ok, sim.t_mono_ns, sim.edges, periodic)
    empty = {k: v[:0] for k, v in sim.edges.items()}
    with pytest.raises(SyncError, match="no usable sync-in edge"):
        fit_sync_in(sim.seq, sim.board_ticks, sim.ok, sim.t_mono_ns, empty, sim.scanner_edges_ms)
    with pytest.raises(SyncError, match="line"):
        check_line(sim.edges["line"], 3)


def test_the_recorder_stores_edges_and_both_readers_read_them(tmp_path):
    path = tmp_path / "r.sprec"
    rec = Recorder(path, subscribe=False)
    e = SyncInEdge(n=1, seq=10, board_ticks=500_000, prev_board_ticks=450_848, level=True, line=0)
    assert rec.feed_sync_in(encode_sync_in_edge(e))
    rec.feed_sync_in(b"\x01garbage")
    w = SyncOutWrite(n=4, seq=11, board_ticks=549_152, delay_ns=61_000, level=False, line=1)
    assert rec.feed_sync_in(encode_sync_out_write(w), kind=T_SYNC_OUT)
    st = rec.close()
    assert st["sync_in_edges"] == 2 and st["sync_out_writes"] == 1
    r = Recording(path)
    list(r)
    assert r.sync_in_edges == [e] and r.decode_errors == 1 and r.trailer["sync_in_edges"] == 2
    assert r.sync_out_writes == [w] and r.trailer["sync_out_writes"] == 1
    samples, rep = read_samples(path)
    assert rep.damaged == [] and rep.sync_in_edges == 1 and rep.sync_in_decode_errors == 1
    assert samples.sync_in["board_ticks"].tolist() == [500_000] and samples.sync_in["level"].tolist() == [True]
    assert rep.sync_out_writes == 1 and samples.sync_out["delay_ns"].tolist() == [61_000]


def _edge_frames(sim):
    out = []
    cols = sim.edges
    for i in range(len(cols["n"])):
        e = SyncInEdge(*(int(cols[k][i]) for k in ("n", "seq", "board_ticks", "prev_board_ticks")),
                       level=bool(cols["level"][i]), line=int(cols["line"][i]))  # fmt: skip
        out.append((T_SYNC_IN, msgpack.packb([0, 0, encode_sync_in_edge(e)], use_bin_type=True)))
    return tuple(out)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("syncin")
    model = ScannerModel(offset_s=-3.0, drift_ppm=100.0, seed=8)
    sim = simulate_sync_in(40, model, line=2, edge_loss=0.02, glitch_hz=0.3, seed=9)
    rec = d / "r.sprec"
    write_recording(rec, len(sim.seq), board_ticks=sim.board_ticks, first_board_ticks=int(sim.board_ticks[0]),
                    frames=_edge_frames(sim))  # fmt: skip
    cfg = d / "rig.yaml"
    cfg.write_text("core:\n  sync_in: {enabled: true, line: 2}\n")
    return d, rec, cfg, model, sim


def test_stringpose_sync_wiring_in_writes_the_mapping_on_the_scanner_clock(recorded, capsys):
    d, rec, cfg, model, sim = recorded
    ttl = write_tags_csv(d / "ttl.csv", sim.scanner_edges_ms)
    assert cli(["sync", str(rec), "--wiring", "in", "--tags", str(ttl), "--config", str(cfg)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["wiring"] == "in" and rep["line"] == 2 and abs(rep["drift_ppm"] - 100) < 3
    assert rep["sync_in_edges_lost"] > 0 and 450 < rep["edge_half_width_us"] < 560
    from stringpose.sync.mapping import read_mapping

    m = read_mapping(d / "r.sprec.sync.json")
    est = m.scanner_ms(sim.board_ticks, sim.seq)
    truth = model.scanner_s(sim.true_board_ticks / BOARD_TICKS_PER_S) * 1e3
    assert np.nanmax(np.abs(est - truth)) <= 0.5


def test_stringpose_sync_wiring_in_refuses_and_writes_nothing(recorded, tmp_path, capsys):
    d, rec, cfg, model, sim = recorded
    rng = np.random.default_rng(2)
    bad = write_tags_csv(tmp_path / "bad.csv", np.sort(rng.uniform(0, 40e3, 900)))
    out = tmp_path / "m.json"
    assert cli(["sync", str(rec), "--wiring", "in", "--tags", str(bad), "--config", str(cfg), "-o", str(out)]) == 3
    assert "no mapping written" in capsys.readouterr().err and not out.exists()
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("core:\n  sync_in: {enabled: true, line: 1}\n")
    ttl = write_tags_csv(tmp_path / "ttl.csv", sim.scanner_edges_ms)
    assert cli(["sync", str(rec), "--wiring", "in", "--tags", str(ttl), "--config", str(wrong), "-o", str(out)]) == 3
    assert "line 1" in capsys.readouterr().err and not out.exists()


def test_sync_out_late_writes_need_their_recorded_delay():
    """A write the core sends late (held up between its read and its write on a loaded host) reaches the board
    late: replaying the schedule dates it at the read; the recorded write (SyncOutWrite) carries the delay."""
    from stringpose.emulator.scanner import simulate_sync_out
    from stringpose.sync.recording_fit import fit_sync_out

    model = ScannerModel(offset_s=-4.0, drift_ppm=100.0, tag_loss=0.02, seed=11)
    code = SyncCode()
    sim = simulate_sync_out(120, model, code, late_writes=0.15, late_ms=(0.6, 5.0), seed=12)
    truth = model.scanner_s(sim.true_board_ticks / BOARD_TICKS_PER_S) * 1e3

    def err_us(fit):
        m = to_mapping(fit, recording="x", recording_created_t_ns=0, code=code)
        est = m.scanner_ms(sim.board_ticks, sim.seq)
        return np.abs(est - truth)[np.isfinite(est)] * 1e3

    with_records = fit_sync_out(sim.seq, sim.board_ticks, sim.ok, code, sim.tags_ms, sim.t_mono_ns,
                                writes=sim.writes)  # fmt: skip
    recorded = err_us(with_records)
    assert recorded.max() <= 100.0 and with_records.result.residual_max_us < 200.0
    replayed = fit_sync_out(sim.seq, sim.board_ticks, sim.ok, code, sim.tags_ms, sim.t_mono_ns)
    # the replay dates every edge at its read: the late ones show in its residuals and pull the map off
    assert replayed.result.residual_max_us > 500.0 and err_us(replayed).max() > 2 * recorded.max()
