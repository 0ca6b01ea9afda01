"""The workspace analysis' surfaces: ``stringpose workspace`` (table, --json, --plot, where the geometry comes from),
``GET /api/v1/workspace[/plot.png]`` (typed report, 404, cache, off the event loop), the REST client, and the
regions the evaluation report marks its test poses with."""

from __future__ import annotations

import asyncio
import io
import json
import time

import numpy as np
import pytest
import yaml
from PIL import Image

from stringpose import cli
from stringpose.api.workspace import WorkspaceAnalyses
from stringpose.calibration.evaluation import evaluation_report, table_text
from stringpose.calibration.plans import rotation_test_set, translation_test_set
from stringpose.calibration.store import CalibrationStore, seed_paper_calibrations
from stringpose.config import designed_geometry, published_calibration
from stringpose.kinematics import workspace as ws
from stringpose.rig.model import RigModel
from stringpose_client.rest import ApiClient, BadRequest, NotFound

from .test_api_http import make_client
from .test_api_jobs import TOKEN

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _config(tmp_path, **core) -> str:
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump({"core": {"calibration_store": str(tmp_path / "store"), **core}}))
    return str(path)


# ---------------------------------------------------------------- CLI
def test_cli_json_and_plot(tmp_path, capsys):
    png = tmp_path / "ws.png"
    argv = ["workspace", "--config", _config(tmp_path), "--calibration", "paper-table2", "--poses", "80",
            "--grid", "7", "--json", "--plot", str(png)]  # fmt: skip
    assert cli.main(argv) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["geometry"]["name"] == "paper-table2" and r["geometry"]["digest"] == published_calibration().digest()
    assert r["monte_carlo"]["poses"] == 80 and sum(r["counts"].values()) == 80
    assert r["workspace"]["max_translation_mm"] == 15.0 and r["seed_set"]["name"] == "core"
    assert len(r["slices"]) == 6 and len(r["slices"][0]["region"]) == 7
    assert "no store" not in r["source"] and "geometry-published-calibration.yaml" in r["source"]
    img = Image.open(io.BytesIO(png.read_bytes()))
    assert png.read_bytes()[:8] == PNG_MAGIC and img.format == "PNG" and img.size[0] > 600


def test_cli_table_uses_the_configured_workspace_and_overrides(tmp_path, capsys):
    cfg = _config(tmp_path, max_translation_mm=10.0, max_rotation_deg=10.0)
    assert cli.main(["workspace", "--config", cfg, "--poses", "50", "--no-slices"]) == 0
    out = capsys.readouterr().out
    assert "|t| <= 10 mm, angles <= 10 deg" in out and "valid" in out and "ambiguous" in out and "singular" in out
    assert "designed" in out and "no calibration is active" in out  # the core's default: the designed geometry
    assert cli.main(["workspace", "--config", cfg, "--poses", "30", "--no-slices", "--max-rotation-deg", "12",
                     "--json"]) == 0  # fmt: skip
    assert json.loads(capsys.readouterr().out)["workspace"]["max_rotation_deg"] == pytest.approx(12.0)


