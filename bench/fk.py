"""FK and calibration benchmark (numerical core). Prints a few lines, then ONE JSON object as the last line.

Figures, each beside its baseline measured in the same run:
- seeded FK per sample (p50, p99, us): ForwardKinematics.solve_into on a realistic 1 kHz head-motion
  trajectory (walking-like sinusoids up to 8 mm / 6 deg, quantized 60 counts/mm lengths from the paper's
  Table 2 geometry), each sample seeded with the previous sample's result;
  baseline: scipy.optimize.least_squares (method "lm", analytic Jacobian) on the same lengths from the
  same seeds -> speedup_vs_least_squares = least_squares_p50 / fk_seeded_p50.
- batch FK samples/s: poses_from_lengths over the whole trajectory (chained seeds);
  baseline: the per-sample Python loop above -> batch_speedup_vs_loop.
- calibration of the full plan (738 poses x 6 legs, ms); baseline: scipy least_squares per leg on the same
  data and start -> calibration_speedup_vs_least_squares.
- the core's tick kernel (core.kernel.tick_kernel through core.acquisition.Acquisition, the kernel call alone) on
  the same trajectory's counts: a tracking tick (seeded with the previous valid pose: one solve, the gates, the
  encoding) and a search tick (every tick forced to search: the uniqueness check of kinematics/uniqueness.py over
  the seed set, as after an outage or an invalid sample) -> search_tick_vs_tracking_tick (p50 ratio) and
  search_tick_vs_seeded_fk (p50 ratio against the seeded solve above).
Targets (FK many times inside a tick): seeded p50 <= 30 us and >= 20x least_squares; batch >= 200,000 samples/s;
calibration <= 100 ms.
Target (the search proving the pose unique): the search tick's p99 <= 200 us (inside the 1 kHz budget).
Usage: .venv/bin/python bench/fk.py [--samples N] [--ls-samples N] [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time

import numpy as np
from scipy.optimize import least_squares

from stringpose.calibration import calibrate, calibration_plan
from stringpose.config import designed_geometry, published_calibration
from stringpose.kinematics import ForwardKinematics, inverse_jacobian, lengths_from_pose, poses_from_lengths
from stringpose.kinematics.uniqueness import SEEDS_UNIT
from stringpose.rig.model import RigModel

TARGETS = {
    "fk_seeded_p50_us_max": 30.0,
    "speedup_vs_least_squares_min": 20.0,
    "batch_fk_samples_per_s_min": 200_000.0,
    "calibration_ms_max": 100.0,
    "search_tick_p99_us_max": 200.0,
}


def kernel_ticks(geometry, truth: np.ndarray, search: bool) -> np.ndarray:
    """The kernel time (ns) of one tick per pose of ``truth`` (counts quantized at 60/mm, homed at zero offsets);
    ``search``: every tick runs the uniqueness search instead of tracking."""
    from stringpose.core import kernel
    from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits
    from stringpose.core.pacer import Tick
    from stringpose.fpga.types import BlockRead
    from stringpose.kinematics.ik import raw_lengths_from_pose

    acq = Acquisition(ActiveCalibration.from_geometry("bench", geometry), Limits(), [0] * 6)
    acq.board_identified = True
    counts = np.floor(raw_lengths_from_pose(truth, geometry) * 60.0).astype(np.int64)
    out = np.empty(len(truth), dtype=np.int64)
    b = BlockRead(ok=True)  # one read, refilled each tick (as the core's loop does)
    for k in range(len(truth)):
        t = (k + 1) * 1_000_000
        b.counts, b.t_ns, b.t_mono_ns, b.board_ticks = counts[k], t, t, round(t * 49.152e-3)
        if search:
            acq.wi[kernel.I_RESEED] = 1
        acq.sample_from_block(Tick(k + 1, t, t, 0), b)
        out[k] = acq.last.fk_ns
    return out


def trajectory(n: int, rate_hz: float = 1000.0) -> np.ndarray:
    """(n, 6) head-like motion sampled at rate_hz: sums of sinusoids near gait frequencies."""
    t = np.arange(n) / rate_hz
    d = math.radians
    return np.stack(
        [
            6 * np.sin(2 * np.pi * 0.9 * t) + 2 * np.sin(2 * np.pi * 1.8 * t + 0.4),
            4 * np.sin(2 * np.pi * 0.45 * t + 1.0) + 1.5 * np.sin(2 * np.pi * 2.7 * t),
            5 * np.sin(2 * np.pi * 1.8 * t + 2.0),
            d(6) * np.sin(2 * np.pi * 0.3 * t + 0.2),
            d(4) * np.sin(2 * np.pi * 0.9 * t + 1.3),
            d(5) * np.sin(2 * np.pi * 1.8 * t + 2.1),
        ],
        axis=1,
    )


def percentiles_us(ns: np.ndarray) -> tuple[float, float]:
    return float(np.percentile(ns, 50) / 1e3), float(np.percentile(ns, 99) / 1e3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20_000)
    ap.add_argument("--ls-samples", type=int, default=2_000)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()

    geometry = published_calibration()
    rig = RigModel(geometry, seed=1)
    truth = trajectory(args.samples)
    lengths = rig.measured_raw_lengths_mm(truth) + geometry.dl_mm  # geometric lengths, quantized

    fk = ForwardKinematics(geometry)
    out = np.empty(6)
    fk.solve_into(lengths[0], truth[0], out)  # warm up (numba dispatch / cache load)

    # ---- seeded FK per sample, seeded with the previous sample's result
    n = args.samples
    times = np.empty(n, dtype=np.int64)
    poses = np.empty((n, 6))
    seeds = np.empty((n, 6))
    status = np.empty(n, dtype=np.int64)
    iters = np.empty(n, dtype=np.int64)
    prev = truth[0].copy()
    clock = time.perf_counter_ns
    for k in range(n):
        seeds[k] = prev
        t0 = clock()
        st, it, _ = fk.solve_into(lengths[k], prev, out)
        times[k] = clock() - t0
        status[k], iters[k] = st, it
        poses[k] = out
        if st == 0:
            prev = out.copy()
    overhead = np.empty(2000, dtype=np.int64)
    for k in range(2000):
        t0 = clock()
        overhead[k] = clock() - t0
    p50, p99 = percentiles_us(times)
    err = np.abs(poses[:, :3] - truth[:, :3]).max()

    # ---- baseline: scipy least_squares, same lengths, same seeds
    m = min(args.ls_samples, n)
    idx = np.linspace(0, n - 1, m).astype(int)
    ls_times = np.empty(m, dtype=np.int64)
    ls_dev = np.empty(m)
    for j, k in enumerate(idx):
        Lk = lengths[k]
        t0 = clock()
        r = least_squares(
            lambda x, Lk=Lk: lengths_from_pose(x, geometry) - Lk,
            seeds[k],
            jac=lambda x: inverse_jacobian(x, geometry),
            method="lm",
        )
        ls_times[j] = clock() - t0
        ls_dev[j] = np.abs(r.x[:3] - poses[k, :3]).max()
    ls_p50, ls_p99 = percentiles_us(ls_times)

    # ---- batch FK
    poses_from_lengths(lengths[:10], geometry, seed=truth[0])
    batch_s = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        b = poses_from_lengths(lengths, geometry, seed=truth[0], chain=True)
        batch_s.append(time.perf_counter() - t0)
    batch_rate = n / float(np.median(batch_s))
    loop_rate = n / (float(times.sum()) / 1e9)
    batch_matches = bool(np.array_equal(b.poses[b.converged], poses[b.converged]))

    # ---- calibration of the full plan
    plan = calibration_plan(seed=0)
    crig = RigModel(geometry, robot_error_mm=0.1, seed=2)
    raw = crig.measured_raw_lengths_mm(plan.poses)
    reported = crig.robot_measured_pose(plan.poses)
    nominal = designed_geometry()
    calibrate(raw, reported, nominal)
    cal_s = []
    for _ in range(max(args.repeats, 11)):
        t0 = time.perf_counter()
        res = calibrate(raw, reported, nominal)
        cal_s.append(time.perf_counter() - t0)
    cal_ms = float(np.median(cal_s)) * 1e3

    from stringpose.kinematics import matrix_from_euler_zyx

    R = matrix_from_euler_zyx(reported[:, 3:])
    t = reported[:, :3]

    def ls_calibration():
        params = []
        for i in range(6):

            def f(th, i=i):
                P = R @ th[3:6] + t - th[0:3]
                return raw[:, i] + th[6] - np.linalg.norm(P, axis=1)

            def jac(th):
                P = R @ th[3:6] + t - th[0:3]
                U = P / np.linalg.norm(P, axis=1, keepdims=True)
                return np.concatenate([U, -np.einsum("na,nab->nb", U, R), np.ones((len(U), 1))], axis=1)

            x0 = np.concatenate([nominal.params[i, :6], [0.0]])
            params.append(least_squares(f, x0, jac=jac, method="lm").x)
        return np.array(params)

    ls_calibration()
    ls_cal_s = []
    for _ in range(5):
        t0 = time.perf_counter()
        ls_params = ls_calibration()
        ls_cal_s.append(time.perf_counter() - t0)
    ls_cal_ms = float(np.median(ls_cal_s)) * 1e3

    # ---- the tick kernel: tracking vs search (the search proves the pose the only solution in the workspace)
    m_k = min(n, 5000)
    kernel_ticks(geometry, truth[:50], True)  # compile / load
    track_ns = kernel_ticks(geometry, truth[:m_k], False)
    search_ns = kernel_ticks(geometry, truth[:m_k], True)
    tr50, tr99 = percentiles_us(track_ns[10:])
    se50, se99 = percentiles_us(search_ns[10:])

    result = {
        "fk_seeded_p50_us": p50,
        "fk_seeded_p99_us": p99,
        "fk_seeded_mean_iterations": float(iters.mean()),
        "fk_seeded_converged_fraction": float((status == 0).mean()),
        "fk_seeded_max_translation_error_mm": float(err),
        "timer_overhead_p50_us": float(np.percentile(overhead, 50) / 1e3),
        "least_squares_p50_us": ls_p50,
        "least_squares_p99_us": ls_p99,
        "least_squares_max_deviation_mm": float(ls_dev.max()),
        "speedup_vs_least_squares": ls_p50 / p50,
        "batch_fk_samples_per_s": batch_rate,
        "per_sample_loop_samples_per_s": loop_rate,
        "batch_speedup_vs_loop": batch_rate / loop_rate,
        "batch_matches_per_sample": batch_matches,
        "calibration_ms": cal_ms,
        "calibration_poses": int(plan.n_poses),
        "calibration_converged": res.converged,
        "least_squares_calibration_ms": ls_cal_ms,
        "calibration_speedup_vs_least_squares": ls_cal_ms / cal_ms,
        "calibration_max_param_difference_vs_least_squares_mm": float(
            np.abs(ls_params - res.geometry.params).max()
        ),
        "tracking_tick_p50_us": tr50,
        "tracking_tick_p99_us": tr99,
        "search_tick_p50_us": se50,
        "search_tick_p99_us": se99,
        "search_tick_vs_tracking_tick": se50 / tr50,
        "search_tick_vs_seeded_fk": se50 / p50,
        "search_seeds": len(SEEDS_UNIT) + 3,
        "samples": n,
        "least_squares_samples": m,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    result["meets_targets"] = {
        "fk_seeded_p50": p50 <= TARGETS["fk_seeded_p50_us_max"],
        "speedup_vs_least_squares": result["speedup_vs_least_squares"]
        >= TARGETS["speedup_vs_least_squares_min"],
        "batch_fk": batch_rate >= TARGETS["batch_fk_samples_per_s_min"],
        "calibration": cal_ms <= TARGETS["calibration_ms_max"],
        "search_tick_p99": se99 <= TARGETS["search_tick_p99_us_max"],
    }
    print(
        f"seeded FK: p50 {p50:.2f} us, p99 {p99:.2f} us ({iters.mean():.2f} iterations on average); "
        f"least_squares p50 {ls_p50:.1f} us -> {result['speedup_vs_least_squares']:.0f}x"
    )
    print(
        f"batch FK: {batch_rate:,.0f} samples/s ({result['batch_speedup_vs_loop']:.1f}x the per-sample loop)"
    )
    print(f"calibration of {plan.n_poses} poses: {cal_ms:.2f} ms (least_squares per leg {ls_cal_ms:.1f} ms)")
    print(
        f"tick kernel: tracking p50 {tr50:.1f} us p99 {tr99:.1f} us; search (uniqueness check) p50 {se50:.1f} us "
        f"p99 {se99:.1f} us ({se50 / tr50:.1f}x tracking, {se50 / p50:.1f}x one seeded solve)"
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
