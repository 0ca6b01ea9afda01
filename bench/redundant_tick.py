"""The core's tick on eight strings, in process (no processes, no load sensitivity but the tick's own cost): the
fault campaign through the compiled tick -- detection and naming latency, the pose error with one string excluded
-- and the tick's cost beside the six-string tick.

    .venv/bin/python bench/redundant_tick.py [--ticks 260] [--quick] [--geometry F.yaml] [--strings 1,5,6]

The core's sample builder (``Acquisition``, so ``core/redundant_tick.py``) on quantised counts (60 counts/mm, uniform
noise of +-0.005 mm) of a walking helmet on config/geometry-table2-plus-2.yaml (or ``--geometry``: then the
shipped one's campaign runs too, in the same run, for its counts beside); on every string in turn a detach
(500 mm/s), a slip (1.5 mm), a glitch (one reading 2 mm off) and a string moving on its own (a drift, at 50 mm/s --
below what two readings can show -- and at 200 mm/s, above it), at onset, with the onset inside 1, 2, 5, 10, 20 or
40 failed reads, and inside a host stall of 7 ms (no tick at all). Per run: readings from the first that shows
the fault to the first that catches it (invalid or the string excluded; 0: that reading) and to the first that
names it (the string excluded), whether a good string was ever excluded, the worst VALID error against the truth,
the error of the VALID samples with the string excluded; the runs not named within 2 readings are printed with
their first samples' flags. The drift rate two readings can show, from the bound: each string's smallest fault the
consistency test is sure to see along the walk, ``2 tol_i / M_ii``, over two readings.

The cost, medians of the compiled call per reading in the same run (a ratio: the host is shared): a fault-free
walk, eight strings against six (Table 2); and the first reading after 7 failed reads, tracked from the last
trusted pose (now) against the search (before; the same tick with ``RF_TRACK_AFTER_GAP`` off).

Prints a table, then ONE JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
from numba import njit

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.unit.test_core_redundant_tick import Rig, _truth  # noqa: E402

from stringpose.config import CONFIG_DIR, load_geometry, published_calibration  # noqa: E402
from stringpose.core import redundant_tick as rt  # noqa: E402
from stringpose.kinematics import redundant as rd  # noqa: E402
from stringpose.kinematics.ik import lengths_from_pose  # noqa: E402
from stringpose.kinematics.redundant_parity import integrity, projector  # noqa: E402
from stringpose_client.messages import Flags  # noqa: E402

ONSET = 150
FAULTS = (("detach", None), ("slip", None), ("glitch", None), ("drift", 50.0), ("drift", 200.0))
SHIPPED = CONFIG_DIR / "geometry-table2-plus-2.yaml"
GAPS = ((0, False), (1, False), (2, False), (5, False), (10, False), (20, False), (40, False), (7, True))


def _err(k: int, s) -> float:
    return float(np.linalg.norm(np.array(s.pos_mm) - _truth(k)[:3]))


def _run(geometry, fault: str, size, leg: int, gap: int, stall: bool, ticks: int) -> dict:
    g = (ONSET - gap // 2, ONSET - gap // 2 + gap) if gap else (0, 0)
    rig = Rig(geometry, fault, leg, ONSET, g, size=size, stall=stall)
    samples = rig.run(ticks)
    first = rig.first
    after = [(k, s) for k, s in samples if k >= first and not s.flags & Flags.BOARD_TIMEOUT]
    caught = next((k for k, s in after if s.string_excluded[leg] or not s.valid), None)
    named = next((k for k, s in after if s.string_excluded[leg]), None)
    wrong = any(e for _k, s in samples for j, e in enumerate(s.string_excluded) if j != leg)
    valid = [_err(k, s) for k, s in samples if s.valid]
    excl = [_err(k, s) for k, s in samples if s.valid and s.string_excluded[leg]]
    # a persistent fault caught but not yet named: no VALID sample may use the string (a glitch is one reading)
    unnamed_valid = (
        0 if fault == "glitch" else sum(s.valid for k, s in after if k >= first + 2 and (named is None or k < named))
    )
    return {"fault": fault if size is None else f"{fault} {size:g} mm/s", "gap": f"{gap}{' stall' if stall else ''}",
            "leg": leg, "caught": None if caught is None else caught - first,
            "named": None if named is None else named - first, "wrong_excluded": wrong,
            "valid_before_named": unnamed_valid,
            "worst_valid_mm": max(valid, default=0.0), "excluded_errs": excl,
            "valid": sum(s.valid for _k, s in samples) / len(samples),
            "first_flags": [str(Flags(s.flags)) for _k, s in after[:3]],
            "later_flags": dict(Counter(str(Flags(s.flags)) for _k, s in after[3:]).most_common(3))}  # fmt: skip


def detectable_drift_mm_s(geometry, noise_mm: float, period_s: float = 1e-3) -> float:
    """The slowest drift two readings are sure to show anywhere along the walk: max over readings and strings of
    the smallest fault the string's own test always sees, ``2 tol_i / |M_ii|`` (the errors at their worst can
    cancel half of it), reached in two readings."""
    B = np.ascontiguousarray(geometry.fk_base)
    H = np.ascontiguousarray(geometry.helmet_mm)
    n = geometry.n_legs
    eb = rd.error_model_mm(n, 60.0, noise_mm)
    use = np.ones(n, np.int64)
    worst = 0.0
    J, Ai, M, tol = np.empty((n, 6)), np.empty((6, 6)), np.empty((n, n)), np.empty(n)
    for k in range(0, 1000, 5):
        x = _truth(k)
        projector(B, H, use, x, J, Ai, M)
        integrity(B, H, use, x, np.zeros(n), eb, tol, False)
        worst = max(worst, float(np.max(2.0 * tol / np.abs(np.diag(M)))))
    return worst / (2.0 * period_s)


def _tick_cost_ns(geometry, ticks: int) -> float:
    rig = Rig(geometry)
    rig.run(50)  # compiled and tracking
    cost = []
    for k in range(51, 51 + ticks):
        rig.run_one(k)
        cost.append(rig.acq.last.fk_ns)
    return float(np.median(cost))


def _after_gap_cost_ns(geometry, track: bool, gaps: int) -> tuple[float, float]:
    """The compiled call's median cost on the first reading after 7 failed reads -> (ns, valid fraction)."""
    rig = Rig(geometry)
    if rig.acq._red is not None:
        rig.acq._red.fn[rt.RF_TRACK_AFTER_GAP] = 1.0 if track else 0.0
    rig.run(50)
    cost, valid = [], 0
    k = 51
    for _ in range(gaps):
        rig.gap = (k, k + 7)
        for kk in range(k, k + 7):
            rig.run_one(kk)
        s = rig.run_one(k + 7)
        cost.append(rig.acq.last.fk_ns)
        valid += s.valid
        for kk in range(k + 8, k + 12):  # a few tracked readings between the gaps
            rig.run_one(kk)
        k += 12
    return float(np.median(cost)), valid / gaps