def test_cli_default_is_the_stores_active_calibration(tmp_path, capsys):
    store = CalibrationStore.open(tmp_path / "store", "rig1")
    seed_paper_calibrations(store)
    store.set_active("paper-table2")
    assert cli.main(["workspace", "--config", _config(tmp_path), "--poses", "20", "--no-slices", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["geometry"]["name"] == "paper-table2" and "active calibration paper-table2" in r["source"]


def test_cli_errors_say_what_to_do(tmp_path, capsys):
    cfg = _config(tmp_path)
    assert cli.main(["workspace", "--config", cfg, "--calibration", "cal-nope", "--poses", "10"]) == 1
    assert "cal-nope" in capsys.readouterr().err
    assert cli.main(["workspace", "--config", cfg, "--poses", "0"]) == 2
    assert "--poses" in capsys.readouterr().err
    assert cli.main(["workspace", "--config", cfg, "--max-rotation-deg", "85", "--poses", "10"]) == 2
    assert "max_rotation" in capsys.readouterr().err
    assert cli.main(["workspace", "--config", cfg, "--no-slices", "--plot", str(tmp_path / "x.png")]) == 2
    with pytest.raises(SystemExit):
        cli.main(["workspace", "--geometry", "a.yaml", "--calibration", "designed"])  # one source only


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["workspace", "--help"])
    assert e.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    for word in ("--calibration", "--geometry", "--plot", "--json", "--seeds", "singular", "ambiguous"):
        assert word in out


# ---------------------------------------------------------------- REST
@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with make_client(tmp_path_factory.mktemp("ws-api")) as c:
        yield c


def test_rest_report(client):
    r = client.get("/api/v1/workspace", params={"poses": 200})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["calibration_id"] == "designed"  # none active: what the core runs
    assert d["geometry"]["digest"] == designed_geometry().digest()
    assert sum(d["counts"].values()) == 200 and sum(d["fractions"].values()) == pytest.approx(1.0)
    assert d["slices"] is None and d["cached"] is False and d["seed_set"]["name"] == "core"
    assert set(d["sensitivity"]["valid"]) == {"translation_mm_per_count", "rotation_deg_per_count", "sigma_min"}
    again = client.get("/api/v1/workspace", params={"poses": 200}).json()
    assert again["cached"] is True and again["counts"] == d["counts"]
    # the same numbers as the analysis offline, for the API's configured workspace
    offline = ws.analyze(designed_geometry(), ws.WorkspaceLimits(), n_poses=200, with_slices=False)
    assert d["counts"] == offline["counts"]


def test_rest_slices_plot_and_errors(client):
    r = client.get("/api/v1/workspace", params={"calibration": "paper-table2", "poses": 100, "slices": "true"})
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["calibration_id"] == d["geometry"]["name"] == "paper-table2"
    assert [s["name"] for s in d["slices"]] == list(ws.SLICES) and len(d["slices"][0]["region"]) == d["slice_grid"]
    png = client.get("/api/v1/workspace/plot.png", params={"calibration": "paper-table2"})
    assert png.status_code == 200 and png.headers["content-type"] == "image/png" and png.content[:8] == PNG_MAGIC
    for path in ("/api/v1/workspace", "/api/v1/workspace/plot.png"):
        e = client.get(path, params={"calibration": "no-such-cal"})
        assert e.status_code == 404 and e.json()["code"] == "not_found" and "no-such-cal" in e.json()["error"]
        assert set(e.json()) == {"error", "code", "detail"}
    bad = client.get("/api/v1/workspace", params={"poses": 10})
    assert bad.status_code == 422 and bad.json()["code"] == "invalid_input"


def test_rest_client(client):
    with ApiClient("http://testserver", token=TOKEN, transport=client._transport) as api:
        d = api.workspace(calibration="paper-table2", poses=100)
        assert d["calibration_id"] == "paper-table2" and d["slices"] is None
        assert api.workspace_plot(calibration="paper-table2")[:8] == PNG_MAGIC
        with pytest.raises(NotFound):
            api.workspace(calibration="no-such-cal")
        with pytest.raises(BadRequest):
            api.workspace(poses=1)


async def test_the_computation_leaves_the_event_loop_free_and_runs_once():
    a = WorkspaceAnalyses(ws.WorkspaceLimits())
    g = published_calibration()
    ticks = 0

    async def ticker():
        nonlocal ticks
        while True:
            await asyncio.sleep(0.005)
            ticks += 1

    tick_task = asyncio.get_running_loop().create_task(ticker())
    t0 = time.perf_counter()
    r1, r2 = await asyncio.gather(a.report(g, n_poses=1500), a.report(g, n_poses=1500))
    elapsed = time.perf_counter() - t0
    tick_task.cancel()
    assert a.computed == 1 and r1["counts"] == r2["counts"]
    assert ticks >= 0.3 * elapsed / 0.005, (ticks, elapsed)  # the loop kept running while it computed
    assert (await a.report(g, n_poses=1500))["cached"] is True and a.computed == 1


# ---------------------------------------------------------------- the evaluation report
def _recordings(truth, radii):
    rig = RigModel(truth, seed=0)
    recs = {}
    for ts in (translation_test_set(radii), rotation_test_set(radii)):
        recs[ts.kind] = {
            "displacement": ts.displacement,
            "raw_lengths_mm": rig.measured_raw_lengths_mm(ts.poses),
            "truth_ring": rig.robot_measured_pose(ts.poses),
        }
    return recs, rig.measured_raw_lengths_mm(np.zeros(6))


def test_evaluation_marks_test_poses_by_region():
    truth = published_calibration().with_name("paper-table2")
    recs, nominal = _recordings(truth, (2.0, 10.0))
    rep = evaluation_report(recs, nominal, truth, designed_geometry())
    for kind in ("translation", "rotation"):
        sec = rep["calibrated"][kind]
        assert len(sec["region"]) == len(recs[kind]["displacement"]) == len(sec["poses"])
        assert sum(sec["region_counts"].values()) == len(sec["region"])
        assert sum(sum(row["regions"].values()) for row in sec["rows"]) == len(sec["region"])
        assert rep["summary"][kind]["regions"] == sec["region_counts"] == rep["regions"]["counts"][kind]
        # per pose: what the analysis says of that ground-truth pose alone
        for k in (0, len(sec["region"]) - 1):
            assert sec["region"][k] == ws.classify_pose(truth, np.asarray(recs[kind]["truth_ring"][k]))
    rot = rep["calibrated"]["rotation"]
    by_shell = {row["displacement"]: row["regions"] for row in rot["rows"]}
    assert by_shell[2.0]["ambiguous"] == 0 and by_shell[10.0]["ambiguous"] > 0  # 10 deg tilts reach it
    assert rep["calibrated"]["translation"]["region_counts"]["valid"] == 28
    text = table_text(rep)
    assert "v/a/s" in text and "ambiguous" in text


def test_evaluation_table_of_a_report_stored_before_the_regions():
    truth = published_calibration().with_name("paper-table2")
    recs, nominal = _recordings(truth, (3.0,))
    rep = evaluation_report(recs, nominal, truth, designed_geometry())
    for kind in ("translation", "rotation"):
        for key in ("region", "region_counts"):
            rep["calibrated"][kind].pop(key)
        for row in rep["calibrated"][kind]["rows"]:
            row.pop("regions")
        rep["calibrated"][kind]["overall"].pop("regions")
    rep.pop("regions")
    text = table_text(rep)
    assert "Overall RMS" in text and "v/a/s" not in text
