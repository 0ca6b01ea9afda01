"""Six and eight strings on the emulated rig, the core without real-time: the valid fraction quiet and beside CPU
hogs, why the invalid samples are invalid, and how fast a detached string is caught -- both rigs in the same run.

    .venv/bin/python bench/redundant_rig.py [--seconds 10] [--hogs 2] [--fault-seconds 3] [--repeats 3]

For six strings (Table 2) and eight (config/geometry-table2-plus-2.yaml) in turn: the emulated rig (emulator and core
as separate processes on loopback, homed with the emulator's true offsets, the true geometry as the calibration, the
subject walking; tests/support/loadrig.py). The core runs *without* real-time: ``core.realtime_priority: 0`` and,
where this host can, started without the permission as well (CAP_SYS_NICE dropped with ``setpriv``, ``ulimit -r
0``). The emulator runs as shipped (its board loop real-time: it stands in for hardware).

What is judged is the core's own record, not what an observer happened to receive: each window's seqs are read back
from the core's pose history once the hogs have ended (tests/support/core_record.py), so every tick of the window
is counted -- published, skipped by the core, or missing (must be 0) -- and the valid fraction is of the window's
ticks. This process only needs the emulator's truth on time to judge the samples: it runs SCHED_FIFO 30 (below the
emulator's board loop; its children at normal priority) where the host permits, and reports its own CPU share and
how much of the truth and of the live stream it received. Every VALID sample is judged against the truth
(0.5 mm / 0.2 deg; tests/support/faultkit.py); the invalid ones are counted by their flags.

Then, on each rig, string 3 is detached (the spring reels it in at 500 mm/s) for ``--fault-seconds``, quiet: the
readings from the first one that may have been sampled after the fault began to the first that shows it caught
(eight strings: the string excluded; six: the pose invalid), and the pose error against the truth of the VALID
samples with it excluded (eight strings).

``--repeats`` rigs of each kind, six and eight in turn (the other work on a shared host falls on both alike). Prints
a table of medians, then ONE JSON line: the medians, every rig's figures, and the eight-string medians as ratios to
the six-string ones of the same run (a shared host: compare runs of one session only; the load average of each
phase is given).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.support.faultkit import READ_FAILED, check_against_truth, data_time_bounds_ns  # noqa: E402
from tests.support.loadrig import LoadedRig, observer_realtime, refused_prefix  # noqa: E402

from stringpose.config import CONFIG_DIR, PUBLISHED_CALIBRATION_FILE  # noqa: E402

FAULT_LEG = 2


def _caught(s, redundant: bool) -> bool:
    return bool(s.string_excluded[FAULT_LEG]) if redundant else not s.valid


def _fault(rig: LoadedRig, seconds: float, redundant: bool) -> dict:
    """Detach string 3 of the running rig -> detection latency (readings from the first that may show it to the
    first that has it caught) and, with eight strings, the pose error with it excluded against the truth."""
    sent: list[int] = []

    def detach() -> None:
        time.sleep(0.5)
        sent.append(time.monotonic_ns())
        r = rig.call(f"{rig.keys.emulator_cmd}/fault", {"kind": "detach", "leg": FAULT_LEG})
        assert r.get("ok"), r
        time.sleep(seconds)

    try:
        w = rig.record(seconds + 0.5, 0, during=detach)
    finally:
        rig.call(f"{rig.keys.emulator_cmd}/fault", {"kind": "clear"})
    readings = [s for s in w.record.samples if not s.flags & READ_FAILED]
    _, latest, _ = data_time_bounds_ns(readings)
    after = next((k for k, t in enumerate(latest.tolist()) if t >= sent[0]), None)  # may have been sampled after it
    caught = next((k for k, s in enumerate(readings) if k >= (after or 0) and _caught(s, redundant)), None)
    out = {"readings_after_onset": None if after is None else len(readings) - after,
           "latency_readings": None if after is None or caught is None else caught - after,
           "violations": len(check_against_truth(w.record.samples, w.truth).violations),
           "missing": len(w.record.missing)}  # fmt: skip
    if redundant:
        excluded = [s for s in w.record.samples if s.string_excluded[FAULT_LEG] and s.valid]
        err = np.asarray(check_against_truth(excluded, w.truth).err_mm)
        out |= {"excluded_valid": len(excluded), "excluded_err_median_mm": float(np.median(err)) if err.size else None,
                "excluded_err_max_mm": float(err.max()) if err.size else None}  # fmt: skip
    return out


def _measure(geometry: Path, seconds: float, hogs: int, fault_s: float, core_rt: str) -> dict:
    redundant = "plus-2" in geometry.name
    history = int((max(seconds, fault_s + 0.5) + 30.0) * 1000)  # the window and the time to read it back
    with tempfile.TemporaryDirectory() as tmp, LoadedRig(Path(tmp), core_rt, geometry, history) as rig:
        out = {name: rig.record(seconds, h).summary() for name, h in (("quiet", 0), ("loaded", hogs))}
        out["fault"] = _fault(rig, fault_s, redundant)
    return out


GEOMETRIES = {6: PUBLISHED_CALIBRATION_FILE, 8: CONFIG_DIR / "geometry-table2-plus-2.yaml"}


def _combined(runs: list[dict]) -> dict:
    """The runs of one rig -> medians of the fractions and costs, totals of what must be 0, every latency."""
    med = lambda f: float(np.median([f(r) for r in runs]))  # noqa: E731
    reasons: Counter = Counter()
    for r in runs:
        reasons.update(r["loaded"]["reasons"]["by_flag"])
    return {
        **{f"{ph}_{k}": med(lambda r, ph=ph, k=k: r[ph][k]) for ph in ("quiet", "loaded")
           for k in ("published", "valid", "valid_of_published", "received_live", "core_cpu_us_per_sample",
                     "load_1min")},
        "violations": sum(r[ph]["violations"] for r in runs for ph in ("quiet", "loaded", "fault")),
        "inconsistent": sum(r[ph]["inconsistent"] for r in runs for ph in ("quiet", "loaded")),
        "missing": sum(r[ph]["missing"] for r in runs for ph in ("quiet", "loaded", "fault")),
        "loaded_invalid_by_flag": dict(reasons.most_common()),
        "detach_latency_readings": [r["fault"]["latency_readings"] for r in runs],
        "excluded_err_median_mm": [r["fault"].get("excluded_err_median_mm") for r in runs],
    }  # fmt: skip


def _row(n: int, c: dict) -> str:
    flags = ", ".join(f"{k} {v}" for k, v in list(c["loaded_invalid_by_flag"].items())[:3]) or "-"
    return (f"| {n} | {c['quiet_published']:.3f} / {c['quiet_valid']:.3f} | {c['loaded_published']:.3f} / "
            f"{c['loaded_valid']:.3f} | {c['loaded_valid_of_published']:.3f} | {c['violations']} | {flags} | "
            f"{c['detach_latency_readings']} | "
            f"{c['quiet_core_cpu_us_per_sample']:.0f} / {c['loaded_core_cpu_us_per_sample']:.0f} | "
            f"{c['loaded_received_live']:.3f} | {c['quiet_load_1min']:.1f} / "
            f"{c['loaded_load_1min']:.1f} |")  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="each quiet and each loaded phase (default 10)")
    ap.add_argument("--hogs", type=int, default=2, help="CPU-bound processes beside the rig (default 2)")
    ap.add_argument("--fault-seconds", type=float, default=3.0, help="the detached string's run (default 3)")
    ap.add_argument("--repeats", type=int, default=3, help="rigs of each kind, six and eight in turn (default 3)")
    args = ap.parse_args()
    observer = observer_realtime()  # before any Zenoh session: its threads inherit it
    core_rt = "off+refused" if refused_prefix() else "off"
    runs: dict[int, list[dict]] = {6: [], 8: []}
    for _ in range(args.repeats):  # in turn, so that the other work on a shared host falls on both alike
        for n, geometry in GEOMETRIES.items():
            runs[n].append(_measure(geometry, args.seconds, args.hogs, args.fault_seconds, core_rt))
    six, eight = _combined(runs[6]), _combined(runs[8])
    print(f"core: {core_rt}; this observer: {observer}; medians of {args.repeats} rigs each")
    print(f"| strings | quiet published / valid | {args.hogs} hogs published / valid | valid of published (hogs) | "
          "VALID off the truth | "
          "invalid beside the hogs, by flag | detach caught after (readings) | core CPU us per sample quiet / "
          "loaded | received live (loaded) | load 1 min quiet / loaded |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    print(_row(6, six))
    print(_row(8, eight))
    keys = (
        "quiet_valid",
        "loaded_valid",
        "loaded_published",
        "loaded_valid_of_published",
        "loaded_core_cpu_us_per_sample",
    )
    ratios = {f"{k}_8_over_6": eight[k] / max(six[k], 1e-9) for k in keys}
    out = {"bench": "redundant_rig", "seconds": args.seconds, "hogs": args.hogs, "repeats": args.repeats,
           "cpus": os.cpu_count(), "core": core_rt, "observer": observer, "six": six, "eight": eight,
           "ratios": ratios, "runs": runs}  # fmt: skip
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
