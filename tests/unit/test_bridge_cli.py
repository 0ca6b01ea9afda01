"""The new commands (ros2, foxglove, export-mcap): listed, helpful, and a clear line + nonzero exit when the thing
they need is not there (nothing left behind)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.support.processes import REPO, free_tcp_port


def run(*argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "stringpose.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)  # fmt: skip


def test_listed_in_the_top_level_help():
    out = run("--help").stdout
    for name in ("ros2", "foxglove", "export-mcap"):
        assert f"  {name} " in out


@pytest.mark.parametrize(("cmd", "words"), [
    ("ros2", ["--router", "--domain-id", "--distro", "rmw_zenohd"]),
    ("foxglove", ["--port", "--rate-hz", "--scene-hz", "loopback"]),
    ("export-mcap", ["--profile", "--compression", "--chunk-size", "MCAP"]),
])  # fmt: skip
def test_help(cmd, words):
    r = run(cmd, "--help")
    assert r.returncode == 0
    for w in words:
        assert w in r.stdout, w


def test_ros2_without_a_router_says_so():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    r = run("ros2", "--router", ep, "--zenoh-connect", ep, "--open-timeout-s", "0.5")
    assert r.returncode == 2
    assert "stringpose ros2:" in r.stderr and ep in r.stderr


def test_ros2_refuses_a_rig_id_that_is_not_a_ros_name():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    r = run("ros2", "--rig", "1rig", "--router", ep, "--open-timeout-s", "0.5")
    assert r.returncode == 2 and "not a valid token" in r.stderr


def test_foxglove_refuses_a_non_loopback_host():
    from stringpose.bridges.foxglove import FoxgloveBridge

    with pytest.raises(ValueError, match="loopback only"):
        FoxgloveBridge("rig1", ["tcp/127.0.0.1:1"], host="0.0.0.0")


def test_export_mcap_of_a_missing_recording(tmp_path):
    r = run("export-mcap", str(tmp_path / "nope.sprec"), str(tmp_path / "out.mcap"))
    assert r.returncode == 2 and "stringpose export-mcap:" in r.stderr
    assert not list(tmp_path.iterdir())
