"""Datasets of six, seven or eight strings (api/models.py Dataset, api/datasets.py): JSON and CSV parse one length
column per string (the same count in every row, ``L1_mm .. Ln_mm`` without a gap), the CSV export writes as many
length columns as the rows have, a six-column dataset's digest is what it always was, and a dataset whose string
count is not the initial geometry's is a 422 before a job exists."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from stringpose.api.calibration_jobs import dataset_model_from_arrays
from stringpose.api.datasets import csv_from_dataset, dataset_from_csv_bytes, dataset_from_json_bytes
from stringpose.api.errors import BadInput
from stringpose.calibration.plans import calibration_plan
from stringpose.calibration.store import dataset_sha256
from stringpose.config import CONFIG_DIR, load_geometry
from stringpose.kinematics.ik import raw_lengths_from_pose

from .test_api_http import make_client, store_snapshot
from .test_api_jobs import AUTH

EIGHT = load_geometry(CONFIG_DIR / "geometry-table2-plus-2.yaml")


def _eight_string_dataset(n_poses: int = 30) -> dict:
    """(n_poses, 8) raw lengths of the eight-string geometry at poses of the paper's plan, and those poses."""
    poses = calibration_plan(0, radius_mm=10.0, passes=2, rotation_per="pose").poses[:n_poses]
    return {"raw_lengths_mm": raw_lengths_from_pose(poses, EIGHT).tolist(), "poses": poses.tolist()}


def _six_column_dataset() -> dict:
    """A fixed six-string dataset, the same numbers on every machine: its digest is pinned below."""
    return {
        "raw_lengths_mm": [[400.0 + 0.25 * i + 10.0 * j for j in range(6)] for i in range(24)],
        "poses": [[0.5 * (i % 5), -0.25 * (i % 3), i / 32, 0.001 * i, -0.002 * (i % 4), 0.0005 * i] for i in range(24)],
    }


# ---------------------------------------------------------------- parsing
def test_an_eight_column_dataset_parses_from_json_and_csv():
    ds = _eight_string_dataset()
    from_json = dataset_from_json_bytes(json.dumps(ds).encode())
    assert from_json.n_strings == 8
    L, X = from_json.arrays()
    assert L.shape == (30, 8) and X.shape == (30, 6)
    text = csv_from_dataset(ds["raw_lengths_mm"], ds["poses"])
    assert text.splitlines()[0] == ",".join([f"L{i}_mm" for i in range(1, 9)] + ["x_mm", "y_mm", "z_mm"]) + (
        ",az_rad,ay_rad,ax_rad"
    )
    from_csv = dataset_from_csv_bytes(text.encode())
    assert from_csv.n_strings == 8
    np.testing.assert_array_equal(from_csv.arrays()[0], L)  # repr() of each float: exact
    np.testing.assert_array_equal(from_csv.arrays()[1], X)
    assert dataset_model_from_arrays(L, X).n_strings == 8


def test_a_seven_column_csv_in_another_column_order_parses():
    ds = _eight_string_dataset(25)
    lines = csv_from_dataset([r[:7] for r in ds["raw_lengths_mm"]], ds["poses"]).splitlines()
    # the columns reversed: names, not places, say which is which
    text = "\n".join(",".join(reversed(line.split(","))) for line in lines)
    d = dataset_from_csv_bytes(text.encode())
    assert d.n_strings == 7
    np.testing.assert_array_equal(d.arrays()[0], np.asarray(ds["raw_lengths_mm"])[:, :7])


def test_ragged_length_rows_are_refused_with_the_row():
    ds = _eight_string_dataset()
    ragged = [list(r) for r in ds["raw_lengths_mm"]]
    ragged[4] = ragged[4][:6]
    with pytest.raises(BadInput, match=r"raw_lengths_mm row 4 has 6 lengths but row 0 has 8"):
        dataset_from_json_bytes(json.dumps({**ds, "raw_lengths_mm": ragged}).encode())
    with pytest.raises(BadInput, match="at most 8 items"):
        dataset_from_json_bytes(
            json.dumps({**ds, "raw_lengths_mm": [[*r, 1.0] for r in ds["raw_lengths_mm"]]}).encode()
        )


