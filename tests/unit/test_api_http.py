"""The REST surface: auth, validation with clear 4xx and no stored change, uploads, health, metrics, OpenAPI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from stringpose.api.app import create_app
from stringpose.api.auth import Token, check_bind, load_token
from stringpose.calibration.plans import calibration_plan
from stringpose.config import Settings, published_calibration
from stringpose.rig.model import RigModel
from tests.support.fake_rig import FakeLink, FakeRig, LinkEmulatorPositioner

from .test_api_jobs import AUTH, TOKEN, wait_job

HERE = Path(__file__).resolve().parent


TEST_TOKEN = Token(TOKEN, "test")


def make_client(tmp_path, token: Token | None = TEST_TOKEN, max_upload: int = 2_000_000):
    rig = FakeRig()
    link = FakeLink(rig)
    settings = Settings.model_validate({"api": {"max_upload_bytes": max_upload}})
    app = create_app(
        settings,
        token=token,
        link=link,
        positioner=LinkEmulatorPositioner(link, poll_s=0.0),
        store_root=tmp_path / "store",
        state_dir=tmp_path / "state",
    )
    app.state.fake_link = link
    return TestClient(app)


@pytest.fixture
def client(tmp_path):
    with make_client(tmp_path) as c:
        yield c


def store_snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def synthetic_dataset(n_passes: int = 3, seed: int = 0) -> dict:
    rig = RigModel(published_calibration(), noise_mm=0.002, seed=seed)
    plan = calibration_plan(seed, radius_mm=10.0, passes=n_passes, rotation_per="pose")
    return {
        "raw_lengths_mm": rig.measured_raw_lengths_mm(plan.poses).tolist(),
        "poses": rig.robot_measured_pose(plan.poses).tolist(),
    }


# ---------------------------------------------------------------- auth
MUTATING = [
    ("post", "/api/v1/homing", {}),
    ("post", "/api/v1/calibrations", {"dataset": {"raw_lengths_mm": [], "poses": []}}),
    ("post", "/api/v1/calibrations/upload", None),
    ("post", "/api/v1/calibrations/paper-table2/activate", None),
    ("post", "/api/v1/evaluations", {}),
    ("delete", "/api/v1/jobs/nope", None),
    ("post", "/api/v1/jobs/nope/cancel", None),
]


@pytest.mark.parametrize(("method", "path", "body"), MUTATING)
def test_mutating_endpoints_need_the_token(client, tmp_path, method, path, body):
    root = tmp_path / "store"
    before = store_snapshot(root)
    for headers in ({}, {"Authorization": "Bearer wrong-token-wrong-token"}, {"Authorization": f"Basic {TOKEN}"}):
        r = client.request(method, path, json=body, headers=headers)
        assert r.status_code == 401, (path, headers, r.text)
        assert r.headers["www-authenticate"] == "Bearer"
        assert TOKEN not in r.text
    assert store_snapshot(root) == before
    assert [k for k, _ in client.app.state.fake_link.log if not k.endswith("/counters")] == []


def test_no_configured_token_refuses_every_change(tmp_path):
    with make_client(tmp_path, token=None) as c:
        r = c.post("/api/v1/calibrations/paper-table2/activate", headers=AUTH)
        assert r.status_code == 401 and "no token configured" in r.json()["error"]
        assert c.get("/api/v1/calibrations").status_code == 200  # reads stay open


def test_reads_are_open(client):
    for path in ("/healthz", "/api/v1/status", "/api/v1/calibrations", "/api/v1/jobs", "/metrics", "/openapi.json"):
        assert client.get(path).status_code == 200, path


def test_load_token_and_bind_rules(tmp_path):
    assert load_token("X_TOKEN", None, environ={}) is None
    t = load_token("X_TOKEN", None, environ={"X_TOKEN": "a" * 20})
    assert t is not None and t.matches("a" * 20) and not t.matches("a" * 19)
    assert "aaaa" not in repr(t) and "aaaa" not in str(t)
    f = tmp_path / "tok"
    f.write_text("b" * 24 + "\n")
    assert load_token("X_TOKEN", f, environ={}).matches("b" * 24)
    with pytest.raises(ValueError, match="at least"):
        load_token("X_TOKEN", None, environ={"X_TOKEN": "short"})
    with pytest.raises(ValueError, match="non-loopback"):
        check_bind("0.0.0.0", None)
    check_bind("0.0.0.0", t)
    check_bind("127.0.0.1", None)
    check_bind("::1", None)


# ---------------------------------------------------------------- validation: 4xx, messages, nothing stored
def _bad_dataset_cases():
    good = synthetic_dataset()
    n = len(good["poses"])
    nan_l = json.loads(json.dumps(good))
    nan_l["raw_lengths_mm"][3][2] = math.nan
    short = {"raw_lengths_mm": good["raw_lengths_mm"][:5], "poses": good["poses"][:5]}
    mismatch = {"raw_lengths_mm": good["raw_lengths_mm"], "poses": good["poses"][:-1]}
    wrong_width = json.loads(json.dumps(good))
    wrong_width["poses"][0] = [0.0] * 5
    degrees = json.loads(json.dumps(good))
    degrees["poses"][1][3] = 3.0 * 57.3
    return [
        ("nan", nan_l, "finite"),
        ("too_few", short, "at least"),
        ("mismatch", mismatch, f"{n} rows"),
        ("shape", wrong_width, "at least 6"),
        ("degrees", degrees, "radians"),
    ]


@pytest.mark.parametrize(
    ("name", "dataset", "needle"), _bad_dataset_cases(), ids=lambda x: x if isinstance(x, str) else ""
)
def test_bad_datasets_give_422_and_store_nothing(client, tmp_path, name, dataset, needle):
    root = tmp_path / "store"
    before = store_snapshot(root)
    # NaN cannot be sent as strict JSON by httpx; send the text as Python's json writes it (NaN literal)
    body = json.dumps({"dataset": dataset})
    r = client.post("/api/v1/calibrations", content=body, headers={**AUTH, "Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    assert needle in r.json()["error"], r.json()["error"]
    r2 = client.post(
        "/api/v1/calibrations/upload", content=json.dumps(dataset), headers={**AUTH, "Content-Type": "application/json"}
    )
    assert r2.status_code == 422, r2.text
    assert client.get("/api/v1/jobs").json()["jobs"] == []
    assert store_snapshot(root) == before


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({}, "exactly one"),
        ({"plan": {"kind": "waypoints"}}, "non-empty"),
        ({"plan": {"kind": "waypoints", "waypoints": [[0, 0, 0, 0, 0, 0]] * 30 + [[40, 0, 0, 0, 0, 0]]}}, "at most 15"),
        ({"plan": {"radius_mm": -1}}, "greater than"),
        ({"plan": {"acquisition": {"samples": 0}}}, "greater than or equal to 1"),
        ({"plan": {"colour": "red"}}, "Extra inputs"),
        ({"plan": {}, "initial": "no-such-calibration"}, "no calibration 'no-such-calibration'"),
    ],
)
def test_bad_calibration_requests(client, tmp_path, body, needle):
    before = store_snapshot(tmp_path / "store")
    r = client.post("/api/v1/calibrations", json=body, headers=AUTH)
    assert 400 <= r.status_code < 500, r.text
    assert needle in r.json()["error"], r.json()["error"]
    assert store_snapshot(tmp_path / "store") == before


def test_unknown_ids_give_404(client, tmp_path):
    before = store_snapshot(tmp_path / "store")
    for method, path in [
        ("get", "/api/v1/calibrations/nope"),
        ("post", "/api/v1/calibrations/nope/activate"),
        ("post", "/api/v1/calibrations/..%2F..%2Fetc/activate"),
        ("get", "/api/v1/jobs/nope"),
        ("post", "/api/v1/jobs/nope/cancel"),
        ("get", "/api/v1/evaluations/nope"),
        ("get", "/api/v1/evaluations/nope/plot.png"),
    ]:
        r = client.request(method, path, headers=AUTH)
        assert r.status_code == 404, (path, r.text)
        assert r.json()["error"]
    r = client.post("/api/v1/evaluations", json={"calibration_id": "nope"}, headers=AUTH)
    assert r.status_code == 404 and "nope" in r.json()["error"]
    assert store_snapshot(tmp_path / "store") == before
    assert client.app.state.fake_link.rig.calibration == "designed"


def test_oversized_upload_is_413_and_stores_nothing(tmp_path):
    with make_client(tmp_path, max_upload=10_000) as c:
        before = store_snapshot(tmp_path / "store")
        body = json.dumps(synthetic_dataset()).encode()
        assert len(body) > 10_000
        r = c.post("/api/v1/calibrations/upload", content=body, headers={**AUTH, "Content-Type": "application/json"})
        assert r.status_code == 413 and "limit is 10000 bytes" in r.json()["error"]

        def chunks():  # no Content-Length: the streamed body is counted
            for i in range(0, len(body), 8192):
                yield body[i : i + 8192]

        r = c.post(
            "/api/v1/calibrations/upload", content=chunks(), headers={**AUTH, "Content-Type": "application/json"}
        )
        assert r.status_code == 413, r.text
        r = c.post("/api/v1/calibrations", content=body, headers={**AUTH, "Content-Type": "application/json"})
        assert r.status_code == 413
        assert store_snapshot(tmp_path / "store") == before


def test_upload_wrong_media_type_and_bad_csv(client, tmp_path):
    before = store_snapshot(tmp_path / "store")
    r = client.post("/api/v1/calibrations/upload", content=b"x", headers={**AUTH, "Content-Type": "text/plain"})
    assert r.status_code == 415 and "text/csv" in r.json()["error"]
    bad = "L1_mm,L2_mm,L3_mm,L4_mm,L5_mm,L6_mm,x_mm,y_mm,z_mm,az_rad,ay_rad,typo\n1,2,3,4,5,6,0,0,0,0,0,0\n"
    r = client.post("/api/v1/calibrations/upload", content=bad, headers={**AUTH, "Content-Type": "text/csv"})
    assert r.status_code == 422 and "missing ['ax_rad']" in r.json()["error"] and "typo" in r.json()["error"]
    r = client.post(
        "/api/v1/calibrations/upload", content=b"{not json", headers={**AUTH, "Content-Type": "application/json"}
    )
    assert r.status_code == 422 and "not valid JSON" in r.json()["error"]
    assert store_snapshot(tmp_path / "store") == before


# ---------------------------------------------------------------- uploads that work
def test_upload_json_and_csv_store_calibrations(client):
    from stringpose.api.datasets import csv_from_dataset

    ds = synthetic_dataset(seed=4)
    r = client.post("/api/v1/calibrations/upload", json=ds, headers=AUTH, params={"note": "json upload"})
    assert r.status_code == 202, r.text
    j = wait_job(client, r.json()["id"])
    assert j["state"] == "succeeded", j["error"]
    res = j["result"]
    rec = client.get(f"/api/v1/calibrations/{res['calibration_id']}").json()
    assert rec["source"] == "dataset" and rec["note"] == "json upload" and rec["rig_id"] == "rig1"
    assert rec["dataset_sha256"] == res["dataset_sha256"]
    assert res["n_holdout"] == len(ds["poses"]) // 5 and res["validation"]["calibrated"]["n"] == res["n_holdout"]
    dl = np.array([leg["dL_mm"] for leg in rec["geometry"]["legs"]])
    assert np.max(np.abs(dl - published_calibration().dl_mm)) < 1.0
    csv_text = csv_from_dataset(ds["raw_lengths_mm"], ds["poses"])
    r = client.post(
        "/api/v1/calibrations/upload", content=csv_text, headers={**AUTH, "Content-Type": "text/csv"},
        params={"activate": "true"},
    )  # fmt: skip
    j2 = wait_job(client, r.json()["id"])
    assert j2["state"] == "succeeded", j2["error"]
    assert j2["result"]["dataset_sha256"] == res["dataset_sha256"]  # same data, same hash
    assert j2["result"]["calibration_id"] != res["calibration_id"]  # but a new calibration, never overwritten
    assert j2["result"]["activation"]["id"] == j2["result"]["calibration_id"]
    assert client.app.state.fake_link.rig.calibration == j2["result"]["calibration_id"]
    ids = [c["id"] for c in client.get("/api/v1/calibrations").json()["calibrations"]]
    assert {"designed", "paper-table2", res["calibration_id"], j2["result"]["calibration_id"]} <= set(ids)


def test_dataset_from_another_rig_is_refused(client):
    ds = {**synthetic_dataset(), "rig_id": "rig7"}
    r = client.post("/api/v1/calibrations", json={"dataset": ds}, headers=AUTH)
    assert r.status_code == 422 and "rig7" in r.json()["error"]


# ---------------------------------------------------------------- health, metrics, openapi
def test_status_and_metrics(client):
    st = client.get("/api/v1/status").json()
    assert st["core"]["alive"] is True and st["board_link"] == "ok" and st["loop"]["rate_hz"] == 1000.0
    assert st["homed"] is False and st["calibration"]["core"] == "designed"
    assert st["last_sample"]["flag_names"] == ["NOT_HOMED"]
    m = client.get("/metrics")
    assert m.headers["content-type"].startswith("text/plain")
    text = m.text
    assert 'stringpose_core_alive{rig="rig1"} 1.0' in text
    assert 'stringpose_loop_rate_hz{rig="rig1"} 1000.0' in text
    assert "stringpose_api_http_requests_total" in text


def test_openapi_snapshot_matches():
    """An accidental API change shows here. After an intended one, regenerate:
    .venv/bin/python -m stringpose.api.openapi tests/unit/openapi_snapshot.json"""
    from stringpose.api.openapi import openapi_text

    snapshot = (HERE / "openapi_snapshot.json").read_text()
    assert openapi_text() == snapshot, "OpenAPI changed; regenerate with: python -m stringpose.api.openapi " + str(
        HERE / "openapi_snapshot.json"
    )


def test_api_command_refuses_a_public_bind_without_token(monkeypatch, capsys):
    from stringpose.api import cli

    monkeypatch.delenv("STRINGPOSE_API_TOKEN", raising=False)
    p = __import__("argparse").ArgumentParser()
    cli.configure(p)
    rc = cli.main(p.parse_args(["--host", "0.0.0.0", "--port", "1"]))
    assert rc == 2
    assert "refusing to bind 0.0.0.0" in capsys.readouterr().err
