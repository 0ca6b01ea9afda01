"""The client side against real processes on loopback: emulator + core (homed, paper Table 2) on free ports, and
the operator's commands, the examples and the subscriber's watchdog against them. The last test kills the core."""

from __future__ import annotations

import contextlib
import re
import signal
import subprocess
import threading

import msgpack
import pytest

from stringpose.loopback import emulated_rig
from stringpose_client.messages import INVALIDATING_FLAGS, encode_map
from stringpose_client.recorder import Recording
from stringpose_client.subscriber import PoseSubscriber
from tests.support.processes import (
    PYTHON,
    REPO,
    default_sigint,
    stringpose_cmd,
    wait_until,
)

pytestmark = pytest.mark.integration

RIG = "rig1"
CALIBRATION = REPO / "config" / "geometry-published-calibration.yaml"


class Rig:
    def ensure_valid(self, timeout_s: float = 30.0) -> None:
        """Valid samples now, re-homing first (set_offsets, as an operator would) if the core latched a LENGTH_JUMP.

        On a loaded machine the core's jump detector can latch on timing jitter alone (seen with the helmet
        holding still); these tests are about the clients, so they restore a valid stream rather than wait."""
        with PoseSubscriber(RIG, [self.ep], stale_after_ms=200) as sub:
            with contextlib.suppress(TimeoutError):
                sub.wait_valid(3)
                return
            s = sub.session
            for r in s.get(f"stringpose/{RIG}/cmd/homing", timeout=5.0,
                           payload=encode_map({"action": "set_offsets", "offsets_counts": self.offsets})):
                assert r.ok is not None and msgpack.unpackb(r.ok.payload.to_bytes())["ok"], "re-homing refused"
            try:
                sub.wait_valid(timeout_s)
            except TimeoutError as exc:
                raise AssertionError(f"{exc}\n{self.core.log()[-3000:]}") from None


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("clients-rig")
    with emulated_rig(tmp, RIG, calibration=CALIBRATION, emulator_args=("--motion", "hold", "--seed", "3"),
                      cwd=REPO) as er:  # fmt: skip
        r = Rig()
        r.tmp, r.udp, r.ep, r.offsets = tmp, er.board_port, er.core_endpoint, list(er.homing_offsets_counts)
        r.core, r.core_args = er.core, er.core.args
        r.ensure_valid(60)
        yield r


def run(args: list[str], timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=REPO)


def test_watch_plain_prints_valid_poses_and_stops_by_itself(rig):
    rig.ensure_valid()
    r = run(stringpose_cmd("watch", "--zenoh-connect", rig.ep, "--plain", "--interval", "0.5", "--duration", "3"))
    assert r.returncode == 0, r.stdout + r.stderr
    lines = [ln for ln in r.stdout.splitlines() if f" {RIG} seq " in ln]
    assert len(lines) >= 3, r.stdout
    assert any(" VALID " in ln and " mm " in ln and " deg " in ln and " Hz " in ln for ln in lines), r.stdout
    assert "samples" in r.stdout.splitlines()[-1]


def test_record_writes_every_sample_with_timestamps(rig):
    rig.ensure_valid()
    out = rig.tmp / "rec.sprec"
    r = run(stringpose_cmd("record", str(out), "--zenoh-connect", rig.ep, "--duration", "2", "--quiet"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "dropped by the recorder 0" in r.stdout
    rec = Recording(out)
    got = list(rec)
    assert len(got) > 200 and rec.trailer is not None and rec.trailer["dropped"] == 0
    seqs = [g.sample.seq for g in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    for a, b in zip(got, got[1:], strict=False):
        assert b.sample.t_mono_ns > a.sample.t_mono_ns and b.rx_mono_ns >= a.rx_mono_ns
    for g in got:
        assert g.rx_mono_ns >= g.sample.t_mono_ns  # same host: it arrived after the board replied
        assert not (g.sample.valid and g.sample.flags & INVALIDATING_FLAGS)
    assert any(g.sample.valid for g in got)
    r2 = run(stringpose_cmd("record", str(out), "--read"))
    assert r2.returncode == 0 and f"{len(got)} samples" in r2.stdout


def test_reconstruction_recorder_example(rig):
    rig.ensure_valid()
    out = rig.tmp / "example.sprec"
    r = run([PYTHON, str(REPO / "examples" / "reconstruction_recorder.py"), "--zenoh-connect", rig.ep,
             "--seconds", "2", "--out", str(out)])  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "read back:" in r.stdout and "complete True" in r.stdout and "first valid sample" in r.stdout


def test_healthchecks_pass_against_the_running_processes(rig):
    for argv in (
        ["healthcheck", "emulator", "--board", f"127.0.0.1:{rig.udp}"],
        ["healthcheck", "core", "--rig", RIG, "--zenoh-connect", rig.ep],
        ["healthcheck", "auto", "--cmdline", " ".join(rig.core_args)],
    ):
        r = run(stringpose_cmd(*argv))
        assert r.returncode == 0 and r.stdout.startswith("healthy:"), (argv, r.stdout, r.stderr)
    r = run(stringpose_cmd("healthcheck", "core", "--rig", "other", "--zenoh-connect", rig.ep, "--timeout", "1"))
    assert r.returncode == 1 and "no liveliness token stringpose/other/alive" in r.stderr


def test_watchdog_fires_and_the_robot_stops_when_the_core_stops(rig):
    """Last: kills the core. The in-process subscriber's on_stale fires, latest_valid() goes None, and the robot
    controller example (a separate process) commands zero velocity through its watchdog."""
    events = []
    fired = threading.Event()

    def on_stale(ev):
        events.append(ev)
        fired.set()

    robot = subprocess.Popen(
        [PYTHON, str(REPO / "examples" / "robot_controller.py"), "--zenoh-connect", rig.ep, "--stale-ms", "50",
         "--duration", "60"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, start_new_session=True,
        preexec_fn=default_sigint,
    )  # fmt: skip
    rig.ensure_valid()
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(robot.stdout.readline, "")), daemon=True).start()
    try:
        with PoseSubscriber(RIG, [rig.ep], stale_after_ms=50, on_stale=on_stale) as sub:
            sub.wait_valid(30)
            wait_until(lambda: any(ln.startswith("following:") for ln in lines), 30, "the robot following the pose")
            fired.clear()
            events.clear()
            rig.core.signal(signal.SIGKILL)
            assert fired.wait(10), "on_stale did not fire after the core was killed"
            assert events[0].reason in ("core gone", "no valid sample")
            wait_until(lambda: sub.core_alive is False, 10, "the core's liveliness token to disappear")
            assert sub.latest_valid() is None and sub.stale
        follow_at = next(i for i, ln in enumerate(lines) if ln.startswith("following:"))
        wait_until(lambda: any("STOP (watchdog:" in ln for ln in lines[follow_at:]), 10, "the robot's STOP line")
    finally:
        with contextlib.suppress(ProcessLookupError):
            import os

            os.killpg(robot.pid, signal.SIGINT)
        robot.wait(20)
    text = "".join(lines)
    assert re.search(r"final command zero: True", text), text
    stop = next(ln for ln in lines[follow_at:] if "STOP (watchdog:" in ln)
    assert "commanded zero velocity" in stop
