"""Size the uniqueness search's seed set by measurement (kinematics/uniqueness.py, SEEDS_UNIT).

For uniformly random poses of the region the core's search covers -- the workspace (|t| <= max_translation_mm,
every Euler angle <= max_rotation_deg) widened by the search margins (0.5 mm, 5 deg; uniqueness.search_region) --
for paper Table 1 and Table 2:

1. **reference**: every solution of the pose's exact lengths inside that region that a dense grid of seeds
   reaches (5^6 = 15 625 seeds over +-80 % of the region; the paper's FK options: 50 iterations, 0.01 mm,
   polished to 1e-7 mm);
2. **search**: the solutions :func:`uniqueness.search_solutions` finds with the candidate seed set, exactly as
   the core's tick runs it (nominal pose as the caller's seed).

``--derive`` picks a new seed set: a greedy cover, over a training set of poses, of every solution that the
4^6 grid of {-0.6, -0.2, 0.2, 0.6} x bound reaches, each solution covered ``--cover`` times (redundancy beyond
the training set), and prints it as Python. Without it, the shipped ``SEEDS_UNIT`` is checked.

Prints per geometry the poses checked, the number of solutions (mean, unique fraction) and the poses where the
search missed a reference solution (with the first few), then one JSON object as the last line.

    .venv/bin/python bench/uniqueness_seeds.py [--poses 300] [--derive --train 1000 --cover 3]
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time

import numpy as np
from numba import njit

from stringpose.config import designed_geometry, published_calibration
from stringpose.kinematics import uniqueness as uq
from stringpose.kinematics.fk import CONVERGED, FkOptions, fk_solve, jacobian_min_singular_value
from stringpose.kinematics.ik import lengths_from_pose


@njit(cache=True)
def _solve_from_each(B, H, L, seeds, opts, out, status):
    x = np.empty(6)
    for k in range(seeds.shape[0]):
        st, _it, _r = fk_solve(B, H, L, seeds[k], opts, x)
        status[k] = st
        out[k, :] = x


def _grid(levels: np.ndarray) -> np.ndarray:
    rows = itertools.product(itertools.product(levels, repeat=3), itertools.product(levels, repeat=3))
    return np.array([list(a) + list(b) for a, b in rows])


def _distinct_inside(out, status, max_t, max_r) -> list[np.ndarray]:
    sols: list[np.ndarray] = []
    for k in range(len(out)):
        x = out[k]
        if status[k] != CONVERGED or np.linalg.norm(x[:3]) > max_t or np.any(np.abs(x[3:]) > max_r):
            continue
        if not any(_same(x, s) for s in sols):
            sols.append(x.copy())
    return sols


def _same(a, b) -> bool:
    """The core's own rule for two copies of one solution (uniqueness.SAME_*)."""
    d_t = np.max(np.abs(a[:3] - b[:3]))
    return bool(d_t <= uq.SAME_TRANSLATION_MM and np.max(np.abs(a[3:] - b[3:])) <= uq.SAME_ROTATION_RAD)


class Study:
    """The core's workspace (w_t, w_r); everything happens over the region its search covers, the workspace widened
    by the search margins (uniqueness.search_region): true poses are drawn there, and every solution there counts."""

    def __init__(self, geometry, w_t: float, w_r: float) -> None:
        self.B = np.ascontiguousarray(geometry.base_mm, dtype=np.float64)
        self.H = np.ascontiguousarray(geometry.helmet_mm, dtype=np.float64)
        self.geometry = geometry
        self.w_t, self.w_r = w_t, w_r
        self.scale, self.opts, box_t2, self.max_r = uq.search_region(w_t, w_r)
        self.max_t = math.sqrt(box_t2)
        self.dense = _grid(np.linspace(-0.8, 0.8, 5)) * self.scale
        self.ref_opts = FkOptions(tolerance_mm=1e-7).as_array()

    def sample(self, rng) -> np.ndarray:
        while True:
            p = np.r_[rng.uniform(-self.max_t, self.max_t, 3), rng.uniform(-self.max_r, self.max_r, 3)]
            if np.linalg.norm(p[:3]) <= self.max_t:
                return p

    def solve_each(self, L, seeds, opts):
        out = np.empty((len(seeds), 6))
        status = np.empty(len(seeds), np.int64)
        _solve_from_each(self.B, self.H, L, np.ascontiguousarray(seeds), opts, out, status)
        return out, status

    def reference(self, L) -> list[np.ndarray]:
        return _distinct_inside(*self.solve_each(L, self.dense, self.ref_opts), self.max_t, self.max_r)

    def search(self, L, seeds_unit) -> np.ndarray:
        return uq.all_solutions(self.geometry, L, self.w_t, self.w_r, seeds_unit=seeds_unit,
                                extra_seeds=np.zeros((1, 6)))  # fmt: skip


