"""``stringpose run``: emulator (unless a real board is configured), core and API as child processes on one machine.

Each child runs in its own session (so a terminal Ctrl-C reaches only this supervisor), with its output passed
through line by line, prefixed with its name. The supervisor starts them in order (emulator, core, API), waits
until each is ready, restarts a child that dies (at most ``--max-restarts`` times), and on Ctrl-C / SIGTERM
stops them in reverse order: SIGTERM, then SIGKILL after ``--stop-timeout`` seconds.

A real board is assumed (no emulator) with ``--no-emulator`` or when the config's board address differs from the
emulator's. Without an API token, one is generated into ``<api.state_dir>/api-token`` (mode 0600) and handed to
the API through its environment; the file's path is printed, the token never is.
"""

from __future__ import annotations

import argparse
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

from ..config import Settings, load_settings
from ..procutil import stop_process


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="YAML config file shared by all processes")
    parser.add_argument("--no-emulator", action="store_true", help="do not start the emulator (a real board)")
    parser.add_argument("--max-restarts", type=int, default=3, help="restarts per child before giving up (3)")
    parser.add_argument("--stop-timeout", type=float, default=5.0, help="seconds between SIGTERM and SIGKILL (5)")
    parser.add_argument("--ready-timeout", type=float, default=60.0, help="seconds to wait for each child (60)")


def _endpoint_host_port(ep: str) -> tuple[str, int] | None:
    proto, _, addr = ep.partition("/")
    if proto not in ("tcp", "udp") or ":" not in addr:
        return None
    host, _, port = addr.rpartition(":")
    return host.strip("[]"), int(port.split("#")[0])


def _tcp_open(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.3):
            return True
    except OSError:
        return False


def _http_ok(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=0.5) as r:  # noqa: S310 - loopback URL built here
            return r.status == 200
    except OSError:
        return False


class Child:
    def __init__(self, name: str, args: list[str], env: dict[str, str], ready) -> None:
        self.name, self.args, self.env, self.ready = name, args, env, ready
        self.popen: subprocess.Popen | None = None
        self.restarts = 0

    def start(self) -> None:
        self.popen = subprocess.Popen(
            self.args,
            env=self.env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        threading.Thread(target=self._pump, daemon=True, name=f"out-{self.name}").start()
        print(f"stringpose run: started {self.name} (pid {self.popen.pid})", flush=True)

    def _pump(self) -> None:
        p = self.popen
        assert p is not None and p.stdout is not None
        for line in iter(p.stdout.readline, b""):
            sys.stdout.write(f"[{self.name}] {line.decode(errors='replace')}")
            sys.stdout.flush()

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def stop(self, timeout_s: float) -> int | None:
        p = self.popen
        if p is None:
            return None
        return stop_process(p, timeout_s, kill_timeout_s=timeout_s)


def _token_env(settings: Settings) -> tuple[dict[str, str], str]:
    env_name = settings.api.token_env
    if os.environ.get(env_name) or (settings.api.token_file and Path(settings.api.token_file).exists()):
        return {}, "from your configuration"
    path = Path(settings.api.state_dir) / "api-token"
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists():
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_urlsafe(32) + "\n")
    return {env_name: path.read_text().strip()}, f"in {path} (generated; use it as 'Authorization: Bearer <token>')"


def main(args: argparse.Namespace) -> int:
    try:
        settings = load_settings(args.config)
    except ValueError as exc:
        print(f"stringpose run: {exc}", file=sys.stderr)
        return 2
    py = [sys.executable, "-m", "stringpose.cli"]
    cfg = ["--config", str(args.config)] if args.config else []
    base_env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    token_env, token_where = _token_env(settings)
    real_board = args.no_emulator or (settings.board.host, settings.board.port) != (
        settings.emulator.host,
        settings.emulator.port,
    )
    core_ep = settings.zenoh.listen[0] if settings.zenoh.listen else (settings.zenoh.connect or [""])[0]
    hp = _endpoint_host_port(core_ep)
    api_url = f"http://{settings.api.host}:{settings.api.port}"

    children: list[Child] = []
    if not real_board:
        children.append(Child("emulator", py + ["emulator", *cfg, "--zenoh-connect", core_ep], base_env, lambda: True))
    children.append(Child("core", py + ["core", *cfg], base_env, (lambda: _tcp_open(*hp)) if hp else (lambda: True)))
    children.append(Child("api", py + ["api", *cfg], {**base_env, **token_env}, lambda: _http_ok(api_url + "/healthz")))

    stopping = threading.Event()

    def _on_signal(signum, frame):
        stopping.set()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)

    def stop_all() -> None:
        for c in reversed(children):
            rc = c.stop(args.stop_timeout)
            if rc is not None:
                print(f"stringpose run: {c.name} stopped (exit {rc})", flush=True)

    try:
        rc = _start_all(children, args, stopping)
        if rc is not None:
            return rc
        board = "emulated" if not real_board else "real"
        print(
            f"stringpose run: up. API {api_url} (token {token_where}); Zenoh {core_ep}; "
            f"board {settings.board.host}:{settings.board.port} ({board}); rig {settings.rig.id}. Ctrl-C stops.",
            flush=True,
        )
        return _supervise(children, args, stopping)
    finally:
        stop_all()


def _start_all(children: list[Child], args: argparse.Namespace, stopping: threading.Event) -> int | None:
    """Start the children in order, each once the one before is ready; an exit code when that fails, else None."""
    for c in children:
        c.start()
        deadline = time.monotonic() + args.ready_timeout
        while not c.ready():
            if stopping.is_set():
                return 130
            if not c.alive():
                print(f"stringpose run: {c.name} exited with {c.popen.returncode} while starting", file=sys.stderr)
                return 1
            if time.monotonic() > deadline:
                print(f"stringpose run: {c.name} not ready after {args.ready_timeout:g} s", file=sys.stderr)
                return 1
            time.sleep(0.1)
    return None


def _supervise(children: list[Child], args: argparse.Namespace, stopping: threading.Event) -> int:
    """Restart a child that died (at most ``max_restarts`` times, backing off) until asked to stop."""
    while not stopping.is_set():
        for c in children:
            if not c.alive() and not stopping.is_set():
                rc = c.popen.returncode
                if c.restarts >= args.max_restarts:
                    print(f"stringpose run: {c.name} exited ({rc}) {c.restarts} times; giving up", file=sys.stderr)
                    return 1
                c.restarts += 1
                print(f"stringpose run: {c.name} exited ({rc}); restart {c.restarts}", file=sys.stderr, flush=True)
                time.sleep(min(5.0, 0.5 * 2**c.restarts))
                c.start()
        stopping.wait(0.2)
    return 0
