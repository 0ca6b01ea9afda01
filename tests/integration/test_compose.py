"""docker/compose.yaml and docker/Dockerfile, tested without a Docker engine (test_compose_engine.py runs them on one).

1. The files: the compose file parses and has the expected services (the Zenoh router pinned to the
   eclipse-zenoh version in pyproject.toml, emulator, core, api, viewer), ports published on loopback only,
   healthchecks, dependencies, every participant connected through the router; the image is slim, non-root,
   with a healthcheck.
2. Every service's command, with its environment (compose ``environment`` interpolated, the Dockerfile's ENV),
   started as the same process locally: compose host names -> 127.0.0.1, container ports -> free loopback ports,
   0.0.0.0 -> 127.0.0.1 (loopback only), cwd a fresh directory standing for /app. Each service must reach health
   through the healthcheck command the compose file gives it, in dependency order.
   The router service is the one exception: there is no zenohd binary here, so the project's own router runs
   instead (docker/compose.router-stringpose.yaml: ``stringpose router``, the eclipse-zenoh package's router
   mode), from the same docker/zenohd.json5 (listen endpoint replaced by a loopback one). Through it, the API
   homes the rig and activates paper-table2 (so API, core and
   emulator really talk through the router), and the viewer shows valid poses.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
import yaml

from stringpose.procutil import send_signal, wait_or_kill
from tests.support.processes import REPO, free_tcp_port, free_udp_port

pytestmark = pytest.mark.integration

DOCKER = REPO / "docker"
COMPOSE = DOCKER / "compose.yaml"
DOCKERFILE = DOCKER / "Dockerfile"
STRINGPOSE_SERVICES = ("emulator", "core", "api", "viewer")
TOKEN = "compose-test-token-0123456789abcdef"


def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def zenoh_version() -> str:
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    (pin,) = [d for d in deps if d.replace(" ", "").startswith("eclipse-zenoh==")]
    return pin.split("==", 1)[1].strip()


def dockerfile_env() -> dict[str, str]:
    """The Dockerfile's ENV instructions (continuation lines joined)."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    env: dict[str, str] = {}
    for line in text.splitlines():
        if line.strip().startswith("ENV "):
            for kv in shlex.split(line.strip()[4:]):
                k, _, v = kv.partition("=")
                env[k] = os.path.expandvars(v)  # PATH=/opt/stringpose/bin:$PATH
    return env


def interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's ${VAR}, ${VAR:-default}, ${VAR:?error} (the forms this file uses)."""

    def sub(m: re.Match) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3) or ""
        v = env.get(name)
        if op == ":?" and not v:
            raise ValueError(f"compose refuses to start: {name}: {arg}")
        if op == ":-" and not v:
            return arg
        return v or ""

    return re.sub(r"\$\{(\w+)(?:(:\?|:-)([^}]*))?\}", sub, str(value))