@njit
def _solves_with_workspace(B, H, L, use, seed, opts, eb, min_sigma, alert, x, r, tol, oi, ws, reps):
    for _ in range(reps):
        rd.solve_redundant(B, H, L, use, seed, opts, eb, min_sigma, alert, x, r, tol, oi, ws)
    return oi[0]


@njit
def _solves_allocating(B, H, L, use, seed, opts, eb, min_sigma, alert, x, r, tol, oi, reps):
    for _ in range(reps):
        rd.solve_redundant(B, H, L, use, seed, opts, eb, min_sigma, alert, x, r, tol, oi)
    return oi[0]


def _scratch_cost_ns(geometry, blocks: int = 40, reps: int = 100) -> tuple[float, float]:
    """One consistent reading's ``solve_redundant`` inside compiled code, as the tick calls it: with the tick's
    workspace and without (each small array allocated per call, as before); medians of interleaved blocks of
    ``reps`` calls -> (ns per call with, without)."""
    B = np.ascontiguousarray(geometry.fk_base)
    H = np.ascontiguousarray(geometry.helmet_mm)
    n = geometry.n_legs
    fk = rd.RedundantFk(geometry)
    L = np.ascontiguousarray(lengths_from_pose(_truth(100), geometry), dtype=np.float64)
    x, r, tol, oi = np.empty(6), np.empty(n), np.empty(n), np.zeros(4, np.int64)
    args = (B, H, L, np.ones(n, np.int64), _truth(99), fk._opts, fk.ebound, fk.min_sigma, fk.alert_mm, x, r, tol, oi)
    ws = np.zeros(rd.WS_SOLVE)
    assert _solves_with_workspace(*args, ws, 1) == _solves_allocating(*args, 1) == rd.R_CONSISTENT
    with_ws, without = [], []
    for _ in range(blocks):
        t0 = time.perf_counter_ns()
        _solves_with_workspace(*args, ws, reps)
        t1 = time.perf_counter_ns()
        _solves_allocating(*args, reps)
        t2 = time.perf_counter_ns()
        with_ws.append((t1 - t0) / reps)
        without.append((t2 - t1) / reps)
    return float(np.median(with_ws)), float(np.median(without))


