"""The hand-off to reconstruction on the emulated rig (clock sync with the scanner, export): the core drives the sync
code on a board output, the emulated scanner (its own clock: offset, 100 ppm drift, 2 % tag loss) records gating tags;
60 s are recorded, then `stringpose sync` and `stringpose export` to every format. The exported times are checked
against the scanner's clock with tags held out of the fit: each held-out tag against the mapped board time of its edge
(the recorded write: its read's board time plus the measured delay)."""

from __future__ import annotations

import csv
import json

import msgpack
import numpy as np
import petsird
import pytest
import yaml

from stringpose.emulator.scanner import write_tags_csv
from stringpose.export.samples import read_samples
from stringpose.sync.mapping import read_mapping
from stringpose.sync.recording_fit import recorded_write_ticks
from stringpose.sync.tags import read_tags_ms
from stringpose_client.messages import Flags, encode_map
from stringpose_client.session import open_session
from tests.integration.test_clients_rig import RIG
from tests.support.processes import stringpose_cmd
from tests.support.recording_rig import recording_rig, run_cli

pytestmark = pytest.mark.integration

RECORD_S = 60


def _emulator_state(endpoint: str) -> dict:
    s = open_session("client", [endpoint], [])
    try:
        for _ in range(50):
            for r in s.get(f"stringpose/{RIG}/emulator/cmd/state", payload=encode_map({}), timeout=2.0):
                if r.ok is not None:
                    return msgpack.unpackb(r.ok.payload.to_bytes())
    finally:
        s.close()
    raise AssertionError("the emulator did not answer its state query")


def test_sync_and_export_on_the_emulated_rig(tmp_path):
    tags_file = tmp_path / "scanner-tags.csv"
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                "core": {"sync_out": {"enabled": True, "line": 1}},
                "emulator": {
                    "scanner": {
                        "enabled": True,
                        "offset_s": -3.0,
                        "drift_ppm": 100.0,
                        "tag_loss": 0.02,
                        "gate_output": 1,
                        "tags_file": str(tags_file),
                    }
                },
            }
        )
    )
    with recording_rig(tmp_path, cfg, RECORD_S) as (emu_ep, rec):
        udp_state = _emulator_state(emu_ep)["udp"]
    print(f"emulator: datagrams handled up to {udp_state['handling_delay_max_us']:.0f} us after arrival, "
          f"{udp_state['handled_late_over_1ms']} over 1 ms")  # fmt: skip
    # hold every fourth tag out of the fit
    tags = read_tags_ms(tags_file)
    assert len(tags) > 0.5 * RECORD_S / 0.04  # ~25 rising edges a second, 2 % lost (fewer on a loaded host)
    held = tags[1::4]
    fit_tags = write_tags_csv(tmp_path / "fit-tags.csv", np.delete(tags, np.s_[1::4]))
    r = run_cli(stringpose_cmd("sync", str(rec), "--tags", str(fit_tags), "--config", str(cfg)))
    assert r.returncode == 0, r.stdout + r.stderr
    fit = json.loads(r.stdout)
    assert abs(fit["drift_ppm"] - 100.0) < 25, fit
    assert fit["residual_p50_us"] < 500, fit
    print(
        f"sync: {fit['n_matched']} of {fit['n_edges']} edges paired, drift {fit['drift_ppm']:.1f} ppm, residual "
        f"p50 {fit['residual_p50_us']:.0f} us max {fit['residual_max_us']:.0f} us, "
        f"{fit['samples_without_scanner_time']} samples without scanner time"
    )
    outs = {
        "csv": tmp_path / "o.csv",
        "yrt-pet": tmp_path / "o.yrt.csv",
        "castor": tmp_path / "o",
        "petsird": tmp_path / "o.petsird",
    }
    reports = {}
    for fmt, out in outs.items():
        r = run_cli(stringpose_cmd("export", str(rec), "--to", fmt, "-o", str(out), "--config", str(cfg)))
        assert r.returncode == 0, r.stdout + r.stderr
        reports[fmt] = json.loads(r.stdout)  # stdout is JSON only
        assert reports[fmt]["clock"] == "scanner"
    # the held-out tags against the mapped board times of the edges: each recorded write's read plus its
    # measured delay (what `stringpose sync` fitted on)
    samples, rep = read_samples(rec)
    assert rep.sync_out_writes > 0.5 * RECORD_S * 50, rep  # a record per write (~50 a second), all but retried
    m = read_mapping(rec.with_name(rec.name + ".sync.json"), samples.header)
    ok = (samples.flags & int(Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR)) == 0
    valid = samples.valid
    edge_ticks, idx = recorded_write_ticks(samples.sync_out, samples.seq, samples.board_ticks, ok)
    edge_ms = m.scanner_ms(edge_ticks, samples.seq[idx])
    edge_ms = edge_ms[np.isfinite(edge_ms) & valid[idx]]
    # each held-out tag with the edge nearest to it (within 5 ms: a tag whose write has no record -- after a
    # retried or failed read -- or whose stretch has no scanner time has none)
    nearest = np.abs(np.subtract.outer(held, edge_ms)).min(axis=1)
    err_ms = nearest[nearest <= 5.0]
    assert len(err_ms) >= 50, (len(held), len(edge_ms))
    q = np.percentile(err_ms, [50, 90, 99, 100])
    print(f"held-out tags: {len(err_ms)}, |error| p50 {q[0]:.3f} p90 {q[1]:.3f} p99 {q[2]:.3f} max {q[3]:.3f} ms")
    assert np.median(err_ms) <= 0.5 and np.mean(err_ms <= 0.5) >= 0.9, q
    with open(outs["csv"], newline="") as f:
        t_ms = np.array([float(x["time_ms"]) for x in csv.DictReader(f)])
    # every format holds motion frames on the scanner's clock
    yrt_starts = [int(ln.split(",")[0]) for ln in outs["yrt-pet"].read_text().splitlines()]  # whole ms, >= 0
    assert yrt_starts and min(yrt_starts) >= max(0.0, np.nanmin(t_ms) - 0.5)
    with petsird.BinaryPETSIRDReader(str(outs["petsird"])) as rd:
        rd.read_header()
        blocks = [b.value for b in rd.read_time_blocks()]
    assert blocks and all(b.time_interval.stop >= b.time_interval.start for b in blocks)
    assert abs(blocks[0].time_interval.start - max(0.0, yrt_starts[0])) <= 1.0
    dyn = (tmp_path / "o.dyn").read_text()
    assert "timestamp_motion_triggers: 0" in dyn