def test_a_csv_header_with_a_gap_in_the_length_columns_is_refused():
    ds = _eight_string_dataset()
    text = csv_from_dataset(ds["raw_lengths_mm"], ds["poses"])
    header, *rows = text.splitlines()
    cells = header.split(",")
    gapped = [c for c in cells if c != "L7_mm"]  # L1..L6 and L8
    keep = [i for i, c in enumerate(cells) if c != "L7_mm"]
    body = "\n".join([",".join(gapped)] + [",".join(r.split(",")[i] for i in keep) for r in rows])
    with pytest.raises(BadInput) as e:
        dataset_from_csv_bytes(body.encode())
    msg = str(e.value)
    assert "missing ['L7_mm']" in msg and "L1_mm .. Ln_mm" in msg and "none left out" in msg
    nine = text.replace("L8_mm", "L9_mm", 1)  # no rig has a ninth string: seven length columns and an unknown one
    with pytest.raises(BadInput, match=r"missing \[\], unexpected \['L9_mm'\].*n = 6 to 8"):
        dataset_from_csv_bytes(nine.encode())


def test_the_export_round_trips_an_eight_column_dataset_and_refuses_ragged_rows():
    ds = _eight_string_dataset()
    back = dataset_from_csv_bytes(csv_from_dataset(ds["raw_lengths_mm"], ds["poses"]).encode())
    assert back.raw_lengths_mm == ds["raw_lengths_mm"] and back.poses == ds["poses"]
    assert dataset_sha256(back.canonical()) == dataset_sha256(ds)
    with pytest.raises(ValueError, match="one count for every row"):
        csv_from_dataset([ds["raw_lengths_mm"][0], ds["raw_lengths_mm"][1][:6]], ds["poses"][:2])


# ---------------------------------------------------------------- six strings as before
def test_a_six_column_datasets_digest_and_export_are_unchanged():
    ds = _six_column_dataset()
    d = dataset_from_json_bytes(json.dumps(ds).encode())
    digest = "f5dac9ccdabaf580209ed0755904dd20d16bebe1ffb9c9e86c0813066f226a43"  # before datasets had n columns
    assert dataset_sha256(d.canonical()) == digest == dataset_sha256(ds)
    text = csv_from_dataset(ds["raw_lengths_mm"], ds["poses"])
    assert text.splitlines()[0] == "L1_mm,L2_mm,L3_mm,L4_mm,L5_mm,L6_mm,x_mm,y_mm,z_mm,az_rad,ay_rad,ax_rad"
    assert dataset_sha256(dataset_from_csv_bytes(text.encode()).canonical()) == digest


# ---------------------------------------------------------------- the API: the initial geometry's strings
def test_an_eight_column_dataset_on_a_six_string_rig_is_a_422_and_no_job(tmp_path):
    ds = _eight_string_dataset()
    with make_client(tmp_path) as c:
        before = store_snapshot(tmp_path / "store")
        jobs = c.get("/api/v1/jobs").json()["jobs"]
        r = c.post("/api/v1/calibrations", json={"dataset": ds}, headers=AUTH)
        assert r.status_code == 422, r.text
        err = r.json()["error"]
        assert "8 lengths per row" in err and "'designed' has 6 strings" in err
        csv_text = csv_from_dataset(ds["raw_lengths_mm"], ds["poses"])
        r = c.post(
            "/api/v1/calibrations/upload", content=csv_text, headers={**AUTH, "Content-Type": "text/csv"},
            params={"initial": "paper-table2"},
        )  # fmt: skip
        assert r.status_code == 422 and "'paper-table2' has 6 strings" in r.json()["error"]
        assert c.get("/api/v1/jobs").json()["jobs"] == jobs
        assert store_snapshot(tmp_path / "store") == before


