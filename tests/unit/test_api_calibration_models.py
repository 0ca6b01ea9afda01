"""The REST calibration jobs take the calibration model: an upload made with per-leg scale errors, solved with
model=select, stores the paper+scale calibration (its length scales in the record's geometry) and reports both
models' held-out residuals; without scale errors select keeps the paper's model; the default stays the paper's."""

from __future__ import annotations

import numpy as np
import pytest

from stringpose.calibration.plans import calibration_plan
from stringpose.config import published_calibration
from stringpose.rig.errors import RigErrorModel
from stringpose.rig.model import RigModel
from tests.unit.test_api_jobs import AUTH, client, rig, wait_job  # noqa: F401  (fixtures)

SCALES = (0.03, -0.02, 0.01, 0.04, -0.03, 0.02)


def _dataset(scale) -> dict:
    plan = calibration_plan(0, passes=3)
    r = RigModel(published_calibration(), errors=RigErrorModel(encoder_scale_error=scale), seed=5)
    return {
        "raw_lengths_mm": r.measured_raw_lengths_mm(plan.poses).tolist(),
        "poses": r.robot_measured_pose(plan.poses).tolist(),
    }


def _upload(c, ds: dict, model: str | None) -> dict:
    params = {} if model is None else {"model": model}
    r = c.post("/api/v1/calibrations/upload", json=ds, params=params, headers=AUTH)
    assert r.status_code == 202, r.text
    j = wait_job(c, r.json()["id"])
    assert j["state"] == "succeeded", j
    return j["result"]


def test_select_stores_the_scale_model_when_the_data_has_scale_errors(client):  # noqa: F811
    res = _upload(client, _dataset(SCALES), "select")
    assert res["model"] == "paper+scale" and res["model_asked"] == "select"
    sel = res["model_selection"]
    assert sel["chosen"] == "paper+scale"
    assert sel["models"]["paper+scale"]["heldout_rms_mm"] < 0.5 * sel["models"]["paper"]["heldout_rms_mm"]
    k = np.array([p["length_scale"] for p in res["parameters"]])
    se = np.array([p["std_errors"]["length_scale"] for p in res["parameters"]])
    assert np.all(np.abs(k - 1 / (1 + np.array(SCALES))) < 3 * se)
    rec = client.get(f"/api/v1/calibrations/{res['calibration_id']}").json()
    np.testing.assert_allclose([leg["length_scale"] for leg in rec["geometry"]["legs"]], k)
    assert rec["report"]["model"] == "paper+scale"


@pytest.mark.parametrize("model", [None, "select"])
def test_without_scale_errors_the_paper_model_is_stored(client, model):  # noqa: F811
    res = _upload(client, _dataset((0.0,) * 6), model)
    assert res["model"] == "paper"
    rec = client.get(f"/api/v1/calibrations/{res['calibration_id']}").json()
    assert all("length_scale" not in leg for leg in rec["geometry"]["legs"])


def test_an_unknown_model_is_a_422_naming_it(client):  # noqa: F811
    r = client.post(
        "/api/v1/calibrations/upload", json=_dataset((0.0,) * 6), params={"model": "paper+tcp"}, headers=AUTH
    )
    assert r.status_code == 422 and "model" in r.text


REGISTRATION_MM, REGISTRATION_DEG, TCP_MM = (0.8, -0.5, 0.3), (0.3, -0.2, 0.4), (3.0, -2.0, 4.0)


def _robot_dataset(seed: int = 6) -> dict:
    """The rig of paper Table 2 (the store's 'paper-table2'), the robot remounted: a registration error and a TCP
    offset, no scale errors."""
    plan = calibration_plan(0, passes=3)
    err = RigErrorModel(
        registration_error_mm=REGISTRATION_MM, registration_error_deg=REGISTRATION_DEG, tcp_offset_mm=TCP_MM
    )
    r = RigModel(published_calibration(), errors=err, seed=seed)
    return {
        "raw_lengths_mm": r.measured_raw_lengths_mm(plan.poses).tolist(),
        "poses": r.robot_measured_pose(plan.poses).tolist(),
    }


def test_a_fixed_attachment_model_needs_a_calibrated_initial_geometry(client):  # noqa: F811
    r = client.post(
        "/api/v1/calibrations/upload",
        json=_robot_dataset(),
        params={"model": "offsets+registration+tcp"},
        headers=AUTH,
    )
    assert r.status_code == 422, r.text
    assert "initial" in r.json()["error"] and "designed" in r.json()["error"]
    assert client.get("/api/v1/jobs").json()["jobs"] == []  # refused before a job exists


def test_select_from_a_calibration_fits_the_registration_and_tcp_and_stores_them_folded(client):  # noqa: F811
    c = client
    r = c.post(
        "/api/v1/calibrations/upload",
        json=_robot_dataset(),
        params={"model": "select", "initial": "paper-table2"},
        headers=AUTH,
    )
    assert r.status_code == 202, r.text
    j = wait_job(c, r.json()["id"])
    assert j["state"] == "succeeded", j
    res = j["result"]
    assert res["model"] == "offsets+registration+tcp", res["model_selection"]["reason"]
    sel = res["model_selection"]
    assert {"paper", "paper+scale", "offsets"} <= set(sel["models"])  # every model that applies was tried
    robot = res["robot"]
    e = np.array(robot["registration_error"]["translation_mm"] + robot["registration_error"]["euler_zyx_deg"])
    se = np.array(
        robot["registration_error"]["std_errors"]["translation_mm"]
        + robot["registration_error"]["std_errors"]["euler_zyx_deg"]
    )
    assert np.all(np.abs(e - np.r_[REGISTRATION_MM, REGISTRATION_DEG]) < 3 * se)
    d, d_se = np.array(robot["tcp_offset"]["offset_mm"]), np.array(robot["tcp_offset"]["std_errors_mm"])
    assert np.all(np.abs(d - TCP_MM) < 3 * d_se)
    # the stored geometry is the fit folded into the attachment points (H' = H - d), without a scale
    rec = c.get(f"/api/v1/calibrations/{res['calibration_id']}").json()
    assert rec["report"]["model"] == "offsets+registration+tcp"
    H = np.array([leg["H_mm"] for leg in rec["geometry"]["legs"]])
    np.testing.assert_allclose(H, published_calibration().helmet_mm - d, atol=1e-9)
    assert all("length_scale" not in leg for leg in rec["geometry"]["legs"])
    # from the designed geometry, select leaves the fixed-attachment models out and says why
    r = c.post("/api/v1/calibrations/upload", json=_robot_dataset(), params={"model": "select"}, headers=AUTH)
    j = wait_job(c, r.json()["id"])
    assert j["state"] == "succeeded", j
    refused = j["result"]["model_selection"]["refused"]
    assert "offsets+registration+tcp" in refused and "designed" in refused["offsets+registration+tcp"]
    assert j["result"]["model"] in ("paper", "paper+scale")
