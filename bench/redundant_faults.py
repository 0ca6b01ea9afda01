"""The single-string fault campaign for redundant strings (kinematics/redundant_campaign.py), in full, with figures.

Every fault (detach, slip, glitch, a string moving on its own) on every string of a 7- or 8-string geometry, at
onset and with its onset inside gaps of 1-40 readings, ``--repeats`` times (seeded), through the per-reading rule
of kinematics/redundant.py (``RedundantTracker``: numerics only, no processes -- the core does not run N > 6 strings
yet). Baseline, measured in the same run on the same readings: the six-string FK of strings 1-6 with no redundancy,
which takes every one of these faults for helmet motion -- its worst pose error is what a six-string rig without
the length-jump check and the gap hold would publish.

The consistency test's bound per string is measured first, the way a rig would measure it
(kinematics/redundant_bounds.py): from one reading at each pose of the calibration plan, taken the campaign's way
(quantised, with its noise); ``--noise-mm`` sets one figure for every string instead, ``--alert-mm`` the protection
level's alert limit.

Prints a table per fault, then one JSON object as the last line: counts, the worst VALID error and its ratio to
the baseline's worst error, the median error with the faulty string excluded, the valid fraction, the bound.

    .venv/bin/python bench/redundant_faults.py [--geometry config/geometry-table2-plus-2.yaml] [--repeats 2]
        [--noise-mm 0.02] [--alert-mm 0.5]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from stringpose.calibration.plans import calibration_plan
from stringpose.config import REPO_ROOT, load_geometry
from stringpose.kinematics import redundant_campaign as rc
from stringpose.kinematics.fk import ForwardKinematics
from stringpose.kinematics.ik import lengths_from_pose
from stringpose.kinematics.redundant_bounds import length_error_bounds


def six_string_baseline(geometry, seed: int, runs: int = 40) -> float:
    """Worst position error (mm) of the six-string FK (strings 1-6, tracked from the last pose) under a 3 mm slip or
    a 500 mm/s detach of one of its strings, over ``runs`` seeded runs: every such fault is a pose."""
    g6 = geometry.subset(range(6))
    fk = ForwardKinematics(g6)
    rng = np.random.default_rng(seed)
    worst = 0.0
    for r in range(runs):
        center = np.r_[rng.uniform(-5, 5, 3), np.radians(rng.uniform(-5, 5, 3))]
        string = r % 6
        x_prev = center.copy()
        for k in range(40):
            x = center + np.r_[0.002 * k, 0, 0, 0, 0, 0]
            raw = lengths_from_pose(x, g6) - g6.dl_mm
            if k >= 20:
                raw[string] += -3.0 if r % 2 else -(0.5 * (k - 19))
            res = fk.solve(raw + g6.dl_mm, x_prev)
            if res.converged:
                x_prev = res.pose
                worst = max(worst, float(np.linalg.norm(res.pose[:3] - x[:3])))
    return worst


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--geometry", default=str(REPO_ROOT / "config" / "geometry-table2-plus-2.yaml"))
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--noise-mm", type=float, default=None,
                   help="one calibration/noise bound for every string (default: each string's, measured from the "
                        "readings of a calibration plan: kinematics/redundant_bounds.py)")  # fmt: skip
    p.add_argument(
        "--alert-mm", type=float, default=None, help="the protection level's alert limit (redundant.ALERT_MM)"
    )
    args = p.parse_args()
    g = load_geometry(args.geometry)
    bounds = None
    if args.noise_mm is None:
        plan = calibration_plan(args.seed)
        readings = rc.calibration_readings(g, plan.poses, np.random.default_rng(args.seed + 2000))
        bounds = length_error_bounds(g, readings, seeds=plan.poses)
        noise = bounds.c_mm
        print(f"bound per string from {bounds.readings} calibration readings (k_sigma {bounds.k_sigma:g}, scale "
              f"{bounds.scale:.2f}): c = {np.round(noise, 4).tolist()} mm")  # fmt: skip
    else:
        noise = args.noise_mm
    t0 = time.perf_counter()
    kw = {} if args.alert_mm is None else {"alert_mm": args.alert_mm}
    runs = rc.campaign(g, seed=args.seed, gaps=(0, 1, 2, 5, 10, 20, 40), repeats=args.repeats, noise_mm=noise, **kw)
    t1 = time.perf_counter()
    rng = np.random.default_rng(args.seed + 1000)
    clean = [rc.run_one(g, "none", 0, gap, rng, noise_mm=noise, **kw) for gap in (0, 1, 2, 5, 10, 20, 40) * 8]
    base = six_string_baseline(g, args.seed)
    s = rc.summary(runs)
    print(f"{g.name}: {g.n_legs} strings, {len(runs)} runs in {t1 - t0:.0f} s (loaded host; numerics only)")
    print("  fault   runs  unseen  caught<=2  later  never  wrong  named  worst VALID mm  excluded median mm  valid")
    for fault, v in s.items():
        med = v["excluded_median_error_mm"]
        print(f"  {fault:6s} {v['runs']:5d} {v['unseen']:7d} {v['caught_within_2']:10d} {v['caught_later']:6d} "
              f"{v['never_caught']:6d} {v['wrong_string']:6d} {v['named']:6d} {v['worst_valid_error_mm']:15.3f} "
              f"{'-' if med is None else f'{med:.4f}':>19s} {v['valid_fraction']:6.3f}")  # fmt: skip
    print(
        f"  no fault ({len(clean)} runs, same gaps): valid fraction {np.mean([r.valid_fraction for r in clean]):.3f}, "
        f"worst VALID error {max(r.worst_valid_error_mm for r in clean):.3f} mm, "
        f"a string excluded in {sum(r.named or r.wrong_string for r in clean)} runs"
    )
    print(f"  baseline: six strings without redundancy publish faults as poses up to {base:.2f} mm off")
    late = [(r.fault, r.string + 1, r.gap, r.caught_after) for r in runs if r.caught_after and r.caught_after > 2]
    if late:
        print(f"  caught later than 2 readings (fault, string, gap, readings): {late[:12]}")
    out = {
        "bench": "redundant_faults",
        "geometry": g.name,
        "strings": g.n_legs,
        "runs": len(runs),
        "seconds": round(t1 - t0, 1),
        "summary": s,
        "no_fault": {
            "runs": len(clean),
            "valid_fraction": float(np.mean([r.valid_fraction for r in clean])),
            "worst_valid_error_mm": max(r.worst_valid_error_mm for r in clean),
            "runs_with_an_exclusion": sum(r.named or r.wrong_string for r in clean),
        },  # fmt: skip
        "bound_mm": np.broadcast_to(np.asarray(noise, dtype=float), (g.n_legs,)).tolist(),
        "bound_derivation": None if bounds is None else bounds.to_dict(),
        "baseline_six_string_worst_error_mm": base,
        "worst_valid_error_ratio_to_baseline": s["all"]["worst_valid_error_mm"] / base if base > 0 else math.nan,
    }
    print(json.dumps(out, allow_nan=True))


if __name__ == "__main__":
    main()
