"""The control plane end to end on the emulated rig: real emulator, core and API processes on free loopback ports.

The emulator's truth is the paper's Table 2; its UR3 runs fast (250 mm/s, 180 deg/s, 20 ms settling) so the
plan-driven jobs stay short. The calibration uses a REDUCED plan: the paper's lattice (5 mm spacing) inside a
10 mm ball (33 points) in 4 passes with a fresh random rotation per pose, 132 poses instead of 738, because the
full plan through the positioner would take minutes (bench/api_full_plan.py runs it); the evaluation uses 3 of the
10 shells (r = 2, 6, 10: 42 + 42 poses).
The tests run in file order and share the processes (module scope): homing -> calibration -> evaluation ->
upload -> rollback -> core restart mid-job -> board reset.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml

from stringpose.config import designed_geometry, published_calibration
from tests.support.api_http import api_status, wait_job
from tests.support.api_rig import start_api, start_core, start_emulator
from tests.support.processes import emulator_command, free_tcp_port, free_udp_port, wait_until

pytestmark = pytest.mark.integration

from stringpose.cli import COMMANDS  # noqa: E402

if "core" not in COMMANDS:  # the core process is built in parallel; until it is registered there is nothing to run
    pytest.skip("`stringpose core` is not registered yet", allow_module_level=True)

TOKEN = "integration-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PLAN = {
    "kind": "paper",
    "radius_mm": 10.0,
    "spacing_mm": 5.0,
    "rotation_sets": 3,
    "rotation_per": "pose",
    "seed": 2,
    "acquisition": {"samples": 20, "settle_s": 0.0, "speed_mm_s": 250.0},
}
EVAL = {"shells": [2, 6, 10], "acquisition": {"samples": 20, "settle_s": 0.0, "speed_mm_s": 250.0}}


class Rig:
    """The three processes and what the tests need to reach them."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.udp = free_udp_port()
        self.zport = free_tcp_port()
        self.http = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zport}"
        # the emulator also listens on its own endpoint, so the tests reach it while the core is down
        self.emu_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.config = tmp / "rig.yaml"
        self.config.write_text(
            yaml.safe_dump(
                {
                    "rig": {"id": "rig1"},
                    "board": {"host": "127.0.0.1", "port": self.udp},
                    "emulator": {
                        "host": "127.0.0.1",
                        "port": self.udp,
                        "robot_speed_mm_s": 250.0,
                        "robot_speed_deg_s": 180.0,
                        "robot_settle_s": 0.02,
                        "seed": 5,
                    },
                    "zenoh": {"listen": [self.endpoint]},
                    "core": {"calibration_store": str(tmp / "store")},
                    "api": {"host": "127.0.0.1", "port": self.http, "state_dir": str(tmp / "state")},
                }
            )
        )
        self.url = f"http://127.0.0.1:{self.http}"
        self.core = None
        self.emulator = None
        self.api = None

    def start_core(self, stack):
        self.core = start_core(stack, self.config, self.tmp, self.zport, name=f"core-{time.monotonic_ns()}")
        return self.core

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30.0)

    def emulator_cmd(self, verb: str, payload: dict | None = None) -> dict:
        return emulator_command("rig1", self.emu_endpoint, verb, payload)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    import contextlib

    tmp = tmp_path_factory.mktemp("api-rig")
    r = Rig(tmp)
    with contextlib.ExitStack() as stack:
        r.emulator = start_emulator(stack, r.config, tmp, r.endpoint, r.emu_endpoint)
        r.start_core(stack)
        r.api = start_api(stack, r.config, tmp, r.url, TOKEN)
        r.stack = stack
        with r.client() as c:
            wait_until(lambda: api_status(c).get("homed") is not None, 30, "core status through the API", r.api)
        yield r


def store_files(rig: Rig) -> dict[str, bytes]:
    root = rig.tmp / "store"
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------- the tests (in order)
def test_status_before_homing(rig):
    with rig.client() as c:
        st = c.get("/api/v1/status").json()
        assert st["core"]["alive"] is True and st["board_link"] == "ok", st
        assert st["homed"] is False and st["loop"]["rate_hz"] > 100
        assert st["last_sample"]["valid"] is False and "NOT_HOMED" in st["last_sample"]["flag_names"]
        assert c.get("/healthz").json()["ok"] is True
        assert "stringpose_core_alive" in c.get("/metrics").text


def test_no_token_is_401(rig):
    with rig.client() as c:
        r = c.post("/api/v1/homing", json={})
        assert r.status_code == 401 and TOKEN not in r.text
    assert TOKEN not in rig.api.log()


