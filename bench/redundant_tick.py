"""The core's tick on eight strings, in process (no processes, no load sensitivity but the tick's own cost):
detection latency, the pose error with one string excluded, and the tick's cost beside the six-string tick.

    .venv/bin/python bench/redundant_tick.py [--ticks 400]

The core's sample builder (``Acquisition``, so ``core/redundant_tick.py``) on quantised counts (60 counts/mm, uniform
noise of +-0.005 mm) of a walking helmet on config/geometry-table2-plus-2.yaml; on every string in turn a detach
(500 mm/s) and a slip (1.5 mm), at onset and with the onset inside 7 failed reads. Per run: readings from the first
that shows the fault to the first that excludes the string (0: that reading), whether the right string and only it
was excluded, the worst VALID error against the truth, and the error of the VALID samples with the string excluded.
The cost: median time of the compiled call per tick over a fault-free walk, eight strings against six (Table 2) in
the same run (a ratio; the host is shared).

Prints a table, then ONE JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.unit.test_core_redundant_tick import Rig, _truth  # noqa: E402

from stringpose.config import CONFIG_DIR, load_geometry, published_calibration  # noqa: E402


def _run(geometry, fault: str | None, leg: int, gap: tuple[int, int], ticks: int) -> dict:
    onset = 150
    rig = Rig(geometry, fault, leg, onset, gap)
    samples = rig.run(ticks)
    first = max(onset, gap[1])
    named = next((k for k, s in samples if k >= first and s.n_strings > 6 and s.string_excluded[leg]), None)
    wrong = any(any(e for j, e in enumerate(s.string_excluded) if j != leg) for _k, s in samples if s.n_strings > 6)
    errs_valid = [float(np.linalg.norm(np.array(s.pos_mm) - _truth(k)[:3])) for k, s in samples if s.valid]
    errs_excl = [float(np.linalg.norm(np.array(s.pos_mm) - _truth(k)[:3])) for k, s in samples
                 if s.valid and s.n_strings > 6 and s.string_excluded[leg]]  # fmt: skip
    return {"latency": None if named is None else named - first, "wrong_excluded": wrong,
            "worst_valid_mm": max(errs_valid) if errs_valid else None, "excluded_errs": errs_excl,
            "valid": sum(s.valid for _k, s in samples) / len(samples)}  # fmt: skip


def _tick_cost_ns(geometry, ticks: int) -> float:
    rig = Rig(geometry)
    rig.run(50)  # compiled and tracking
    cost = []
    for k in range(51, 51 + ticks):
        rig.run_one(k)
        cost.append(rig.acq.last.fk_ns)
    return float(np.median(cost))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=400, help="readings per run (default 400)")
    args = ap.parse_args()
    eight = load_geometry(CONFIG_DIR / "geometry-table2-plus-2.yaml")
    rows = []
    for fault in ("detach", "slip"):
        for gap in ((0, 0), (148, 155)):
            for leg in range(8):
                rows.append({"fault": fault, "gap": gap[1] - gap[0], "leg": leg,
                             **_run(eight, fault, leg, gap, args.ticks)})  # fmt: skip
    lat = [r["latency"] for r in rows]
    excl = [e for r in rows for e in r["excluded_errs"]]
    out = {
        "bench": "redundant_tick",
        "runs": len(rows),
        "named_within_2_readings": sum(1 for v in lat if v is not None and v <= 1),
        "never_named": sum(1 for v in lat if v is None),
        "latency_readings_max": max((v for v in lat if v is not None), default=None),
        "wrong_string_excluded": sum(r["wrong_excluded"] for r in rows),
        "worst_valid_error_mm": max(r["worst_valid_mm"] for r in rows if r["worst_valid_mm"] is not None),
        "excluded_error_median_mm": float(np.median(excl)) if excl else None,
        "excluded_error_max_mm": float(np.max(excl)) if excl else None,
        "valid_fraction_mean": float(np.mean([r["valid"] for r in rows])),
    }
    six_ns = _tick_cost_ns(published_calibration(), 2000)
    eight_ns = _tick_cost_ns(eight, 2000)
    out["tick_ns_median_six"] = six_ns
    out["tick_ns_median_eight"] = eight_ns
    out["tick_cost_eight_over_six"] = eight_ns / six_ns if six_ns else math.nan
    print("| fault | gap | named within 2 | worst VALID mm | valid |")
    print("|---|---|---|---|---|")
    for fault in ("detach", "slip"):
        for g in (0, 7):
            rs = [r for r in rows if r["fault"] == fault and r["gap"] == g]
            ok = sum(1 for r in rs if r["latency"] is not None and r["latency"] <= 1)
            print(f"| {fault} | {g} | {ok}/{len(rs)} | {max(r['worst_valid_mm'] for r in rs):.3f} | "
                  f"{np.mean([r['valid'] for r in rs]):.3f} |")  # fmt: skip
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
