"""``stringpose home``: home the six string encoders through the control plane, with progress per string.

    stringpose home [--url http://127.0.0.1:8000] [--token-file F] [--timeout 120] [--no-gesture] [--plain]

The API puts the core in homing mode; on the emulated rig the robot performs the homing gesture (on a real rig,
draw each string back towards its encoder past its first index pulse, then let it out). When every string's
index has latched, the API computes each encoder's offset, sends it to the core and saves it.
"""

from __future__ import annotations

import argparse
import json

from stringpose_client.rest import ApiClient, Job

from .common import add_api_args, add_config_arg, api_client, check_api, load_settings, run_main
from .jobs import follow_job


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Home the encoders: wait for every string's first index pulse, compute and send the offsets. On the "
        "emulated rig the robot performs the homing gesture; on a real rig draw each string back past its index."
    )
    add_config_arg(p)
    add_api_args(p)
    p.add_argument("--timeout", type=float, help="give up after this many seconds (default: api.homing_timeout_s)")
    p.add_argument("--no-gesture", action="store_true", help="do not ask the robot for the homing gesture")
    p.add_argument("--plain", action="store_true", help="a line per change instead of a progress bar")
    p.add_argument("--json", action="store_true", help="print the job's result as JSON")


def strings_text(job: Job) -> str:
    """'1✓ 2✓ 3· ...' from the job's per-string detail."""
    strings = job.progress.detail.get("strings") or []
    return " ".join(f"{s['leg']}{'✓' if s.get('latched') else '·'}" for s in strings)


def run_homing(api: ApiClient, *, plain: bool, timeout_s: float | None = None, gesture: bool = True,
               console=None) -> Job:
    job = api.start_homing(timeout_s=timeout_s, gesture=gesture)
    wait = None if timeout_s is None else timeout_s + 30.0
    return follow_job(api, job, label="homing", plain=plain, timeout_s=wait, extra=strings_text, console=console)


def _main(args: argparse.Namespace) -> int:
    settings = load_settings(args)
    with api_client(args, settings, need_token=True) as api:
        check_api(api)
        job = run_homing(api, plain=args.plain, timeout_s=args.timeout, gesture=not args.no_gesture)
        r = job.result or {}
        if args.json:
            print(json.dumps(r, indent=1))
        else:
            offs = r.get("offsets_counts") or []
            reads = r.get("readings_mm") or []
            print(f"homed (job {job.id}): offsets {offs} counts; string lengths now "
                  f"{', '.join(f'{v:.2f}' for v in reads)} mm")
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("home", _main, args)
