"""Eight strings on the emulated rig: valid fraction on a walk (quiet, and beside CPU hogs), the pose error with one
string excluded, and how fast a failed string is caught -- each beside the six-string rig measured in the same run.

    .venv/bin/python bench/redundant_rig.py [--seconds 10] [--hogs 2] [--fault-seconds 3]

For six strings (Table 2) and eight (config/geometry-table2-plus-2.yaml) in turn: the emulated rig (emulator and core
as separate processes on loopback, homed with the emulator's true offsets, the true geometry as the calibration, the
subject walking; tests/support/loadrig.py) with the core *without* real-time priority (``core.realtime_priority: 0``),
measured by an independent subscriber for ``--seconds`` quiet and ``--seconds`` beside ``--hogs`` CPU-bound
processes at normal priority. Every VALID sample is judged against the emulator's truth (0.5 mm / 0.2 deg). Then, on
the eight-string rig, string 3 is detached (the spring reels it in at 500 mm/s) for ``--fault-seconds``: the
readings from the first one whose residual shows it to the first that excludes it (the detection latency), and the
error against the truth of the VALID samples with it excluded (their median).

Prints a table, then ONE JSON line: each figure, and the eight-string figures as ratios to the six-string ones of
the same run (a shared host: compare runs of one session only; the load average of each phase is given).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.support.faultkit import check_against_truth  # noqa: E402
from tests.support.loadrig import LoadedRig  # noqa: E402

from stringpose.config import CONFIG_DIR, PUBLISHED_CALIBRATION_FILE  # noqa: E402
from stringpose_client.messages import Flags  # noqa: E402

FAULT_LEG = 2


def _fault(rig: LoadedRig, seconds: float) -> dict:
    """Detach one string of the running eight-string rig -> detection latency (readings) and the pose error with
    it excluded (median, worst; mm) against the truth."""
    rig.samples.take()
    rig.truth.take()
    rig.samples.active = rig.truth.active = True
    time.sleep(0.5)
    r = rig.call(f"{rig.keys.emulator_cmd}/fault", {"kind": "detach", "leg": FAULT_LEG})
    assert r.get("ok"), r
    time.sleep(seconds)
    rig.samples.active = rig.truth.active = False
    rig.call(f"{rig.keys.emulator_cmd}/fault", {"kind": "clear"})
    samples = sorted(rig.samples.take(), key=lambda s: s.seq)
    truth = rig.truth.take()
    ok = [s for s in samples if not s.flags & (Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR)]  # readings
    shows = next((k for k, s in enumerate(ok) if abs(s.string_residual_mm[FAULT_LEG]) > 0.2 or not s.valid), None)
    named = next((k for k, s in enumerate(ok) if s.string_excluded[FAULT_LEG]), None)
    excluded = [s for s in samples if s.string_excluded[FAULT_LEG]]
    chk = check_against_truth(excluded, truth)
    err = np.asarray(chk.err_mm)
    return {
        "latency_readings": None if shows is None or named is None else named - shows,
        "excluded_samples": len(excluded),
        "excluded_valid": sum(s.valid for s in excluded),
        "excluded_err_median_mm": float(np.median(err)) if err.size else None,
        "excluded_err_max_mm": float(err.max()) if err.size else None,
        "violations": len(chk.violations),
    }


def _measure(geometry: Path, seconds: float, hogs: int, fault_s: float) -> dict:
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp, LoadedRig(Path(tmp), "off", geometry) as rig:
        for name, h in (("quiet", 0), ("loaded", hogs)):
            m = rig.measure(seconds, hogs=h)
            out[name] = {"valid": m.valid_fraction, "received": m.received_fraction, "violations": len(m.violations),
                         "load_1min": m.load_1min, "realtime": m.realtime}  # fmt: skip
        if "plus-2" in geometry.name:
            out["fault"] = _fault(rig, fault_s)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="each quiet and each loaded phase (default 10)")
    ap.add_argument("--hogs", type=int, default=2, help="CPU-bound processes beside the rig (default 2)")
    ap.add_argument("--fault-seconds", type=float, default=3.0, help="the detached string's run (default 3)")
    args = ap.parse_args()
    six = _measure(PUBLISHED_CALIBRATION_FILE, args.seconds, args.hogs, args.fault_seconds)
    eight = _measure(CONFIG_DIR / "geometry-table2-plus-2.yaml", args.seconds, args.hogs, args.fault_seconds)
    print("| strings | quiet valid | loaded valid | loaded/quiet | violations | load 1 min quiet/loaded |")
    print("|---|---|---|---|---|---|")
    for n, d in ((6, six), (8, eight)):
        q, lo = d["quiet"], d["loaded"]
        print(f"| {n} | {q['valid']:.3f} | {lo['valid']:.3f} | {lo['valid'] / max(q['valid'], 1e-9):.3f} | "
              f"{q['violations'] + lo['violations']} | {q['load_1min']:.1f} / {lo['load_1min']:.1f} |")  # fmt: skip
    print("fault on string 3 of eight:", json.dumps(eight.get("fault")))
    ratios = {
        "quiet_valid_8_over_6": eight["quiet"]["valid"] / max(six["quiet"]["valid"], 1e-9),
        "loaded_valid_8_over_6": eight["loaded"]["valid"] / max(six["loaded"]["valid"], 1e-9),
    }
    print(json.dumps({"bench": "redundant_rig", "seconds": args.seconds, "hogs": args.hogs, "cpus": os.cpu_count(),
                      "six": six, "eight": eight, "ratios": ratios}))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
