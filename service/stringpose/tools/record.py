"""``stringpose record``: write every pose sample of a rig, with its timestamps, to a recording file.

    stringpose record FILE [--duration S] [--rig rig1] [--zenoh-connect EP] [--meta key=value ...]

The file is append-only (length-prefixed msgpack frames with CRCs, see ``stringpose_client.recorder``): a crash
loses at most the last frame. Samples the writer could not keep up with are dropped and counted, never silently:
the count is printed, and written into the file. Read it back with ``stringpose_client.recorder.Recording``
(iterator, ``to_columns()``, ``to_csv()``) or ``stringpose record --read FILE`` for a summary.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

from .common import (
    CliError,
    add_config_arg,
    add_zenoh_args,
    core_alive,
    load_settings,
    open_zenoh,
    rig_of,
    run_main,
    zenoh_endpoints,
)


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Record every pose sample of a rig (with the core's timestamps and this host's arrival times) to FILE, "
        "until --duration passes or Ctrl-C; then print a summary read back from the file."
    )
    p.add_argument("file", type=Path, help="recording to write (never overwritten; by convention *.sprec)")
    add_config_arg(p)
    add_zenoh_args(p)
    p.add_argument("--duration", type=float, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--queue-size", type=int, default=65536, help="samples the writer may fall behind (65536)")
    p.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE", help="stored in the file's header")
    p.add_argument("--csv", type=Path, help="also export the samples as CSV here when done")
    p.add_argument("--read", action="store_true", help="do not record: print the summary of an existing FILE")
    p.add_argument("--quiet", action="store_true", help="no progress line every second")


def summary_text(summary: dict) -> str:
    s = summary
    lat = "" if s["latency_p50_us"] is None else (
        f"; latency (core's board reply -> this host) p50 {s['latency_p50_us']:.0f} us, "
        f"p99 {s['latency_p99_us']:.0f} us"
    )
    state = "complete" if s["complete"] else "NO TRAILER (the recorder did not close cleanly)"
    trunc = f"; {s['truncated_bytes']} bytes of a torn last frame ignored" if s["truncated_bytes"] else ""
    return (
        f"{s['path']}: {s['samples']} samples ({s['valid']} valid, {100 * s['valid_fraction']:.1f} %) over "
        f"{s['duration_s']:.2f} s = {s['rate_hz']:.1f} Hz; dropped by the recorder {s['dropped_by_recorder']}; "
        f"missed upstream {s['missed_upstream']} in {s['seq_gaps']} gaps (recovered from the core: "
        f"{s.get('recovered', 0)}, lost: {s.get('lost_upstream', 0)}){lat}; {state}{trunc}"
    )


def _main(args: argparse.Namespace) -> int:
    from stringpose_client.recorder import Recorder, Recording, RecordingError

    if args.read:
        try:
            r = Recording(args.file)
            summary = r.summary()
        except (OSError, RecordingError) as exc:
            raise CliError(f"cannot read {args.file}: {exc}") from None
        print(summary_text(summary))
        print(json.dumps({"header": r.header, "trailer": r.trailer}, default=str))
        return 0
    meta = {}
    for kv in args.meta:
        k, sep, v = kv.partition("=")
        if not sep or not k:
            raise CliError(f"--meta takes KEY=VALUE, got {kv!r}", code=2)
        meta[k] = v
    if args.file.exists():
        raise CliError(f"{args.file} already exists; a recording is never overwritten: choose another name", code=2)
    settings = load_settings(args)
    rig = rig_of(args, settings)
    endpoints = zenoh_endpoints(args, settings)
    session = open_zenoh(endpoints, args.zenoh_mode, timeout_s=3.0, config_file=settings.zenoh.config_file)
    try:
        if not core_alive(session, rig, 2.0):
            print(f"stringpose record: warning: no core of rig {rig!r} is alive behind {', '.join(endpoints)} yet "
                  "(no liveliness token); recording whatever arrives", flush=True)
        rec = Recorder(args.file, rig, session=session, queue_size=args.queue_size,
                       meta={"endpoints": endpoints, **meta})
        print(f"stringpose record: recording stringpose/{rig}/pose to {args.file}"
              f"{'' if args.duration is None else f' for {args.duration:g} s'}; Ctrl-C stops", flush=True)
        stop = threading.Event()
        t_end = None if args.duration is None else time.monotonic() + args.duration
        try:
            while not stop.is_set():
                left = None if t_end is None else t_end - time.monotonic()
                if left is not None and left <= 0:
                    break
                stop.wait(1.0 if left is None else min(1.0, left))
                if not args.quiet:
                    st = rec.stats
                    print(f"  {st['written']} written, {st['dropped']} dropped, {st['bytes'] / 1e6:.1f} MB",
                          flush=True)
        except KeyboardInterrupt:
            pass
        final = rec.close()
    finally:
        session.close()
    if final["error"]:
        print(f"stringpose record: write errors ({final['write_errors']}): {final['error']}", flush=True)
    summary = Recording(args.file).summary()
    print(summary_text(summary), flush=True)
    if args.csv:
        n = Recording(args.file).to_csv(args.csv)
        print(f"stringpose record: {n} rows written to {args.csv}")
    if summary["samples"] == 0:
        raise CliError(f"no sample arrived on stringpose/{rig}/pose; is the core running and publishing?")
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("record", _main, args)
