"""`stringpose emulator move|motion|replay|fault|state`: arguments -> payloads, checked against the emulator's own
command handler in-process (no network), and the step motion they can choose."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from stringpose import cli
from stringpose.config import Settings
from stringpose.emulator.app import COMMAND_HELP, Emulator
from stringpose.emulator.motion import StepsMotion, StepsParams, WalkParams, rim_displacements_mm
from stringpose.tools import emulator_cmd
from stringpose.tools.common import CliError


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="stringpose emulator")
    emulator_cmd.configure(p)
    return p.parse_args(list(argv))


def command(*argv: str) -> tuple[str, dict]:
    return emulator_cmd.build_command(parse(*argv))


@pytest.fixture
def emu() -> Emulator:
    return Emulator(Settings(), seed=3)


# ---------------------------------------------------------------------------------------------------- move
def test_move_takes_degrees_and_sends_radians():
    verb, p = command("move", "1", "-2", "3.5", "10", "-5", "0.5", "--speed-mm-s", "20")
    assert verb == "move"
    assert p["pose"][:3] == [1.0, -2.0, 3.5]
    assert p["pose"][3:] == pytest.approx([math.radians(10), math.radians(-5), math.radians(0.5)])
    assert p["speed_mm_s"] == 20.0 and "speed_deg_s" not in p


def test_move_rad_takes_radians_as_given():
    _, p = command("move", "0", "0", "0", "0.1", "0", "-0.05", "--rad")
    assert p["pose"] == [0.0, 0.0, 0.0, 0.1, 0.0, -0.05]


@pytest.mark.parametrize(
    "argv",
    [
        ("move", "1", "2", "3"),  # six numbers needed
        ("move", "1", "2", "3", "0", "0", "x"),  # not a number
        ("move", "1", "2", "nan", "0", "0", "0"),  # not finite
        ("move", "0", "0", "0", "0", "0", "0", "--speed-mm-s", "-1"),
    ],
)
def test_move_bad_arguments_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as e:
        parse(*argv)
    assert e.value.code == 2


def test_move_angle_beyond_half_turn_is_refused_before_sending():
    with pytest.raises(CliError) as e:
        command("move", "0", "0", "0", "181", "0", "0")
    assert e.value.code == 2 and "180" in str(e.value)


def test_move_payload_is_what_the_emulator_takes(emu):
    _, p = command("move", "2", "-1", "0.5", "1", "0.5", "-0.5")
    r = emu.handle_command("move", p)
    assert r["ok"], r
    assert r["target"] == pytest.approx(p["pose"])


def test_move_the_emulator_refuses_changes_nothing(emu):
    before = list(emu.robot.target)
    _, p = command("move", "90", "0", "0", "0", "0", "0")  # beyond the workspace: the emulator's check
    r = emu.handle_command("move", p)
    assert not r["ok"] and "workspace" in r["error"]
    assert list(emu.robot.target) == before
    # a misspelt key is an error, not a default
    r = emu.handle_command("move", {"pose": [0, 0, 0, 0, 0, 0], "speed": 5})
    assert not r["ok"] and "unknown parameter" in r["error"] and "speed_mm_s" in r["error"]
    assert list(emu.robot.target) == before


# ---------------------------------------------------------------------------------------------------- motion
def test_motion_still_is_hold():
    assert command("motion", "still") == ("motion", {"kind": "hold"})
    assert command("motion", "hold") == ("motion", {"kind": "hold"})


def test_motion_walk_sends_only_the_given_parameters(emu):
    verb, p = command("motion", "walk", "--step-hz", "1.7", "--bob-mm", "2")
    assert (verb, p) == ("motion", {"kind": "walk", "step_hz": 1.7, "bob_mm": 2.0})
    r = emu.handle_command(verb, p)
    assert r["ok"] and r["motion"]["step_hz"] == 1.7 and r["motion"]["sway_mm"] == WalkParams().sway_mm


def test_motion_walk_options_cover_every_walk_parameter():
    h = parse("motion", "walk")
    from dataclasses import fields

    for f in fields(WalkParams):
        assert hasattr(h, f"p_{f.name}")


def test_motion_steps_payload_and_emulator(emu):
    verb, p = command("motion", "steps", "--hold-s", "5", "--count", "4", "--seed", "2")
    assert p == {"kind": "steps", "hold_s": 5.0, "count": 4, "seed": 2}
    r = emu.handle_command(verb, p)
    assert r["ok"] and r["motion"]["kind"] == "steps" and r["motion"]["period_s"] == 20.0
    assert emu.twin.motion.kind == "steps"


def test_motion_steps_bad_count_exit_2():
    with pytest.raises(SystemExit) as e:
        parse("motion", "steps", "--count", "2.5")
    assert e.value.code == 2


def test_motion_refused_keeps_the_old_motion(emu):
    emu.handle_command("motion", {"kind": "walk"})
    r = emu.handle_command("motion", {"kind": "walk", "step_hz": 9})  # not a cadence
    assert not r["ok"] and emu.twin.motion.kind == "walk"
    r = emu.handle_command("motion", {"kind": "steps", "step_mm": 19, "step_deg": 9})  # beyond the clearance
    assert not r["ok"] and "clearance" in r["error"] and emu.twin.motion.kind == "walk"


# ---------------------------------------------------------------------------------------------------- replay
def _table_file(tmp_path, rows):
    f = tmp_path / "traj.csv"
    f.write_text("t_s,x,y,z,a_z,a_y,a_x\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    return f


def test_replay_sends_the_absolute_path(tmp_path, emu, monkeypatch):
    f = _table_file(tmp_path, [[0, 0, 0, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0, 0.01]])
    monkeypatch.chdir(tmp_path)
    verb, p = command("replay", "traj.csv", "--once")
    assert verb == "motion" and p == {"kind": "replay", "loop": False, "file": str(f.resolve())}
    r = emu.handle_command(verb, p)
    assert r["ok"] and r["motion"]["rows"] == 2 and r["motion"]["loop"] is False


def test_replay_inline_sends_the_rows(tmp_path, emu):
    f = _table_file(tmp_path, [[0, 0, 0, 0, 0, 0, 0], [0.5, 0, 1, 0, 0, 0, 0], [1, 0, 0, 1, 0, 0, 0]])
    verb, p = command("replay", str(f), "--inline")
    assert p["table"][2] == [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0] and p["loop"] is True and "file" not in p
    assert emu.handle_command(verb, p)["ok"]


@pytest.mark.parametrize(
    "rows,why",
    [
        ([[0, 0, 0, 0, 0, 0, 0]], "at least 2 rows"),
        ([[0, 0, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0, 0]], "increase"),
        ([[0, 0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 5, 0, 0]], "radians"),
        ([[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]], "7 values"),
    ],
)
def test_replay_bad_file_is_refused_here(tmp_path, rows, why):
    f = _table_file(tmp_path, rows)
    with pytest.raises(CliError) as e:
        command("replay", str(f))
    assert e.value.code == 2 and why in str(e.value)


def test_replay_missing_file(tmp_path):
    with pytest.raises(CliError) as e:
        command("replay", str(tmp_path / "nope.csv"))
    assert "does not exist" in str(e.value)


# ---------------------------------------------------------------------------------------------------- fault
@pytest.mark.parametrize(
    "argv,payload",
    [
        (("fault", "drop", "--fraction", "0.1"), {"kind": "drop", "fraction": 0.1}),
        (("fault", "drop", "--notify"), {"kind": "drop", "notify": True}),
        (
            ("fault", "delay", "--delay-ms", "3", "--jitter-ms", "1"),
            {"kind": "delay", "delay_ms": 3.0, "jitter_ms": 1.0},
        ),
        (
            ("fault", "corrupt", "--mode", "truncate", "--fraction", "0.2"),
            {"kind": "corrupt", "mode": "truncate", "fraction": 0.2},
        ),
        (("fault", "duplicate"), {"kind": "duplicate"}),
        (("fault", "silent"), {"kind": "silent"}),
        (("fault", "detach", "--leg", "3", "--leg", "1"), {"kind": "detach", "legs": [1, 3]}),
        (
            ("fault", "glitch", "--leg", "5", "--jump-counts", "777", "--probability", "0.5"),
            {"kind": "glitch", "legs": [5], "jump_counts": 777, "probability": 0.5},
        ),
        (
            ("fault", "glitch", "--persistent", "--jump-counts", "-300"),
            {"kind": "glitch", "jump_counts": -300, "persistent": True},
        ),
        (("fault", "clear"), {"kind": "clear"}),
        (("fault", "clear", "delay"), {"kind": "clear", "what": "delay"}),
        (("fault", "clear", "detach", "--leg", "2"), {"kind": "clear", "what": "detach", "legs": [2]}),
        (("fault", "drift", "--leg", "1", "--speed-mm-s", "-40"), {"kind": "drift", "legs": [1], "speed_mm_s": -40.0}),
        (("fault", "clear", "drift", "--leg", "1"), {"kind": "clear", "what": "drift", "legs": [1]}),
    ],
)
def test_fault_payloads_are_what_the_emulator_takes(argv, payload, emu):
    verb, p = command(*argv)
    assert (verb, p) == ("fault", payload)
    r = emu.handle_command(verb, p)
    assert r["ok"], r


def test_a_leg_the_rig_does_not_have_is_refused(emu):
    r = emu.handle_command(*command("fault", "detach", "--leg", "6"))  # a six-string rig: legs 0..5
    assert not r["ok"] and "0..5" in r["error"], r


def test_drift_moves_one_string_on_its_own(emu):
    t, _ts = emu._now()
    before = emu.twin.lengths_now(t)
    assert emu.handle_command(*command("fault", "drift", "--leg", "2", "--speed-mm-s", "100"))["ok"]
    assert emu.faults_state()["drifting"] == [2]
    start_s = emu.twin.strings._drift[2][0]  # the command's own time
    later = emu.twin.strings.lengths_at(start_s + 0.1, before)
    assert abs(later[2] - before[2] - 10.0) < 0.5 and later[:2] == before[:2] and later[3:] == before[3:]
    emu.handle_command(*command("fault", "clear", "drift"))
    assert emu.faults_state()["drifting"] == []


def test_fault_injected_then_cleared(emu):
    emu.handle_command(*command("fault", "drop", "--fraction", "0.25"))
    emu.handle_command(*command("fault", "detach", "--leg", "4"))
    st = emu.faults_state()
    assert st["active"] == {"drop": {"fraction": 0.25, "notify": False}} and st["detached"] == [4]
    emu.handle_command(*command("fault", "clear", "drop"))
    assert emu.faults_state()["active"] == {} and emu.faults_state()["detached"] == [4]
    emu.handle_command(*command("fault", "clear"))
    assert emu.faults_state()["detached"] == []


@pytest.mark.parametrize(
    "argv",
    [
        ("fault", "drop", "--fraction", "1.5"),
        ("fault", "delay"),  # --delay-ms is required
        ("fault", "corrupt", "--mode", "melt"),
        ("fault", "detach"),  # which string?
        ("fault", "detach", "--leg", "8"),  # eight strings at most: legs 0..7
        ("fault", "drift"),  # which string?
        ("fault", "glitch", "--persistent", "--probability", "0.1"),
        ("fault", "clear", "everything"),
        ("fault", "melt"),
    ],
)
def test_fault_bad_arguments_exit_2(argv):
    with pytest.raises(SystemExit) as e:
        parse(*argv)
    assert e.value.code == 2


def test_fault_clear_leg_needs_detach():
    with pytest.raises(CliError):
        command("fault", "clear", "drop", "--leg", "1")


def test_fault_misspelt_parameter_is_refused_and_changes_nothing(emu):
    r = emu.handle_command("fault", {"kind": "drop", "fractoin": 0.01})
    assert not r["ok"] and "unknown parameter" in r["error"] and "fraction" in r["error"]
    assert emu.faults_state()["active"] == {}
    r = emu.handle_command("fault", {"kind": "delay", "delay_ms": 9000})
    assert not r["ok"] and emu.faults_state()["active"] == {}


def test_state_payload_and_reply_lines(emu):
    verb, p = command("state")
    r = emu.handle_command(verb, p)
    assert r["ok"]
    text = emulator_cmd.describe(verb, p, r)
    assert "motion hold" in text and "ring frame" in text


def test_describe_move_and_motion(emu):
    verb, p = command("move", "1", "0", "0", "2", "0", "0")
    line = emulator_cmd.describe(verb, p, emu.handle_command(verb, p))
    assert "1.000, 0.000, 0.000] mm" in line and "2.000, 0.000, 0.000] deg" in line
    verb, p = command("motion", "steps")
    assert emulator_cmd.describe(verb, p, emu.handle_command(verb, p)).startswith("motion: steps (hold_s 6")


# ---------------------------------------------------------------------------------------------------- dispatch
def test_cli_routes_verbs_and_help_shows_the_payload(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["emulator", "fault", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "payload: " + COMMAND_HELP["fault"][:40] in out


def test_emulator_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["emulator", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for verb in emulator_cmd.VERBS:
        assert f"stringpose emulator {verb}" in out
    assert "--zenoh-listen" in out  # the process's own options are still there


def test_no_emulator_exits_3(capsys):
    from tests.support.processes import free_tcp_port

    rc = cli.main(
        ["emulator", "state", "--zenoh-connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--timeout-s", "0.5", "--json"]
    )
    assert rc == 3
    out = capsys.readouterr()
    assert '"ok": false' in out.out and "stringpose emulator state" in out.err


# ---------------------------------------------------------------------------------------------------- steps
def test_steps_motion_holds_then_ramps_smoothly():
    m = StepsMotion(StepsParams(hold_s=2.0, ramp_s=0.5, count=3, seed=1))
    assert m.offset_at(0.0) == (0.0,) * 6
    assert m.offset_at(1.4) == (0.0,) * 6  # held until the ramp
    a, b = np.array(m.poses()[0]), np.array(m.poses()[1])
    assert np.allclose(m.offset_at(2.0), b) and np.allclose(m.offset_at(3.2), b)
    assert np.allclose(m.offset_at(1.75), (a + b) / 2)  # half-way through the cosine ramp
    t = np.arange(0.0, 12.0, 0.001)
    x = np.array([m.offset_at(float(v)) for v in t])
    assert np.abs(np.diff(x, axis=0)).max() < 0.05  # no jump anywhere (mm, rad per ms), the cycle wrap included
    assert np.allclose(m.offset_at(6.1), m.offset_at(0.1))


def test_steps_motion_is_seeded_and_inside_its_limits():
    p = StepsParams(step_mm=3.0, step_deg=1.0, count=20, seed=5)
    a, b = StepsMotion(p).poses(), StepsMotion(p).poses()
    assert a == b and a != StepsMotion(StepsParams(seed=6)).poses()
    x = np.array(a)
    assert np.abs(x[:, :3]).max() <= 3.0 and np.abs(x[:, 3:]).max() <= math.radians(1.0)
    assert rim_displacements_mm(x).max() <= p.clearance_mm


def test_steps_params_reject_unknown_and_bad():
    with pytest.raises(ValueError, match="unknown"):
        StepsParams.from_dict({"hold": 3})
    with pytest.raises(ValueError, match="integer"):
        StepsParams.from_dict({"count": 2.5})
    with pytest.raises(ValueError, match="ramp_s"):
        StepsMotion(StepsParams(hold_s=1.0, ramp_s=1.0))
