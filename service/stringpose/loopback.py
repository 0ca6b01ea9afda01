"""stringpose processes started on loopback by a program that drives them: free ports, a child with its log, waiting
for it, and the emulated rig (``stringpose emulator`` and ``stringpose core``, homed with the emulator's true
offsets, a valid pose flowing).

The integration tests (through ``tests/support/processes.py``) and the benches start their rigs with it, so both
start them the same way; neither imports the other (each may import the service). Standard library, the client
library and :mod:`stringpose.procutil`'s stop sequence; nothing else of stringpose is imported (the children are
started by command line).

    with emulated_rig(log_dir, "rig1", calibration=path, emulator_args=("--motion", "walk")) as rig:
        ...   # rig.core_endpoint: subscribe there; rig.emulator_endpoint: the emulator's commands
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from .procutil import send_signal, stop_process


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port the OS says is free on 127.0.0.1 (TCP by default, UDP with socket.SOCK_DGRAM)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)


def free_udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def tcp_open(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something accepts a TCP connection at ``host:port`` (a child's endpoint is up)."""
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


def default_sigint() -> None:
    """``preexec_fn`` for a child stopped with SIGINT (Ctrl-C): the default disposition. A program started in the
    background of a non-interactive shell (``./scripts/test &``, nohup) has SIGINT ignored, every child inherits
    that, and Python then installs no KeyboardInterrupt handler: the child would never see the Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def stringpose_cmd(*args: str) -> list[str]:
    """The command line of ``stringpose ARGS`` with this interpreter (no installed script needed)."""
    return [sys.executable, "-m", "stringpose.cli", *args]


class Proc:
    """A child process in its own process group; output goes to a log file kept for failure messages."""

    def __init__(self, args: list[str], log_path: Path, env: dict[str, str] | None = None, cwd: Path | None = None):
        self.args = args
        self.log_path = log_path
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.popen = subprocess.Popen(
            args, stdout=self._log, stderr=subprocess.STDOUT, env=full_env, cwd=cwd, start_new_session=True,
            preexec_fn=default_sigint,
        )  # fmt: skip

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
    """Poll pred until true; on timeout (or when ``proc`` exits first) AssertionError with ``what`` and its log."""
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
def spawn(
    args: list[str], log_dir: Path, name: str, env: dict[str, str] | None = None, cwd: Path | None = None
) -> Iterator[Proc]:
    """Context manager: start ``args`` (e.g. :func:`stringpose_cmd`), its log ``log_dir/<name>.log``; stop it on
    exit."""
    p = Proc(args, log_dir / f"{name}.log", env, cwd)
    try:
        yield p
    finally:
        p.stop()


@dataclass(frozen=True)
class EmulatedRig:
    """A running emulator and core on loopback (see :func:`emulated_rig`)."""

    rig: str
    board_port: int  # the emulated board's UDP port
    emulator_endpoint: str  # the emulator's Zenoh listen endpoint (its commands: stringpose/<rig>/emulator/cmd/*)
    core_endpoint: str  # the core's Zenoh listen endpoint (poses, status, commands)
    homing_offsets_counts: tuple[int, ...]  # the emulator's true offsets, the core homed with them
    emulator: Proc
    core: Proc


@contextlib.contextmanager
def emulated_rig(
    log_dir: Path,
    rig: str,
    *,
    calibration: Path,
    config: Path | None = None,
    emulator_args: Sequence[str] = (),
    log_prefix: str = "",
    timeout_s: float = 60.0,
    cwd: Path | None = None,
) -> Iterator[EmulatedRig]:
    """Start ``stringpose emulator`` (``emulator_args`` added) and ``stringpose core`` (the geometry
    ``calibration``, homed with the emulator's true offsets, as by a perfect homing) on free loopback ports, both
    from the config file ``config`` if given; yield once the core publishes a valid pose; stop both on exit.

    Each wait (the emulator's endpoint, its state, the core's endpoint, the first valid pose) may take up to
    ``timeout_s``; AssertionError (a child's log in it) or TimeoutError when one does not come. Logs:
    ``log_dir/<log_prefix>emulator.log`` and ``...core.log``."""
    from stringpose_client.subscriber import PoseSubscriber

    udp, emu_port, core_port = free_udp_port(), free_tcp_port(), free_tcp_port()
    emu_ep, core_ep = f"tcp/127.0.0.1:{emu_port}", f"tcp/127.0.0.1:{core_port}"
    cfg = ["--config", str(config)] if config is not None else []
    with contextlib.ExitStack() as stack:
        emulator = stack.enter_context(spawn(stringpose_cmd(
            "emulator", *cfg, "--port", str(udp), "--rig", rig, "--zenoh-listen", emu_ep, *emulator_args),
            log_dir, log_prefix + "emulator", cwd=cwd))  # fmt: skip
        wait_until(lambda: tcp_open(emu_port), timeout_s, "the emulator's Zenoh endpoint", emulator)
        offsets = true_homing_offsets(rig, emu_ep, timeout_s)
        core = stack.enter_context(spawn(stringpose_cmd(
            "core", *cfg, "--board-port", str(udp), "--rig", rig, "--zenoh-listen", core_ep, "--zenoh-connect",
            emu_ep, "--calibration", str(calibration), "--homing-offsets", ",".join(map(str, offsets))),
            log_dir, log_prefix + "core", cwd=cwd))  # fmt: skip
        wait_until(lambda: tcp_open(core_port), timeout_s, "the core's Zenoh endpoint", core)
        with PoseSubscriber(rig, [core_ep], stale_after_ms=200) as sub:
            sub.wait_valid(timeout_s)
        yield EmulatedRig(rig, udp, emu_ep, core_ep, tuple(offsets), emulator, core)


def true_homing_offsets(rig: str, endpoint: str, timeout_s: float = 60.0) -> list[int]:
    """The emulator's true homing offsets (counts, from its ``state`` command at ``endpoint``); AssertionError when
    it does not answer within ``timeout_s``."""
    import msgpack

    from stringpose_client.messages import encode_map
    from stringpose_client.session import open_session

    s = open_session("client", [endpoint], [])
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            for r in s.get(f"stringpose/{rig}/emulator/cmd/state", payload=encode_map({}), timeout=2.0):
                if r.ok is not None:
                    return list(msgpack.unpackb(r.ok.payload.to_bytes())["true_homing_offsets_counts"])
            time.sleep(0.1)
    finally:
        s.close()
    raise AssertionError(f"the emulator at {endpoint} did not answer its state command within {timeout_s:g} s")
