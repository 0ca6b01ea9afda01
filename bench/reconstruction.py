"""Hand-off to reconstruction benchmark (clock sync with the scanner, exports). Prints a few lines, then ONE JSON object
as the last line.

Figures, each beside its baseline measured in the same run:
- sync error over an emulated 10-minute recording (simulated clock, emulator/scanner.py: 1 kHz reads with pacer
  jitter, the core's sync-out rule, 60 +- 20 us write latency, a scanner 100 ppm fast with 2 % of its tags lost),
  |mapped - true scanner time| over every sample, p50 and max (us), for 0 % and 0.1 % failed board reads;
  baseline: the same samples mapped with the host's clock alone (the recording's t_mono_ns, offset fitted on
  the tags, no drift) -> error_vs_host_clock_p50 (ratio).
- sync in, the same way (emulator/scanner.py simulate_sync_in: the scanner's pseudo-random TTL on a home input,
  sampled by every block read, the core's edge detector, 2 % of the edges lost on the way, 0.2 Hz of one-read
  glitches on the line), for 0 %, 0.1 % and 1 % failed board reads; the same host-clock baseline.
- export of a 10-minute recording (600 000 samples, synthesized with the recorder's own writer, walking head
  motion, one invalid stretch): per format, seconds and bytes (median of --repeats runs);
  baseline: reading the same file with the client's own reader (Recording.to_columns) -> seconds_vs_read, and
  bytes_vs_recording against the recording's size.
Target (a pose dated to well under a list-mode ms): sync |error| <= 500 us over the 10 minutes.
Usage: .venv/bin/python bench/reconstruction.py [--seconds 600] [--repeats 3]   (--repeats 0: no export figures)
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stringpose.emulator.scanner import ScannerModel, simulate_sync_in, simulate_sync_out
from stringpose.export import WRITERS, writer
from stringpose.export.options import ExportOptions
from stringpose.sync.code import BOARD_TICKS_PER_S, SyncCode
from stringpose.sync.recording_fit import fit_sync_in, fit_sync_out, to_mapping
from stringpose_client.recording import Recording

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.support.recordings import write_recording  # noqa: E402


def sync_error(seconds: float, read_failure: float) -> dict:
    code = SyncCode()
    model = ScannerModel(offset_s=-17.3, drift_ppm=100.0, tag_loss=0.02, seed=21)
    run = simulate_sync_out(seconds, model, code, read_failure=read_failure, seed=22)
    t0 = time.perf_counter()
    fit = fit_sync_out(run.seq, run.board_ticks, run.ok, code, run.tags_ms, run.t_mono_ns)
    fit_s = time.perf_counter() - t0
    m = to_mapping(fit, recording="bench", recording_created_t_ns=0, code=code)
    est = m.scanner_ms(run.board_ticks, run.seq)
    timed = run.ok & np.isfinite(est)
    truth = model.scanner_s(run.true_board_ticks / BOARD_TICKS_PER_S) * 1e3
    err_us = np.abs(est[timed] - truth[timed]) * 1e3
    # baseline: the host's monotonic clock, one offset (the tags' mean), no drift
    host_ms = run.t_mono_ns / 1e6
    off = np.median(truth[run.ok] - host_ms[run.ok])  # the best single offset a host-clock map could have
    base_us = np.abs(host_ms[run.ok] + off - truth[run.ok]) * 1e3
    return {
        "read_failure": read_failure,
        "tags": int(fit.result.n_tags),
        "matched": int(fit.result.n_matched),
        "lost_tags": int(run.scanner.lost),
        "drift_ppm_fitted": round(fit.result.drift_ppm, 3),
        "error_p50_us": round(float(np.median(err_us)), 1),
        "error_max_us": round(float(err_us.max()), 1),
        "samples_without_time": int(fit.samples_without_offset),
        "fit_s": round(fit_s, 3),
        "host_clock_error_p50_us": round(float(np.median(base_us)), 1),
        "host_clock_error_max_us": round(float(base_us.max()), 1),
        "error_vs_host_clock_p50": round(float(np.median(err_us) / np.median(base_us)), 4),
    }


def sync_in_error(seconds: float, read_failure: float) -> dict:
    model = ScannerModel(offset_s=-17.3, drift_ppm=100.0, seed=21)
    run = simulate_sync_in(seconds, model, read_failure=read_failure, edge_loss=0.02, glitch_hz=0.2, seed=22)
    t0 = time.perf_counter()
    fit, et = fit_sync_in(run.seq, run.board_ticks, run.ok, run.t_mono_ns, run.edges, run.scanner_edges_ms)
    fit_s = time.perf_counter() - t0
    m = to_mapping(fit, recording="bench", recording_created_t_ns=0, code=None, wiring="in")
    est = m.scanner_ms(run.board_ticks, run.seq)
    timed = run.ok & np.isfinite(est)
    truth = model.scanner_s(run.true_board_ticks / BOARD_TICKS_PER_S) * 1e3
    err_us = np.abs(est[timed] - truth[timed]) * 1e3
    host_ms = run.t_mono_ns / 1e6
    off = np.median(truth[run.ok] - host_ms[run.ok])
    base_us = np.abs(host_ms[run.ok] + off - truth[run.ok]) * 1e3
    return {
        "read_failure": read_failure,
        "scanner_edges": len(run.scanner_edges_ms),
        "board_edges_seen": run.edges_seen,
        "edges_lost": run.edges_lost,
        "glitches": run.glitches,
        "matched": int(fit.result.n_matched),
        "drift_ppm_fitted": round(fit.result.drift_ppm, 3),
        "edge_half_width_us": round(float(np.median(et.half_width_ticks)) / BOARD_TICKS_PER_S * 1e6, 1),
        "error_p50_us": round(float(np.median(err_us)), 1),
        "error_max_us": round(float(err_us.max()), 1),
        "samples_without_time": int(fit.samples_without_offset),
        "fit_s": round(fit_s, 3),
        "host_clock_error_p50_us": round(float(np.median(base_us)), 1),
        "error_vs_host_clock_p50": round(float(np.median(err_us) / np.median(base_us)), 4),
    }


def export_figures(seconds: float, repeats: int) -> dict:
    n = int(seconds * 1000)
    with tempfile.TemporaryDirectory() as d:
        rec = Path(d) / "r.sprec"
        t0 = time.perf_counter()
        header = write_recording(rec, n, invalid=((n // 2, n // 2 + 200),))
        write_s = time.perf_counter() - t0
        rec_bytes = rec.stat().st_size
        reads = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            Recording(rec).to_columns()
            reads.append(time.perf_counter() - t0)
        read_s = statistics.median(reads)
        code = SyncCode()
        from stringpose.sync.mapping import SyncMapping

        mapping = SyncMapping(
            wiring="out",
            offset_ms=1000.0,
            scale=1.0001,
            ref_board_ticks=1_000_000,
            residual_p50_us=0,
            residual_p99_us=0,
            residual_max_us=0,
            residual_rms_us=0,
            n_edges=0,
            n_tags=0,
            n_matched=0,
            n_extra_tags=0,
            n_missing_tags=0,
            recording="r.sprec",
            recording_created_t_ns=header["created_t_ns"],
            code=code.as_dict(),
        )
        out: dict = {
            "samples": n,
            "recording_bytes": rec_bytes,
            "synthesize_s": round(write_s, 2),
            "baseline_read_s": round(read_s, 3),
        }
        for fmt in WRITERS:
            times, size = [], 0
            for k in range(repeats):
                target = Path(d) / f"out{k}.{fmt}"
                t0 = time.perf_counter()
                rep = writer(fmt)(rec, target, ExportOptions(mapping=mapping))
                times.append(time.perf_counter() - t0)
                # every writer's own count of what it wrote (MCAP: the file's size, and no frames: it keeps every
                # sample on its own timestamp)
                size, frames = rep.bytes, rep.frames
            s = statistics.median(times)
            out[fmt] = {
                "seconds": round(s, 3),
                "bytes": size,
                "frames": frames,
                "seconds_vs_read": round(s / read_s, 3),
                "bytes_vs_recording": round(size / rec_bytes, 5),
            }
            print(f"export {fmt}: {s:.2f} s, {size} bytes, {frames} frames", flush=True)
    return out


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--seconds", type=float, default=600.0)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    syncs = []
    for fail in (0.0, 0.001):
        r = sync_error(args.seconds, fail)
        print(
            f"sync, {100 * fail:g} % failed reads: p50 {r['error_p50_us']} us, max {r['error_max_us']} us", flush=True
        )
        syncs.append(r)
    syncs_in = []
    for fail in (0.0, 0.001, 0.01):
        r = sync_in_error(args.seconds, fail)
        print(
            f"sync in, {100 * fail:g} % failed reads: p50 {r['error_p50_us']} us, max {r['error_max_us']} us",
            flush=True,
        )
        syncs_in.append(r)
    exports = export_figures(args.seconds, args.repeats) if args.repeats > 0 else {}
    result = {
        "bench": "reconstruction",
        "seconds": args.seconds,
        "sync": syncs,
        "sync_in": syncs_in,
        "export": exports,
        "target_sync_error_max_us": 500.0,
        "sync_target_met": all(r["error_max_us"] <= 500.0 for r in syncs),
        "sync_in_target_met": all(r["error_max_us"] <= 500.0 for r in syncs_in),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
