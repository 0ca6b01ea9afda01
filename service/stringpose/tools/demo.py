"""``stringpose demo`` (what ``./scripts/demo`` runs): the emulated rig, homed and calibrated, live in the terminal.

    stringpose demo [--duration S] [--plain] [--free-ports] [--motion walk|hold] [--state-dir var/demo]

1. starts ``stringpose run`` (emulator, core and control plane; Zenoh in peer mode on loopback; no docker), its
   output going to ``<state-dir>/run.log``;
2. homes the encoders through the API (the emulated robot performs the homing gesture), progress per string;
3. activates the shipped calibration ``paper-table2`` (the paper's Table 2: the emulator's true geometry);
4. lets the emulated subject walk and shows the live pose stream (``stringpose watch``) until Ctrl-C or
   ``--duration``; then stops everything it started.

Ports: the defaults (board UDP 1394, Zenoh 7447, API 8000) when they are free, else free ones (printed);
``--free-ports`` always picks free ones.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from ..procutil import stop_process
from .common import CliError, open_zenoh, run_main

DEFAULT_UDP, DEFAULT_ZENOH, DEFAULT_HTTP = 1394, 7447, 8000


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Bring up the emulated rig on this machine (emulator, core, control plane; Zenoh peer mode on loopback), "
        "home it, activate the shipped calibration (paper Table 2) and show the live pose stream. Ctrl-C stops "
        "everything."
    )
    p.add_argument("--duration", type=float, help="show the live view this many seconds, then stop by itself")
    p.add_argument("--plain", action="store_true", help="a line per second instead of the full-screen view")
    p.add_argument("--interval", type=float, default=1.0, help="seconds between lines with --plain (1)")
    p.add_argument("--free-ports", action="store_true", help="use free ports rather than 1394/7447/8000")
    p.add_argument("--motion", choices=("walk", "hold"), default="walk",
                   help="what the emulated subject does after homing (walk)")
    p.add_argument("--state-dir", type=Path, default=Path("var/demo"),
                   help="config, calibration store, API state, token and log of the demo (var/demo)")
    p.add_argument("--startup-timeout", type=float, default=180.0,
                   help="seconds to wait for the processes to come up (first start compiles the FK: 180)")


# ---------------------------------------------------------------------------------------------------- ports
def _tcp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def _free(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def choose_ports(force_free: bool) -> tuple[int, int, int, list[str]]:
    """(udp, zenoh, http, notes): the defaults where free, free ports elsewhere."""
    notes = []
    udp = DEFAULT_UDP if not force_free and _udp_free(DEFAULT_UDP) else _free(socket.SOCK_DGRAM)
    z = DEFAULT_ZENOH if not force_free and _tcp_free(DEFAULT_ZENOH) else _free(socket.SOCK_STREAM)
    h = DEFAULT_HTTP if not force_free and _tcp_free(DEFAULT_HTTP) else _free(socket.SOCK_STREAM)
    if not force_free:
        for name, want, got in (("board UDP", DEFAULT_UDP, udp), ("Zenoh", DEFAULT_ZENOH, z), ("API", DEFAULT_HTTP, h)):
            if want != got:
                notes.append(f"{name} port {want} is in use (another stringpose?), using {got}")
    return udp, z, h, notes


def write_config(state: Path, udp: int, zport: int, http: int) -> Path:
    import yaml

    state.mkdir(parents=True, exist_ok=True)
    cfg = {
        "rig": {"id": "rig1"},
        "board": {"host": "127.0.0.1", "port": udp},
        "emulator": {"host": "127.0.0.1", "port": udp, "motion": "hold"},
        "zenoh": {"mode": "peer", "listen": [f"tcp/127.0.0.1:{zport}"], "connect": []},
        "core": {"calibration_store": str((state / "calibrations").resolve())},
        "api": {"host": "127.0.0.1", "port": http, "state_dir": str((state / "api").resolve())},
    }
    path = state / "demo.yaml"
    path.write_text("# written by `stringpose demo`; reused by nothing else\n" + yaml.safe_dump(cfg, sort_keys=False))
    return path


# ---------------------------------------------------------------------------------------------------- the child
def _die_with_parent() -> None:
    """In the child: get SIGTERM when the demo dies, however it dies (Linux; best effort)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:
        pass