def test_whole_homing(rig):
    truth = rig.emulator_cmd("state")["true_homing_offsets_counts"]
    with rig.client() as c:
        r = c.post("/api/v1/homing", json={"timeout_s": 30}, headers=AUTH)
        assert r.status_code == 202, r.text
        j = wait_job(c, r.json()["id"], 60, rig.api)
        assert j["state"] == "succeeded", j["error"]
        assert j["result"]["gesture"] is True
        assert j["result"]["offsets_counts"] == truth
        assert all(s["latched"] for s in j["progress"]["detail"]["strings"])
        wait_until(lambda: api_status(c).get("homed") is True, 10, "homed in status")
        wait_until(lambda: (api_status(c).get("last_sample") or {}).get("valid") is True, 10, "valid samples")


def test_bad_inputs_give_4xx_and_store_nothing(rig):
    before = store_files(rig)
    with rig.client() as c:
        cases = [
            ({"dataset": {"raw_lengths_mm": [[1, 2, 3, 4, 5, math.nan]] * 30, "poses": [[0] * 6] * 30}}, 422),
            ({"dataset": {"raw_lengths_mm": [[40.0] * 6] * 5, "poses": [[0.0] * 6] * 5}}, 422),
            ({"dataset": {"raw_lengths_mm": [[40.0] * 5] * 30, "poses": [[0.0] * 6] * 30}}, 422),
            ({"plan": {"kind": "waypoints", "waypoints": [[30.0, 0, 0, 0, 0, 0]] * 25}}, 422),
            ({"plan": {}, "initial": "unknown-id"}, 404),
        ]
        for body, code in cases:
            r = c.post(
                "/api/v1/calibrations", content=json.dumps(body), headers={**AUTH, "Content-Type": "application/json"}
            )
            assert r.status_code == code, (body, r.text)
            assert r.json()["error"]
        r = c.post(
            "/api/v1/calibrations/upload", content=b"x" * 6_000_000, headers={**AUTH, "Content-Type": "text/csv"}
        )
        assert r.status_code == 413
        assert c.post("/api/v1/calibrations/nope/activate", headers=AUTH).status_code == 404
        assert c.get("/api/v1/jobs").json()["jobs"][-1]["kind"] == "homing"  # no job was started
    assert store_files(rig) == before


def test_calibration_from_plan_recovers_table2(rig):
    with rig.client() as c:
        r = c.post("/api/v1/calibrations", json={"plan": PLAN, "note": "integration"}, headers=AUTH)
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        wait_until(lambda: c.get(f"/api/v1/jobs/{jid}").json()["progress"]["step"] >= 3, 30, "plan progress")
        p = c.get(f"/api/v1/jobs/{jid}").json()["progress"]
        assert p["total"] == 132 and p["eta_s"] is not None and p["eta_s"] > 0
        j = wait_job(c, jid, 240, rig.api)
        assert j["state"] == "succeeded", j["error"]
        res = j["result"]
        rec = c.get(f"/api/v1/calibrations/{res['calibration_id']}").json()
    got = np.array([[*leg["B_mm"], *leg["H_mm"], leg["dL_mm"]] for leg in rec["geometry"]["legs"]])
    se = np.array(
        [[*p["std_errors"]["B_mm"], *p["std_errors"]["H_mm"], p["std_errors"]["dL_mm"]] for p in res["parameters"]]
    )
    truth = published_calibration().params
    err = got - truth
    rig.calibration_id = res["calibration_id"]
    rig.param_errors = err
    (rig.tmp / "param_errors.json").write_text(json.dumps({"err": err.tolist(), "se": se.tolist()}))
    print("\nparameter errors vs Table 2 (mm), rows legs, [Bx By Bz Hx Hy Hz dL]:\n", np.round(err, 3))
    worst, rms_err, worst_z = np.abs(err).max(), np.sqrt(np.mean(err**2)), np.max(np.abs(err) / se)
    print(f"max |error| {worst:.3f} mm, RMS {rms_err:.3f} mm, max |error|/SE {worst_z:.2f}")
    assert np.all(np.abs(err) <= 5 * se + 0.25), (err, se)
    designed = designed_geometry().params
    assert np.sqrt(np.mean(err**2)) < 0.3 * np.sqrt(np.mean((designed - truth) ** 2))
    assert res["validation"]["calibrated"]["translation_rms_mm"] < res["validation"]["initial"]["translation_rms_mm"]


