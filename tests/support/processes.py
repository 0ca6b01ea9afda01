"""Starting real stringpose processes on loopback for integration tests, and cleaning them up.

The helpers are the service's own (``stringpose/loopback.py``, which the benches use too); here they run from the
repository's root, as the tests expect."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from pathlib import Path

from stringpose.loopback import (
    Proc,
    default_sigint,
    free_port,
    free_tcp_port,
    free_udp_port,
    stringpose_cmd,
    tcp_open,
    wait_until,
)
from stringpose.loopback import spawn as _spawn

__all__ = [  # the tests' names for them
    "PYTHON", "REPO", "Proc", "default_sigint", "emulator_command", "free_port", "free_tcp_port", "free_udp_port",
    "spawn", "stringpose_cmd", "tcp_open", "wait_until",
]  # fmt: skip

REPO = Path(__file__).resolve().parents[2]
PYTHON = sys.executable


@contextlib.contextmanager
def spawn(args: list[str], log_dir: Path, name: str, env: dict[str, str] | None = None) -> Iterator[Proc]:
    """Context manager: start ``args`` (a list; use ``[PYTHON, '-m', 'stringpose.cli', ...]``) in the repository's
    root, stop it on exit."""
    with _spawn(args, log_dir, name, env, cwd=REPO) as p:
        yield p


def emulator_command(rig: str, endpoint: str, verb: str, payload: dict | None = None) -> dict:
    """One command to a running ``stringpose emulator`` over Zenoh (a client session to ``endpoint``) -> its reply."""
    from stringpose.positioner.emulated import EmulatorCommands

    c = EmulatorCommands(rig, connect=[endpoint], mode="client")
    try:
        return c.call(verb, payload or {})
    finally:
        c.close()
