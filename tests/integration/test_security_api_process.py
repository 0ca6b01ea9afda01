"""The API process itself: the token never reaches its log even at debug level (uvicorn's access log included),
and it refuses to serve a non-loopback address without a token -- before binding anything."""

from __future__ import annotations

import subprocess

import httpx
import pytest
import yaml

from tests.support.processes import PYTHON, REPO, free_tcp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration

TOKEN = "process-log-token-0123456789abcdef"
WRONG = "someone-elses-token-0123456789abcdef"


def _ok(url: str) -> bool:
    try:
        return httpx.get(url, timeout=0.5).status_code == 200
    except httpx.HTTPError:
        return False


def test_the_token_is_not_in_the_api_log_even_at_debug_level(tmp_path):
    port = free_tcp_port()
    cfg = tmp_path / "api.yaml"
    cfg.write_text(yaml.safe_dump({
        "rig": {"id": "logrig"},
        "core": {"calibration_store": str(tmp_path / "store")},
        "api": {"port": port, "state_dir": str(tmp_path / "state"),
                "zenoh_connect": [f"tcp/127.0.0.1:{free_tcp_port()}"]},  # no core there: the API starts anyway
    }))  # fmt: skip
    with spawn(stringpose_cmd("api", "--config", str(cfg), "--log-level", "debug"), tmp_path, "api",
               env={"STRINGPOSE_API_TOKEN": TOKEN}) as api:  # fmt: skip
        url = f"http://127.0.0.1:{port}"
        wait_until(lambda: _ok(url + "/healthz"), 60, "API up", api)
        with httpx.Client(base_url=url, timeout=10.0) as c:
            paths = c.get("/openapi.json").json()["paths"]
            n = 0
            for path, ops in paths.items():
                for method in ops:
                    p = path.replace("{cal_id}", "paper-table2").replace("{job_id}", "nope").replace("{eval_id}", "x")
                    for tok in (TOKEN, WRONG):
                        r = c.request(method, p, headers={"Authorization": f"Bearer {tok}"},
                                      json={} if method != "get" else None)  # fmt: skip
                        assert TOKEN not in r.text and WRONG not in r.text
                        n += 1
            # a token in the query string, where a careless client might put it, is not logged either
            c.get("/api/v1/status", params={"token": TOKEN})
        assert n > 30
    log = api.log()
    assert "GET /api/v1/status" in log or "/api/v1/status" in log, "no access log: the check would prove nothing"
    assert TOKEN not in log, "the API token appears in the API's log"
    assert WRONG not in log, "a presented (wrong) token appears in the API's log"


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.0.2.7"])
def test_a_public_bind_without_a_token_is_refused_before_binding(tmp_path, host):
    port = free_tcp_port()
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO), "HOME": str(tmp_path)}
    r = subprocess.run([PYTHON, "-m", "stringpose.cli", "api", "--host", host, "--port", str(port),
                        "--state-dir", str(tmp_path / "s"), "--store", str(tmp_path / "c")],
                       capture_output=True, text=True, timeout=60, env=env, cwd=REPO)  # fmt: skip
    assert r.returncode == 2, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    assert "non-loopback" in r.stderr and "STRINGPOSE_API_TOKEN" in r.stderr
    assert not (tmp_path / "c").exists(), "the store was created although the API refused to start"
