"""`stringpose sync` and `stringpose export` end to end on a synthetic recording whose board times come from the
simulated sync-out chain (emulated scanner with its own clock): the exported times against the scanner's clock."""

from __future__ import annotations

import csv
import json

import numpy as np
import petsird
import pytest

from stringpose.cli import main as cli
from stringpose.emulator.scanner import ScannerModel, simulate_sync_out, write_tags_csv
from stringpose.sync.code import BOARD_TICKS_PER_S, SyncCode
from tests.support.recordings import write_recording

SECONDS = 30


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("sync")
    model = ScannerModel(offset_s=-4.0, drift_ppm=100.0, tag_loss=0.02, extra_tag_hz=0.5, seed=5)
    sim = simulate_sync_out(SECONDS, model, SyncCode(), seed=6)
    rec = d / "r.sprec"
    write_recording(
        rec,
        len(sim.seq),
        board_ticks=sim.board_ticks,
        first_board_ticks=int(sim.board_ticks[0]),
        invalid=((12000, 12100),),
    )
    tags = write_tags_csv(d / "tags.csv", sim.tags_ms)
    return d, rec, tags, model, sim


def test_sync_writes_the_mapping_and_export_times_are_on_the_scanner_clock(run, capsys):
    d, rec, tags, model, sim = run
    assert cli(["sync", str(rec), "--tags", str(tags)]) == 0
    fit = json.loads(capsys.readouterr().out)
    assert (d / "r.sprec.sync.json").exists()
    assert abs(fit["drift_ppm"] - 100.0) < 5 and fit["n_matched"] > 0.9 * fit["n_tags"] - 20
    assert cli(["export", str(rec), "--to", "csv", "-o", str(d / "o.csv")]) == 0
    capsys.readouterr()
    with open(d / "o.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    bt = np.array([int(r["board_ticks"]) for r in rows])
    t_ms = np.array([float(r["time_ms"]) for r in rows])
    truth_ms = model.scanner_s(bt / BOARD_TICKS_PER_S) * 1e3
    assert np.abs(t_ms - truth_ms).max() <= 0.1  # well inside the 0.5 ms, on every sample
    for fmt, out in (("yrt-pet", "o.yrt.csv"), ("castor", "o"), ("petsird", "o.petsird")):
        assert cli(["export", str(rec), "--to", fmt, "-o", str(d / out), "--frames", "0.5,0.5"]) == 0
        out_err = capsys.readouterr()
        rep = json.loads(out_err.out)  # stdout is the JSON report only
        assert rep["clock"] == "scanner" and rep["frames"] > 0 and rep["gaps"]
        assert "gaps" in out_err.err  # the sentence about them goes to stderr
    # --board-clock is honoured although r.sprec.sync.json exists: the times are the board's, as asked
    assert cli(["export", str(rec), "--to", "csv", "--board-clock", "-o", str(d / "b.csv")]) == 0
    assert json.loads(capsys.readouterr().out)["clock"] == "board"
    with open(d / "b.csv", newline="") as f:
        first = next(csv.DictReader(f))
    assert first["clock"] == "board" and float(first["time_ms"]) == pytest.approx(0.0, abs=1e-6)
    assert cli(["export", str(rec), "--to", "csv", "--board-clock", "--sync", str(d / "r.sprec.sync.json"),
                "-o", str(d / "c.csv")]) == 2  # fmt: skip
    assert "choose one" in capsys.readouterr().err and not (d / "c.csv").exists()
    # yrt-pet: each line's start is a sample's time on the scanner's clock, in whole ms (yrt-pet reads an
    # integer): within the rounding (0.5 ms) and this chain's sync error (< 0.1 ms, checked above on every sample)
    starts = [int(ln.split(",")[0]) for ln in (d / "o.yrt.csv").read_text().splitlines()]
    assert np.abs(np.subtract.outer(starts, truth_ms)).min(axis=1).max() <= 0.5 + 0.1
    with petsird.BinaryPETSIRDReader(str(d / "o.petsird")) as r:
        r.read_header()
        blocks = [b.value for b in r.read_time_blocks()]
    first = min(b.time_interval.start for b in blocks)
    assert abs(first - truth_ms[truth_ms >= 0][0]) <= 1.0  # whole ms in PETSIRD


def test_sync_refuses_unrelated_tags_and_writes_nothing(run, tmp_path, capsys):
    _, rec, _, _, _ = run
    rng = np.random.default_rng(1)
    bad = write_tags_csv(tmp_path / "bad.csv", np.sort(rng.uniform(0, SECONDS * 1e3, 800)))
    out = tmp_path / "m.json"
    assert cli(["sync", str(rec), "--tags", str(bad), "-o", str(out)]) == 3
    assert "no mapping written" in capsys.readouterr().err
    assert not out.exists()


def test_export_without_mapping_is_refused(tmp_path, capsys):
    rec = tmp_path / "r.sprec"
    write_recording(rec, 500)
    assert cli(["export", str(rec), "--to", "yrt-pet", "-o", str(tmp_path / "o.csv")]) == 2
    assert "stringpose sync" in capsys.readouterr().err
    assert not (tmp_path / "o.csv").exists()
    assert cli(["export", str(rec), "--to", "csv", "--board-clock", "-o", str(tmp_path / "o.csv")]) == 0
    assert cli(["export", str(rec), "--to", "csv", "--frames", "x", "-o", str(tmp_path / "p.csv")]) == 2
