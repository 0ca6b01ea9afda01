"""Stopping a child process: a signal, a grace period, then SIGKILL.

The one stop sequence of everything that starts stringpose processes: ``stringpose run`` (its children),
``stringpose demo`` (its ``stringpose run``), the benches and the integration tests. Standard library only, and
nothing of stringpose: any layer may use it (pyproject.toml, [tool.importlinter]).
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess


def send_signal(p: subprocess.Popen, sig: int, *, group: bool = True) -> None:
    """``sig`` to ``p``'s process group (``group``: ``p`` was started with ``start_new_session=True``, so it leads
    one, and its own children get the signal too), else to ``p`` alone; nothing when it is gone already."""
    with contextlib.suppress(ProcessLookupError):
        if group:
            os.killpg(p.pid, sig)
        else:
            os.kill(p.pid, sig)


def wait_or_kill(p: subprocess.Popen, timeout_s: float, *, group: bool = True, kill_timeout_s: float = 5.0) -> int:
    """Wait up to ``timeout_s`` for ``p`` to exit; then SIGKILL (its group, see :func:`send_signal`) and wait up to
    ``kill_timeout_s`` more. Returns its exit code (raises ``subprocess.TimeoutExpired`` if even that wait ends)."""
    try:
        return p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        send_signal(p, signal.SIGKILL, group=group)
        return p.wait(kill_timeout_s)


def stop_process(
    p: subprocess.Popen,
    timeout_s: float,
    *,
    sig: int = signal.SIGTERM,
    group: bool = True,
    signal_group: bool | None = None,
    kill_timeout_s: float = 5.0,
) -> int | None:
    """Stop ``p`` unless it has exited: ``sig`` (SIGTERM), up to ``timeout_s`` to exit, then SIGKILL and up to
    ``kill_timeout_s``. Returns its exit code.

    ``group``: where the signals go (see :func:`send_signal`); ``signal_group``: where ``sig`` goes when that differs
    (``stringpose demo`` interrupts ``stringpose run`` alone, which stops its own children in order, and SIGKILLs
    the group only when it does not exit).
    """
    if p.poll() is None:
        send_signal(p, sig, group=group if signal_group is None else signal_group)
        wait_or_kill(p, timeout_s, group=group, kill_timeout_s=kill_timeout_s)
    return p.returncode
