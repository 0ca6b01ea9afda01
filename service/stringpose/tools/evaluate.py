"""``stringpose evaluate``: the paper's accuracy test through the control plane, with a progress bar.

    stringpose evaluate [--calibration ID] [--shells 1,2,...,10] [--motions translation,rotation]
                        [--samples 20] [--plot accuracy.png] [--json]

140 translational and 140 rotational poses by default (14 per shell of radius 1..10 mm / deg), measured through
the positioner, scored with the evaluated calibration and, side by side, the designed geometry. Prints the
paper's table layout and the reduction of the combined error epsilon.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import (
    CliError,
    add_api_args,
    add_config_arg,
    api_client,
    check_api,
    load_settings,
    parse_int_list,
    run_main,
)
from .jobs import follow_job


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run the paper's accuracy test (Tables 3 and 4) on the rig through the positioner, with a calibration "
        "(default: the active one) and the designed geometry side by side. Needs the rig homed."
    )
    add_config_arg(p)
    add_api_args(p)
    p.add_argument("--calibration", help="calibration id to evaluate (default: the active one)")
    p.add_argument("--shells", help="shell radii 1..10, comma-separated (default: all ten)")
    p.add_argument("--motions", default="translation,rotation", help="translation, rotation or both (both)")
    p.add_argument("--samples", type=int, default=20, help="samples averaged per pose (20)")
    p.add_argument("--settle-s", type=float, default=0.05, help="wait after the robot settles (0.05 s)")
    p.add_argument("--speed-mm-s", type=float, help="robot speed (positioner default)")
    p.add_argument("--plot", type=Path, help="save the error-vs-displacement plot (PNG) here")
    p.add_argument("--plain", action="store_true", help="a line per change instead of a progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON instead of the table")


def _main(args: argparse.Namespace) -> int:
    settings = load_settings(args)
    motions = [m.strip() for m in args.motions.split(",") if m.strip()]
    bad = [m for m in motions if m not in ("translation", "rotation")]
    if bad or not motions:
        raise CliError(f"--motions takes translation and/or rotation, got {args.motions!r}", code=2)
    shells = parse_int_list(args.shells, "--shells") if args.shells else None
    acq = {"samples": args.samples, "settle_s": args.settle_s}
    if args.speed_mm_s is not None:
        acq["speed_mm_s"] = args.speed_mm_s
    with api_client(args, settings, need_token=True) as api:
        check_api(api)
        job = api.start_evaluation(calibration_id=args.calibration, shells=shells, motions=motions, acquisition=acq)
        job = follow_job(api, job, label="evaluation", plain=args.plain)
        r = job.result or {}
        eval_id = r.get("evaluation_id", job.id)
        if args.json:
            print(json.dumps(r, indent=1))
        else:
            print(api.evaluation_table(eval_id))
            for kind, s in (r.get("summary") or {}).items():
                red = s.get("epsilon_reduction")
                print(f"{kind}: epsilon {s['epsilon_uncalibrated_mm']:.3f} mm (designed) -> "
                      f"{s['epsilon_calibrated_mm']:.3f} mm ({r.get('calibration_id')})"
                      f"{'' if red is None else f', reduced by {100 * red:.0f} %'}{_regions_text(s.get('regions'))}")
        if args.plot:
            args.plot.write_bytes(api.evaluation_plot(eval_id))
            print(f"plot saved to {args.plot}")
        print(f"report: {api.url}/api/v1/evaluations/{eval_id}")
    return 0


def _regions_text(counts: dict | None) -> str:
    """The test poses by region of the workspace (kinematics/workspace.py); "" for a report without them."""
    if not counts:
        return ""
    text = (
        f"; test poses {counts.get('valid', 0)} valid, {counts.get('ambiguous', 0)} ambiguous, "
        f"{counts.get('singular', 0)} singular"
    )
    return text + (f", {counts['outside']} outside" if counts.get("outside") else "")


def main(args: argparse.Namespace) -> int:
    return run_main("evaluate", _main, args)
