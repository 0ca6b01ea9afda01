"""``stringpose export``: a recording's poses for image reconstruction, on the scanner's clock.

    stringpose export RECORDING --to petsird|castor|yrt-pet|csv [--sync MAPPING] [--frames MM,DEG|eps=MM] -o OUT

The times come from the sync mapping (``stringpose sync``; default RECORDING.sync.json); without one the export
is refused unless ``--board-clock`` (times then on the board's clock from the first sample, and said so). The
transforms are in scanner coordinates through ``reconstruction.scanner_from_ring`` of the config. Prints a JSON
report (stdout holds the JSON only; sentences about damage and gaps go to stderr): files and bytes written,
samples, motion frames, gaps (never bridged), and what of the recording was not intact. ``--board-clock`` is
honoured even when RECORDING.sync.json exists. Each format's layout, transform direction and frame:
docs/reconstruction.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .common import CliError, add_config_arg, load_settings, run_main

_GAP_NOTE = {
    "yrt-pet": "a line with error 1 at each gap's start, but yrt-pet does not use the error: it corrects a gap's "
    "events with the pose held from before it (stringpose correct --invalid drop leaves them out)",
    "castor": "seconds without a valid sample repeat the last trigger's transform",
    "petsird": "no gantry block covers a gap",
    "csv": "their samples are written with valid 0",
    "mcap": "their samples are written as they are",
}


def configure(p: argparse.ArgumentParser) -> None:
    from ..export import WRITERS

    p.description = __doc__.split("\n\n")[0]
    p.add_argument("recording", type=Path)
    p.add_argument("--to", required=True, choices=sorted(WRITERS), help="the format")
    p.add_argument(
        "-o",
        "--out",
        type=Path,
        required=True,
        help="output file (castor: a base name: OUT.dyn, OUT.deformation.conf)",
    )
    p.add_argument("--sync", type=Path, help="the sync mapping (default RECORDING.sync.json)")
    p.add_argument(
        "--board-clock",
        action="store_true",
        help="export on the board's clock (ms from the first sample), not the scanner's, even if a mapping exists",
    )
    p.add_argument(
        "--frames",
        metavar="MM,DEG|eps=MM",
        help="motion frame thresholds: a new frame after MM of translation or DEG of rotation "
        "(config reconstruction.frame_max_mm / frame_max_deg: 1,1); eps=MM: when the paper's combined "
        "eps = d + 100 mm * tan(theta) of the motion exceeds MM (config reconstruction.frame_max_eps_mm)",
    )
    p.add_argument("--petsird-module-types", type=int, default=1, help="transforms per gantry block (petsird)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    add_config_arg(p)


def _frames(text: str | None, settings) -> tuple[float, float, float | None]:
    """-> (max_mm, max_deg, max_eps_mm or None)."""
    rc = settings.reconstruction
    if text is None:
        return rc.frame_max_mm, rc.frame_max_deg, rc.frame_max_eps_mm
    t = text.strip()
    if t.lower().startswith("eps="):
        try:
            eps = float(t[4:])
        except ValueError:
            raise CliError(f"--frames {text!r}: expected eps=MM, e.g. eps=0.8", code=2) from None
        if not (eps > 0 and eps < 1e3):
            raise CliError("--frames: the eps threshold must be > 0 (mm)", code=2)
        return rc.frame_max_mm, rc.frame_max_deg, eps
    try:
        mm, deg = (float(v) for v in t.split(","))
    except ValueError:
        raise CliError(f"--frames {text!r}: expected MM,DEG (e.g. 1,0.5) or eps=MM (e.g. eps=0.8)", code=2) from None
    if not (mm > 0 and deg > 0):
        raise CliError("--frames: both thresholds must be > 0", code=2)
    return mm, deg, None


def mapping_for(recording: Path, sync: Path | None, board_clock: bool):
    """The sync mapping to use: ``sync`` or ``RECORDING.sync.json`` -- none with ``board_clock`` (honoured even
    when the sidecar exists; with ``sync`` as well it is an error). CliError when the mapping does not read or
    belongs to another recording."""
    from stringpose_client.recording_format import RecordingError

    from ..export.samples import read_samples
    from ..sync.mapping import MappingError, read_mapping, sidecar_path

    if board_clock and sync is not None:
        raise CliError("--board-clock and --sync: choose one (the board's clock, or the scanner's via MAPPING)", code=2)
    if board_clock:
        return None
    path = sync or sidecar_path(recording)
    if sync is None and not path.exists():
        return None
    try:
        header = read_samples(recording)[0].header if path.exists() else None
        return read_mapping(path, header)
    except (MappingError, RecordingError, OSError) as e:
        raise CliError(str(e), code=2) from None


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from stringpose_client.recording_format import RecordingError

    from ..export import writer
    from ..export.options import ExportError, ExportOptions

    settings = load_settings(args)
    max_mm, max_deg, max_eps_mm = _frames(args.frames, settings)
    mapping = mapping_for(args.recording, args.sync, args.board_clock)
    if args.petsird_module_types < 1:
        raise CliError("--petsird-module-types must be >= 1", code=2)
    opts = ExportOptions(
        mapping=mapping,
        allow_board_clock=args.board_clock,
        scanner_from_ring=np.asarray(settings.reconstruction.scanner_from_ring, dtype=float),
        max_mm=max_mm,
        max_deg=max_deg,
        max_eps_mm=max_eps_mm,
        max_gap_ms=settings.reconstruction.frame_max_gap_ms,
        petsird_module_types=args.petsird_module_types,
        overwrite=args.force,
    )
    t0 = time.perf_counter()
    try:
        rep = writer(args.to)(args.recording, args.out, opts)
    except (ExportError, RecordingError, OSError, ValueError) as e:
        raise CliError(f"nothing exported: {e}", code=2) from None
    d = rep.as_dict()
    d["seconds"] = round(time.perf_counter() - t0, 3)
    print(json.dumps(d, indent=1, default=str))  # stdout is the JSON report only; sentences go to stderr
    if d["read"]["problems"]:
        print("stringpose export: the recording was not intact: " + "; ".join(d["read"]["problems"]), file=sys.stderr)
    if d["gaps"]:
        print(
            f"stringpose export: {len(d['gaps'])} gaps (invalid or missing samples): " + _GAP_NOTE.get(args.to, ""),
            file=sys.stderr,
        )
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("export", _run, args)
