"""The REST calibration takes the exit-guide models and a lab's reference measurements: a guide model's radii are
stored in the record's legs; a dataset uploaded with references is fitted to the poses the robot's reports stand
for (the per-leg scales the encoders' own, not the robot's), the references' fit in the report; bad references are
a 422 before a job exists."""

from __future__ import annotations

import numpy as np

from stringpose.calibration.plans import calibration_plan
from stringpose.calibration.twin_references import measure_references
from stringpose.config import published_calibration
from stringpose.rig.errors import PAPER_BUDGET
from stringpose.rig.model import RigModel
from tests.unit.test_api_jobs import AUTH, client, rig, wait_job  # noqa: F401  (fixtures)

ERRORS = PAPER_BUDGET


def _dataset(errors=ERRORS, references: bool = False) -> dict:
    plan = calibration_plan(0, passes=3)
    r = RigModel(published_calibration(), errors=errors, seed=5)
    ds = {
        "raw_lengths_mm": r.measured_raw_lengths_mm(plan.poses).tolist(),
        "poses": r.robot_measured_pose(plan.poses).tolist(),
    }
    if references:
        m = measure_references(errors, np.random.default_rng(7))
        ds["references"] = {
            "robot_noise_mm": m.robot_noise_mm,
            "robot_noise_deg": m.robot_noise_deg,
            "pivot_reports": m.pivot_reports.tolist(),
            "seat_reports": m.seat_reports.tolist(),
            "seat_pose": m.seat_pose.tolist(),
            "length_reports": m.length_reports.tolist(),
            "length_mm": m.length_mm.tolist(),
            "angle_reports": m.angle_reports.tolist(),
            "angle_deg": m.angle_deg.tolist(),
        }
    return ds


def _upload(c, ds: dict, model: str) -> dict:
    r = c.post("/api/v1/calibrations/upload", json=ds, params={"model": model}, headers=AUTH)
    assert r.status_code == 202, r.text
    j = wait_job(c, r.json()["id"])
    assert j["state"] == "succeeded", j
    return j["result"]


def test_a_guide_model_stores_its_radii(client):  # noqa: F811
    res = _upload(client, _dataset(), "paper+scale+guide")
    assert res["model"] == "paper+scale+guide"
    r = np.array([p["guide_radius_mm"] for p in res["parameters"]])
    assert np.all((r > 2.5) & (r < 4.5)), r  # the profile's 3.383 mm
    rec = client.get(f"/api/v1/calibrations/{res['calibration_id']}").json()
    np.testing.assert_allclose([leg["guide_radius_mm"] for leg in rec["geometry"]["legs"]], r)


def test_references_take_the_robots_errors_out_of_the_poses(client):  # noqa: F811
    errors = ERRORS.replace(exit_guide_radius_mm=0.0)
    k_true = 1.0 / (1.0 + np.asarray(errors.encoder_scale_error))
    plain = _upload(client, _dataset(errors), "paper+scale")
    refd = _upload(client, _dataset(errors, references=True), "paper+scale")
    k_plain = np.array([p["length_scale"] for p in plain["parameters"]])
    k_ref = np.array([p["length_scale"] for p in refd["parameters"]])
    assert np.abs(k_plain - k_true).max() > 0.03  # the robot's +7.5 % translation scale absorbed
    assert np.abs(k_ref - k_true).max() < 0.004
    refs = refd["references"]
    assert refs["not_determined"] == [] and "references" not in plain
    assert abs(refs["values"]["k_t"] - errors.robot_translation_scale_error) < 0.005
    assert refd["dataset_sha256"] != plain["dataset_sha256"]


def test_bad_references_are_a_422(client):  # noqa: F811
    ds = _dataset(references=True)
    ds["references"]["length_mm"] = ds["references"]["length_mm"][:-1]
    r = client.post("/api/v1/calibrations/upload", json=ds, params={"model": "paper"}, headers=AUTH)
    assert r.status_code == 422 and "length_mm" in r.text
    ds = _dataset()
    ds["references"] = {"robot_noise_mm": 0.06, "robot_noise_deg": 0.05}
    r = client.post("/api/v1/calibrations/upload", json=ds, params={"model": "paper"}, headers=AUTH)
    assert r.status_code == 422 and "at least one procedure" in r.text
