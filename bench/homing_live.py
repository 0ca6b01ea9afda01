"""Homing accuracy through the REST API: a stock board (live I bit) against the latch extension (the baseline).

Processes per mode: ``stringpose emulator`` (truth: its power-up counter origin, so the true offsets are exact),
``stringpose core``, ``stringpose api``, on free loopback ports; the API's homing job runs ``--runs`` times per
mode with the emulated homing gesture (30 mm/s, every first index passed down and up). Modes:

* ``latch``:           the emulator's index-latch extension (the board captures the index count) -- baseline;
* ``stock``:           a stock board, the core watching the live I bit with ``core.homing_extra_reads`` (3)
                       extra block reads per tick in homing mode;
* ``stock_no_extra``:  a stock board, the ticks' 1 kHz reads only.

Figures: per mode the offset error |homed offset - true offset| (counts, all 6 strings x runs: median, max),
the uncertainty the job reported (stock modes), the I-bit readings per second during homing (the effective
sampling rate), the error of the rising edge alone (the first reading with I high against the true edge: the
index count -/+ the pulse half-width by the direction of travel; what a single edge would give), and the
ratio of each stock mode's median error to the latch mode's (+1 count in both, so a zero baseline still gives a
ratio).

Prints a line per run, then ONE JSON object as the last line of stdout.
Usage: python bench/homing_live.py [--runs 5] [--motion hold|walk] [--modes latch,stock,stock_no_extra]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402
from tests.support.api_http import api_status, http_ok, wait_job  # noqa: E402
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until  # noqa: E402

TOKEN = "bench-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MODES = {"latch": (True, 3), "stock": (False, 3), "stock_no_extra": (False, 0)}


def run_mode(mode: str, runs: int, motion: str, seed: int) -> dict:
    latch, extra = MODES[mode]
    with tempfile.TemporaryDirectory() as d, contextlib.ExitStack() as stack:
        tmp = Path(d)
        udp, zport, http, eport = free_udp_port(), free_tcp_port(), free_tcp_port(), free_tcp_port()
        endpoint, emu_ep = f"tcp/127.0.0.1:{zport}", f"tcp/127.0.0.1:{eport}"
        cfg = tmp / "rig.yaml"
        cfg.write_text(yaml.safe_dump({
            "rig": {"id": "rig1"},
            "board": {"host": "127.0.0.1", "port": udp},
            "emulator": {"host": "127.0.0.1", "port": udp, "seed": seed, "index_latch": latch, "motion": motion},
            "zenoh": {"listen": [endpoint]},
            "core": {"calibration_store": str(tmp / "store"), "homing_extra_reads": extra},
            "api": {"host": "127.0.0.1", "port": http, "state_dir": str(tmp / "state")},
        }))
        stack.enter_context(spawn(stringpose_cmd("emulator", "--config", str(cfg), "--zenoh-connect", endpoint,
                                                 "--zenoh-listen", emu_ep), tmp, "emulator"))
        stack.enter_context(spawn(stringpose_cmd("core", "--config", str(cfg)), tmp, "core"))
        api = stack.enter_context(spawn(stringpose_cmd("api", "--config", str(cfg)), tmp, "api",
                                        env={"STRINGPOSE_API_TOKEN": TOKEN}))
        url = f"http://127.0.0.1:{http}"
        wait_until(lambda: http_ok(url + "/healthz"), 60, "API /healthz", api)
        from stringpose.positioner.emulated import EmulatorCommands

        emu = EmulatorCommands("rig1", connect=[emu_ep], mode="client")
        errs, uncs, rates, failures, rise_errs = [], [], [], [], []
        try:
            with httpx.Client(base_url=url, timeout=30.0) as c:
                wait_until(lambda: api_status(c).get("board_link") == "ok", 60, "board link", api)
                for k in range(runs):
                    st = emu.call("state", {})
                    truth = np.array(st["true_homing_offsets_counts"])
                    w = int(st["board"].get("index_halfwidth_counts", 2))
                    first_abs = np.array([row[0] for row in st["board"]["index_abs_counts"]])
                    t0 = time.monotonic()
                    jid = c.post("/api/v1/homing", json={"timeout_s": 40}, headers=AUTH).json()["id"]
                    j = wait_job(c, jid, 80, api)
                    dt = time.monotonic() - t0
                    if j["state"] != "succeeded":
                        failures.append(j.get("error"))
                        print(f"  {mode} run {k}: {j['state']}: {j.get('error')}", flush=True)
                        continue
                    res = j["result"]
                    err = np.abs(np.array(res["offsets_counts"]) - truth)
                    errs.extend(err.tolist())
                    line = f"  {mode} run {k}: |error| {err.tolist()} counts, job {dt:.1f} s"
                    if "offset_uncertainty_counts" in res:
                        uncs.extend(res["offset_uncertainty_counts"])
                        iw = res["index_watch"]
                        rates.append(iw["readings"] / dt)
                        # the rising edge (the first reading with I high) against the true edge: the index count
                        # in leg counts, minus the half-width in the direction of travel
                        for i, sd in enumerate(j["progress"]["detail"]["strings"]):
                            idx_leg = first_abs[i] - truth[i]
                            edge = idx_leg - sd["rise_direction"] * w
                            rise_errs.append(abs(sd["rise_count"] - edge))
                        line += f", ± {res['offset_uncertainty_counts']}, readings {iw['readings']} " \
                                f"(extra {iw['extra_reads']}, failed {iw['extra_failed']})"
                    print(line, flush=True)
        finally:
            emu.close()
    e = np.array(errs, dtype=float)
    out = {
        "runs_ok": runs - len(failures),
        "failures": failures,
        "error_counts_median": float(np.median(e)) if e.size else None,
        "error_counts_max": float(e.max()) if e.size else None,
        "error_counts_exact_fraction": float(np.mean(e == 0)) if e.size else None,
    }
    if uncs:
        u = np.array(uncs)
        out.update({
            "uncertainty_counts_median": float(np.median(u)),
            "uncertainty_counts_max": float(u.max()),
            "error_within_uncertainty": bool(np.all(e <= u + 1e-9)) if e.size == u.size else None,
            "i_readings_per_s_median": float(np.median(rates)),
        })
    if rise_errs:
        out["rise_edge_error_counts_median"] = float(np.median(rise_errs))
        out["rise_edge_error_counts_max"] = float(np.max(rise_errs))
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--motion", choices=("hold", "walk"), default="hold")
    ap.add_argument("--modes", default="latch,stock,stock_no_extra")
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    for m in modes:
        if m not in MODES:
            raise SystemExit(f"unknown mode {m!r}; modes: {sorted(MODES)}")
    results = {}
    for m in modes:
        print(f"mode {m}", flush=True)
        results[m] = run_mode(m, args.runs, args.motion, args.seed)
    base = results.get("latch", {}).get("error_counts_median")
    out = {"runs_per_mode": args.runs, "motion": args.motion, "gesture_speed_mm_s": 30.0, "modes": results}
    for m, r in results.items():
        if m != "latch" and base is not None and r.get("error_counts_median") is not None:
            out[f"{m}_vs_latch_median_error_ratio_plus1"] = (r["error_counts_median"] + 1.0) / (base + 1.0)
    if "stock" in results and "stock_no_extra" in results:
        a, b = results["stock"].get("i_readings_per_s_median"), results["stock_no_extra"].get("i_readings_per_s_median")
        if a and b:
            out["extra_reads_sampling_rate_ratio"] = a / b
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
