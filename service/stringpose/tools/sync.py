"""``stringpose sync``: fit the board-to-scanner clock map of a recording from the sync code's edges and the
scanner's gating tags, and store it beside the recording.

    stringpose sync RECORDING --tags TAGS.csv [--config FILE] [-o MAPPING] [--force]

Wiring "out" (the core drove ``core.sync_out``'s code on a board output into the scanner's gating input): the
edges' board times come from the recording itself (the core's rule replayed on the samples' ``board_ticks``), the
tags from TAGS.csv (a ``t_ms`` column of list-mode ms, exported from the list mode). Prints the fit (offset, drift,
residuals, tags matched / lost / extra) as JSON and writes ``RECORDING.sync.json``; if the code cannot be matched
it says why and writes nothing (exit 3). See docs/reconstruction.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import CliError, add_config_arg, load_settings, run_main


def configure(p: argparse.ArgumentParser) -> None:
    p.description = __doc__.split("\n\n")[0]
    p.add_argument("recording", type=Path, help="the recording (stringpose record)")
    p.add_argument("--tags", type=Path, required=True, help="the scanner's gating tags: a t_ms column, list-mode ms")
    add_config_arg(p)
    p.add_argument(
        "--wiring",
        choices=("out",),
        default="out",
        help="out: the core's code on a board output -> the scanner's gating input (the one supported)",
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
    from stringpose_client.recording_format import RecordingError

    from ..export.samples import read_samples
    from ..fpga.registers import FPGA_CLOCK_HZ
    from ..sync.code import BOARD_TICKS_PER_MS
    from ..sync.edges import sync_out_rising_ticks
    from ..sync.mapping import SyncMapping, sidecar_path, write_mapping
    from ..sync.match import SyncError, match_edges
    from ..sync.tags import read_tags_ms

    settings = load_settings(args)
    out = args.out or sidecar_path(args.recording)
    if out.exists() and not args.force:
        raise CliError(f"{out} exists; pass --force to replace it", code=2)
    try:
        samples, rep = read_samples(args.recording)
    except (OSError, RecordingError) as e:
        raise CliError(str(e), code=2) from None
    code = settings.core.sync_out.code()
    ok = (samples.flags & int(Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR)) == 0
    try:
        edges = sync_out_rising_ticks(
            samples.seq,
            samples.board_ticks,
            ok,
            code,
            write_latency_ticks=round(args.write_latency_us * 1e-6 * FPGA_CLOCK_HZ),
        )
        tags_ms = read_tags_ms(args.tags)
        max_drift = args.max_drift_ppm or settings.reconstruction.max_drift_ppm
        r = match_edges(edges / FPGA_CLOCK_HZ, tags_ms / 1e3, max_drift_ppm=max_drift)
    except SyncError as e:
        raise CliError(f"no mapping written: {e}", code=3) from None
    ref_ticks = round(r.ref_board_s * FPGA_CLOCK_HZ)
    # offset at the integer reference tick (the fit's own reference is a float)
    offset_ms = float(r.to_scanner_s(ref_ticks / FPGA_CLOCK_HZ)) * 1e3
    m = SyncMapping(
        wiring="out",
        offset_ms=offset_ms,
        scale=r.scale,
        ref_board_ticks=ref_ticks,
        residual_p50_us=r.residual_p50_us,
        residual_p99_us=r.residual_p99_us,
        residual_max_us=r.residual_max_us,
        residual_rms_us=r.residual_rms_us,
        n_edges=r.n_edges,
        n_tags=r.n_tags,
        n_matched=r.n_matched,
        n_extra_tags=r.n_extra_tags,
        n_missing_tags=r.n_missing_tags,
        recording=args.recording.name,
        recording_created_t_ns=int(samples.header.get("created_t_ns", 0)),
        code=code.as_dict(),
        tags_file=str(args.tags),
        line=settings.core.sync_out.line,
    )
    write_mapping(m, out)
    report = {
        "mapping": str(out),
        "drift_ppm": m.drift_ppm,
        **m.to_json(),
        "recording_read": rep.as_dict(),
        "board_ms_per_tick": 1 / BOARD_TICKS_PER_MS,
    }
    print(json.dumps(report, indent=1))
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("sync", _run, args)
