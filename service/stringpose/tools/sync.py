"""``stringpose sync``: fit the board-to-scanner clock map of a recording from the sync code's edges and the
scanner's gating tags, and store it beside the recording.

    stringpose sync RECORDING --tags TAGS.csv [--config FILE] [-o MAPPING] [--force]

Wiring "out" (the core drove ``core.sync_out``'s code on a board output into the scanner's gating input): the
edges' board times come from the recording itself (the core's rule replayed on the samples' ``board_ticks``), the
tags from TAGS.csv (a ``t_ms`` column of list-mode ms, exported from the list mode). Prints the fit (offset, drift,
residuals, tags matched / lost / extra) as JSON and writes ``RECORDING.sync.json``; if the code cannot be matched
it says why and writes nothing (exit 3). See docs/reconstruction.md.

Wiring "in" (the scanner's gate/frame TTL on a board home input, ``core.sync_in``): the edges the core saw are in
the recording (E frames), TAGS.csv is the scanner's own log of the rising edges it drove (list-mode ms); same fit,
same report, same mapping.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import CliError, add_config_arg, load_settings, run_main


def configure(p: argparse.ArgumentParser) -> None:
    p.description = __doc__.split("\n\n")[0]
    p.add_argument("recording", type=Path, help="the recording (stringpose record)")
    p.add_argument(
        "--tags",
        type=Path,
        required=True,
        help="the scanner's times, a t_ms column of list-mode ms: its gating tags (out) or its TTL edges (in)",
    )
    add_config_arg(p)
    p.add_argument(
        "--wiring",
        choices=("out", "in"),
        default="out",
        help="out: the core's code on a board output -> the scanner's gating input; in: the scanner's TTL -> a "
        "board home input (core.sync_in)",
    )
    p.add_argument("-o", "--out", type=Path, help="where to write the mapping (default RECORDING.sync.json)")
    p.add_argument("--force", action="store_true", help="replace an existing mapping")
    p.add_argument(
        "--write-latency-us",
        type=float,
        default=0.0,
        help="add this to each edge's board time: the output write's way from the core to the board",
    )
    p.add_argument("--max-drift-ppm", type=float, help="a fitted drift beyond this is no match (config: 500)")


def _run(args: argparse.Namespace) -> int:
    from stringpose_client.messages import Flags

    from ..sync.mapping import sidecar_path, write_mapping
    from ..sync.match import SyncError
    from ..sync.recording_fit import to_mapping
    from ..sync.tags import read_tags_ms

    settings = load_settings(args)
    out = args.out or sidecar_path(args.recording)
    if out.exists() and not args.force:
        raise CliError(f"{out} exists; pass --force to replace it", code=2)
    samples, rep = _read(args.recording)
    ok = (samples.flags & int(Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR)) == 0
    max_drift = args.max_drift_ppm or settings.reconstruction.max_drift_ppm
    try:
        tags_ms = read_tags_ms(args.tags)
        fit_wiring = _fit_out if args.wiring == "out" else _fit_in
        fit, code, line, half_width_us, extra = fit_wiring(args, settings, samples, rep, ok, tags_ms, max_drift)
    except SyncError as e:
        raise CliError(f"no mapping written: {e}", code=3) from None
    m = to_mapping(
        fit,
        recording=args.recording.name,
        recording_created_t_ns=int(samples.header.get("created_t_ns", 0)),
        code=code,
        tags_file=str(args.tags),
        line=line,
        wiring=args.wiring,
        edge_half_width_us=half_width_us,
    )
    write_mapping(m, out)
    report = {
        "mapping": str(out),
        **m.to_json(),
        "stretches": len(fit.segments),
        "stretches_without_tags": fit.segments_without_offset,
        "samples_without_scanner_time": fit.samples_without_offset,
        **extra,
        "recording_read": rep.as_dict(),
    }
    report.pop("segments")
    print(json.dumps(report, indent=1))
    return 0


def _read(recording: Path):
    """The recording's samples and its read report; a CliError (exit 2) when it cannot be read."""
    from stringpose_client.recording_format import RecordingError

    from ..export.samples import read_samples

    try:
        return read_samples(recording)
    except (OSError, RecordingError) as e:
        raise CliError(str(e), code=2) from None


def _fit_out(args, settings, samples, rep, ok, tags_ms, max_drift: float):
    """Wiring out: the core's code on a board output -> (fit, code, line, edge half width (us), report extras)."""
    from ..fpga.registers import FPGA_CLOCK_HZ
    from ..sync.recording_fit import fit_sync_out

    code = settings.core.sync_out.code()
    fit = fit_sync_out(
        samples.seq,
        samples.board_ticks,
        ok,
        code,
        tags_ms,
        samples.t_mono_ns,
        write_latency_ticks=round(args.write_latency_us * 1e-6 * FPGA_CLOCK_HZ),
        max_drift_ppm=max_drift,
        writes=samples.sync_out,
    )
    extra = {
        "sync_out_writes_recorded": rep.sync_out_writes,
        "edges_from": "recorded writes" if rep.sync_out_writes else "schedule replay",
    }
    return fit, code, settings.core.sync_out.line, 0.0, extra


def _fit_in(args, settings, samples, rep, ok, tags_ms, max_drift: float):
    """Wiring in: the scanner's TTL on a board home input -> (fit, None, line, edge half width (us), extras)."""
    import numpy as np

    from ..fpga.registers import FPGA_CLOCK_HZ
    from ..sync.recording_fit import fit_sync_in
    from ..sync.sync_in import check_line

    line = settings.core.sync_in.line
    if args.write_latency_us:
        raise CliError("--write-latency-us is for the out wiring (no write in sync in)", code=2)
    check_line(samples.sync_in.get("line", []), line)
    fit, et = fit_sync_in(
        samples.seq, samples.board_ticks, ok, samples.t_mono_ns, samples.sync_in, tags_ms, max_drift_ppm=max_drift
    )
    half_width_us = float(np.median(et.half_width_ticks)) / FPGA_CLOCK_HZ * 1e6
    extra = {
        "sync_in_rising_edges": et.edges,
        "sync_in_edges_unusable": et.unusable,
        "sync_in_edges_lost": et.lost,
    }
    return fit, None, line, half_width_us, extra


def main(args: argparse.Namespace) -> int:
    return run_main("sync", _run, args)
