"""What the 8-string rule costs per reading (kinematics/redundant.py), against the six-string tracked FK solve.

Per reading, compiled, seeded from the previous pose 1 ms earlier on a walking trajectory: the baseline is the
core's six-string ``fk.fk_solve`` on strings 1-6; then ``solve_redundant`` on all eight with consistent lengths
(least squares + consistency test + protection level), and with one string 2 mm off (plus leave-one-out over the
eight). Medians of per-call times (perf_counter_ns around each call, so they include the call's dispatch), on the
shared, loaded host: read the ratios, not the microseconds.

    .venv/bin/python bench/redundant_fk.py [--readings 3000]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from stringpose.config import REPO_ROOT, load_geometry
from stringpose.kinematics import redundant as rd
from stringpose.kinematics.fk import FkOptions, fk_solve
from stringpose.kinematics.ik import lengths_from_pose


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--readings", type=int, default=3000)
    args = p.parse_args()
    g = load_geometry(REPO_ROOT / "config" / "geometry-table2-plus-2.yaml")
    g6 = g.subset(range(6))
    B, H = np.ascontiguousarray(g.base_mm), np.ascontiguousarray(g.helmet_mm)
    B6, H6 = np.ascontiguousarray(g6.base_mm), np.ascontiguousarray(g6.helmet_mm)
    opts = FkOptions().as_array()
    eb = rd.error_bounds_mm(8, 60.0, 0.02)
    use = np.ones(8, dtype=np.int64)
    k = np.arange(args.readings + 1) / 1000.0
    w = 2 * math.pi
    X = np.stack([3 * np.sin(w * 1.9 * k), 2 * np.cos(w * 1.3 * k), 1.5 * np.sin(w * 0.7 * k),
                  np.radians(2) * np.sin(w * k), np.radians(1) * np.cos(w * 0.8 * k), 0 * k], axis=1)  # fmt: skip
    rng = np.random.default_rng(0)
    L = lengths_from_pose(X, g)
    Lq = (np.floor((L - g.dl_mm) * 60) + 0.5) / 60 + g.dl_mm + rng.uniform(-0.005, 0.005, L.shape)
    x, r, tol, oi = np.empty(6), np.empty(8), np.empty(8), np.zeros(4, dtype=np.int64)
    # warm up (compile or load the cache)
    fk_solve(B6, H6, np.ascontiguousarray(Lq[1, :6]), X[0], opts, x)
    rd.solve_redundant(B, H, np.ascontiguousarray(Lq[1]), use, X[0], opts, eb, 0.15, rd.ALERT_MM, x, r, tol, oi)
    t6, t8, t8f, outcomes = [], [], [], []
    for i in range(1, args.readings + 1):
        l6 = np.ascontiguousarray(Lq[i, :6])
        l8 = np.ascontiguousarray(Lq[i])
        lf = l8.copy()
        lf[i % 8] += 2.0
        a = time.perf_counter_ns()
        fk_solve(B6, H6, l6, X[i - 1], opts, x)
        b = time.perf_counter_ns()
        rd.solve_redundant(B, H, l8, use, X[i - 1], opts, eb, 0.15, rd.ALERT_MM, x, r, tol, oi)
        c = time.perf_counter_ns()
        rd.solve_redundant(B, H, lf, use, X[i - 1], opts, eb, 0.15, rd.ALERT_MM, x, r, tol, oi)
        d = time.perf_counter_ns()
        t6.append(b - a)
        t8.append(c - b)
        t8f.append(d - c)
        outcomes.append(int(oi[0]))
    m6, m8, m8f = (float(np.median(v)) / 1e3 for v in (t6, t8, t8f))
    print(f"six-string tracked solve {m6:.1f} us; eight strings consistent {m8:.1f} us ({m8 / m6:.1f}x); "
          f"one string off, leave-one-out {m8f:.1f} us ({m8f / m6:.1f}x); p99 of the last "
          f"{np.percentile(t8f, 99) / 1e3:.1f} us (medians, loaded host)")  # fmt: skip
    print(json.dumps({"bench": "redundant_fk", "readings": args.readings, "six_string_us": m6,
                      "eight_consistent_us": m8, "eight_fault_us": m8f, "eight_consistent_ratio": m8 / m6,
                      "eight_fault_ratio": m8f / m6,
                      "eight_fault_p99_ratio": float(np.percentile(t8f, 99) / np.percentile(t6, 99))}))  # fmt: skip


if __name__ == "__main__":
    main()
