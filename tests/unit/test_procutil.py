"""The one stop sequence for child processes (stringpose.procutil): a signal, a grace period, then SIGKILL."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

from stringpose.procutil import stop_process

IGNORE_SIGTERM = (
    "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); time.sleep(60)"
)


def _gone(pid: int, timeout_s: float = 5.0) -> bool:
    """The process has exited (gone, or a zombie nobody has reaped yet)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if Path(f"/proc/{pid}/stat").read_text().split(") ")[-1].startswith("Z"):
                return True
        except (FileNotFoundError, ProcessLookupError):
            return True
        time.sleep(0.02)
    return False


def test_a_child_that_exits_on_sigterm_is_stopped_by_it():
    p = subprocess.Popen(["sleep", "30"], start_new_session=True)
    assert stop_process(p, 5.0) == -signal.SIGTERM


def test_a_child_that_ignores_sigterm_is_killed_after_the_grace_period():
    p = subprocess.Popen([sys.executable, "-c", IGNORE_SIGTERM], stdout=subprocess.PIPE, start_new_session=True)
    assert p.stdout is not None and p.stdout.readline().strip() == b"ready"
    t0 = time.monotonic()
    assert stop_process(p, 0.3) == -signal.SIGKILL
    assert time.monotonic() - t0 >= 0.3
    p.stdout.close()


def test_the_signal_reaches_the_childs_own_children():
    p = subprocess.Popen(["sh", "-c", "sleep 30 & echo $!; wait"], stdout=subprocess.PIPE, start_new_session=True)
    assert p.stdout is not None
    grandchild = int(p.stdout.readline())
    stop_process(p, 5.0)
    p.stdout.close()
    assert _gone(grandchild), f"pid {grandchild} (the child's child) outlived the stop"


def test_an_exited_child_is_left_alone():
    p = subprocess.Popen(["true"], start_new_session=True)
    p.wait(5)
    assert stop_process(p, 5.0) == 0