def test_activate_and_evaluate_shows_eps_reduced(rig):
    with rig.client() as c:
        a = c.post(f"/api/v1/calibrations/{rig.calibration_id}/activate", headers=AUTH)
        assert a.status_code == 200, a.text
        wait_until(lambda: api_status(c)["calibration"]["core"] == rig.calibration_id, 10, "core runs the calibration")
        r = c.post("/api/v1/evaluations", json=EVAL, headers=AUTH)
        assert r.status_code == 202, r.text
        j = wait_job(c, r.json()["id"], 240, rig.api)
        assert j["state"] == "succeeded", j["error"]
        s = j["result"]["summary"]
        eid = j["result"]["evaluation_id"]
        table = c.get(f"/api/v1/evaluations/{eid}/table").text
        png = c.get(f"/api/v1/evaluations/{eid}/plot.png")
        report = c.get(f"/api/v1/evaluations/{eid}").json()
    print("\n" + table)
    # the emulated positioner reads the twin's truth with every measurement: the second judge
    assert report["judges"] == ["robot", "truth"]
    for kind in ("translation", "rotation"):
        truth = np.asarray(report["recordings"][kind]["true_pose_ring"])
        assert truth.shape == np.asarray(report["recordings"][kind]["truth_ring"]).shape
        assert report["calibrated"][kind]["against_truth"]["overall"]["n"] > 0
    (rig.tmp / "evaluation_summary.json").write_text(json.dumps(s))
    for kind in ("translation", "rotation"):
        assert s[kind]["epsilon_reduction"] >= 0.60, s
    assert "Overall RMS" in table and png.content[:4] == b"\x89PNG"


def test_dataset_upload_of_the_recorded_plan(rig):
    with rig.client() as c:
        csv_text = c.get(f"/api/v1/calibrations/{rig.calibration_id}/dataset", params={"format": "csv"}).text
        r = c.post("/api/v1/calibrations/upload", content=csv_text, headers={**AUTH, "Content-Type": "text/csv"})
        assert r.status_code == 202, r.text
        j = wait_job(c, r.json()["id"], 60, rig.api)
        assert j["state"] == "succeeded", j["error"]
        new = c.get(f"/api/v1/calibrations/{j['result']['calibration_id']}").json()
        old = c.get(f"/api/v1/calibrations/{rig.calibration_id}").json()
    a = np.array([leg["dL_mm"] for leg in new["geometry"]["legs"]])
    b = np.array([leg["dL_mm"] for leg in old["geometry"]["legs"]])
    assert new["id"] != old["id"] and new["source"] == "dataset"
    assert np.allclose(a, b, atol=1e-6)  # the same measurements give the same solution


def test_rollback(rig):
    with rig.client() as c:
        for cal_id in ("paper-table2", "designed", rig.calibration_id):
            r = c.post(f"/api/v1/calibrations/{cal_id}/activate", headers=AUTH)
            assert r.status_code == 200, r.text
            wait_until(lambda cid=cal_id: api_status(c)["calibration"]["core"] == cid, 10, f"core switched to {cal_id}")
        listing = c.get("/api/v1/calibrations").json()
        assert listing["active"] == rig.calibration_id
        pointer = c.get("/api/v1/calibrations/active").json()["pointer"]
        assert [h["id"] for h in pointer["history"]][-3:] == ["paper-table2", "designed", rig.calibration_id]


def test_core_restart_mid_job_fails_the_job_and_homing_survives(rig):
    with rig.client() as c:
        r = c.post("/api/v1/evaluations", json=EVAL, headers=AUTH)
        jid = r.json()["id"]
        wait_until(lambda: c.get(f"/api/v1/jobs/{jid}").json()["progress"]["step"] >= 3, 30, "evaluation running")
        rig.core.kill()
        j = wait_job(c, jid, 30, rig.api)
        assert j["state"] == "failed" and "core" in j["error"], j
        assert c.get("/api/v1/evaluations").json()["evaluations"].count(jid) == 0
        wait_until(lambda: api_status(c)["core"]["alive"] is False, 15, "core seen gone")
        rig.start_core(rig.stack)
        # the board stayed powered: the API re-sends the saved offsets and the active calibration
        wait_until(lambda: api_status(c).get("homed") is True, 30, "homed again without re-homing", rig.api)
        st = api_status(c)
        assert "re-sent" in st["resync"]["homing"], st["resync"]
        wait_until(lambda: api_status(c)["calibration"]["core"] == rig.calibration_id, 10, "calibration re-sent")
        wait_until(lambda: (api_status(c).get("last_sample") or {}).get("valid") is True, 10, "valid samples again")


def test_board_reset_drops_the_saved_homing(rig):
    with rig.client() as c:
        rig.core.stop()
        wait_until(lambda: api_status(c)["core"]["alive"] is False, 15, "core seen gone")
        rig.emulator_cmd("power_cycle")
        rig.start_core(rig.stack)
        wait_until(lambda: (api_status(c).get("resync") or {}).get("homing", "").startswith("saved homing dropped"), 30,
                   "saved homing dropped", rig.api)  # fmt: skip
        st = api_status(c)
        assert st["homed"] is False and st["saved_homing"] is None
