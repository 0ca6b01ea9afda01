"""Record a rig's poses for image reconstruction: every sample with its timestamps, then read the file back.

    ./scripts/demo                       # in one terminal: the emulated rig, homed and calibrated
    .venv/bin/python examples/reconstruction_recorder.py --seconds 10 [--out scan1.sprec]

For motion correction, each PET event (list-mode, with the scanner's timestamps) needs the head pose at its time.
The recording keeps, per sample: the core's host wall clock ``t_ns`` and monotonic ``t_mono_ns`` at the board's
reply, the board's own ``board_ticks``, this host's arrival times, the pose, the six lengths, ``valid`` and
``flags``. Only samples with ``valid`` true may be used for correction; gaps in ``seq`` are ticks that never
reached this host, and samples this recorder could not write in time are counted as drops (in the file too).
Only stringpose_client is needed (numpy is used only if installed, for the last lines).
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from stringpose_client.recorder import Recorder, Recording


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rig", default="rig1")
    p.add_argument("--zenoh-connect", action="append", metavar="EP", help="core or router (tcp/127.0.0.1:7447)")
    p.add_argument("--seconds", type=float, default=10.0, help="how long to record (10 s)")
    p.add_argument("--out", help="recording file (default: recording-<time>.sprec)")
    args = p.parse_args(argv)
    out = args.out or time.strftime("recording-%Y%m%d-%H%M%S.sprec")
    connect = args.zenoh_connect or ["tcp/127.0.0.1:7447"]

    try:
        rec = Recorder(out, args.rig, connect, meta={"purpose": "example"})
    except (ConnectionError, FileExistsError) as exc:
        print(f"reconstruction_recorder: {exc}", file=sys.stderr)
        return 1
    print(f"recording stringpose/{args.rig}/pose from {', '.join(connect)} to {out} for {args.seconds:g} s",
          flush=True)
    try:
        t_end = time.monotonic() + args.seconds
        while time.monotonic() < t_end:
            time.sleep(min(1.0, max(0.0, t_end - time.monotonic())))
            st = rec.stats
            print(f"  {st['written']} samples written, {st['dropped']} dropped", flush=True)
    except KeyboardInterrupt:
        pass
    final = rec.close()
    print(f"closed: {final['written']} written, {final['dropped']} dropped, {final['bytes'] / 1e6:.2f} MB")

    r = Recording(out)
    s = r.summary()
    print(f"read back: {s['samples']} samples, {s['valid']} valid ({100 * s['valid_fraction']:.1f} %), "
          f"{s['rate_hz']:.1f} Hz over {s['duration_s']:.2f} s; recorder drops {s['dropped_by_recorder']}; "
          f"missed upstream {s['missed_upstream']} in {s['seq_gaps']} gaps; complete {s['complete']}")
    if s["latency_p50_us"] is not None:
        print(f"transport latency (board reply -> this host): p50 {s['latency_p50_us']:.0f} us, "
              f"p99 {s['latency_p99_us']:.0f} us")
    cols = r.to_columns(valid_only=True)
    if cols["seq"]:
        for name in ("x_mm", "y_mm", "z_mm"):
            v = cols[name]
            print(f"  {name}: {min(v):+8.3f} .. {max(v):+8.3f}")
        for name in ("a_z_rad", "a_y_rad", "a_x_rad"):
            v = cols[name]
            print(f"  {name[:-4]}_deg: {math.degrees(min(v)):+7.3f} .. {math.degrees(max(v)):+7.3f}")
        first = next(iter(r.samples(valid_only=True)))
        print(f"first valid sample: seq {first.sample.seq} t_ns {first.sample.t_ns} pos_mm "
              f"{[round(c, 3) for c in first.sample.pos_mm]} quat_wxyz {[round(c, 5) for c in first.sample.quat_wxyz]}")
    rc = 0 if s["samples"] else 1
    try:
        import numpy  # noqa: F401 - optional
    except ImportError:
        return rc
    arr = r.to_columns(valid_only=True, numpy=True)
    print(f"as numpy: {len(arr['seq'])} rows x {len(arr)} columns (e.g. arr['t_ns'], arr['x_mm'])")
    return rc


if __name__ == "__main__":
    sys.exit(main())