class RunChild:
    def __init__(self, config: Path, log_path: Path) -> None:
        env = {k: v for k, v in os.environ.items() if k != "STRINGPOSE_API_TOKEN"}  # run generates the demo's own
        env["PYTHONUNBUFFERED"] = "1"
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "stringpose.cli", "run", "--config", str(config)],
            stdout=self._log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
        )

    def alive(self) -> bool:
        return self.popen.poll() is None

    def log_tail(self, n: int = 30) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])

    def stop(self, timeout_s: float = 30.0) -> int | None:
        # SIGINT to `stringpose run` alone: it stops its children in reverse order; SIGKILL to its group
        rc = stop_process(self.popen, timeout_s, sig=signal.SIGINT, signal_group=False)
        self._log.close()
        return rc


def wait_up(child: RunChild, api, timeout_s: float, say) -> dict:
    """Wait until the API answers and sees the core; the API status when it does."""
    from stringpose_client.rest import ApiError

    deadline = time.monotonic() + timeout_s
    last_note = time.monotonic()
    while True:
        if not child.alive():
            raise CliError(f"`stringpose run` exited with {child.popen.returncode} while starting; its log "
                           f"({child.log_path}) ends with:\n{child.log_tail()}")
        try:
            st = api.status()
            if st.get("core", {}).get("alive") and st.get("homed") is not None and st.get("board_link") == "ok":
                return st
        except ApiError:
            pass
        if time.monotonic() > deadline:
            raise CliError(f"the rig did not come up within {timeout_s:g} s; the log ({child.log_path}) ends "
                           f"with:\n{child.log_tail()}")
        if time.monotonic() - last_note > 15:
            say(f"  still starting ({time.monotonic() - deadline + timeout_s:.0f} s; the first start compiles the "
                "FK with numba)...")
            last_note = time.monotonic()
        time.sleep(0.2)


def _emulator_motion(session, rig: str, kind: str) -> str | None:
    """Ask the emulator for a motion; None when it answered ok, else what went wrong."""
    from stringpose_client.messages import Keys, decode_map, encode_map

    key = f"{Keys(rig).emulator_cmd}/motion"
    try:
        for r in session.get(key, payload=encode_map({"kind": kind}), timeout=3.0):
            if r.ok is not None:
                reply = decode_map(r.ok.payload.to_bytes(), "emulator reply")
                return None if reply.get("ok") else str(reply.get("error"))
        return "no answer from the emulator"
    except Exception as exc:
        return str(exc)


# ---------------------------------------------------------------------------------------------------- main
def _on_term(signum, frame):  # `kill`, docker stop: stop everything like Ctrl-C does
    raise KeyboardInterrupt


def _say(msg: str) -> None:
    print(msg, flush=True)


class _Live:
    """What the demo opened after the processes (closed, if opened, before they stop)."""

    def __init__(self) -> None:
        self.session = None
        self.watcher = None

    def close(self) -> None:
        if self.watcher is not None:
            self.watcher.close()
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()


