"""``stringpose calibrate``: calibration jobs and the calibration store, through the control plane.

    stringpose calibrate list                                   stored calibrations; * marks the active one
    stringpose calibrate show ID [--json]                       parameters, standard errors, validation
    stringpose calibrate activate ID                            send it to the core (any earlier id rolls back)
    stringpose calibrate plan [--radius-mm 15 --spacing-mm 5 --rotation-sets 5 --samples 20 ...] [--activate]
                                                                measure the paper's plan through the positioner
    stringpose calibrate plan --optimal [--n-poses 150 --optimal-rotation-deg 10]
                                                                a plan chosen for observability (150 poses)
    stringpose calibrate upload FILE.json|FILE.csv [--activate] solve a recorded dataset offline
    --model paper|paper+scale|offsets[+registration][+tcp][+scale]|select
                                                                the calibration model (paper; select: the data's;
                                                                offsets...: needs --initial a calibration id)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from stringpose_client.rest import ApiClient, Job

from ..api.models import CALIBRATION_MODEL_NAMES
from .common import CliError, add_api_args, add_config_arg, api_client, check_api, load_settings, run_main
from .jobs import follow_job


def configure(p: argparse.ArgumentParser) -> None:
    p.description = "Calibrate the kinematics against the robot, or from a dataset; list, show and activate results."
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")

    def common(sp: argparse.ArgumentParser) -> argparse.ArgumentParser:
        add_config_arg(sp)
        add_api_args(sp)
        return sp

    common(sub.add_parser("list", help="stored calibrations (* = active)"))
    s = common(sub.add_parser("show", help="one calibration: parameters, standard errors, validation"))
    s.add_argument("id")
    s.add_argument("--json", action="store_true", help="the whole record as JSON")
    a = common(sub.add_parser("activate", help="activate a stored calibration (or roll back to an earlier one)"))
    a.add_argument("id")

    def job_opts(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--holdout-every", type=int, default=5, help="every k-th pose is held out for validation (5)")
        sp.add_argument("--initial", default="designed", help="calibration whose geometry seeds the solve (designed)")
        sp.add_argument("--activate", action="store_true", help="activate the result when the job succeeds")
        sp.add_argument("--note", default="", help="stored with the calibration")
        sp.add_argument("--model", choices=CALIBRATION_MODEL_NAMES, default="paper",
                        help="calibration model: the paper's 7 per leg, + a length scale per leg, the attachment "
                        "points held at --initial's with the robot's registration, TCP offset, scales "
                        "(offsets+registration+tcp+scale and its subsets), or the one the held-out poses support "
                        "(paper)")
        sp.add_argument("--plain", action="store_true", help="a line per change instead of a progress bar")
        sp.add_argument("--json", action="store_true", help="print the job's result as JSON")

    pl = common(sub.add_parser("plan", help="measure a plan through the positioner (the robot) and solve",
                               description="The paper's plan: a lattice of points spacing-mm apart inside a ball "
                               "of radius-mm, repeated rotation-sets times with random rotations (738 poses with "
                               "the defaults). Needs the rig homed."))
    pl.add_argument("--radius-mm", type=float, default=15.0, help="lattice ball radius (15)")
    pl.add_argument("--spacing-mm", type=float, default=5.0, help="lattice spacing (5)")
    pl.add_argument("--rotation-sets", type=int, default=5, help="repeats with random rotations (5)")
    pl.add_argument("--rotation-sigma-deg", type=float, default=3.0, help="rotation spread (3)")
    pl.add_argument("--rotation-per", choices=("pass", "pose"), default="pass", help="draw rotations per pass|pose")
    pl.add_argument("--seed", type=int, default=0)
    pl.add_argument("--samples", type=int, default=20, help="samples averaged per waypoint (20)")
    pl.add_argument("--settle-s", type=float, default=0.05, help="wait after the robot settles (0.05 s)")
    pl.add_argument("--speed-mm-s", type=float, help="robot speed (positioner default)")
    pl.add_argument("--optimal", action="store_true",
                    help="a plan chosen for observability instead of the paper's (stringpose.calibration.optimal_plan)")
    pl.add_argument("--n-poses", type=int, default=150, help="poses of the --optimal plan (150)")
    pl.add_argument("--optimal-rotation-deg", type=float, default=10.0, help="rotation of its candidates (10)")
    job_opts(pl)
    up = common(sub.add_parser("upload", help="solve a dataset file offline (JSON or CSV)",
                               description="JSON {raw_lengths_mm: [[n]...], poses: [[6]...]} or CSV with columns "
                               "L1_mm..Ln_mm, x_mm, y_mm, z_mm, az_rad, ay_rad, ax_rad (or *_deg); n: the "
                               "rig's strings, 6-8."))
    up.add_argument("file", type=Path)
    job_opts(up)


def report_text(result: dict[str, Any]) -> str:
    """Parameters with standard errors and the held-out validation, from a calibration job's result or record."""
    rep = result.get("report", result)
    lines = []
    params = rep.get("parameters") or []
    if params:
        lines.append("leg    B_mm (x, y, z)                  H_mm (x, y, z)                dL_mm     sigma(dL)")
        for p in params:
            se = p.get("std_errors") or {}
            sd = se.get("dL_mm") if isinstance(se, dict) else None
            b = ", ".join(f"{v:8.3f}" for v in p["B_mm"])
            h = ", ".join(f"{v:8.3f}" for v in p["H_mm"])
            lines.append(f"{p['leg']:>3}  {b}   {h}   {p['dL_mm']:7.3f}   "
                         f"{'' if sd is None else f'{sd:.4f}'}")
    val = (rep.get("validation") or {})
    for name in ("calibrated", "initial"):
        v = val.get(name)
        if v:
            lines.append(f"held-out validation, {name:>10}: {v['n']} poses, translation RMS "
                         f"{v['translation_rms_mm']:.4f} mm, rotation RMS {v['rotation_rms_deg']:.4f} deg")
    return "\n".join(lines)