def derive(studies, rng, n_train: int, cover: int) -> np.ndarray:
    unit = _grid(np.array([-0.6, -0.2, 0.2, 0.6]))
    train = []
    for s in studies:
        pool = unit * s.scale
        for _ in range(n_train):
            L = lengths_from_pose(s.sample(rng), s.geometry)
            out, status = s.solve_each(L, pool, s.opts)
            sols = _distinct_inside(out, status, s.max_t, s.max_r)
            found = np.full(len(pool), -1)
            for k in range(len(pool)):
                if status[k] == CONVERGED:
                    for j, x in enumerate(sols):
                        if _same(out[k], x):
                            found[k] = j
                            break
            train.append(found)
    counts = [dict() for _ in train]
    chosen: list[int] = []
    while True:
        gain = np.zeros(len(unit))
        for i, found in enumerate(train):
            for j in set(found[found >= 0].tolist()):
                c = counts[i].get(j, 0)
                if c < cover:
                    gain[found == j] += 1.0 / (1 + c)
        gain[chosen] = 0
        k = int(np.argmax(gain))
        if gain[k] == 0:
            break
        chosen.append(k)
        for i, found in enumerate(train):
            if found[k] >= 0:
                counts[i][int(found[k])] = counts[i].get(int(found[k]), 0) + 1
    return unit[chosen]


def check(study: Study, rng, n: int, seeds_unit, min_sigma: float = 0.15) -> dict:
    """A missed solution matters where the pose could be VALID: where sigma_min at the true pose clears the
    NEAR_SINGULAR gate (next to a singular configuration the sample is invalid anyway, and the dense grid's copies
    of one smeared solution are not told apart there). Both counts are reported."""
    n_sol, missed, t_search = [], [], []
    missed_near_singular = 0
    for _ in range(n):
        p = study.sample(rng)
        L = lengths_from_pose(p, study.geometry)
        ref = study.reference(L)
        t0 = time.perf_counter_ns()
        found = study.search(L, seeds_unit)
        t_search.append(time.perf_counter_ns() - t0)
        lost = [r for r in ref if not any(_same(r, f) for f in found)]
        n_sol.append(len(ref))
        if lost and jacobian_min_singular_value(study.B, study.H, p) < min_sigma:
            missed_near_singular += 1
        elif lost:
            missed.append({"pose": np.round(p, 4).tolist(), "missed": [np.round(r, 4).tolist() for r in lost]})
    n_sol = np.array(n_sol)
    return {
        "poses": n,
        "mean_solutions": round(float(n_sol.mean()), 3),
        "unique_fraction": round(float(np.mean(n_sol == 1)), 4),
        "max_solutions": int(n_sol.max()),
        "poses_with_a_missed_solution": len(missed),
        "near_singular_poses_with_a_missed_solution": missed_near_singular,
        "missed_examples": missed[:3],
        "search_p50_us_python_call": round(float(np.median(t_search)) / 1e3, 1),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=300, help="held-out poses per geometry")
    ap.add_argument("--max-translation-mm", type=float, default=15.0)
    ap.add_argument("--max-rotation-deg", type=float, default=15.0)
    ap.add_argument("--derive", action="store_true", help="derive a new seed set first (greedy cover)")
    ap.add_argument("--train", type=int, default=1000, help="--derive: training poses per geometry")
    ap.add_argument("--cover", type=int, default=3, help="--derive: times each training solution is covered")
    ap.add_argument("--seed", type=int, default=2026)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    max_r = math.radians(a.max_rotation_deg)
    geoms = {"table1": designed_geometry(), "table2": published_calibration()}
    studies = {k: Study(g, a.max_translation_mm, max_r) for k, g in geoms.items()}
    seeds = uq.SEEDS_UNIT
    if a.derive:
        t0 = time.perf_counter()
        seeds = derive(list(studies.values()), rng, a.train, a.cover)
        print(f"derived {len(seeds)} seeds in {time.perf_counter() - t0:.0f} s:", file=sys.stderr)
        print("SEEDS_UNIT = np.array(", file=sys.stderr)
        print("    [", file=sys.stderr)
        for row in seeds:
            print("        [" + ", ".join(f"{v:.1f}" for v in row) + "],", file=sys.stderr)
        print("    ],\n    dtype=np.float64,\n)", file=sys.stderr)
    s0 = next(iter(studies.values()))
    out = {
        "workspace": [a.max_translation_mm, a.max_rotation_deg],
        "search_region": [round(s0.max_t, 3), round(math.degrees(s0.max_r), 3)],
        "n_seeds": int(len(seeds)),
        "derived": a.derive,
    }
    for k, s in studies.items():
        out[k] = check(s, rng, a.poses, seeds)
        print(k, json.dumps(out[k]), file=sys.stderr)
    out["ok"] = all(out[k]["poses_with_a_missed_solution"] == 0 for k in studies)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
