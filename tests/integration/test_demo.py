"""The README's first command: ``./scripts/demo`` brings up the emulated rig (emulator, core, API; Zenoh peer mode on
loopback), homes it, activates paper-table2 and shows live poses; Ctrl-C stops everything it started."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time

import httpx
import pytest

from tests.support.processes import REPO, default_sigint, wait_until

pytestmark = pytest.mark.integration


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def test_scripts_demo_shows_live_valid_poses_and_ctrl_c_stops_everything(tmp_path):
    state = tmp_path / "demo"
    out_path = tmp_path / "demo.out"
    env = {k: v for k, v in os.environ.items() if k != "STRINGPOSE_API_TOKEN"}
    with open(out_path, "wb") as out:
        p = subprocess.Popen(
            ["bash", str(REPO / "scripts" / "demo"), "--free-ports", "--plain", "--interval", "0.5",
             "--state-dir", str(state)],
            stdout=out, stderr=subprocess.STDOUT, cwd=REPO, env=env, start_new_session=True, preexec_fn=default_sigint,
        )  # fmt: skip
    text = lambda: out_path.read_text(errors="replace")  # noqa: E731
    try:
        wait_until(lambda: len(re.findall(r" rig1 seq \d+ VALID .* cal paper-table2", text())) >= 3
                   or p.poll() is not None, 240, "three valid live pose lines")
        assert p.poll() is None, text()
        log = (state / "run.log").read_text()
        pids = {m[0]: int(m[1]) for m in re.findall(r"started (\w+) \(pid (\d+)\)", log)}
        assert set(pids) == {"emulator", "core", "api"}, log
        # the demo prints the operator console's address (and opens nothing itself): the page answers there
        console = re.search(r"operator console: (http://127\.0\.0\.1:\d+/console/)", text())
        assert console, text()
        page = httpx.get(console.group(1), timeout=10)
        assert page.status_code == 200 and "stringpose console" in page.text
        os.killpg(p.pid, signal.SIGINT)  # what Ctrl-C in the terminal does
        p.wait(60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)
    t = text()
    assert p.returncode == 0, t
    assert "homing: succeeded 6/6" in t and "homed: offsets" in t
    assert "calibration: paper-table2" in t and "is active" in t
    assert "live poses on Zenoh key stringpose/rig1/pose" in t
    assert "stopped (stringpose run exit 0)" in t
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(_alive(pid) for pid in pids.values()):
        time.sleep(0.1)
    assert not [n for n, pid in pids.items() if _alive(pid)], (state / "run.log").read_text()[-3000:]
    assert stat_mode(state / "api" / "api-token") == 0o600
    assert (state / "api" / "api-token").read_text().strip() not in t  # the token is never printed


def stat_mode(path) -> int:
    return os.stat(path).st_mode & 0o777
