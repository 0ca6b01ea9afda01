"""Clock sync by sync in (the scanner's TTL into a board input), on the emulated rig: the emulated scanner (its own
clock: offset, 100 ppm drift) drives its pseudo-random TTL into board home input 2 and logs the rising edges it drove on
its clock; the core watches that input (core.sync_in) and publishes each edge, the recorder stores them; `stringpose
sync --wiring in` fits the map with a quarter of the scanner's log held out, and each held-out edge's scanner time is
checked against the mapped time of the edge the board saw."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from stringpose.emulator.scanner import write_tags_csv
from stringpose.export.samples import read_samples
from stringpose.sync.mapping import read_mapping
from stringpose.sync.sync_in import rising_edge_times
from stringpose.sync.tags import read_tags_ms
from stringpose_client.messages import Flags
from tests.support.processes import stringpose_cmd
from tests.support.recording_rig import recording_rig, run_cli

pytestmark = pytest.mark.integration

RECORD_S = 40
LINE = 2


def test_sync_in_on_the_emulated_rig(tmp_path):
    ttl_file = tmp_path / "scanner-ttl.csv"
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                "core": {"sync_in": {"enabled": True, "line": LINE}},
                "emulator": {
                    "scanner": {
                        "enabled": True,
                        "offset_s": -2.0,
                        "drift_ppm": 100.0,
                        "ttl_input": LINE,
                        "ttl_file": str(ttl_file),
                    }
                },
            }
        )
    )
    with recording_rig(tmp_path, cfg, RECORD_S) as (_, rec):
        pass  # recorded; the processes stop here
    samples, rep = read_samples(rec)
    assert rep.sync_in_edges > RECORD_S * 25 * 0.5, rep  # ~25 rising (and as many falling) edges a second
    assert set(samples.sync_in["line"].tolist()) == {LINE}
    # the scanner's log, every fourth edge held out of the fit
    log_ms = read_tags_ms(ttl_file)
    held = log_ms[1::4]
    fit_log = write_tags_csv(tmp_path / "fit-ttl.csv", np.delete(log_ms, np.s_[1::4]))
    r = run_cli(stringpose_cmd("sync", str(rec), "--wiring", "in", "--tags", str(fit_log), "--config", str(cfg)))
    assert r.returncode == 0, r.stdout + r.stderr
    fit = json.loads(r.stdout)
    # the drift: on a calm host within a few ppm; on a loaded one (stretches of a few reads, each step measured
    # on the host's clock) only roughly -- 53 to 208 ppm were seen at loads of 3-5 on 2 cores, while the held-out
    # times below met the target (docs/reconstruction.md, "Figures")
    assert fit["wiring"] == "in" and 0 < fit["drift_ppm"] < 300, fit
    print(
        f"sync in: {fit['n_matched']} of {fit['n_edges']} edges paired, drift {fit['drift_ppm']:.1f} ppm, residual "
        f"p50 {fit['residual_p50_us']:.0f} us max {fit['residual_max_us']:.0f} us, edge +- "
        f"{fit['edge_half_width_us']:.0f} us, {fit['samples_without_scanner_time']} samples without scanner time"
    )
    # each held-out edge against the mapped time of the board's edge nearest to it
    m = read_mapping(rec.with_name(rec.name + ".sync.json"), samples.header)
    ok = (samples.flags & int(Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR)) == 0
    e = samples.sync_in
    et = rising_edge_times(e["n"], e["seq"], e["board_ticks"], e["prev_board_ticks"], e["level"], samples.seq,
                           samples.board_ticks, ok)  # fmt: skip
    edge_ms = m.scanner_ms(et.ticks, samples.seq[et.sample_index])
    half_ms = et.half_width_ticks / 49_152.0  # each board edge is known to +- half its read interval (uniform)
    timed = np.isfinite(edge_ms)
    edge_ms, half_ms = edge_ms[timed], half_ms[timed]
    signed = held[:, None] - edge_ms[None, :]
    j = np.abs(signed).argmin(axis=1)
    nearest = signed[np.arange(len(held)), j]
    near = np.abs(nearest) <= 5.0
    err_ms, half_ms = nearest[near], half_ms[j][near]
    assert len(err_ms) >= 0.5 * len(held), (len(err_ms), len(held))
    # the map's own error: what a held-out edge misses by beyond its known read interval
    beyond_ms = np.maximum(np.abs(err_ms) - half_ms, 0.0)
    q = np.percentile(np.abs(err_ms), [50, 90, 99, 100])
    qb = np.percentile(beyond_ms, [50, 90, 99, 100])
    print(
        f"held-out TTL edges: {len(err_ms)}, |error| p50 {q[0]:.3f} p90 {q[1]:.3f} p99 {q[2]:.3f} max {q[3]:.3f} ms; "
        f"beyond the read interval p50 {qb[0]:.3f} p90 {qb[1]:.3f} p99 {qb[2]:.3f} max {qb[3]:.3f} ms; "
        f"mean {np.mean(err_ms) * 1e3:.0f} us"
    )
    # unbiased, and the 0.5 ms on the map (the sync-out test's criterion, less each edge's read interval)
    assert abs(np.mean(err_ms)) <= 0.1, q
    assert np.median(np.abs(err_ms)) <= 0.5 and np.mean(beyond_ms <= 0.5) >= 0.9, (q, qb)