def _main(args: argparse.Namespace) -> int:
    from rich.console import Console

    console = Console()
    plain = args.plain or not console.is_terminal
    signal.signal(signal.SIGTERM, _on_term)
    say = _say

    state: Path = args.state_dir
    udp, zport, http, notes = choose_ports(args.free_ports)
    cfg = write_config(state, udp, zport, http)
    endpoint = f"tcp/127.0.0.1:{zport}"
    url = f"http://127.0.0.1:{http}"
    log_path = state / "run.log"
    say("stringpose demo: the emulated rig on this machine (no hardware, no docker)")
    for n in notes:
        say(f"  note: {n}")
    say(f"  starting emulator (board on udp 127.0.0.1:{udp}), core (Zenoh peer on {endpoint}) and API ({url})")
    say(f"  config {cfg}, log {log_path}")
    child = RunChild(cfg, log_path)
    live = _Live()
    rc = 0
    try:
        token_file = _start_home_activate(child, url, state, args, plain, console)
        _watch(live, args, endpoint, url, token_file, plain, console)
    except KeyboardInterrupt:
        say("stringpose demo: interrupted")
        rc = 130
    except CliError:
        rc = 1
        raise
    finally:
        live.close()
        say("stringpose demo: stopping API, core and emulator ...")
        code = child.stop()
        say(f"stringpose demo: stopped (stringpose run exit {code}); log in {log_path}")
    return rc


def _start_home_activate(child: RunChild, url: str, state: Path, args: argparse.Namespace, plain: bool,
                         console) -> Path:  # fmt: skip
    """Wait for the stack, home the rig, activate the paper's Table 2 calibration -> the API token's file."""
    from stringpose_client.rest import ApiClient

    from .home import run_homing

    say = _say
    api = ApiClient(url, timeout_s=10.0)
    t0 = time.monotonic()
    st = wait_up(child, api, args.startup_timeout, say)
    say(f"  up in {time.monotonic() - t0:.1f} s: core alive, board {st['board_link']}, loop "
        f"{(st.get('loop') or {}).get('rate_hz', 0):.0f} Hz, homed {st['homed']}")
    token_file = state / "api" / "api-token"
    deadline = time.monotonic() + 10
    while not token_file.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    api.token = token_file.read_text().strip()
    say("homing: the emulated robot performs the homing gesture; each string must pass its first index pulse")
    job = run_homing(api, plain=plain, timeout_s=120.0, console=console)
    offs = (job.result or {}).get("offsets_counts")
    say(f"  homed: offsets {offs} counts")
    act = api.activate("paper-table2")
    say(f"calibration: {act['id']} (paper Table 2, the emulator's true geometry) is active; "
        f"previous {act.get('previous') or 'designed'}")
    return token_file


def _watch(live: _Live, args: argparse.Namespace, endpoint: str, url: str, token_file: Path, plain: bool,
           console) -> None:  # fmt: skip
    """Open Zenoh, start the motion, show the live poses until Ctrl-C or ``--duration``, then the counts."""
    from .watch import Watcher, wait_first_sample, watch_loop

    say = _say
    session = live.session = open_zenoh([endpoint], "client", timeout_s=5.0)
    if args.motion == "walk":
        err = _emulator_motion(session, "rig1", "walk")
        say("motion: the emulated subject walks on a treadmill" if err is None
            else f"motion: could not start walking ({err}); the helmet holds still")
    watcher = live.watcher = Watcher(session, "rig1")
    wait_first_sample(watcher, session, [endpoint], 10.0)
    say(f"live poses on Zenoh key stringpose/rig1/pose ({endpoint}); REST on {url} (token in {token_file})")
    say(f"  operator console: {url}/console/  (open it in a browser; log in with the token in {token_file})")
    say("  try in another terminal: .venv/bin/stringpose watch --zenoh-connect " + endpoint
        + f"   or   curl -s {url}/api/v1/status")
    say("  Ctrl-C stops everything." if args.duration is None else f"  stopping by itself in {args.duration:g} s.")
    with contextlib.suppress(KeyboardInterrupt):
        watch_loop(watcher, endpoint=endpoint, plain=plain, interval_s=args.interval, duration_s=args.duration,
                   console=console)
    s = watcher.sub.stats
    say(f"stringpose demo: {s['received']} pose samples received ({s['valid']} valid, {s['seq_gaps']} gaps)")


def main(args: argparse.Namespace) -> int:
    return run_main("demo", _main, args)
