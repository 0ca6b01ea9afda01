"""The paper's whole procedure through the REST API on the emulated rig: homing, the FULL calibration plan
(123 lattice points x 6 passes = 738 poses), activation, the FULL accuracy test (140 + 140 poses).

Processes: ``stringpose emulator`` (truth = paper Table 2, robot error 0.1 mm / 0.02 deg, UR3 run fast:
250 mm/s, 180 deg/s, 20 ms settling), ``stringpose core``, ``stringpose api``, on free loopback ports.

Figures, each against its baseline from the same run:
* parameter errors of the recovered geometry vs the truth (Table 2), beside the designed geometry's (Table 1)
  errors vs the truth -> ratio;
* eps (the paper's combined error) with the calibration, beside eps with the designed geometry -> reduction;
* time per waypoint of the plan-driven job, beside the robot's own move + settle time per waypoint.

Prints a few lines, then ONE JSON object as the last line of stdout.
Usage: .venv/bin/python bench/api_full_plan.py [--samples 20] [--rotation-per pass|pose]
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
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until  # noqa: E402

from stringpose.config import designed_geometry, published_calibration  # noqa: E402

TOKEN = "bench-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _ok(url: str) -> bool:
    try:
        return httpx.get(url, timeout=0.5).status_code == 200
    except httpx.HTTPError:
        return False


def _wait_job(c: httpx.Client, jid: str, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        j = c.get(f"/api/v1/jobs/{jid}", params={"wait_s": 5.0}).json()
        if j["state"] in ("succeeded", "failed", "cancelled"):
            return j
        p = j["progress"]
        print(f"  {j['kind']}: {p['step']}/{p['total']} eta {p['eta_s'] or 0:.0f} s", flush=True)
    raise RuntimeError(f"job {jid} not done in {timeout_s} s")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--rotation-per", choices=("pass", "pose"), default="pass")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-api-"))
    udp, zport, http = free_udp_port(), free_tcp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{zport}"
    speed, settle = 250.0, 0.02
    cfg = tmp / "rig.yaml"
    cfg.write_text(yaml.safe_dump({
        "board": {"port": udp},
        "emulator": {"port": udp, "robot_speed_mm_s": speed, "robot_speed_deg_s": 180.0, "robot_settle_s": settle,
                     "seed": 7},
        "zenoh": {"listen": [ep]},
        "core": {"calibration_store": str(tmp / "store")},
        "api": {"port": http, "state_dir": str(tmp / "state")},
    }))  # fmt: skip
    acq = {"samples": a.samples, "settle_s": 0.0, "speed_mm_s": speed}
    url = f"http://127.0.0.1:{http}"
    with contextlib.ExitStack() as st:
        st.enter_context(spawn(stringpose_cmd("emulator", "--config", str(cfg), "--zenoh-connect", ep), tmp, "emu"))
        core = st.enter_context(spawn(stringpose_cmd("core", "--config", str(cfg)), tmp, "core"))
        api = st.enter_context(
            spawn(stringpose_cmd("api", "--config", str(cfg)), tmp, "api", env={"STRINGPOSE_API_TOKEN": TOKEN})
        )
        wait_until(lambda: _ok(url + "/healthz"), 60, "API", api)
        c = httpx.Client(base_url=url, timeout=60)
        wait_until(lambda: c.get("/api/v1/status").json()["core"]["alive"], 60, "core alive", core)
        wait_until(lambda: c.get("/api/v1/status").json()["homed"] is not None, 30, "core status", core)
        j = _wait_job(c, c.post("/api/v1/homing", json={}, headers=AUTH).json()["id"], 120)
        assert j["state"] == "succeeded", j
        plan = {"kind": "paper", "seed": a.seed, "rotation_per": a.rotation_per, "acquisition": acq}
        t0 = time.monotonic()
        j = _wait_job(c, c.post("/api/v1/calibrations", json={"plan": plan}, headers=AUTH).json()["id"], 3600)
        t_cal = time.monotonic() - t0
        assert j["state"] == "succeeded", j["error"]
        res = j["result"]
        cal_id = res["calibration_id"]
        rec = c.get(f"/api/v1/calibrations/{cal_id}").json()
        assert c.post(f"/api/v1/calibrations/{cal_id}/activate", headers=AUTH).status_code == 200
        j = _wait_job(c, c.post("/api/v1/evaluations", json={"acquisition": acq}, headers=AUTH).json()["id"], 3600)
        assert j["state"] == "succeeded", j["error"]
        summary = j["result"]["summary"]
        table = c.get(f"/api/v1/evaluations/{j['result']['evaluation_id']}/table").text
    truth = published_calibration().params
    got = np.array([[*leg["B_mm"], *leg["H_mm"], leg["dL_mm"]] for leg in rec["geometry"]["legs"]])
    se = np.array([[*p["std_errors"]["B_mm"], *p["std_errors"]["H_mm"], p["std_errors"]["dL_mm"]]
                   for p in res["parameters"]])  # fmt: skip
    err = got - truth
    base = designed_geometry().params - truth
    print(table)
    print("parameter errors vs Table 2 (mm), [Bx By Bz Hx Hy Hz dL] per leg:")
    print(np.round(err, 3))
    n = res["n_poses"]
    # the robot alone: a 5 mm move at `speed` lasts max(1.875 * 5 / speed, 0.05) s, then `settle`
    robot_s = max(1.875 * 5.0 / speed, 0.05) + settle
    out = {
        "n_poses": n,
        "samples_per_pose": a.samples,
        "rotation_per": a.rotation_per,
        "param_error_max_mm": float(np.abs(err).max()),
        "param_error_rms_mm": float(np.sqrt(np.mean(err**2))),
        "dl_error_max_mm": float(np.abs(err[:, 6]).max()),
        "param_error_over_se_max": float(np.max(np.abs(err) / se)),
        "designed_param_error_rms_mm": float(np.sqrt(np.mean(base**2))),
        "param_error_rms_ratio_vs_designed": float(np.sqrt(np.mean(err**2)) / np.sqrt(np.mean(base**2))),
        "param_errors_mm": np.round(err, 4).tolist(),
        "eps": {k: {kk: summary[k][kk] for kk in ("epsilon_uncalibrated_mm", "epsilon_calibrated_mm",
                                                   "epsilon_reduction")} for k in summary},  # fmt: skip
        "calibration_job_s": t_cal,
        "s_per_waypoint": t_cal / n,
        "robot_s_per_waypoint": robot_s,
        "s_per_waypoint_ratio_vs_robot": t_cal / n / robot_s,
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