# ---------------------------------------------------------------------------------------------------- the files
def test_compose_services_ports_healthchecks():
    c = compose()
    s = c["services"]
    assert set(s) == {"zenoh", *STRINGPOSE_SERVICES}
    assert s["zenoh"]["image"] == f"eclipse/zenoh:{zenoh_version()}", "router image must match the Python package"
    assert s["zenoh"]["command"] == ["-c", "/etc/zenoh/zenohd.json5"]
    assert "./zenohd.json5:/etc/zenoh/zenohd.json5:ro" in s["zenoh"]["volumes"]
    published = {n: [interpolate(p, {}) for p in svc.get("ports", [])] for n, svc in s.items() if svc.get("ports")}
    assert published == {"zenoh": ["127.0.0.1:7447:7447"], "api": ["127.0.0.1:8000:8000"]}  # loopback only
    moved = {"STRINGPOSE_ROUTER_PORT": "17447", "STRINGPOSE_API_PORT": "18000"}  # another host port, still loopback
    assert [interpolate(p, moved) for p in s["api"]["ports"]] == ["127.0.0.1:18000:8000"]
    assert [interpolate(p, moved) for p in s["zenoh"]["ports"]] == ["127.0.0.1:17447:7447"]
    # one build (the emulator's) makes the image every stringpose service runs; the others never pull it
    builds = {name for name, svc in s.items() if "build" in svc}
    assert builds == {"emulator"} and s["emulator"]["build"]["dockerfile"] == "docker/Dockerfile"
    args = s["emulator"]["build"]["args"]
    assert interpolate(args["BASE_IMAGE"], {}) == "python:3.11-slim"
    assert interpolate(args["BASE_IMAGE"], {"STRINGPOSE_BASE_IMAGE": "local/base:1"}) == "local/base:1"
    assert {"PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL", "PIP_TRUSTED_HOST"} <= set(args)
    assert all(args[k] is None for k in ("PIP_INDEX_URL", "PIP_EXTRA_INDEX_URL", "PIP_TRUSTED_HOST"))  # shell's
    for name in STRINGPOSE_SERVICES:
        svc = s[name]
        assert svc["image"] == "stringpose:0.1.0"
        assert svc["init"] is True, f"{name} needs an init as PID 1 (SIGTERM passed on)"
        assert svc["restart"] == "unless-stopped"
        if name != "emulator":
            assert svc["pull_policy"] == "never", name
        assert "../config:/app/config:ro" in svc["volumes"]
        assert "zenoh" in svc["depends_on"], name
        cmd = svc["command"]
        assert cmd[0] == name if name != "viewer" else cmd[0] == "watch"
        i = cmd.index("--zenoh-connect")
        assert cmd[i + 1] == "tcp/zenoh:7447", f"{name} must reach Zenoh through the router"
        assert "--zenoh-listen" not in cmd
        hc = svc["healthcheck"]
        assert hc["test"][:3] == ["CMD", "stringpose", "healthcheck"] and hc["retries"] >= 1
    assert s["core"]["command"][s["core"]["command"].index("--zenoh-mode") + 1] == "client"
    assert s["core"]["command"][s["core"]["command"].index("--board-host") + 1] == "emulator"
    assert s["emulator"]["healthcheck"]["test"][3] == "emulator"
    assert s["core"]["healthcheck"]["test"][3] == "core"
    assert s["api"]["healthcheck"]["test"][3:] == ["api", "--url", "http://127.0.0.1:8000/healthz"]
    assert s["core"]["depends_on"]["emulator"]["condition"] == "service_healthy"
    assert s["api"]["depends_on"]["core"]["condition"] == "service_healthy"
    assert s["viewer"]["depends_on"]["core"]["condition"] == "service_healthy"
    assert "calibrations:/app/var" in s["api"]["volumes"] and "calibrations" in c["volumes"]
    assert "STRINGPOSE_API_TOKEN" in s["api"]["environment"]
    assert s["zenoh"]["init"] is True
    # the core's real-time priority (README "Docker"): asked for, and what grants it in a container
    core = s["core"]
    assert core["command"][core["command"].index("--realtime-priority") + 1] == "50"
    assert core["user"] == "0:0" and core["cap_drop"] == ["ALL"] and core["cap_add"] == ["SYS_NICE"]
    emu = s["emulator"]
    assert emu["cap_drop"] == ["ALL"] and emu["cap_add"] == ["SYS_NICE"]
    # only the board loop thread real-time (stringpose/realtime.py), as outside containers: no chrt on the process
    assert emu["command"][emu["command"].index("--realtime-priority") + 1] == "40" and "entrypoint" not in emu


