"""The operator console's server side: the page and its vendored assets, the login check, the settings, and the
decimated live stream's frames (banner, staleness, string states) -- in-process with the fake link."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from stringpose.api.app import create_app
from stringpose.api.auth import Token
from stringpose.api.console import STATIC_DIR
from stringpose.api.console.frames import STALE_AFTER_S, LengthWindow, build_frame, string_states
from stringpose.config import Settings
from stringpose_client.messages import Flags, PoseSample, Status
from tests.support.fake_rig import FakeLink, FakeRig, LinkEmulatorPositioner

TOKEN = "console-test-token-0123456789"
WINDOW = LengthWindow(min_length_mm=2.0, max_length_mm=198.0)
REPO = Path(__file__).resolve().parents[2]


def pose(flags: int = 0, lengths=(100.0,) * 6, valid: bool | None = None) -> PoseSample:
    return PoseSample(
        seq=7, t_ns=1, t_mono_ns=1, board_ticks=1, pos_mm=[1.0, -2.0, 3.0], quat_wxyz=[1.0, 0, 0, 0],
        euler_zyx_rad=[math.radians(1.0), math.radians(-2.0), 0.0], lengths_mm=list(lengths), residual_mm=1e-6,
        iterations=2, valid=(flags == 0 or flags == Flags.UNCALIBRATED) if valid is None else valid, flags=int(flags),
        calibration="paper-table2",
    )  # fmt: skip


def status(homed: bool = True, jump: bool = False) -> Status:
    return Status(
        t_ns=1, seq=1, rate_hz=1000.0, target_rate_hz=1000.0, lateness_p50_us=50.0, lateness_p99_us=150.0,
        lateness_max_us=400.0, missed_ticks=0, late_ticks=0, board_timeouts=0, board_errors=0, fk_failures=0,
        valid_fraction=1.0, homed=homed, homing_mode=False, calibration="paper-table2", board_link="ok",
        length_jump_latched=jump,
    )  # fmt: skip


def snap(p=None, st=None, age=0.01, alive=True, connected=True) -> dict:
    return {
        "core_alive": alive, "core_epoch": 1, "status": st, "status_age_s": 0.1, "pose": p, "pose_age_s": age,
        "pose_count": 10, "status_count": 1, "zenoh_connected": connected, "zenoh_error": None,
    }  # fmt: skip


# ---------------------------------------------------------------- frames
def test_a_fresh_valid_pose_is_current_and_in_degrees():
    f = build_frame(snap(pose(), status()), WINDOW)
    assert f["stale"] is False and f["banner"]["state"] == "valid" and f["banner"]["level"] == "ok"
    assert f["pose"]["pos_mm"] == [1.0, -2.0, 3.0]
    assert f["pose"]["euler_zyx_deg"] == pytest.approx([1.0, -2.0, 0.0])
    assert [s["state"] for s in f["strings"]] == ["in_range"] * 6
    json.dumps(f, allow_nan=False)  # the stream sends it as strict JSON


def test_an_old_pose_is_never_current():
    f = build_frame(snap(pose(), status(), age=STALE_AFTER_S + 0.01), WINDOW)
    assert f["stale"] is True and f["banner"]["state"] == "stale" and "STALE" in f["banner"]["text"]
    for s in (snap(pose(), status(), alive=False), snap(None, status()), snap(pose(), status(), connected=False)):
        g = build_frame(s, WINDOW)
        assert g["stale"] is True and g["banner"]["level"] == "bad", g["banner"]
    assert build_frame(snap(pose(), status(), age=None), WINDOW)["stale"] is True


def test_ambiguous_and_invalid_poses_say_so_in_words():
    a = build_frame(snap(pose(Flags.AMBIGUOUS), status()), WINDOW)
    assert a["banner"]["state"] == "ambiguous" and a["banner"]["level"] == "bad" and a["stale"] is False
    b = build_frame(snap(pose(Flags.FK_NOT_CONVERGED | Flags.SEED_RESET), status()), WINDOW)
    assert b["banner"]["state"] == "invalid" and "did not converge" in b["banner"]["text"]
    assert b["pose"]["flag_names"] == ["FK_NOT_CONVERGED", "SEED_RESET"]
    c = build_frame(snap(pose(Flags.UNCALIBRATED), status()), WINDOW)
    assert (
        c["banner"]["state"] == "valid"
        and c["banner"]["level"] == "warn"
        and "designed geometry" in c["banner"]["text"]
    )


def test_string_states():
    assert [s["state"] for s in string_states(pose(Flags.NOT_HOMED), status(homed=False), WINDOW)] == ["not_homed"] * 6
    assert [s["state"] for s in string_states(None, None, WINDOW)] == ["not_homed"] * 6
    out = string_states(
        pose(Flags.LENGTH_OUT_OF_RANGE, lengths=(100, 1.0, 100, 199.0, 100, math.nan)), status(), WINDOW
    )
    assert [s["state"] for s in out] == [
        "in_range",
        "out_of_range",
        "in_range",
        "out_of_range",
        "in_range",
        "out_of_range",
    ]
    assert out[5]["length_mm"] is None
    # the core reports the jump latch for the rig, so it marks every string
    assert {s["state"] for s in string_states(pose(Flags.LENGTH_JUMP), status(jump=True), WINDOW)} == {"jump_latched"}


def test_string_states_of_eight_strings_show_the_excluded_one_and_the_residuals():
    p = pose(Flags.STRING_EXCLUDED, valid=True)
    p.n_strings = 8
    p.string_lengths_mm = [100.0] * 6 + [60.0, 250.0]
    p.string_residual_mm = [0.001] * 6 + [0.002, 1.5]
    p.string_excluded = [False] * 7 + [True]
    p.string_inconsistent = [False] * 7 + [True]
    out = string_states(p, status(), WINDOW)
    assert [s["leg"] for s in out] == list(range(1, 9))
    assert [s["state"] for s in out] == ["in_range"] * 7 + ["excluded"]  # excluded: whatever its reading
    assert out[7]["residual_mm"] == 1.5 and out[6]["length_mm"] == 60.0
    p.string_excluded = [False] * 8
    assert string_states(p, status(), WINDOW)[7]["state"] == "inconsistent"
    frame = build_frame(snap(p, status()), WINDOW)
    assert frame["banner"]["state"] == "valid" and frame["banner"]["level"] == "warn"
    assert "left out" in frame["banner"]["text"]
    assert len(frame["strings"]) == 8
    # six strings: no residual column, as before
    assert "residual_mm" not in string_states(pose(), status(), WINDOW)[0]


# ---------------------------------------------------------------- HTTP
@pytest.fixture
def client(tmp_path):
    rig = FakeRig()
    link = FakeLink(rig)
    app = create_app(
        Settings(), token=Token(TOKEN, "test"), link=link, positioner=LinkEmulatorPositioner(link, poll_s=0.0),
        store_root=tmp_path / "store", state_dir=tmp_path / "state",
    )  # fmt: skip
    with TestClient(app) as c:
        yield c


def test_page_and_assets_are_served_with_relative_urls_only(client):
    r = client.get("/console", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "console/"  # relative: works under a proxy's prefix
    r = client.get("/", follow_redirects=False)  # the API's address leads a person to the console
    assert r.status_code == 307 and r.headers["location"] == "console/"
    page = client.get("/console/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    refs = re.findall(r'(?:src|href)="([^"]+)"', page.text) + re.findall(r'"three":\s*"([^"]+)"', page.text)
    assert refs and all(not u.startswith(("/", "http:", "https:", "//")) for u in refs), refs
    for u in refs:
        got = client.get("/console/" + u.removeprefix("./"))
        assert got.status_code == 200 and len(got.content) > 100, u
    app_js = client.get("/console/static/app.js").text
    for m in re.findall(r"""(?:fetch|EventSource)\(\s*['"`]([^'"`]+)""", app_js):
        assert not m.startswith("/"), m
    assert "http://" not in app_js and "https://" not in app_js  # no CDN, nothing off the package


def test_vendored_assets_match_their_checksums_and_licences():
    import hashlib

    vendor = STATIC_DIR / "vendor"
    lines = (vendor / "SHA256SUMS").read_text().split("\n")
    sums = dict(reversed(line.split()) for line in lines if line.strip())
    assert {"three/three.module.min.js", "three/three.core.min.js", "uplot/uPlot.iife.min.js"} <= set(sums)
    for rel, digest in sums.items():
        assert hashlib.sha256((vendor / rel).read_bytes()).hexdigest() == digest, rel
    assert (
        "MIT" in (vendor / "three" / "LICENSE").read_text()
        or "Permission is hereby granted" in (vendor / "three" / "LICENSE").read_text()
    )
    assert (vendor / "uplot" / "LICENSE").is_file()
    pins = (REPO / "scripts" / "vendor-console-assets.sh").read_text()
    assert "THREE_VERSION=0.185.0" in pins and "UPLOT_VERSION=1.6.32" in pins
    assert "0.185.0" in (vendor / "README.md").read_text() and "1.6.32" in (vendor / "README.md").read_text()


def test_login_checks_the_token_and_changes_nothing(client):
    assert client.post("/api/v1/console/login").status_code == 401
    bad = client.post("/api/v1/console/login", headers={"Authorization": "Bearer wrong-token-wrong-token"})
    assert bad.status_code == 401 and bad.json()["error"]
    ok = client.post("/api/v1/console/login", headers={"Authorization": f"Bearer {TOKEN}"})
    assert ok.status_code == 200 and ok.json() == {"ok": True, "rig_id": "rig1"}
    s = client.get("/api/v1/console/settings").json()
    assert s["token_configured"] is True and s["min_length_mm"] == 2.0 and 30 <= s["stream_rate_hz"] <= 60


def test_the_stream_sends_json_frames_and_refuses_bad_rates(client):
    with client.stream("GET", "/api/v1/console/stream", params={"rate_hz": 60, "limit": 3}) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        text = "".join(r.iter_text())
    frames = [json.loads(line[len("data: ") :]) for line in text.split("\n") if line.startswith("data: ")]
    assert len(frames) == 3 and text.count("event: frame") == 3
    assert all(set(f) >= {"banner", "pose", "strings", "status", "stale"} for f in frames)
    for rate in (0, 61, "fast"):
        r = client.get("/api/v1/console/stream", params={"rate_hz": rate})
        assert r.status_code == 422 and "rate_hz" in r.json()["error"]
    assert "stringpose_console_streams" in client.get("/metrics").text
