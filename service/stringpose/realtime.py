"""Real-time scheduling for one thread: SCHED_FIFO at a configured priority, memory locked, optional CPU affinity.

The core's tick thread and the emulator's board loop use it (docs/realtime.md); the API, the bridges and the tools
never do. Standard library only, and nothing of stringpose: any layer may use it (pyproject.toml, [tool.importlinter]).

What it does, in order, for the calling thread (Linux: pid 0 in ``sched_setscheduler`` is the calling thread):

1. CPU affinity, when given (a list of CPUs; refused CPUs are said and the thread runs unpinned);
2. ``SCHED_FIFO`` at ``priority`` with ``SCHED_RESET_ON_FORK`` (a child process starts at normal priority). Permitted
   to root, to a process with CAP_SYS_NICE, or up to the soft ``RLIMIT_RTPRIO`` (``ulimit -r``). An rtprio limit
   below the priority asked for is used as it is (one log line says so);
3. the memory locked (``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``: pages are locked as they are touched,
   so a page fault never waits on the disk), only where the memlock limit allows it (root, CAP_IPC_LOCK or an
   unlimited ``ulimit -l``) -- a locked process past a finite limit would fail its allocations.

Where real-time is refused the thread runs at normal priority and :class:`RealtimeState` says why, with how to grant
it (``reason``); the caller logs ``refusal_line()`` once and publishes ``granted``. Nothing here spins or changes the
kernel's RT throttling (``/proc/sys/kernel/sched_rt_runtime_us``: by default real-time threads get at most 95 % of
each second, so a runaway one cannot freeze the host); the threads that use it sleep on a timer or a socket between
ticks.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import logging
import os
import resource
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23

GRANT_HINT = (
    "grant it with CAP_SYS_NICE (run as root, `setcap cap_sys_nice+ep` on the interpreter, systemd "
    "AmbientCapabilities=CAP_SYS_NICE) or an rtprio limit (`ulimit -r {prio}`, limits.conf `rtprio {prio}`, systemd "
    "LimitRTPRIO={prio}); in docker compose: `cap_add: [SYS_NICE]` and `ulimits: {{rtprio: {prio}}}` "
    "(docs/realtime.md)"
)


@dataclass
class RealtimeState:
    """What :func:`make_realtime` obtained for the calling thread."""

    requested_priority: int = 0  # 0: real-time not asked for (configured off)
    granted: bool = False  # the thread runs SCHED_FIFO
    priority: int = 0  # the SCHED_FIFO priority it runs at (0 when not granted)
    memory_locked: bool = False
    cpus: list[int] = field(default_factory=list)  # the thread's CPUs after pinning ([] = not pinned)
    reason: str = ""  # why not granted (or what was reduced), with how to grant it; "" when fully granted
    notes: list[str] = field(default_factory=list)  # what else happened (affinity refused, memory not locked)

    def refusal_line(self, who: str) -> str:
        """The one log line for a refusal: what runs instead, why, and how to grant it."""
        return (
            f"{who}: real-time refused, running at normal priority -- {self.reason}; on a loaded host its ticks will "
            "be late and its samples held or timed out"
        )

    def as_status(self) -> dict[str, object]:
        return {"realtime": self.granted, "realtime_priority": self.priority, "realtime_reason": self.reason}


def _cap_effective(cap: int) -> bool:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> cap & 1)
    except (OSError, ValueError):
        pass
    return False


def rtprio_limit() -> int:
    """The soft RLIMIT_RTPRIO (the highest SCHED_FIFO priority an unprivileged process may take); 99 if unlimited."""
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return 99 if soft == resource.RLIM_INFINITY else int(soft)


def _why_refused(priority: int, exc: OSError) -> str:
    lim = rtprio_limit()
    cap = "CAP_SYS_NICE present" if _cap_effective(CAP_SYS_NICE) else "no CAP_SYS_NICE"
    what = f"SCHED_FIFO {priority} not permitted ({exc.strerror or exc}; {cap}, rtprio limit {lim})"
    if exc.errno == errno.EPERM and _cap_effective(CAP_SYS_NICE):
        # capable but still refused: a cgroup without an RT budget (cgroup v1 cpu.rt_runtime_us = 0, e.g. docker)
        what += "; the cgroup may have no real-time budget (cpu.rt_runtime_us; docker: --cpu-rt-runtime)"
    return f"{what}; {GRANT_HINT.format(prio=priority)}"


def _lock_memory() -> tuple[bool, str]:
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if not (os.geteuid() == 0 or _cap_effective(CAP_IPC_LOCK) or soft == resource.RLIM_INFINITY):
        return False, f"memory not locked (memlock limit {soft} bytes; unlimited `ulimit -l` or CAP_IPC_LOCK locks it)"
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) != 0:
            e = ctypes.get_errno()
            return False, f"memory not locked (mlockall: {os.strerror(e)})"
    except (OSError, AttributeError) as exc:
        return False, f"memory not locked ({exc})"
    return True, ""


def make_realtime(priority: int | None, cpus: list[int] | None = None, *, _setscheduler=None) -> RealtimeState:
    """Make the calling thread real-time as far as the host permits (see the module docstring); never raises for
    a refusal. ``priority`` None or 0: only the affinity. ``_setscheduler``: a test's stand-in for
    ``os.sched_setscheduler`` (to refuse without dropping the process's privileges)."""
    setsched = _setscheduler or os.sched_setscheduler
    st = RealtimeState(requested_priority=int(priority or 0))
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
            st.cpus = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError) as exc:
            st.notes.append(f"CPU affinity {sorted(cpus)} not applied ({exc}); running unpinned")
    if not st.requested_priority:
        st.reason = "real-time is configured off (realtime_priority 0)"
        return st
    prio = st.requested_priority
    policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    try:
        setsched(0, policy, os.sched_param(prio))
    except OSError as exc:
        lim = rtprio_limit()
        if exc.errno == errno.EPERM and 0 < lim < prio:
            try:
                setsched(0, policy, os.sched_param(lim))
            except OSError as exc2:
                st.reason = _why_refused(prio, exc2)
                return st
            st.notes.append(f"SCHED_FIFO {prio} above the rtprio limit {lim}: running SCHED_FIFO {lim}")
            prio = lim
        else:
            st.reason = _why_refused(prio, exc)
            return st
    st.granted, st.priority = True, prio
    st.memory_locked, note = _lock_memory()
    if note:
        st.notes.append(note)
    return st