def test_override_files_router_from_the_project_image_and_the_rt_budget():
    router = yaml.safe_load((DOCKER / "compose.router-stringpose.yaml").read_text())["services"]
    assert set(router) == {"zenoh"}
    z = router["zenoh"]
    assert z["image"] == "stringpose:0.1.0" and z["pull_policy"] == "never"
    assert z["command"] == ["router", "-c", "/etc/zenoh/zenohd.json5"]  # the file the base mounts there
    assert z["healthcheck"]["test"][:4] == ["CMD", "stringpose", "healthcheck", "router"]
    rt = yaml.safe_load((DOCKER / "compose.rt-budget.yaml").read_text())["services"]
    assert set(rt) == {"core", "emulator"}
    budget = sum(svc["cpu_rt_runtime"] for svc in rt.values())
    engine = (REPO / "scripts/engine.sh").read_text()
    dockerd_budget = int(re.search(r"^DOCKERD_RT_RUNTIME_US=(\d+)$", engine, re.M).group(1))
    assert budget <= dockerd_budget, "the containers' real-time budgets must fit in dockerd's"


def test_api_token_is_required_not_defaulted():
    env_value = compose()["services"]["api"]["environment"]["STRINGPOSE_API_TOKEN"]
    with pytest.raises(ValueError, match="set STRINGPOSE_API_TOKEN"):
        interpolate(env_value, {})
    assert interpolate(env_value, {"STRINGPOSE_API_TOKEN": TOKEN}) == TOKEN


def test_dockerfile_is_slim_non_root_with_a_healthcheck():
    text = DOCKERFILE.read_text()
    assert re.search(r"^ARG BASE_IMAGE=python:3\.11-slim$", text, re.M)  # the default base; another by build arg
    assert re.search(r"^FROM \$\{BASE_IMAGE\}$", text, re.M)
    assert "RUN python3 -m stringpose.tools.compile_kernels" in text  # numba's cache filled at build time
    users = re.findall(r"^USER (\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0")
    assert re.search(r'^HEALTHCHECK .*CMD \["stringpose", "healthcheck", "auto"\]', text, re.M)
    assert re.search(r'^ENTRYPOINT \["stringpose"\]', text, re.M)
    for src in re.findall(r"^COPY (?:--\S+ )*(.+) \S+$", text, re.M):
        for part in src.split():
            assert (REPO / part).exists(), f"Dockerfile copies {part}, which is not in the repository"
    assert "chown stringpose:stringpose /app/var" in text  # the API's volume must be writable by that user
    # the build context is what the image copies, never .venv/ or var/ (a gigabyte)
    rules = [ln.strip() for ln in (REPO / ".dockerignore").read_text().splitlines() if ln.strip()[:1] not in ("", "#")]
    assert rules[0] == "*", rules
    copied = {p.rstrip("/") for src in re.findall(r"^COPY (?:--\S+ )*(.+) \S+$", text, re.M) for p in src.split()}
    assert copied <= {r[1:].rstrip("/") for r in rules if r.startswith("!")}, (copied, rules)


def test_router_config_is_a_router_without_multicast():
    import zenoh

    conf = zenoh.Config.from_file(str(DOCKER / "zenohd.json5"))
    assert conf.get_json("mode") == '"router"'
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("listen/endpoints") == '["tcp/0.0.0.0:7447"]'


