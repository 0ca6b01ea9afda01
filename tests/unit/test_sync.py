"""Clock sync with a PET scanner: the code, the schedule rule, matching and the offset+drift fit on synthetic tags, and
the sync error over an emulated 10-minute recording (simulated clock: the emulated scanner, no processes)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from stringpose.emulator.scanner import EmulatedScanner, ScannerModel, simulate_sync_out, write_tags_csv
from stringpose.sync.code import BOARD_TICKS_PER_S, SyncCode
from stringpose.sync.edges import SyncOutSchedule, sync_out_rising_ticks
from stringpose.sync.mapping import MappingError, SyncMapping, read_mapping, sidecar_path, write_mapping
from stringpose.sync.match import SyncError, match_edges
from stringpose.sync.recording_fit import fit_sync_out, to_mapping
from stringpose.sync.tags import read_tags_ms

CODE = SyncCode()


def _synthetic(duration_s=120.0, offset_s=23.4, drift_ppm=80.0, loss=0.0, extra_hz=0.0, jitter_us=30.0, seed=3):
    rng = np.random.default_rng(seed)
    edges = CODE.rising_ticks(int(duration_s * BOARD_TICKS_PER_S)) / BOARD_TICKS_PER_S
    tags = offset_s + (1 + drift_ppm * 1e-6) * edges + rng.normal(0, jitter_us * 1e-6, len(edges))
    tags = tags[rng.random(len(tags)) >= loss]
    if extra_hz:
        tags = np.sort(np.concatenate((tags, rng.uniform(tags[0], tags[-1], int(extra_hz * duration_s)))))
    return edges, tags


def test_code_is_deterministic_and_chunk_independent():
    a = CODE.rising_ticks(60 * BOARD_TICKS_PER_S)
    b = [t for t, level in itertools.islice(CODE.edges(), 2 * len(a)) if level]
    assert np.array_equal(a, np.asarray(b))
    assert not np.array_equal(a, SyncCode(seed=18).rising_ticks(60 * BOARD_TICKS_PER_S)[: len(a)])
    gaps_ms = np.diff(a) / 49_152
    assert (
        gaps_ms.min() >= CODE.unit_ms * CODE.min_units - 1e-6 and gaps_ms.max() <= CODE.unit_ms * CODE.max_units + 1e-6
    )


def test_code_rejects_bad_parameters():
    with pytest.raises(ValueError):
        SyncCode(pulse_ms=50.0)
    with pytest.raises(ValueError):
        SyncCode(min_units=5, max_units=5)


def test_schedule_writes_each_edge_once_and_skips_a_pulse_missed_whole():
    s = SyncOutSchedule(CODE)
    rise, fall = CODE.rising_ticks(BOARD_TICKS_PER_S)[0], CODE.rising_ticks(BOARD_TICKS_PER_S)[0] + 5 * 49_152
    assert s.on_block(rise - 1) is None
    assert s.on_block(rise) is True
    assert s.on_block(rise + 1) is None
    assert s.on_block(fall) is False
    # an outage over a whole pulse: neither edge written (the sync replay leaves that edge out too)
    nxt = CODE.rising_ticks(2 * BOARD_TICKS_PER_S)[1]
    assert s.on_block(nxt + 6 * 49_152) is None


@pytest.mark.parametrize("drift_ppm", [-150.0, 0.0, 100.0, 300.0])
def test_fit_recovers_offset_and_drift(drift_ppm):
    edges, tags = _synthetic(drift_ppm=drift_ppm)
    r = match_edges(edges, tags)
    assert r.n_matched == len(tags)
    assert abs(r.drift_ppm - drift_ppm) < 2.0
    truth = 23.4 + (1 + drift_ppm * 1e-6) * edges
    assert np.abs(r.to_scanner_s(edges) - truth).max() < 50e-6


def test_fit_is_robust_to_lost_and_extra_tags():
    edges, tags = _synthetic(loss=0.2, extra_hz=3.0)
    r = match_edges(edges, tags)
    assert r.n_extra_tags > 0.5 * 3.0 * 120
    assert r.n_missing_tags > 0.1 * len(edges)
    truth = 23.4 + (1 + 80e-6) * edges
    assert np.abs(r.to_scanner_s(edges) - truth).max() < 50e-6


def test_tags_starting_late_and_ending_early_still_match():
    edges, tags = _synthetic(duration_s=300.0, offset_s=-40.0)
    tags = tags[(tags > 5.0) & (tags < 200.0)]  # list mode started 45 s after the board, stopped early
    r = match_edges(edges, tags)
    truth = -40.0 + (1 + 80e-6) * edges
    assert np.abs(r.to_scanner_s(edges) - truth).max() < 50e-6


def test_a_recording_inside_a_longer_acquisition():
    edges, tags = _synthetic(duration_s=400.0, offset_s=12.0)
    part = edges[(edges > 150.0) & (edges < 210.0)]  # recorded 60 s of a 400 s acquisition
    r = match_edges(part, tags)
    assert np.abs(r.to_scanner_s(part) - (12.0 + (1 + 80e-6) * part)).max() < 50e-6
    assert r.n_matched == len(part)


def test_no_match_is_an_error():
    edges, _ = _synthetic()
    rng = np.random.default_rng(9)
    with pytest.raises(SyncError, match="not found|two offsets|paired"):
        match_edges(edges, np.sort(rng.uniform(0, 120, 3000)))  # tags unrelated to the code
    _, other = _synthetic()
    other_code = SyncCode(seed=99).rising_ticks(120 * BOARD_TICKS_PER_S) / BOARD_TICKS_PER_S
    with pytest.raises(SyncError):
        match_edges(other_code, other)  # the scanner saw another code
    periodic = np.arange(0.1, 120, 0.04)
    with pytest.raises(SyncError, match="two offsets"):
        match_edges(periodic, periodic + 3.0)
    with pytest.raises(SyncError, match="scanner tags"):
        match_edges(edges, other[:5])


def test_replay_of_the_core_rule_gives_the_write_ticks():
    model = ScannerModel(offset_s=-3.0, drift_ppm=50.0, tag_loss=0.0, tag_jitter_us=0.0)
    run = simulate_sync_out(20.0, model, CODE, write_latency_us=(0.0, 0.0), read_failure=0.01, seed=4)
    edges = sync_out_rising_ticks(run.seq, run.board_ticks, run.ok, CODE)
    # every edge found is a sample's board_ticks, the first at or past a scheduled rise
    rises = CODE.rising_ticks(int(run.board_ticks[-1]))
    i = np.searchsorted(run.board_ticks, rises)
    assert set(edges.tolist()) <= set(run.board_ticks[i[i < len(run.board_ticks)]].tolist())
    assert len(edges) > 0.9 * len(rises)
    # and, from the scanner's start (board time 3 s) on, they are the times the scanner saw (no jitter, the
    # least write latency of the simulation: 5 us)
    seen = model.board_s(run.tags_ms / 1e3)
    true_edges = run.true_board_ticks[np.searchsorted(run.board_ticks, edges)]  # (failed reads keep the last value)
    acquired = true_edges[true_edges / BOARD_TICKS_PER_S > 3.001] / BOARD_TICKS_PER_S
    assert np.abs(np.subtract.outer(acquired, seen)).min(axis=1).max() < 10e-6


def _fit_error_us(run, model):
    fit = fit_sync_out(run.seq, run.board_ticks, run.ok, CODE, run.tags_ms, run.t_mono_ns)
    m = to_mapping(fit, recording="r", recording_created_t_ns=0, code=CODE)
    est_ms = m.scanner_ms(run.board_ticks, run.seq)
    timed = run.ok & np.isfinite(est_ms)
    truth_ms = model.scanner_s(run.true_board_ticks[timed] / BOARD_TICKS_PER_S) * 1e3
    return fit, np.abs(est_ms[timed] - truth_ms) * 1e3, timed


def test_sync_error_over_an_emulated_10_minute_recording():
    """The issue's target: |error| <= 0.5 ms over 10 minutes, 100 ppm drift, 2 % of tags lost -- on every sample's
    time, with 0.1 % of the board reads failing (each one a step in board_ticks)."""
    model = ScannerModel(offset_s=-17.3, drift_ppm=100.0, tag_loss=0.02, seed=11)
    run = simulate_sync_out(600.0, model, CODE, read_failure=0.001, seed=12)
    assert 0.01 < run.scanner.lost / run.scanner.edges_seen < 0.03
    fit, err_us, timed = _fit_error_us(run, model)
    assert err_us.max() <= 500.0
    assert abs(fit.result.drift_ppm - 100.0) < 2.0
    assert timed.sum() > 0.9 * run.ok.sum()  # stretches too short to hold a tag have no time (left out)


def test_failed_reads_step_board_ticks_and_each_stretch_gets_its_own_offset():
    model = ScannerModel(offset_s=2.0, drift_ppm=-80.0, tag_loss=0.0, seed=2)
    run = simulate_sync_out(60.0, model, CODE, read_failure=0.002, seed=3)
    assert (run.true_board_ticks - run.board_ticks).max() > 49_152 * 50  # ~120 failed reads: ~0.1 s lost
    # one offset for the whole recording cannot follow the steps; per stretch it does
    edges = sync_out_rising_ticks(run.seq, run.board_ticks, run.ok, CODE)
    with pytest.raises(SyncError):
        r = match_edges(edges / BOARD_TICKS_PER_S, run.tags_ms / 1e3)
        bs = run.board_ticks[run.ok] / BOARD_TICKS_PER_S
        truth = model.scanner_s(run.true_board_ticks[run.ok] / BOARD_TICKS_PER_S)
        if np.abs(r.to_scanner_s(bs) - truth).max() > 0.5e-3:
            raise SyncError("a single offset is off by more than 0.5 ms")
    fit, err_us, timed = _fit_error_us(run, model)
    assert err_us.max() <= 500.0
    assert fit.samples_without_offset == (~timed & run.ok).sum()


def test_tags_file_round_trip_and_bad_files(tmp_path):
    p = write_tags_csv(tmp_path / "tags.csv", [1.5, 20.25, 300.125])
    assert np.allclose(read_tags_ms(p), [1.5, 20.25, 300.125])
    (tmp_path / "bad.csv").write_text("t_ms\n1.0\nabc\n")
    with pytest.raises(SyncError, match="not a number"):
        read_tags_ms(tmp_path / "bad.csv")
    (tmp_path / "empty.csv").write_text("# nothing\n")
    with pytest.raises(SyncError, match="no tag"):
        read_tags_ms(tmp_path / "empty.csv")


def test_scanner_ttl_for_sync_in():
    sc = EmulatedScanner(ScannerModel(offset_s=-1.0, drift_ppm=200.0))
    rises_ms = sc.ttl_rising_scanner_ms(10.0)
    b = sc.model.board_s(rises_ms[3] / 1e3)
    assert sc.ttl_level(b + 1e-6) and not sc.ttl_level(b - 1e-6)
    assert not sc.ttl_level(0.5)  # before its acquisition started


def test_mapping_sidecar_round_trip(tmp_path):
    m = SyncMapping(
        wiring="out",
        offset_ms=1234.5,
        scale=1.0001,
        ref_board_ticks=49_152_000,
        residual_p50_us=1,
        residual_p99_us=2,
        residual_max_us=3,
        residual_rms_us=1.5,
        n_edges=10,
        n_tags=9,
        n_matched=9,
        n_extra_tags=0,
        n_missing_tags=1,
        recording="r.sprec",
        recording_created_t_ns=42,
        code=CODE.as_dict(),
    )
    p = write_mapping(m, sidecar_path(tmp_path / "r.sprec"))
    assert p.name == "r.sprec.sync.json"
    back = read_mapping(p, {"created_t_ns": 42})
    assert back == m
    assert back.scanner_ms(49_152_000 + 49_152) == pytest.approx(1234.5 + 1.0001)
    with pytest.raises(MappingError, match="another recording"):
        read_mapping(p, {"created_t_ns": 43})
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(MappingError):
        read_mapping(tmp_path / "x.json")
