"""The control plane's jobs end to end against an in-process fake core + emulator (fast; no processes)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from stringpose.api.app import create_app
from stringpose.api.auth import Token
from stringpose.config import Settings, designed_geometry, published_calibration
from tests.support.fake_rig import FakeLink, FakeRig, LinkEmulatorPositioner, offsets_truth

TOKEN = "unit-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def rig():
    return FakeRig()


@pytest.fixture
def client(tmp_path, rig):
    link = FakeLink(rig)
    app = create_app(
        Settings(),
        token=Token(TOKEN, "test"),
        link=link,
        positioner=LinkEmulatorPositioner(link, poll_s=0.0),
        store_root=tmp_path / "store",
        state_dir=tmp_path / "state",
    )
    app.state.fake_link = link
    with TestClient(app) as c:
        c.app.state.service.poll_s = 0.001
        yield c


def wait_job(c: TestClient, job_id: str, timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        j = c.get(f"/api/v1/jobs/{job_id}", params={"wait_s": 1.0}).json()
        if j["state"] in ("succeeded", "failed", "cancelled"):
            return j
    raise AssertionError(f"job {job_id} still running after {timeout_s} s: {j}")


def home(c: TestClient) -> dict:
    r = c.post("/api/v1/homing", json={"timeout_s": 10}, headers=AUTH)
    assert r.status_code == 202, r.text
    return wait_job(c, r.json()["id"])


def test_homing_finds_the_true_offsets(client, rig):
    j = home(client)
    assert j["state"] == "succeeded", j
    assert j["result"]["offsets_counts"] == offsets_truth(rig)
    assert rig.offsets is not None and not rig.homing_mode
    assert [s["latched"] for s in j["progress"]["detail"]["strings"]] == [True] * 6
    st = client.get("/api/v1/status").json()
    assert st["homed"] is True and st["saved_homing"]["offsets_counts"] == offsets_truth(rig)


def test_homing_timeout_names_the_strings_that_never_latched(client, rig):
    rig.gesture_legs = [0, 1, 3, 5]
    r = client.post("/api/v1/homing", json={"timeout_s": 0.3}, headers=AUTH)
    j = wait_job(client, r.json()["id"])
    assert j["state"] == "failed"
    assert "[3, 5]" in j["error"] and "never passed" in j["error"]
    assert not rig.homing_mode and rig.offsets is None  # left homing mode, nothing set


def test_homing_survives_core_restart_and_is_dropped_after_board_reset(client, rig):
    link = client.app.state.fake_link
    assert home(client)["state"] == "succeeded"
    truth = offsets_truth(rig)
    # core restarts, board stays powered: the API re-sends the saved offsets
    client.portal.call(_restart, link)
    _wait(lambda: rig.offsets is not None)
    assert rig.offsets.tolist() == truth
    assert "re-sent" in client.get("/api/v1/status").json()["resync"]["homing"]
    # the board is reset, then the core restarts: the saved homing must be dropped
    rig.power_cycle()
    client.portal.call(_restart, link)
    _wait(lambda: client.app.state.service.resync_log and client.app.state.service.resync_log[-1]["epoch"] == 3)
    assert rig.offsets is None
    assert "dropped" in client.app.state.service.resync_log[-1]["homing"]
    assert client.get("/api/v1/homing").json()["saved"] is None


async def _restart(link):
    link.core_down()
    link.core_up()


def _wait(pred, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError("condition not reached")


SMALL_PLAN = {
    "kind": "paper",
    "radius_mm": 10.0,
    "spacing_mm": 5.0,
    "rotation_sets": 2,
    "rotation_per": "pose",
    "seed": 1,
    "acquisition": {"samples": 5, "settle_s": 0.0},
}


def test_calibration_plan_recovers_table2_then_activation_and_rollback(client, rig):
    assert home(client)["state"] == "succeeded"
    r = client.post("/api/v1/calibrations", json={"plan": SMALL_PLAN}, headers=AUTH)
    assert r.status_code == 202, r.text
    j = wait_job(client, r.json()["id"])
    assert j["state"] == "succeeded", j["error"]
    res = j["result"]
    assert res["n_poses"] == 99 and j["progress"]["step"] == 1
    cal = client.get(f"/api/v1/calibrations/{res['calibration_id']}").json()
    got = np.array([[*leg["B_mm"], *leg["H_mm"], leg["dL_mm"]] for leg in cal["geometry"]["legs"]])
    err = np.abs(got - published_calibration().params)
    se = np.array(
        [[*p["std_errors"]["B_mm"], *p["std_errors"]["H_mm"], p["std_errors"]["dL_mm"]] for p in res["parameters"]]
    )
    # within the reported uncertainty (plus 0.2 mm for the registration's robot error, which is systematic)
    assert np.all(err <= 5 * se + 0.2), (err, se)
    designed_err = np.abs(designed_geometry().params - published_calibration().params)
    assert np.sqrt(np.mean(err**2)) < 0.5 * np.sqrt(np.mean(designed_err**2))
    assert res["validation"]["calibrated"]["translation_rms_mm"] < res["validation"]["initial"]["translation_rms_mm"]
    assert len(res["parameters"]) == 6 and "std_errors" in res["parameters"][0]
    # activation goes to the core and the pointer; rollback to the designed geometry
    a = client.post(f"/api/v1/calibrations/{res['calibration_id']}/activate", headers=AUTH)
    assert a.status_code == 200, a.text
    assert rig.calibration == res["calibration_id"]
    b = client.post("/api/v1/calibrations/designed/activate", headers=AUTH).json()
    assert b["previous"] == res["calibration_id"] and rig.calibration == "designed"
    assert client.get("/api/v1/calibrations").json()["active"] == "designed"
    # the dataset is stored and downloadable in both forms
    ds = client.get(f"/api/v1/calibrations/{res['calibration_id']}/dataset").json()
    assert len(ds["raw_lengths_mm"]) == 99
    csv_text = client.get(f"/api/v1/calibrations/{res['calibration_id']}/dataset", params={"format": "csv"}).text
    assert csv_text.splitlines()[0].startswith("L1_mm")


def test_evaluation_reduces_epsilon_and_renders(client, rig):
    assert home(client)["state"] == "succeeded"
    client.post("/api/v1/calibrations/paper-table2/activate", headers=AUTH)
    r = client.post(
        "/api/v1/evaluations", json={"shells": [2, 6, 10], "acquisition": {"samples": 5, "settle_s": 0}}, headers=AUTH
    )
    assert r.status_code == 202, r.text
    j = wait_job(client, r.json()["id"])
    assert j["state"] == "succeeded", j["error"]
    s = j["result"]["summary"]
    for kind in ("translation", "rotation"):
        assert s[kind]["epsilon_reduction"] >= 0.6, s
    eid = j["result"]["evaluation_id"]
    rep = client.get(f"/api/v1/evaluations/{eid}").json()
    assert rep["calibration_id"] == "paper-table2" and len(rep["calibrated"]["translation"]["rows"]) == 3
    table = client.get(f"/api/v1/evaluations/{eid}/table").text
    assert "Overall RMS" in table and "Uncalibrated" in table
    png = client.get(f"/api/v1/evaluations/{eid}/plot.png")
    assert png.headers["content-type"] == "image/png" and png.content[:8] == b"\x89PNG\r\n\x1a\n"


def test_core_restart_mid_calibration_fails_the_job_and_stores_nothing(client, rig):
    assert home(client)["state"] == "succeeded"
    before = client.get("/api/v1/calibrations").json()["calibrations"]
    client.app.state.fake_link.fail_after_collects = 10
    r = client.post("/api/v1/calibrations", json={"plan": SMALL_PLAN}, headers=AUTH)
    j = wait_job(client, r.json()["id"])
    assert j["state"] == "failed"
    assert "core" in j["error"] and ("went away" in j["error"] or "restarted" in j["error"])
    assert client.get("/api/v1/calibrations").json()["calibrations"] == before


def test_one_job_at_a_time_and_cancel(client, rig):
    assert home(client)["state"] == "succeeded"
    plan = {**SMALL_PLAN, "acquisition": {"samples": 5, "settle_s": 0.2}}
    r = client.post("/api/v1/calibrations", json={"plan": plan}, headers=AUTH)
    assert r.status_code == 202
    jid = r.json()["id"]
    busy = client.post("/api/v1/homing", json={}, headers=AUTH)
    assert busy.status_code == 409 and jid in busy.json()["error"]
    busy2 = client.post("/api/v1/evaluations", json={}, headers=AUTH)
    assert busy2.status_code == 409
    c = client.post(f"/api/v1/jobs/{jid}/cancel", headers=AUTH)
    assert c.status_code == 200
    j = wait_job(client, jid)
    assert j["state"] == "cancelled"
    again = client.post(f"/api/v1/jobs/{jid}/cancel", headers=AUTH)
    assert again.status_code == 409


def test_calibration_refused_when_not_homed(client):
    r = client.post("/api/v1/calibrations", json={"plan": SMALL_PLAN}, headers=AUTH)
    assert r.status_code == 409 and "not homed" in r.json()["error"]


def test_calibration_refused_while_homing(client, rig):
    rig.homing_mode = True
    rig.offsets = np.zeros(6, dtype=np.int64) + 2000
    r = client.post("/api/v1/calibrations", json={"plan": SMALL_PLAN}, headers=AUTH)
    assert r.status_code == 409 and "homing" in r.json()["error"]


def test_a_latched_length_jump_fails_the_job_saying_to_rehome(client, rig):
    from stringpose_client.messages import Flags

    assert home(client)["state"] == "succeeded"
    original = rig.sample

    def jumped():
        s = original()
        s.valid, s.flags = False, int(Flags.LENGTH_JUMP)
        return s

    rig.sample = jumped
    plan = {**SMALL_PLAN, "acquisition": {"samples": 5, "settle_s": 0.0, "sample_timeout_s": 0.2}}
    r = client.post("/api/v1/calibrations", json={"plan": plan}, headers=AUTH)
    j = wait_job(client, r.json()["id"])
    assert j["state"] == "failed" and "length jump" in j["error"] and "homing" in j["error"], j["error"]


def test_unreadable_latches_after_a_core_restart_keep_the_saved_homing(client, rig):
    link = client.app.state.fake_link
    svc = client.app.state.service
    assert home(client)["state"] == "succeeded"
    rig.latches = False  # the restarted core cannot read the latches just now
    client.portal.call(_restart, link)
    _wait(lambda: svc.resync_log and svc.resync_log[-1]["epoch"] == 2)
    assert "kept but NOT re-sent" in svc.resync_log[-1]["homing"]
    assert rig.offsets is None and svc.homing_file.load() is not None
    rig.latches = True
    client.portal.call(_restart, link)
    _wait(lambda: rig.offsets is not None)
    assert rig.offsets.tolist() == offsets_truth(rig)
