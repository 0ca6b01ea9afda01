"""`stringpose emulator move|motion|replay|fault|state` as real processes against a real `stringpose emulator` on
loopback (Zenoh on a free port, multicast scouting off): what each command changes, and that refused input changes
nothing."""

from __future__ import annotations

import json
import math
import subprocess

import pytest

from tests.support.processes import REPO, free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration
RIG = "emucli"


class Cli:
    def __init__(self, ep: str) -> None:
        self.ep = ep

    def run(self, *argv: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
        args = stringpose_cmd("emulator", *argv, "--rig", RIG, "--zenoh-connect", self.ep, "--timeout-s", "5")
        return subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)

    def json(self, *argv: str) -> dict:
        r = self.run(*argv, "--json")
        assert r.returncode == 0, (r.returncode, r.stdout, r.stderr)
        return json.loads(r.stdout.strip().splitlines()[-1])

    def state(self) -> dict:
        return self.json("state")


@pytest.fixture(scope="module")
def cli(tmp_path_factory):
    udp, zport = free_udp_port(), free_tcp_port()
    ep = f"tcp/127.0.0.1:{zport}"
    log_dir = tmp_path_factory.mktemp("emulator-cli")
    args = stringpose_cmd("emulator", "--port", str(udp), "--rig", RIG, "--zenoh-listen", ep, "--seed", "7")
    with spawn(args, log_dir, "emulator") as proc:
        wait_until(lambda: "stringpose emulator: DQLA board" in proc.log(), 30.0, "the emulator's banner", proc)
        c = Cli(ep)
        wait_until(lambda: c.run("state").returncode == 0, 30.0, "the emulator answering commands", proc)
        yield c


def test_motion_and_state(cli):
    assert cli.state()["motion"]["kind"] == "hold"
    r = cli.json("motion", "steps", "--hold-s", "4", "--count", "3")
    assert r["ok"] and r["motion"]["kind"] == "steps" and r["motion"]["period_s"] == 12.0
    assert cli.state()["motion"]["kind"] == "steps"
    plain = cli.run("motion", "walk", "--step-hz", "1.8")
    assert plain.returncode == 0 and plain.stdout.startswith("motion: walk (step_hz 1.8"), plain
    assert cli.state()["motion"]["step_hz"] == 1.8
    assert cli.json("motion", "still")["motion"] == {"kind": "hold"}


def test_move_then_refused_move_changes_nothing(cli):
    r = cli.json("move", "2", "-1", "0.5", "1", "0", "0", "--speed-mm-s", "50")
    assert r["ok"] and r["target"][:3] == pytest.approx([2.0, -1.0, 0.5])
    assert r["target"][3] == pytest.approx(math.radians(1.0))
    target = cli.state()["robot"]["target"]
    bad = cli.run("move", "90", "0", "0", "0", "0", "0")  # outside the workspace: the emulator refuses
    assert bad.returncode == 1 and "nothing changed" in bad.stderr and "workspace" in bad.stderr, bad
    assert cli.state()["robot"]["target"] == target
    arg = cli.run("move", "0", "0", "0", "200", "0", "0")  # refused before anything is sent
    assert arg.returncode == 2 and "180" in arg.stderr
    assert cli.state()["robot"]["target"] == target


def test_fault_inject_and_clear(cli):
    r = cli.json("fault", "drop", "--fraction", "0.5")
    assert r["faults"]["active"]["drop"] == {"fraction": 0.5, "notify": False}
    cli.json("fault", "detach", "--leg", "2")
    st = cli.state()["faults"]
    assert "drop" in st["active"] and st["detached"] == [2]
    bad = cli.run("fault", "drop", "--fraction", "7")
    assert bad.returncode == 2 and "fraction" in bad.stderr
    assert cli.state()["faults"]["active"]["drop"]["fraction"] == 0.5
    plain = cli.run("fault", "clear")
    assert plain.returncode == 0 and plain.stdout.strip() == "faults active: none", plain
    st = cli.state()["faults"]
    assert st["active"] == {} and st["detached"] == []


def test_replay_file(cli, tmp_path):
    f = tmp_path / "traj.csv"
    f.write_text("# t_s,x,y,z,a_z,a_y,a_x\n0,0,0,0,0,0,0\n1,1.5,0,0,0,0,0\n2,0,0,0,0,0,0\n")
    r = cli.json("replay", str(f))
    assert r["motion"]["kind"] == "replay" and r["motion"]["rows"] == 3 and r["motion"]["source"] == str(f.resolve())
    r = cli.json("replay", str(f), "--inline", "--once")
    assert r["motion"]["source"] == "inline table" and r["motion"]["loop"] is False
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0,0,0,0,0,0\n0,1,0,0,0,0,0\n")
    out = cli.run("replay", str(bad))
    assert out.returncode == 2 and "increase" in out.stderr
    assert cli.state()["motion"]["source"] == "inline table"
    cli.json("motion", "hold")


def test_wrong_rig_exits_3(cli):
    args = stringpose_cmd("emulator", "state", "--rig", "no-such-rig", "--zenoh-connect", cli.ep, "--timeout-s", "1")
    r = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=30)
    assert r.returncode == 3 and "no emulator answered" in r.stderr
