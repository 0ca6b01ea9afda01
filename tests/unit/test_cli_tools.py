"""The operator's commands: help that explains, and errors a person can act on (nothing running -> a clear line
on stderr and a nonzero exit)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from stringpose import cli
from stringpose.tools import healthcheck
from tests.support.processes import REPO, free_tcp_port, free_udp_port

NEW_COMMANDS = ("demo", "home", "calibrate", "evaluate", "watch", "record", "healthcheck")


def test_top_level_help_lists_every_command():
    r = subprocess.run([sys.executable, "-m", "stringpose.cli", "--help"], capture_output=True, text=True,
                       timeout=60, cwd=REPO)
    assert r.returncode == 0
    for name in (*NEW_COMMANDS, "run", "core", "api", "emulator", "reproduce-paper"):
        assert f"  {name} " in r.stdout, name


@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        (["demo", "--help"], ["--duration", "--plain", "Ctrl-C", "paper Table 2"]),
        (["home", "--help"], ["--url", "--token-file", "--no-gesture", "index"]),
        (["calibrate", "--help"], ["list", "show", "activate", "plan", "upload"]),
        (["calibrate", "plan", "--help"], ["--radius-mm", "--samples", "--activate", "738"]),
        (["calibrate", "upload", "--help"], ["L1_mm", "--activate"]),
        (["evaluate", "--help"], ["--calibration", "--shells", "--plot", "Tables 3 and 4"]),
        (["watch", "--help"], ["--plain", "--duration", "--zenoh-connect", "--rig", "lateness"]),
        (["record", "--help"], ["--duration", "--queue-size", "--read", "timestamps"]),
        (["healthcheck", "--help"], ["emulator", "core", "api", "router", "auto"]),
        (["healthcheck", "core", "--help"], ["--rig", "--zenoh-connect", "liveliness"]),
    ],
)
def test_help_explains(capsys, argv, expect):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for word in expect:
        assert word in out, (argv, word, out)


def test_watch_without_a_core_says_what_to_do(capsys):
    port = free_tcp_port()
    rc = cli.main(["watch", "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--duration", "1"])
    err = capsys.readouterr().err
    assert rc == 1
    assert f"no core answered on tcp/127.0.0.1:{port} within 3 s — is `stringpose core` running?" in err


def test_home_without_an_api_says_what_to_do(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("STRINGPOSE_API_TOKEN", "a-token-for-the-test-0123")
    port = free_tcp_port()
    rc = cli.main(["home", "--url", f"http://127.0.0.1:{port}"])
    err = capsys.readouterr().err
    assert rc == 1 and f"no API answered at http://127.0.0.1:{port}" in err and "stringpose run" in err


def test_home_without_a_token_says_where_to_get_one(capsys, monkeypatch, tmp_path):
    monkeypatch.delenv("STRINGPOSE_API_TOKEN", raising=False)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"api: {{state_dir: {tmp_path / 'state'}}}\n")
    rc = cli.main(["home", "--config", str(cfg), "--url", f"http://127.0.0.1:{free_tcp_port()}"])
    err = capsys.readouterr().err
    assert rc == 2 and "needs the API token" in err and "STRINGPOSE_API_TOKEN" in err and "--token-file" in err


def test_bad_config_file_is_named(capsys, tmp_path):
    rc = cli.main(["watch", "--config", str(tmp_path / "missing.yaml")])
    assert rc == 2 and "missing.yaml does not exist" in capsys.readouterr().err


def test_record_refuses_to_overwrite(capsys, tmp_path):
    f = tmp_path / "r.sprec"
    f.write_bytes(b"x")
    rc = cli.main(["record", str(f), "--duration", "1"])
    assert rc == 2 and "never overwritten" in capsys.readouterr().err and f.read_bytes() == b"x"


def test_evaluate_checks_its_arguments_before_anything(capsys):
    rc = cli.main(["evaluate", "--motions", "sideways", "--url", f"http://127.0.0.1:{free_tcp_port()}"])
    assert rc == 2 and "--motions takes translation and/or rotation" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["healthcheck", "api", "--url", "http://127.0.0.1:{tcp}", "--timeout", "1"], "no API answered"),
        (["healthcheck", "emulator", "--board", "127.0.0.1:{udp}", "--timeout", "0.5"], "no board answered identify"),
        (["healthcheck", "core", "--zenoh-connect", "tcp/127.0.0.1:{tcp}", "--timeout", "1"], "no core answered"),
        (["healthcheck", "emulator", "--board", "nonsense"], "HOST:PORT"),
        (["healthcheck", "router", "--zenoh-connect", "tcp/127.0.0.1:{tcp}", "--timeout", "1"], "no Zenoh router"),
    ],
)
def test_healthchecks_fail_with_exit_1_and_a_reason(capsys, argv, needle):
    argv = [a.format(tcp=free_tcp_port(), udp=free_udp_port()) for a in argv]
    assert cli.main(argv) == 1
    assert needle in capsys.readouterr().err


def test_healthcheck_auto_derives_the_check_from_the_command(monkeypatch):
    calls = []
    monkeypatch.setattr(
        healthcheck, "check_core", lambda rig, eps, t, config_file=None: calls.append(("core", rig, eps)) or (True, "")
    )
    monkeypatch.setattr(healthcheck, "check_api", lambda url, t: calls.append(("api", url)) or (True, ""))
    monkeypatch.setattr(healthcheck, "check_emulator", lambda b, t: calls.append(("emulator", b)) or (True, ""))
    hc = healthcheck.check_from_cmdline
    assert hc(["/usr/local/bin/python", "/usr/local/bin/stringpose", "core", "--rig", "r2", "--zenoh-mode",
               "client", "--zenoh-connect", "tcp/zenoh:7447"], 1.0)[0]
    assert hc(["stringpose", "core"], 1.0)[0]  # defaults: peer, listening on tcp/127.0.0.1:7447
    assert hc(["stringpose", "core", "--zenoh-listen", "tcp/0.0.0.0:7448"], 1.0)[0]
    assert hc(["stringpose", "api", "--host", "0.0.0.0", "--port", "8001"], 1.0)[0]
    assert hc(["python", "-m", "stringpose.cli", "emulator", "--host", "0.0.0.0", "--port", "1395"], 1.0)[0]
    assert calls == [
        ("core", "r2", ["tcp/zenoh:7447"]),
        ("core", "rig1", ["tcp/127.0.0.1:7447"]),
        ("core", "rig1", ["tcp/127.0.0.1:7448"]),
        ("api", "http://127.0.0.1:8001/healthz"),
        ("emulator", "0.0.0.0:1395"),
    ]
    monkeypatch.setattr(healthcheck, "check_router", lambda eps, t: calls.append(("router", eps)) or (True, ""))
    assert hc(["stringpose", "router", "-c", str(REPO / "docker/zenohd.json5")], 1.0)[0]  # its endpoint, on loopback
    assert hc(["stringpose", "router", "--listen", "tcp/127.0.0.1:7449"], 1.0)[0]
    assert calls[-2:] == [("router", ["tcp/127.0.0.1:7447"]), ("router", ["tcp/127.0.0.1:7449"])]
    ok, msg = hc(["stringpose", "watch", "--plain"], 1.0)
    assert ok and "running" in msg
    ok, msg = hc(["sleep", "100"], 1.0)
    assert not ok and "cannot tell" in msg


def test_healthchecks_do_not_import_the_compiled_kernels():
    """A container's healthcheck must answer within its timeout on a loaded host: the emulator, API and router
    checks, and ``auto`` for a command line that names what it checks, never import numba (seconds to import)."""
    code = """
import sys
from stringpose import cli
from stringpose.tools import healthcheck
for argv in (["healthcheck", "emulator", "--board", "127.0.0.1:{udp}", "--timeout", "0.3"],
             ["healthcheck", "api", "--url", "http://127.0.0.1:{tcp}/healthz", "--timeout", "0.3"],
             ["healthcheck", "router", "--zenoh-connect", "tcp/127.0.0.1:{tcp}", "--timeout", "0.3"]):
    assert cli.main(argv) == 1
for line in ("stringpose emulator --host 0.0.0.0 --port {udp}", "stringpose api --host 0.0.0.0 --port {tcp}",
             "stringpose core --rig rig1 --zenoh-mode client --zenoh-connect tcp/127.0.0.1:{tcp}"):
    assert not healthcheck.check_from_cmdline(line.split(), 0.3)[0]
print("numba" in sys.modules, "httpx" in sys.modules)
""".format(udp=free_udp_port(), tcp=free_tcp_port())
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-2:] == ["False", "False"], r.stdout
