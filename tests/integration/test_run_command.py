"""``stringpose run``: emulator, core and API as supervised children; Ctrl-C stops them all."""

from __future__ import annotations

import json
import os
import re
import signal
import stat
import subprocess
import time

import httpx
import pytest
import yaml

from stringpose.cli import COMMANDS
from tests.support.processes import REPO, free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration

if "core" not in COMMANDS:
    pytest.skip("`stringpose core` is not registered yet", allow_module_level=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purposes
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _ok(url: str) -> bool:
    try:
        return httpx.get(url, timeout=0.5).status_code == 200
    except httpx.HTTPError:
        return False


def test_run_starts_supervises_and_stops_everything(tmp_path):
    udp, zport, http = free_udp_port(), free_tcp_port(), free_tcp_port()
    state = tmp_path / "state"
    cfg = tmp_path / "run.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                "board": {"port": udp},
                "emulator": {"port": udp},
                "zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]},
                "core": {"calibration_store": str(tmp_path / "store")},
                "api": {"port": http, "state_dir": str(state)},
            }
        )
    )
    env = {k: v for k, v in os.environ.items() if k != "STRINGPOSE_API_TOKEN"}
    with spawn(stringpose_cmd("run", "--config", str(cfg)), tmp_path, "run", env=env) as run:
        url = f"http://127.0.0.1:{http}"
        wait_until(lambda: "stringpose run: up." in run.log(), 60, "run says it is up", run)
        pids = {m[0]: int(m[1]) for m in re.findall(r"started (\w+) \(pid (\d+)\)", run.log())}
        assert set(pids) == {"emulator", "core", "api"}
        wait_until(lambda: httpx.get(url + "/api/v1/status").json()["core"]["alive"], 30, "core alive via API", run)
        token_file = state / "api-token"
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
        token = token_file.read_text().strip()
        assert token not in run.log()
        r = httpx.post(url + "/api/v1/calibrations/paper-table2/activate", headers={"Authorization": f"Bearer {token}"})
        assert r.status_code == 200, r.text
        # the emulator's commands from a shell reach it at the config's default endpoint (where the core listens)
        emu = subprocess.run(stringpose_cmd("emulator", "motion", "walk", "--config", str(cfg), "--json"), cwd=REPO,
                             capture_output=True, text=True, timeout=60)  # fmt: skip
        assert emu.returncode == 0 and json.loads(emu.stdout)["motion"]["kind"] == "walk", (emu.stdout, emu.stderr)
        run.signal(signal.SIGINT)  # what Ctrl-C does
        run.popen.wait(30)
        assert run.popen.returncode == 0, run.log()[-3000:]
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(p) for p in pids.values()):
            time.sleep(0.1)
        assert not [n for n, p in pids.items() if _alive(p)], run.log()[-3000:]
        assert not _ok(url + "/healthz")
        for name in ("api", "core", "emulator"):
            assert f"{name} stopped (exit" in run.log()