def _print_result(job: Job, as_json: bool) -> None:
    r = job.result or {}
    if as_json:
        print(json.dumps(r, indent=1))
        return
    print(f"calibration {r.get('calibration_id')} stored ({r.get('n_poses')} poses, dataset sha256 "
          f"{str(r.get('dataset_sha256', ''))[:12]}...)")
    text = report_text(r)
    if text:
        print(text)
    act = r.get("activation")
    if act:
        print(f"activation: {act.get('error') or 'active now (previous: ' + str(act.get('previous')) + ')'}")
    else:
        print(f"not active yet: `stringpose calibrate activate {r.get('calibration_id')}`")


def _main(args: argparse.Namespace) -> int:
    settings = load_settings(args)
    need_token = args.action in ("activate", "plan", "upload")
    with api_client(args, settings, need_token=need_token) as api:
        check_api(api)
        return _dispatch(api, args)


def _dispatch(api: ApiClient, args: argparse.Namespace) -> int:
    if args.action == "list":
        d = api.calibrations()
        active = d.get("active")
        for c in d.get("calibrations", []):
            mark = "*" if c.get("id") == active else " "
            desc = c.get("note") or c.get("source") or ""
            print(f"{mark} {c.get('id'):<40} {c.get('created_at', c.get('created', '')):<28} {desc}")
        for prob in d.get("problems") or []:
            print(f"  problem: {prob}")
        if active is None:
            print("(none active: `stringpose calibrate activate paper-table2` uses the paper's Table 2)")
        return 0
    if args.action == "show":
        rec = api.calibration(args.id)
        if args.json:
            print(json.dumps(rec, indent=1))
        else:
            print(f"{rec.get('id')}: source {rec.get('source')}, created {rec.get('created_at', '')}, "
                  f"rig {rec.get('rig_id', '')}")
            print(report_text(rec.get("report") or {}) or "(no solve report: imported geometry)")
        return 0
    if args.action == "activate":
        r = api.activate(args.id)
        print(f"calibration {r['id']} is active (previous: {r.get('previous')}); the core switched between two ticks")
        return 0
    common = dict(holdout_every=args.holdout_every, activate=args.activate, initial=args.initial, note=args.note,
                  model=args.model)
    if args.action == "plan":
        acq: dict[str, Any] = {"samples": args.samples, "settle_s": args.settle_s}
        if args.speed_mm_s is not None:
            acq["speed_mm_s"] = args.speed_mm_s
        plan = {"kind": "paper", "radius_mm": args.radius_mm, "spacing_mm": args.spacing_mm,
                "rotation_sets": args.rotation_sets, "rotation_sigma_deg": args.rotation_sigma_deg,
                "rotation_per": args.rotation_per, "seed": args.seed, "acquisition": acq}
        if args.optimal:
            plan = {"kind": "optimal", "n_poses": args.n_poses, "optimal_rotation_deg": args.optimal_rotation_deg,
                    "optimal_model": "paper" if args.model == "paper" else "paper+scale", "acquisition": acq}
        job = api.calibrate_plan(plan, **common)
    else:
        if not args.file.is_file():
            raise CliError(f"dataset file {args.file} does not exist", code=2)
        job = api.upload_dataset(args.file, **common)
    job = follow_job(api, job, label="calibration", plain=args.plain)
    _print_result(job, args.json)
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("calibrate", _main, args)