# ---------------------------------------------------------------------------------------------------- running
class Local:
    """Compose's network on loopback: host names and ports mapped, processes in fresh directories."""

    def __init__(self, tmp: Path, services: dict) -> None:
        self.tmp = tmp
        self.ports = {7447: free_tcp_port(), 1394: free_udp_port(), 8000: free_tcp_port()}
        self.hosts = {*services, "0.0.0.0", "127.0.0.1", "localhost"}
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []

    def arg(self, a: str, prev: str | None) -> str:
        if prev in ("--host", "--board-host") and a in self.hosts:
            return "127.0.0.1"
        if prev in ("--port", "--board-port") and a.isdigit():
            assert int(a) in self.ports, f"port {a} of the compose file is not one this test maps"
            return str(self.ports[int(a)])
        pattern = r"(?<![\w.-])(" + "|".join(re.escape(h) for h in sorted(self.hosts, key=len, reverse=True))
        pattern += r"):(\d+)"

        def sub(m: re.Match) -> str:
            port = int(m.group(2))
            assert port in self.ports, f"endpoint {m.group(0)} of the compose file is not one this test maps"
            return f"127.0.0.1:{self.ports[port]}"

        return re.sub(pattern, sub, a)

    def localize(self, argv: list[str]) -> list[str]:
        return [self.arg(a, argv[i - 1] if i else None) for i, a in enumerate(argv)]

    def env(self, svc: dict) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if k != "STRINGPOSE_API_TOKEN"}
        env.update(dockerfile_env())
        env["NUMBA_CACHE_DIR"] = str(self.tmp / "numba-cache")  # filled first, as the image's build does
        shell = {"STRINGPOSE_API_TOKEN": TOKEN}
        for k, v in (svc.get("environment") or {}).items():
            env[k] = interpolate(v, shell)
        return env

    def start(self, name: str, argv: list[str], env: dict[str, str]) -> subprocess.Popen:
        cwd = self.tmp / f"app-{name}"  # stands for the container's WORKDIR /app (var/ lands here)
        cwd.mkdir(exist_ok=True)
        log = self.tmp / f"{name}.log"
        p = subprocess.Popen(argv, stdout=open(log, "wb"), stderr=subprocess.STDOUT, env=env, cwd=cwd,  # noqa: SIM115
                             start_new_session=True)
        self.procs.append((name, p, log))
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def stop_all(self) -> None:
        for _, p, _ in reversed(self.procs):  # all at once (compose down), then each gets 10 s before SIGKILL
            if p.poll() is None:
                send_signal(p, signal.SIGTERM)
        for _, p, _ in reversed(self.procs):
            wait_or_kill(p, 10)

    def stringpose(self, argv: list[str]) -> list[str]:
        assert argv[0] == "stringpose"
        return [sys.executable, "-m", "stringpose.cli", *argv[1:]]

    def wait_healthy(self, name: str, svc: dict, proc: subprocess.Popen, env: dict[str, str]) -> str:
        """Run the service's compose healthcheck (localized) until it passes; its output."""
        hc = svc["healthcheck"]
        test = hc["test"]
        assert test[0] == "CMD"
        cmd = self.stringpose(self.localize(test[1:]))
        budget = _seconds(hc.get("start_period", "0s")) + _seconds(hc["interval"]) * hc["retries"] + 60
        deadline = time.monotonic() + budget
        out = ""
        while time.monotonic() < deadline:
            assert proc.poll() is None, f"{name} exited with {proc.returncode}:\n{self.log(name)[-3000:]}"
            r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=_seconds(hc["timeout"]) + 30)
            out = r.stdout + r.stderr
            if r.returncode == 0:
                return out
            time.sleep(0.5)
        raise AssertionError(f"{name} not healthy after {budget:g} s ({out.strip()}):\n{self.log(name)[-3000:]}")


def _seconds(text: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)", str(text))
    assert m, text
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, "m": 60.0}[m.group(2)]


def _order(services: dict) -> list[str]:
    """Dependency order (compose's depends_on), the router first."""
    done: list[str] = []

    def visit(n: str) -> None:
        if n in done:
            return
        for d in services[n].get("depends_on") or {}:
            visit(d)
        done.append(n)

    for n in services:
        visit(n)
    return done