def test_the_initial_calibration_names_the_strings_and_its_stored_dataset_downloads_as_eight_columns(tmp_path):
    """An eight-string calibration in the store: a six-column dataset solved from it is refused by its count, and
    the eight-column dataset stored with it downloads as a CSV of eight length columns."""
    ds = _eight_string_dataset()
    with make_client(tmp_path) as c:
        rec = c.app.state.store.add(EIGHT, {}, dataset_hash=dataset_sha256(ds), source="plan", dataset=ds)
        six = {"raw_lengths_mm": [r[:6] for r in ds["raw_lengths_mm"]], "poses": ds["poses"]}
        r = c.post("/api/v1/calibrations", json={"dataset": six, "initial": rec.id}, headers=AUTH)
        assert r.status_code == 422, r.text
        assert f"6 lengths per row (strings) but the initial geometry {rec.id!r} has 8 strings" in r.json()["error"]
        r = c.get(f"/api/v1/calibrations/{rec.id}/dataset", params={"format": "csv"})
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
        assert r.text.splitlines()[0].startswith("L1_mm,L2_mm,L3_mm,L4_mm,L5_mm,L6_mm,L7_mm,L8_mm,x_mm")
        back = dataset_from_csv_bytes(r.content)
        np.testing.assert_array_equal(back.arrays()[0], np.asarray(ds["raw_lengths_mm"]))


def test_a_six_string_model_on_an_eight_string_initial_is_a_422_and_no_job(tmp_path):
    """On seven or eight strings only ``paper`` and the guide models fit every string: another model is refused
    before a job exists (it failed inside the job before), and ``paper`` on the same request is taken."""
    ds = _eight_string_dataset()
    with make_client(tmp_path) as c:
        rec = c.app.state.store.add(EIGHT, {}, dataset_hash=dataset_sha256(ds), source="plan", dataset=ds)
        jobs = c.get("/api/v1/jobs").json()["jobs"]
        for model in ("paper+scale", "select", "offsets"):
            r = c.post("/api/v1/calibrations", json={"dataset": ds, "initial": rec.id, "model": model}, headers=AUTH)
            assert r.status_code == 422, (model, r.text)
            assert f"model {model!r} fits six strings only" in r.json()["error"] and "has 8" in r.json()["error"]
        assert c.get("/api/v1/jobs").json()["jobs"] == jobs
        r = c.post("/api/v1/calibrations", json={"dataset": ds, "initial": rec.id, "model": "paper"}, headers=AUTH)
        assert r.status_code == 202, r.text


# ---------------------------------------------------------------- end to end: an uploaded eight-column dataset solved
def test_an_uploaded_eight_column_dataset_calibrates_every_string():
    from stringpose.calibration.reproduce import redundant_rig
    from stringpose.calibration.solve import solve_calibration
    from stringpose.rig.model import RigModel

    truth, nominal = redundant_rig(str(CONFIG_DIR / "geometry-table2-plus-2.yaml"), 0)
    rig = RigModel(truth, noise_mm=0.002, seed=0)
    poses = calibration_plan(0, radius_mm=10.0, passes=3, rotation_per="pose").poses
    text = csv_from_dataset(rig.measured_raw_lengths_mm(poses), rig.robot_measured_pose(poses))
    L, X = dataset_from_csv_bytes(text.encode()).arrays()
    assert L.shape[1] == 8
    report, g = solve_calibration(L, X, nominal, holdout_every=5, model="paper")
    assert g.n_legs == 8 and report["converged"]
    held = report["validation"]
    assert held["calibrated"]["n"] == len(L) // 5
    # every string, the two extra ones too (which start from their design, dL = 0), fits the held-out poses to the
    # robot's noise, where the initial geometry is millimetres off
    assert max(held["calibrated"]["residual_rms_mm"]) < 0.1 < 1.0 < min(held["initial"]["residual_rms_mm"])
    off = np.abs(raw_lengths_from_pose(poses, g) - raw_lengths_from_pose(poses, truth)).max(axis=0)
    assert off.shape == (8,) and off.max() < 0.15
    # a model that fits six strings only is refused by the solve itself, naming the ones that fit every string
    for model in ("paper+scale", "select", "offsets"):
        with pytest.raises(
            ValueError, match=rf"model '{re.escape(model)}' fits six strings only; use one of \['paper', 'paper\+guide'"
        ):
            solve_calibration(L, X, nominal, holdout_every=5, model=model)
