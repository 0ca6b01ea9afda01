"""Starting real stringpose processes on loopback for integration tests, and cleaning them up."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from stringpose.procutil import send_signal, stop_process

REPO = Path(__file__).resolve().parents[2]
PYTHON = sys.executable


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port the OS says is free on 127.0.0.1 (TCP by default, UDP with socket.SOCK_DGRAM)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tcp_open(port: int, host: str = "127.0.0.1") -> bool:
    """Something accepts TCP connections on ``host:port`` (a process's listening endpoint is up)."""
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def free_tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)


def free_udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def default_sigint() -> None:
    """``preexec_fn`` for a child a test stops with SIGINT (Ctrl-C): the default disposition. A test run started in
    the background of a non-interactive shell (``./scripts/test &``, nohup) has SIGINT ignored, every child inherits
    that, and Python then installs no KeyboardInterrupt handler: the child would never see the test's Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Proc:
    """A child process in its own process group; output goes to a log file kept for failure messages."""

    def __init__(self, args: list[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.args = args
        self.log_path = log_path
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.popen = subprocess.Popen(
            args, stdout=self._log, stderr=subprocess.STDOUT, env=full_env, cwd=REPO, start_new_session=True,
            preexec_fn=default_sigint,
        )

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""

    def signal(self, sig: int) -> None:
        send_signal(self.popen, sig)

    def stop(self, timeout_s: float = 5.0) -> int | None:
        stop_process(self.popen, timeout_s, kill_timeout_s=timeout_s)
        self._log.close()
        return self.popen.returncode

    def kill(self) -> None:
        self.signal(signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(5.0)


def wait_until(pred: Callable[[], bool], timeout_s: float, what: str, proc: Proc | None = None) -> None:
    """Poll pred until true; on timeout fail with ``what`` and the process log."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        if proc is not None and not proc.alive():
            raise AssertionError(f"{what}: process exited with {proc.popen.returncode}\n{proc.log()[-4000:]}")
        time.sleep(0.05)
    tail = f"\n--- log of {proc.args}\n{proc.log()[-4000:]}" if proc else ""
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}{tail}")


@contextlib.contextmanager
def spawn(args: list[str], log_dir: Path, name: str, env: dict[str, str] | None = None) -> Iterator[Proc]:
    """Context manager: start ``args`` (a list; use ``[PYTHON, '-m', 'stringpose.cli', ...]``), stop it on exit."""
    p = Proc(args, log_dir / f"{name}.log", env)
    try:
        yield p
    finally:
        p.stop()


def stringpose_cmd(*args: str) -> list[str]:
    return [PYTHON, "-m", "stringpose.cli", *args]


def emulator_command(rig: str, endpoint: str, verb: str, payload: dict | None = None) -> dict:
    """One command to a running ``stringpose emulator`` over Zenoh (a client session to ``endpoint``) -> its reply."""
    from stringpose.positioner.emulated import EmulatorCommands

    c = EmulatorCommands(rig, connect=[endpoint], mode="client")
    try:
        return c.call(verb, payload or {})
    finally:
        c.close()