@pytest.mark.timeout(600)  # compiling numba's kernels (the image's build step) first takes a minute or more
def test_every_service_command_starts_locally_and_reaches_health(tmp_path):
    from stringpose_client.rest import ApiClient

    services = compose()["services"]
    order = _order(services)
    assert order[0] == "zenoh" and order.index("emulator") < order.index("core") < order.index("api")
    local = Local(tmp_path, services)
    try:
        # the router: the project's own (docker/compose.router-stringpose.yaml; no zenohd binary here), its command
        # with the mounted file's path mapped to the repository's and a loopback listen endpoint instead of 0.0.0.0
        own = yaml.safe_load((DOCKER / "compose.router-stringpose.yaml").read_text())["services"]["zenoh"]
        argv = [str(DOCKER / "zenohd.json5") if a == "/etc/zenoh/zenohd.json5" else a for a in own["command"]]
        router_ep = f"tcp/127.0.0.1:{local.ports[7447]}"
        router = local.start("zenoh", [sys.executable, "-m", "stringpose.cli", *argv, "--listen", router_ep],
                             dict(os.environ))
        local.wait_healthy("zenoh", own, router, dict(os.environ))
        # the image's build step: numba's cache filled before any container starts (the Dockerfile's RUN)
        env0 = local.env(services["core"])
        build_step = [sys.executable, "-m", "stringpose.tools.compile_kernels"]
        r = subprocess.run(build_step, capture_output=True, text=True, env=env0, cwd=tmp_path, timeout=600)
        assert r.returncode == 0 and "compiled" in r.stdout, r.stdout + r.stderr
        health = {}
        procs = {}
        for name in order[1:]:
            svc = services[name]
            env = local.env(svc)
            argv = local.localize(svc["command"])
            assert "0.0.0.0" not in " ".join(argv) and "zenoh:" not in " ".join(argv)
            procs[name] = local.start(name, [sys.executable, "-m", "stringpose.cli", *argv], env)
            if name == "viewer":
                break
            health[name] = local.wait_healthy(name, svc, procs[name], env)
            if name == "api":
                # through the router: the API homes the rig (the emulator's UR3 gestures) and activates Table 2
                with ApiClient(f"http://127.0.0.1:{local.ports[8000]}", token=TOKEN, timeout_s=30) as api:
                    st = api.status()
                    assert st["core"]["alive"] and st["board_link"] == "ok", st
                    job = api.wait(api.start_homing(timeout_s=60).id, timeout_s=90)
                    assert job.state == "succeeded"
                    assert api.activate("paper-table2")["id"] == "paper-table2"
        assert "board at 127.0.0.1" in health["emulator"] and "DQLA" in health["emulator"]
        assert "core of rig 'rig1' is alive" in health["core"]
        assert "answers 200" in health["api"]
        # the API's state went where the volume is mounted in the container (/app/var)
        assert (tmp_path / "app-api" / "var" / "calibrations").is_dir()
        # the viewer: a line per second, valid poses once homed and calibrated
        def viewer_valid(timeout_s: float) -> bool:
            deadline = time.monotonic() + timeout_s
            while not re.search(r" rig1 seq \d+ VALID .* cal paper-table2", local.log("viewer")):
                assert procs["viewer"].poll() is None, local.log("viewer")
                if time.monotonic() > deadline:
                    return False
                time.sleep(0.2)
            return True

        if not viewer_valid(30):
            # On a loaded machine the core's length-jump detector can latch on timing jitter alone; an operator
            # re-homes then. Anything else is a failure of this rig.
            with ApiClient(f"http://127.0.0.1:{local.ports[8000]}", token=TOKEN, timeout_s=30) as api:
                assert api.status()["core_status"]["length_jump_latched"], local.log("viewer")[-3000:]
                api.wait(api.start_homing(timeout_s=60).id, timeout_s=90)
            assert viewer_valid(30), local.log("viewer")[-3000:]
        local.wait_healthy("viewer", services["viewer"], procs["viewer"], local.env(services["viewer"]))
        # the Dockerfile's own HEALTHCHECK (auto) derives the same checks from each container's command
        for name in ("emulator", "core", "api"):
            cmdline = "stringpose " + shlex.join(local.localize(services[name]["command"]))
            r = subprocess.run(local.stringpose(["stringpose", "healthcheck", "auto", "--cmdline", cmdline]),
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == 0, (name, r.stdout, r.stderr)
    finally:
        local.stop_all()