def _table(rows: list[dict]) -> None:
    print("| fault | runs | caught within 2 | named within 2 | named later | never named | good string excluded "
          "| worst VALID mm | valid |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for f in dict.fromkeys(r["fault"] for r in rows):
        rs = [r for r in rows if r["fault"] == f]
        c2 = sum(r["caught"] is not None and r["caught"] <= 1 for r in rs)
        n2 = sum(r["named"] is not None and r["named"] <= 1 for r in rs)
        nl = sum(r["named"] is not None and r["named"] > 1 for r in rs)
        nn = sum(r["named"] is None for r in rs)
        print(f"| {f} | {len(rs)} | {c2} | {n2} | {nl} | {nn} | {sum(r['wrong_excluded'] for r in rs)} | "
              f"{max(r['worst_valid_mm'] for r in rs):.3f} | {np.mean([r['valid'] for r in rs]):.3f} |")  # fmt: skip
    for r in rows:
        if r["named"] is None or r["named"] > 1:
            print(f"  not named within 2: {r['fault']} gap {r['gap']} string {r['leg'] + 1}: caught {r['caught']} "
                  f"named {r['named']}; first {r['first_flags']}; then {r['later_flags']}")  # fmt: skip


def _campaign(geometry, gaps, legs, ticks: int) -> tuple[dict, list[dict]]:
    """Every fault on every string of ``legs`` in every gap -> (the counts, the rows)."""
    rows = [_run(geometry, f, size, leg, gap, stall, ticks) for f, size in FAULTS for gap, stall in gaps
            for leg in legs]  # fmt: skip
    excl = [e for r in rows for e in r["excluded_errs"]]
    named = [r["named"] for r in rows]
    return {
        "runs": len(rows),
        "caught_within_2_readings": sum(r["caught"] is not None and r["caught"] <= 1 for r in rows),
        "named_within_2_readings": sum(v is not None and v <= 1 for v in named),
        "named_later": sum(v is not None and v > 1 for v in named),
        "never_named": sum(v is None for v in named),
        "wrong_string_excluded": sum(r["wrong_excluded"] for r in rows),
        "valid_before_named": sum(r["valid_before_named"] for r in rows),
        "worst_valid_error_mm": max(r["worst_valid_mm"] for r in rows),
        "excluded_error_median_mm": float(np.median(excl)) if excl else None,
        "excluded_error_max_mm": float(np.max(excl)) if excl else None,
        "valid_fraction_mean": float(np.mean([r["valid"] for r in rows])),
    }, rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=260, help="readings per run (default 260)")
    ap.add_argument("--quick", action="store_true", help="gaps of 0 and 7 only, strings 1, 6, 8")
    ap.add_argument("--geometry", type=Path, default=SHIPPED,
                    help="an 8-string geometry file (default: the shipped proposal; another also runs the shipped "
                    "one's campaign in the same run, its counts under 'shipped')")  # fmt: skip
    ap.add_argument("--strings", type=str, default=None, metavar="1,5,6",
                    help="the strings to fault (1-based; default: all, with --quick 1, 6, 8)")  # fmt: skip
    args = ap.parse_args()
    eight = load_geometry(args.geometry)
    if eight.n_legs != 8:
        ap.error(f"--geometry needs 8 strings, {args.geometry} has {eight.n_legs}")
    gaps = ((0, False), (7, False)) if args.quick else GAPS
    legs = (0, 5, 7) if args.quick else range(8)
    if args.strings:
        legs = tuple(int(v) - 1 for v in args.strings.split(","))
        if not all(0 <= v < 8 for v in legs):
            ap.error(f"--strings takes 1 .. 8, got {args.strings}")
    counts, rows = _campaign(eight, gaps, legs, args.ticks)
    out = {"bench": "redundant_tick", "geometry": eight.name, **counts,
           "drift_detectable_in_2_readings_mm_s": detectable_drift_mm_s(eight, 0.02)}  # fmt: skip
    if args.geometry.resolve() != SHIPPED.resolve():
        out["shipped"] = _campaign(load_geometry(SHIPPED), gaps, legs, args.ticks)[0]
    six_ns = _tick_cost_ns(published_calibration(), 2000)
    eight_ns = _tick_cost_ns(eight, 2000)
    out["tick_ns_median_six"] = six_ns
    out["tick_ns_median_eight"] = eight_ns
    out["tick_cost_eight_over_six"] = eight_ns / six_ns if six_ns else math.nan
    search_ns, search_valid = _after_gap_cost_ns(eight, False, 60)
    track_ns, track_valid = _after_gap_cost_ns(eight, True, 60)
    out["after_gap_ns_median_search"] = search_ns
    out["after_gap_ns_median_tracked"] = track_ns
    out["after_gap_tracked_over_search"] = track_ns / search_ns if search_ns else math.nan
    out["after_gap_tracked_over_six_tick"] = track_ns / six_ns if six_ns else math.nan
    out["after_gap_valid_search"] = search_valid
    out["after_gap_valid_tracked"] = track_valid
    ws_ns, alloc_ns = _scratch_cost_ns(eight)
    out["solve_ns_median_workspace"] = ws_ns
    out["solve_ns_median_allocating"] = alloc_ns
    out["solve_workspace_over_allocating"] = ws_ns / alloc_ns if alloc_ns else math.nan
    _table(rows)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
