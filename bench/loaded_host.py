"""The pose stream on a loaded host (issue 25): issue 25's table, re-measured, and a long walk beside two CPU hogs.

    .venv/bin/python bench/loaded_host.py [--seconds 20] [--walk-seconds 60] [--hogs 2] [--skip-walk]

For each set-up -- the core as shipped (real-time where this host permits: here it is asked for and, when permitted,
granted) and the core refused real-time (CAP_SYS_NICE dropped with ``setpriv``, ``ulimit -r 0``; configured off where
that cannot be done) -- the emulated rig (emulator, core as separate processes on loopback, homed, the emulator's
true geometry as the calibration, the subject walking) is measured by an independent subscriber (this process) for
``--seconds`` quiet, then ``--seconds`` beside ``--hogs`` CPU-bound processes at normal priority. Then, as shipped,
``--walk-seconds`` of walking beside the hogs (the issue's closing figure). Every VALID sample is judged against the
emulator's truth (0.5 mm / 0.2 deg; tests/support/faultkit.py). The emulator runs as shipped (its board loop
real-time where permitted: it stands in for hardware a loaded host does not starve).

Prints a table, then ONE JSON line: per set-up the received and valid fractions quiet and loaded, each loaded figure
also as a ratio to the same set-up's quiet figure measured in the same run, the violations (must be 0), and the
host's 1-minute load average during each phase (a shared host: compare runs of one session only).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.support.loadrig import LoadedRig, refused_prefix  # noqa: E402

DUMPS = Path(os.environ.get("STRINGPOSE_BENCH_DUMPS", tempfile.gettempdir()))  # violations' evidence goes here


def _phase(rig: LoadedRig, seconds: float, hogs: int, name: str) -> dict:
    dump = DUMPS / f"loaded-host-violations-{name}.jsonl"
    m = rig.measure(seconds, hogs=hogs, dump=dump)
    d = m.as_dict()
    if m.violations:
        d["dump"] = str(dump)
        print(
            f"{name}: {len(m.violations)} VALID samples off the truth, e.g. (seq, mm, deg, flags) "
            f"{m.violations[:5]}; every sample and the truth in {dump}",
            flush=True,
        )
    return d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="each quiet and each loaded phase (default 20)")
    ap.add_argument("--walk-seconds", type=float, default=60.0, help="the long walk beside the hogs (default 60)")
    ap.add_argument("--hogs", type=int, default=2, help="CPU-bound processes beside the rig (default 2)")
    ap.add_argument("--skip-walk", action="store_true", help="no long walk")
    args = ap.parse_args()
    refused = "refused" if refused_prefix() is not None else "off"
    out: dict = {"bench": "loaded_host", "seconds": args.seconds, "hogs": args.hogs, "cpus": os.cpu_count(),
                 "setups": {}}  # fmt: skip
    rows = []
    with tempfile.TemporaryDirectory(prefix="loaded-host-") as tmp:
        for name, mode in (("as shipped", "default"), (f"real-time {refused}", refused)):
            d = Path(tmp) / mode
            d.mkdir()
            with LoadedRig(d, mode) as rig:
                quiet = _phase(rig, args.seconds, 0, f"{mode}-quiet")
                loaded = _phase(rig, args.seconds, args.hogs, f"{mode}-loaded")
            setup = {
                "core_realtime": loaded["realtime"],
                "quiet": {k: quiet[k] for k in ("received", "valid", "violations", "load_1min")},
                "loaded": {k: loaded[k] for k in ("received", "valid", "violations", "load_1min")},
                "truth_loaded": loaded["truth"],
                "loaded_vs_quiet": {
                    "received": loaded["received"] / quiet["received"] if quiet["received"] else None,
                    "valid": loaded["valid"] / quiet["valid"] if quiet["valid"] else None,
                },
                "max_error_mm": max(filter(None, (quiet["truth"]["max_mm"], loaded["truth"]["max_mm"])), default=None),
            }
            out["setups"][name] = setup
            rows.append((name, setup))
        if not args.skip_walk:
            d = Path(tmp) / "walk"
            d.mkdir()
            with LoadedRig(d, "default") as rig:
                walk = _phase(rig, args.walk_seconds, args.hogs, "walk")
            out["walk"] = {
                k: walk[k] for k in ("seconds", "received", "valid", "violations", "realtime", "load_1min", "truth")
            }
    print(f"\n| set-up | quiet: received / valid | {args.hogs} CPU hogs: received / valid | loaded/quiet valid | "
          "core real-time | load (quiet, loaded) |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for name, s in rows:
        q, lo = s["quiet"], s["loaded"]
        ratio = s["loaded_vs_quiet"]["valid"]
        print(f"| {name} | {q['received']:.3f} / {q['valid']:.3f} | {lo['received']:.3f} / {lo['valid']:.3f} | "
              f"{ratio if ratio is None else round(ratio, 3)} | {s['core_realtime']} | "
              f"{q['load_1min']:.1f}, {lo['load_1min']:.1f} |")  # fmt: skip
    if "walk" in out:
        w = out["walk"]
        print(f"\nwalk {w['seconds']:g} s beside {args.hogs} hogs, as shipped: received {w['received']:.3f}, valid "
              f"{w['valid']:.3f}, violations {w['violations']}, load {w['load_1min']:.1f}")  # fmt: skip
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
