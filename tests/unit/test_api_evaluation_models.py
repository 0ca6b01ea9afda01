"""The evaluation report and its plot show the models side by side with the paper's printed numbers: every model
the evaluated calibration's job fitted (from the geometries its report keeps) and any calibration asked for by id,
all solved from the same recordings; an unknown id to compare with is a 404 before a job exists."""

from __future__ import annotations

import io

import numpy as np

from stringpose.calibration.plans import calibration_plan
from stringpose.calibration.reproduce import PAPER_TABLE3, PAPER_TABLE4
from stringpose.config import published_calibration
from stringpose.rig.errors import RigErrorModel
from stringpose.rig.model import RigModel
from tests.unit.test_api_jobs import AUTH, client, home, rig, wait_job  # noqa: F401  (fixtures)

SHELLS = [2, 6, 10]


def _select_calibration(c) -> str:
    plan = calibration_plan(0, passes=3)
    r = RigModel(published_calibration(), errors=RigErrorModel(encoder_scale_error=(0.0,) * 6), seed=5)
    ds = {
        "raw_lengths_mm": r.measured_raw_lengths_mm(plan.poses).tolist(),
        "poses": r.robot_measured_pose(plan.poses).tolist(),
    }
    up = c.post("/api/v1/calibrations/upload", json=ds, params={"model": "select"}, headers=AUTH)
    j = wait_job(c, up.json()["id"])
    assert j["state"] == "succeeded", j
    return j["result"]["calibration_id"]


def test_models_side_by_side_in_the_report_table_and_plot(client):  # noqa: F811
    c = client
    cal_id = _select_calibration(c)
    assert home(c)["state"] == "succeeded"
    body = {
        "calibration_id": cal_id,
        "shells": SHELLS,
        "compare_calibration_ids": ["paper-table2"],
        "acquisition": {"samples": 5, "settle_s": 0},
    }
    r = c.post("/api/v1/evaluations", json=body, headers=AUTH)
    assert r.status_code == 202, r.text
    j = wait_job(c, r.json()["id"])
    assert j["state"] == "succeeded", j["error"]
    eid = j["result"]["evaluation_id"]
    rep = c.get(f"/api/v1/evaluations/{eid}").json()
    m = rep["models"]
    labels = [e["label"] for e in m["models"]]
    assert labels == [f"paper ({cal_id})", f"paper+scale (fitted in {cal_id})", "paper (paper-table2)"], labels
    assert [e["source"] for e in m["models"]][0] == "evaluated"
    # the evaluated entry is the report's own calibrated section, shell by shell
    ev = m["models"][0]
    for kind in ("translation", "rotation"):
        np.testing.assert_allclose(
            [row["epsilon_mm"] for row in ev[kind]["rows"]],
            [row["epsilon_mm"] for row in rep["calibrated"][kind]["rows"]],
        )
        # the other models were solved from the same recordings: their own errors, not copies
        assert [row["epsilon_mm"] for row in m["models"][1][kind]["rows"]] != [
            row["epsilon_mm"] for row in ev[kind]["rows"]
        ]
    # the paper's printed calibrated columns for the same shells
    for kind, table in (("translation", PAPER_TABLE3), ("rotation", PAPER_TABLE4)):
        printed = m["paper_printed"][kind]
        assert [p["displacement"] for p in printed] == SHELLS
        assert [p["epsilon_mm"] for p in printed] == [float(table[s - 1, 5]) for s in SHELLS]
        assert [p["dt_mm"] for p in printed] == [float(table[s - 1, 3]) for s in SHELLS]
    # both judges: the twin's truth beside the robot's report, for the report and every model
    assert rep["judges"] == ["robot", "truth"]
    for kind in ("translation", "rotation"):
        assert len(rep["recordings"][kind]["true_pose_ring"]) == len(rep["recordings"][kind]["truth_ring"])
        t = rep["calibrated"][kind]["against_truth"]
        assert [r["displacement"] for r in t["rows"]] == SHELLS
        assert rep["summary"][kind]["epsilon_calibrated_against_truth_mm"] == t["overall"]["epsilon_mm"]
        # the robot's per-target error makes the two judges differ
        assert [r["epsilon_mm"] for r in t["rows"]] != [r["epsilon_mm"] for r in rep["calibrated"][kind]["rows"]]
        for e in m["models"]:
            assert len(e[kind]["against_truth"]["rows"]) == len(SHELLS)
    for judge in ("robot", "truth"):
        ss = m["shell_selection"][judge]
        assert ss["baseline"] == labels[0] and ss["chosen"] in labels
        assert set(ss["models"]) == set(labels)
    text = c.get(f"/api/v1/evaluations/{eid}/table").text
    assert "against the truth" in text and "Shell by shell against the paper model" in text
    assert "Models side by side" in text
    for label in labels:
        assert label in text
    paper_row = [ln for ln in text.splitlines() if ln.strip().startswith("[paper]")][0]
    assert f"{PAPER_TABLE3[1, 5]:.2f}" in paper_row and f"{PAPER_TABLE3[9, 5]:.2f}" in paper_row
    # the plot has a third row of panels: read it back with a PNG reader
    import matplotlib.image as mpimg

    png = c.get(f"/api/v1/evaluations/{eid}/plot.png")
    img = mpimg.imread(io.BytesIO(png.content), format="png")
    assert img.shape[0] == 3 * 360 and img.shape[1] == 1000


def test_an_unknown_calibration_to_compare_is_a_404_before_a_job(client):  # noqa: F811
    assert home(client)["state"] == "succeeded"
    client.post("/api/v1/calibrations/paper-table2/activate", headers=AUTH)
    before = client.get("/api/v1/jobs").json()["jobs"]
    r = client.post("/api/v1/evaluations", json={"compare_calibration_ids": ["nope"]}, headers=AUTH)
    assert r.status_code == 404 and "nope" in r.text
    assert client.get("/api/v1/jobs").json()["jobs"] == before