def make_normal(state: RealtimeState) -> None:
    """Back to normal scheduling for the calling thread (after a run that took real-time in a longer-lived process,
    e.g. a test's); the memory stays locked until the process ends. ``state`` keeps saying what the run had."""
    if state.granted:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def rt_throttling() -> str:
    """The kernel's real-time throttling, for the log ('95 % of each 1 s' or 'off')."""
    try:
        with open("/proc/sys/kernel/sched_rt_runtime_us") as f:
            runtime = int(f.read())
        with open("/proc/sys/kernel/sched_rt_period_us") as f:
            period = int(f.read())
    except (OSError, ValueError):
        return "unknown"
    if runtime < 0:
        return "off (sched_rt_runtime_us = -1: a runaway real-time thread could freeze the host)"
    return f"{100.0 * runtime / period:.0f} % of each {period / 1e6:g} s"


def outcome_lines(who: str, st: RealtimeState) -> list[tuple[int, str]]:
    """(logging level, line): what was granted, or the one refusal line (a warning); the notes as warnings."""
    if st.granted:
        lines = [
            (
                logging.INFO,
                f"{who}: real-time SCHED_FIFO {st.priority}"
                f"{', memory locked' if st.memory_locked else ''}"
                f"{f', CPUs {st.cpus}' if st.cpus else ''} (kernel RT throttling: {rt_throttling()})",
            )
        ]
    elif st.requested_priority:
        lines = [(logging.WARNING, st.refusal_line(who))]
    else:
        lines = [(logging.INFO, f"{who}: real-time configured off; normal priority")]
    return lines + [(logging.WARNING, f"{who}: {n}") for n in st.notes]


def log_outcome(log: logging.Logger, who: str, st: RealtimeState) -> None:
    for level, line in outcome_lines(who, st):
        log.log(level, "%s", line)
