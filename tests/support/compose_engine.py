"""The compose rig (docker/compose.yaml) on a real container engine, for tests/integration/test_compose_engine.py
and bench/compose.py: the engine's availability, one compose project on free loopback ports, its services' health,
the core's process on the host, and what a project leaves behind.

The engine itself (dockerd, the compose v2 plugin, a base image where no registry answers) is scripts/engine.sh's
job; it writes why it could not make one to var/engine/unavailable.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from pathlib import Path

from tests.support.processes import REPO, free_tcp_port

DOCKER = REPO / "docker"
SERVICES = ("zenoh", "emulator", "core", "api", "viewer")
UNAVAILABLE = REPO / "var" / "engine" / "unavailable"


def _run(argv: list[str], timeout_s: float = 30.0, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, env=env)


def engine_unavailable() -> str | None:
    """Why no engine test can run here (None: it can)."""
    if UNAVAILABLE.exists():
        return f"scripts/engine.sh: {UNAVAILABLE.read_text().strip()}"
    if shutil.which("docker") is None:
        return "no docker command (scripts/engine.sh installs Debian's docker.io as root)"
    try:
        info = _run(["docker", "info", "--format", "{{.ServerVersion}}"], 20)
        if info.returncode != 0:
            return f"no Docker daemon answers ({info.stderr.strip()[:200]}); scripts/engine.sh starts one as root"
        v = _run(["docker", "compose", "version", "--short"], 20)
    except subprocess.TimeoutExpired:
        return "the docker command did not answer within 20 s"
    if v.returncode != 0 or not v.stdout.strip().lstrip("v").startswith(("2.", "3.", "4.", "5.")):
        return "no compose v2 plugin (`docker compose`); scripts/engine.sh installs one as root"
    if not base_image():
        return "no base image: python:3.11-slim is not in the engine and STRINGPOSE_BASE_IMAGE is not set"
    return None


def base_image() -> str | None:
    """The image docker/Dockerfile builds FROM here: STRINGPOSE_BASE_IMAGE (scripts/engine.sh), or python:3.11-slim
    when the engine has it."""
    name = os.environ.get("STRINGPOSE_BASE_IMAGE")
    if name:
        return name
    if _run(["docker", "image", "inspect", "python:3.11-slim"], 20).returncode == 0:
        return "python:3.11-slim"
    return None


def dockerd_has_rt_budget() -> bool:
    """dockerd started with a real-time budget for containers (cgroup v1 with RT group scheduling only)."""
    if not Path("/sys/fs/cgroup/cpu/cpu.rt_runtime_us").exists():
        return False
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if argv and argv[0].endswith(b"dockerd"):
            return any(a.startswith(b"--cpu-rt-runtime") for a in argv)
    return False


class ComposeRig:
    """One compose project of the rig: docker/compose.yaml with the project's own router image
    (compose.router-stringpose.yaml, as no registry gives eclipse/zenoh here) and, where dockerd grants one, the
    core's real-time budget (compose.rt-budget.yaml); the API and the router published on free loopback ports."""

    def __init__(self, project: str, token: str = "engine-test-token-0123456789abcdef") -> None:
        self.project = project
        self.token = token
        self.api_port = free_tcp_port()
        self.router_port = free_tcp_port()
        self.files = [DOCKER / "compose.yaml", DOCKER / "compose.router-stringpose.yaml"]
        self.rt_budget = dockerd_has_rt_budget()
        if self.rt_budget:
            self.files.append(DOCKER / "compose.rt-budget.yaml")
        self.env = dict(os.environ)
        self.env.update(
            STRINGPOSE_API_TOKEN=token,
            STRINGPOSE_API_PORT=str(self.api_port),
            STRINGPOSE_ROUTER_PORT=str(self.router_port),
            STRINGPOSE_BASE_IMAGE=base_image() or "python:3.11-slim",
            COMPOSE_PROGRESS="plain",  # build output as lines (a log, not a terminal's redraws)
        )
        self.env.pop("COMPOSE_FILE", None)

    @property
    def router_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.router_port}"

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    def compose(self, *args: str, timeout_s: float = 120.0, check: bool = True) -> subprocess.CompletedProcess:
        argv = ["docker", "compose", "-p", self.project]
        for f in self.files:
            argv += ["-f", str(f)]
        r = _run([*argv, *args], timeout_s, self.env)
        if check and r.returncode != 0:
            raise AssertionError(
                f"docker compose {' '.join(args)} failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
            )
        return r

    def build(self, timeout_s: float = 1500.0) -> float:
        """Build the image (nice: the machine is shared); seconds it took."""
        t0 = time.monotonic()
        argv = ["nice", "docker", "compose", "-p", self.project]
        for f in self.files:
            argv += ["-f", str(f)]
        r = _run([*argv, "build"], timeout_s, self.env)
        if r.returncode != 0:
            out = f"{r.stdout[-4000:]}\n{r.stderr[-4000:]}"
            raise AssertionError(f"docker compose build failed ({r.returncode}):\n{out}")
        return time.monotonic() - t0

    def states(self) -> dict[str, dict]:
        """service -> {state, health, exit_code, id} of its container (every container, running or not)."""
        r = self.compose("ps", "-a", "--format", "json", timeout_s=60)
        out: dict[str, dict] = {}
        text = r.stdout.strip()
        rows = json.loads(text) if text.startswith("[") else [json.loads(line) for line in text.splitlines() if line]
        for row in rows:
            out[row["Service"]] = {
                "state": row.get("State"),
                "health": row.get("Health") or "",
                "exit_code": row.get("ExitCode"),
                "id": row.get("ID"),
            }
        return out

    def wait_healthy(self, services=SERVICES, timeout_s: float = 600.0, since_restarts: dict | None = None) -> float:
        """Poll until every one of ``services`` is running and healthy; seconds it took. AssertionError (with
        the states and the logs' ends) when not within ``timeout_s``."""
        t0 = time.monotonic()
        states: dict[str, dict] = {}
        while time.monotonic() - t0 < timeout_s:
            states = self.states()
            if all(states.get(s, {}).get("state") == "running" and states[s]["health"] == "healthy" for s in services):
                return time.monotonic() - t0
            time.sleep(0.5)
        raise AssertionError(f"not healthy within {timeout_s:g} s: {states}\n{self.logs_tail()}")

    def restart_count(self, service: str) -> int:
        cid = self.states()[service]["id"]
        r = _run(["docker", "inspect", "-f", "{{.RestartCount}}", cid], 30)
        return int(r.stdout.strip() or 0)

    def main_pid(self, service: str) -> int:
        """The host pid of the service's own process: the child of the container's init (compose's init: true)."""
        cid = self.states()[service]["id"]
        init_pid = int(_run(["docker", "inspect", "-f", "{{.State.Pid}}", cid], 30).stdout.strip())
        children = Path(f"/proc/{init_pid}/task/{init_pid}/children").read_text().split()
        assert children, f"{service}: its init (pid {init_pid}) has no child"
        return int(children[0])

    def exec(self, service: str, *argv: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
        return self.compose("exec", "-T", service, *argv, timeout_s=timeout_s, check=False)

    def logs(self, service: str) -> str:
        return self.compose("logs", "--no-color", service, timeout_s=60, check=False).stdout

    def logs_tail(self, n: int = 30) -> str:
        return "\n".join(f"--- {s}\n" + "\n".join(self.logs(s).splitlines()[-n:]) for s in SERVICES)

    def leftovers(self) -> dict[str, list[str]]:
        """Containers, volumes and networks of this project still in the engine."""
        label = f"label=com.docker.compose.project={self.project}"
        out = {}
        for kind, argv in (
            ("containers", ["docker", "ps", "-aq", "--filter", label]),
            ("volumes", ["docker", "volume", "ls", "-q", "--filter", label]),
            ("networks", ["docker", "network", "ls", "-q", "--filter", label]),
        ):
            out[kind] = _run(argv, 30).stdout.split()
        return out

    def down(self) -> None:
        self.compose("down", "-v", "--remove-orphans", "-t", "10", timeout_s=180, check=False)
