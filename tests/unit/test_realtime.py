"""stringpose.realtime: SCHED_FIFO where permitted; a refusal is said (why, how to grant it) and never raises.

The refusal is produced two ways: a stand-in for ``sched_setscheduler`` (the seam) and, where ``setpriv`` exists and
this process may drop CAP_SYS_NICE, a child process without it and with ``ulimit -r 0``.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys

import pytest

from stringpose.config import Settings
from stringpose.core.telemetry import Telemetry
from stringpose.realtime import RealtimeState, make_normal, make_realtime, outcome_lines


def _refuse(*_a):
    raise PermissionError(errno.EPERM, "Operation not permitted")


def test_a_refusal_says_why_and_how_to_grant_it():
    st = make_realtime(50, _setscheduler=_refuse)
    assert not st.granted and st.priority == 0 and st.requested_priority == 50
    (level, line), *_ = outcome_lines("core loop thread", st)
    assert level >= 30  # a warning, never silent
    for needed in ("real-time refused", "normal priority", "CAP_SYS_NICE", "ulimit -r 50", "cap_add", "SYS_NICE",
                   "ulimits", "rtprio"):  # fmt: skip
        assert needed in line, (needed, line)
    assert st.as_status() == {"realtime": False, "realtime_priority": 0, "realtime_reason": st.reason}


def test_configured_off_asks_for_nothing():
    called = []
    st = make_realtime(0, _setscheduler=lambda *a: called.append(a))
    assert not st.granted and not called and "off" in st.reason


def test_granted_where_permitted_and_back_to_normal():
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        pytest.skip("this process may not use SCHED_FIFO")
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    st = make_realtime(10)
    try:
        assert st.granted and st.priority == 10 and st.reason == ""
        assert os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0) == os.SCHED_FIFO
        # a child process starts at normal priority (SCHED_RESET_ON_FORK)
        out = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                             capture_output=True, text=True, check=True).stdout  # fmt: skip
        assert int(out) == os.SCHED_OTHER
    finally:
        make_normal(st)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert st.granted  # the state still says what the run had


def test_a_process_without_the_permission_is_refused_and_says_so():
    setpriv = shutil.which("setpriv")
    if setpriv is None or os.geteuid() != 0:
        pytest.skip("needs setpriv and root to drop CAP_SYS_NICE")
    code = ("import logging,sys; from stringpose.realtime import make_realtime, outcome_lines; "
            "st = make_realtime(50); print(st.granted); [print(l) for _, l in outcome_lines('core', st)]")  # fmt: skip
    r = subprocess.run(["bash", "-c", f'ulimit -r 0; exec {setpriv} --bounding-set -sys_nice --inh-caps -sys_nice '
                        f'"{sys.executable}" -c "{code}"'], capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stderr
    first, line, *_ = r.stdout.splitlines()
    assert first == "False" and "no CAP_SYS_NICE" in line and "rtprio limit 0" in line, r.stdout


def test_the_status_says_realtime():
    tel = Telemetry.__new__(Telemetry)
    tel.realtime = None
    assert tel._realtime_fields()["realtime"] is False  # before the loop runs: not real-time
    tel.realtime = RealtimeState(requested_priority=50, granted=True, priority=50)
    assert tel._realtime_fields() == {"realtime": True, "realtime_priority": 50, "realtime_reason": ""}


def test_real_time_is_the_default_for_the_core_and_the_emulator():
    s = Settings()
    assert s.core.realtime_priority == 50 and s.emulator.realtime_priority == 40  # below the core's
    assert Settings.model_validate({"core": {"realtime_priority": 0}}).core.realtime_priority == 0
