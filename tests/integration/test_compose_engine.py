"""docker/compose.yaml on a real container engine: the rig built, brought up, used, broken and taken down.

What tests/integration/test_compose.py cannot show without an engine: the image builds from the repository (its
base named by STRINGPOSE_BASE_IMAGE where no registry answers: scripts/engine.sh makes one with debootstrap), every
service reaches health through its own healthcheck, the API homes the rig and activates paper-table2 through
``docker compose exec api``, a subscriber on the host receives the pose stream through the router's published port,
the API's address leads to the console, the core comes back after ``docker compose restart core`` and after a
SIGKILL of its process (the restart policy) and gives valid poses again with no one's help (the API re-sends the
calibration and the saved homing: no re-homing), every service stops on SIGTERM (none needs the engine's SIGKILL), and
``down -v`` leaves no container, volume or network of the project behind.

The router is the project's own (docker/compose.router-stringpose.yaml): eclipse/zenoh cannot be pulled here.
scripts/engine.sh provides the engine (dockerd, a compose v2 plugin, the base image) where it is root; without one
the test skips, saying why, except in CI (CI set), where it fails.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import urllib.error
import urllib.request

import pytest

from tests.support.compose_engine import ComposeRig, engine_unavailable

pytestmark = [pytest.mark.integration, pytest.mark.timeout(2400)]

VALID_AGAIN_S = 90  # after a restart or a SIGKILL of the core: the API's resync and the board's first readings


@pytest.fixture(scope="module")
def rig():
    why = engine_unavailable()
    if why:
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the compose engine test: {why}")
        pytest.skip(why)
    r = ComposeRig(f"stringpose-test-{os.getpid()}")
    try:
        r.build()
        yield r
    finally:
        r.down()


class Poses:
    """Every sample a host subscriber receives through the router (seq, valid, calibration)."""

    def __init__(self, endpoint: str) -> None:
        from stringpose_client.subscriber import PoseSubscriber

        self.lock = threading.Lock()
        self.samples: list[tuple[int, bool, str]] = []
        self.sub = PoseSubscriber("rig1", [endpoint], on_sample=self._on, stale_after_ms=200, open_timeout_s=30)

    def _on(self, s) -> None:
        with self.lock:
            self.samples.append((s.seq, s.valid, s.calibration))

    def count(self) -> int:
        with self.lock:
            return len(self.samples)

    def since(self, n: int) -> list[tuple[int, bool, str]]:
        with self.lock:
            return self.samples[n:]

    def wait(self, pred, timeout_s: float, what: str, rig: ComposeRig) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            assert time.monotonic() < deadline, f"{what} within {timeout_s:g} s\n{rig.logs_tail()}"
            time.sleep(0.2)

    def close(self) -> None:
        self.sub.close()


def _valid_with_table2(samples) -> bool:
    return any(valid and cal == "paper-table2" for _, valid, cal in samples)


def _through_api(rig: ComposeRig, *argv: str, attempts: int = 3) -> str:
    """``stringpose ARGV`` in the API's container (``docker compose exec api``); its output. A command the core did
    not answer in time, or a refusal that says to retry (a board reply lost to a stalled host; nothing changed), is
    retried as an operator would, up to ``attempts`` times."""
    for attempt in range(attempts):
        r = rig.exec("api", "stringpose", *argv)
        if r.returncode == 0:
            return r.stdout
        retriable = "retry" in r.stderr or "Timeout" in r.stderr
        assert retriable and attempt + 1 < attempts, (
            f"stringpose {' '.join(argv)} through exec api failed:\n{r.stdout}\n{r.stderr}\n{rig.logs_tail()}"
        )
    raise AssertionError("unreachable")


def _resync(rig: ComposeRig) -> str:
    """The API's last resync with the core (GET /api/v1/status), for a failure's message."""
    r = rig.exec("api", "python", "-c", "import json, os, urllib.request as u; print(json.load(u.urlopen(u.Request("
                 "'http://127.0.0.1:8000/api/v1/status', headers={'Authorization': 'Bearer ' + "
                 "os.environ['STRINGPOSE_API_TOKEN']})))['resync'])")  # fmt: skip
    return r.stdout.strip() or r.stderr.strip()[-2000:]


def _home(rig: ComposeRig) -> None:
    assert "homed" in _through_api(rig, "home", "--plain")


def test_compose_rig_on_a_real_engine(rig: ComposeRig):
    rig.compose("up", "-d", timeout_s=600)
    rig.wait_healthy()
    core_log = rig.logs("core")
    # the core's real-time request: granted where the engine gives a budget, else the refusal is logged
    if rig.rt_budget:
        assert "core loop thread: real-time SCHED_FIFO 50" in core_log, core_log[-3000:]
    else:
        assert "core loop thread: real-time refused" in core_log, core_log[-3000:]

    # the API's address leads to the console
    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *a, **k):
            return None

    try:
        urllib.request.build_opener(NoRedirect).open(rig.api_url + "/", timeout=30)
        raise AssertionError("GET / did not redirect")
    except urllib.error.HTTPError as exc:
        assert exc.code == 307 and exc.headers["Location"] == "console/", (exc.code, exc.headers)
    with urllib.request.urlopen(rig.api_url + "/", timeout=30) as page:
        assert page.status == 200 and b"<html" in page.read(4096).lower()

    # homing and paper-table2 through `docker compose exec api`, the poses on the host through the router
    _home(rig)
    assert "paper-table2" in _through_api(rig, "calibrate", "activate", "paper-table2")
    poses = Poses(rig.router_endpoint)
    try:
        poses.wait(lambda: poses.count() > 0, 60, "no pose sample reached the host through the router", rig)

        def valid_soon(n0: int, timeout_s: float) -> bool:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                if _valid_with_table2(poses.since(n0)):
                    return True
                time.sleep(0.2)
            return False

        def valid_or_rehome(n0: int, what: str) -> None:
            if valid_soon(n0, 45):
                return
            # On a loaded host the length-jump detector can latch on timing jitter alone: an operator re-homes.
            _home(rig)
            assert valid_soon(poses.count(), 60), f"no valid paper-table2 sample {what}\n{rig.logs_tail()}"

        def valid_again(n0: int, what: str) -> None:
            # the README's promise: a restarted core resumes the active calibration and, the board kept powered,
            # its homing (the API re-sends both) -- valid poses again with no one's help
            assert valid_soon(n0, VALID_AGAIN_S), (
                f"no valid paper-table2 sample within {VALID_AGAIN_S} s {what}, without re-homing; the API's resync: "
                f"{_resync(rig)}\n{rig.logs_tail()}"
            )

        valid_or_rehome(0, "after homing and activation")
        seqs = [s for s, _, _ in poses.since(0)]
        assert seqs == sorted(seqs), "the host received samples out of order"

        # `docker compose restart core`: the core comes back (homing survives: the board kept power), poses too
        rig.compose("restart", "core", timeout_s=180)
        rig.wait_healthy(("core",), timeout_s=300)
        n0 = poses.count()
        poses.wait(lambda: poses.count() > n0, 60, "no pose after `restart core`", rig)
        valid_again(n0, "after `restart core`")

        # a SIGKILL of the core's process (a crash): the restart policy brings the container back
        restarts = rig.restart_count("core")
        pid = rig.main_pid("core")
        os.kill(pid, signal.SIGKILL)
        poses.wait(
            lambda: rig.restart_count("core") > restarts,
            120,
            "the core's container was not restarted after its process was killed",
            rig,
        )
        rig.wait_healthy(("core",), timeout_s=300)
        n0 = poses.count()
        poses.wait(lambda: poses.count() > n0, 60, "no pose after the core was killed", rig)
        valid_again(n0, "after the core's SIGKILL")
    finally:
        poses.close()

    # every service stops on SIGTERM: none is left for the engine to SIGKILL (exit code 137)
    rig.compose("stop", "-t", "60", timeout_s=400)
    states = rig.states()
    assert {s: st["state"] for s, st in states.items()} == dict.fromkeys(states, "exited"), states
    killed = {s: st["exit_code"] for s, st in states.items() if st["exit_code"] == 137}
    assert not killed, f"services needed SIGKILL to stop: {killed}"

    rig.down()
    left = rig.leftovers()
    assert left == {"containers": [], "volumes": [], "networks": []}, left
