"""``stringpose correct``: move each list-mode event by the head's pose at its time, for reconstructors that cannot
follow motion in time.

    stringpose correct LISTMODE --recording RECORDING -o OUT [--scanner NAME.hscan] [--sync MAPPING]
                       [--invalid drop|separate] [--max-interp-ms MS] [--frame-s S]

LISTMODE is CASToR list mode (``.cdh``; its scanner's look-up table with ``--scanner``) or PETSIRD (``.petsird``,
whose header carries the scanner). Each event's line of response is moved by ``M(t)^-1`` -- the head's pose at
its time, from the recording on the scanner's clock through the sync mapping as ``stringpose export`` reads it --
back to the reference (the first motion frame), and re-binned to the nearest detector pair; the list mode is
written back in the same format, and any reconstructor then reconstructs a still head. Prints a JSON report
(stdout: JSON only): events corrected, without a pose, leaving the scanner, per frame. docs/reconstruction.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .common import CliError, add_config_arg, load_settings, run_main


def configure(p: argparse.ArgumentParser) -> None:
    p.description = __doc__.split("\n\n")[0]
    p.add_argument("listmode", type=Path, help="CASToR list mode (.cdh) or PETSIRD (.petsird)")
    p.add_argument("--recording", type=Path, required=True, help="the pose recording of the same acquisition")
    p.add_argument("-o", "--out", type=Path, required=True, help="the corrected list mode (same format)")
    p.add_argument("--scanner", type=Path, help="CASToR: the scanner's NAME.hscan (NAME.lut beside it) or .lut")
    p.add_argument("--sync", type=Path, help="the sync mapping (default RECORDING.sync.json)")
    p.add_argument(
        "--board-clock",
        action="store_true",
        help="take the list mode's ms as the board's clock from the first sample (no scanner; tests only)",
    )
    p.add_argument(
        "--invalid",
        choices=("drop", "separate"),
        default="drop",
        help="events where the recording has no valid pose: drop = left out (counted); separate = written "
        "uncorrected to OUT.no-pose.* (never corrected with an invented pose)",
    )
    p.add_argument(
        "--max-interp-ms",
        type=float,
        help="interpolate the pose between valid samples at most this far apart (default: the config's "
        "reconstruction.frame_max_gap_ms, 5); a longer gap has no pose",
    )
    p.add_argument("--frame-s", type=float, default=1.0, help="the report's frames, seconds (default 1)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    add_config_arg(p)


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..correct.run import CorrectError, CorrectOptions, correct_castor, correct_petsird
    from ..export.options import ExportOptions
    from .export import mapping_for

    settings = load_settings(args)
    rc = settings.reconstruction
    mapping = mapping_for(args.recording, args.sync, args.board_clock)
    if mapping is None and not args.board_clock:
        raise CliError(
            "no sync mapping: the poses would not be on the list mode's clock. Run `stringpose sync` first "
            "(or pass --sync MAPPING)",
            code=2,
        )
    if not (args.frame_s > 0):
        raise CliError("--frame-s must be > 0", code=2)
    if args.max_interp_ms is not None and not (0 < args.max_interp_ms <= 1000):
        raise CliError("--max-interp-ms must be in (0, 1000]", code=2)
    opts = CorrectOptions(
        export=ExportOptions(
            mapping=mapping,
            allow_board_clock=args.board_clock,
            scanner_from_ring=np.asarray(rc.scanner_from_ring, dtype=float),
            max_mm=rc.frame_max_mm,
            max_deg=rc.frame_max_deg,
            max_eps_mm=rc.frame_max_eps_mm,
            max_gap_ms=rc.frame_max_gap_ms,
        ),
        max_interp_ms=args.max_interp_ms if args.max_interp_ms is not None else rc.frame_max_gap_ms,
        invalid=args.invalid,
        frame_ms=1000.0 * args.frame_s,
        overwrite=args.force,
    )
    suffix = args.listmode.suffix.lower()
    t0 = time.perf_counter()
    try:
        if suffix == ".cdh":
            if args.scanner is None:
                raise CliError("CASToR list mode needs --scanner NAME.hscan (its look-up table NAME.lut)", code=2)
            rep = correct_castor(args.listmode, args.recording, args.scanner, args.out, opts)
        elif suffix in (".petsird", ".bin"):
            rep = correct_petsird(args.listmode, args.recording, args.out, opts)
        else:
            raise CliError(f"{args.listmode}: a CASToR header (.cdh) or a PETSIRD stream (.petsird)", code=2)
    except (CorrectError, OSError) as e:
        raise CliError(f"nothing written: {e}", code=2) from None
    rep["seconds"] = round(time.perf_counter() - t0, 3)
    print(json.dumps(rep, indent=1))
    if rep["no_pose"]:
        where = "left out" if args.invalid == "drop" else "written uncorrected apart"
        print(f"stringpose correct: {rep['no_pose']} events had no valid pose: {where}", file=sys.stderr)
    if rep["left_scanner"]:
        print(
            f"stringpose correct: {rep['left_scanner']} events ({100 * rep['left_scanner_share']:.2f} %) left the "
            "scanner when moved: not written; weight the normalisation by the time at each pose (docs)",
            file=sys.stderr,
        )
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("correct", _run, args)
