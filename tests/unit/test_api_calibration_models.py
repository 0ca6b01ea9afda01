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
