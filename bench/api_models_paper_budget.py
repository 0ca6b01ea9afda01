"""The paper's model against the extended one, through the REST jobs, on the paper-budget twin.

Processes: ``stringpose emulator`` with ``emulator.error_profile: paper-budget`` (docs/accuracy.md; UR3 run fast:
250 mm/s, 180 deg/s, 20 ms settling), ``stringpose core``, ``stringpose api`` on free loopback ports. Steps: homing;
ONE plan calibration job with ``model: select`` (the plan: ``--plan paper`` = 738 poses, or ``optimal`` = 150);
the same stored dataset uploaded again with ``model: paper`` (so both models see the same poses); the selected
calibration activated and evaluated by ONE evaluation job (140 + 140 poses, shells 1..10 mm and deg) with
``compare_calibration_ids: [the paper one]``: the report's ``models`` section solves the same recordings with both
(and with every other model the select job fitted), so the models are compared on the same noise draws.

Figures, each against its baseline from the same run: the extended model's calibrated eps per shell and overall
against the paper model's (ratio), the paper's printed values beside them; the job's estimated duration against
its measured one. Prints the two evaluation tables, then ONE JSON object as the last line of stdout.
Usage: .venv/bin/python bench/api_models_paper_budget.py [--plan paper|optimal] [--samples 10]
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
import yaml  # noqa: E402
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until  # noqa: E402

from stringpose.calibration.reproduce import PAPER_TABLE3, PAPER_TABLE4  # noqa: E402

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
    raise RuntimeError(f"job {jid} not done in {timeout_s} s")


def _evaluate(c: httpx.Client, cal_id: str, acq: dict, compare: list[str]) -> tuple[dict, str]:
    assert c.post(f"/api/v1/calibrations/{cal_id}/activate", headers=AUTH).status_code == 200
    body = {"acquisition": acq, "compare_calibration_ids": compare}
    j = _wait_job(c, c.post("/api/v1/evaluations", json=body, headers=AUTH).json()["id"], 3600)
    assert j["state"] == "succeeded", j["error"]
    eid = j["result"]["evaluation_id"]
    return c.get(f"/api/v1/evaluations/{eid}").json(), c.get(f"/api/v1/evaluations/{eid}/table").text


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--plan", choices=("paper", "optimal"), default="paper")
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--profile", choices=("paper-budget", "ideal"), default="paper-budget")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-models-"))
    udp, zport, http = free_udp_port(), free_tcp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{zport}"
    speed, settle = 250.0, 0.02
    cfg = tmp / "rig.yaml"
    cfg.write_text(yaml.safe_dump({
        "board": {"port": udp},
        "emulator": {"port": udp, "robot_speed_mm_s": speed, "robot_speed_deg_s": 180.0, "robot_settle_s": settle,
                     "seed": 7, "error_profile": a.profile},
        "zenoh": {"listen": [ep]},
        # a shared, loaded machine drops board replies now and then: tolerate silences without unhoming (a bench
        # of accuracy, not of the outage rules)
        "core": {"calibration_store": str(tmp / "store"), "outage_unhome_ms": 5000.0,
                 "unverified_outage_unhome_ms": 5000.0},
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
        wait_until(lambda: c.get("/api/v1/status").json()["homed"] is True, 30, "homed in the status", core)
        plan = {"kind": a.plan, "acquisition": acq}
        t0 = time.monotonic()
        r = c.post("/api/v1/calibrations", json={"plan": plan, "model": "select"}, headers=AUTH)
        assert r.status_code == 202, r.text
        ref = r.json()
        estimated_s = c.get(f"/api/v1/jobs/{ref['id']}").json().get("params", {}).get("estimated_duration_s")
        j = _wait_job(c, ref["id"], 3600)
        t_cal = time.monotonic() - t0
        assert j["state"] == "succeeded", j["error"]
        ext = j["result"]
        ds = c.get(f"/api/v1/calibrations/{ext['calibration_id']}/dataset").json()
        up = c.post("/api/v1/calibrations/upload", params={"model": "paper"}, headers=AUTH,
                    json={"raw_lengths_mm": ds["raw_lengths_mm"], "poses": ds["poses"]}).json()  # fmt: skip
        j = _wait_job(c, up["id"], 600)
        assert j["state"] == "succeeded", j["error"]
        pap = j["result"]
        rep, table = _evaluate(c, ext["calibration_id"], acq, [pap["calibration_id"]])
    print(f"selected model {ext['model']} ({ext['calibration_id']}), paper model {pap['calibration_id']}:\n{table}")
    models = {e["calibration_id"] + ":" + e["model"]: e for e in rep["models"]["models"] if "error" not in e}
    e_ext = models[ext["calibration_id"] + ":" + ext["model"]]
    e_pap = models[pap["calibration_id"] + ":paper"]
    paper = {"translation": PAPER_TABLE3[:10, 5].tolist(), "rotation": PAPER_TABLE4[:10, 5].tolist()}
    shells = {}
    for kind in ("translation", "rotation"):
        e_p = [r["epsilon_mm"] for r in e_pap[kind]["rows"]]
        e_x = [r["epsilon_mm"] for r in e_ext[kind]["rows"]]
        shells[kind] = {
            "paper_model_eps_mm": e_p,
            "extended_model_eps_mm": e_x,
            "ratio_extended_over_paper_model": [x / p for x, p in zip(e_x, e_p, strict=True)],
            "paper_printed_eps_mm": paper[kind],
            "overall_ratio": e_ext[kind]["overall_epsilon_mm"] / e_pap[kind]["overall_epsilon_mm"],
            "halving_met_per_shell": [x <= 0.5 * p for x, p in zip(e_x, e_p, strict=True)],
            "below_0_5_mm_per_shell": [x < 0.5 for x in e_x],
        }
    others = {
        k: {kind: [r["epsilon_mm"] for r in e[kind]["rows"]] for kind in ("translation", "rotation")}
        for k, e in models.items()
    }
    sel = ext.get("model_selection", {})
    out = {
        "profile": a.profile,
        "plan": a.plan,
        "n_poses": ext["n_poses"],
        "selected_model": ext["model"],
        "heldout_rms_mm": {k: v["heldout_rms_mm"] for k, v in sel.get("models", {}).items()},
        "shells": shells,
        "every_model_eps_mm": others,
        "calibration_job_s": t_cal,
        "estimated_duration_s": estimated_s,
        "measured_over_estimated": (t_cal / estimated_s) if estimated_s else None,
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
