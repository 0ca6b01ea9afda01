"""The emulated rig beside CPU hogs (issue 25): what a loaded host does to the pose stream, with and without real-time.

``LoadedRig`` starts ``stringpose emulator`` (walking subject) and ``stringpose core`` (calibrated with the
emulator's true geometry, homed with its true offsets) on free loopback ports, as shipped: real-time where the host
permits. ``core_rt="refused"`` starts the core without the permission (CAP_SYS_NICE dropped from its bounding and
inheritable sets with ``setpriv``, ``ulimit -r 0``), which is what a host that does not grant it gives; ``"off"``
configures it off (``core.realtime_priority: 0``) where ``setpriv`` cannot drop it. ``measure(seconds)`` records every
sample an independent subscriber (this process) receives and the emulator's truth, then judges them
(tests/support/faultkit.py): received and valid fractions of the ticks in the window, and the VALID samples
further than 0.5 mm / 0.2 deg from the truth.

The emulator runs as shipped: its board loop SCHED_FIFO 40 where permitted (``emulator.realtime_priority``): it
stands in for hardware, which a loaded host does not starve (issue 25's table measured the same way).

``record(seconds)`` judges instead the core's own record of the window (its pose history read back once the hogs
have ended: every tick counted, whatever this process received; tests/support/core_record.py), for
bench/redundant_rig.py; ``observer_realtime()`` lets the observer itself run SCHED_FIFO below the emulator, so the
truth reaches it on time; ``process_cpu_s(pid)`` a process's CPU time.

``CpuHogs(n, max_s)``: n processes spinning at normal priority, each ending by itself after ``max_s`` and killed
(by its pid) when the block ends, however it ends. Used by tests/integration/test_loaded_host.py and
bench/loaded_host.py.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import yaml

from stringpose.config import PUBLISHED_CALIBRATION_FILE, load_geometry
from stringpose_client.messages import Keys, Status, decode_status, encode_map
from stringpose_client.subscriber import PoseSubscriber
from tests.support.core_record import Window, fetch_history
from tests.support.faultkit import SampleRecorder, TruthRecorder, check_against_truth, inconsistent_validity
from tests.support.processes import PYTHON, free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

_RIG_COUNT = [0]  # each LoadedRig its own rig id (its own Zenoh keys), so nothing of an earlier one is taken for it
HOG = "import time\nend = time.monotonic() + {max_s}\nwhile time.monotonic() < end:\n    pass\n"


class CpuHogs:
    """``n`` CPU-bound processes at normal priority for at most ``max_s`` (each stops by itself then); ended at exit."""

    def __init__(self, n: int, max_s: float) -> None:
        self.n, self.max_s = n, max_s
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> CpuHogs:
        for _ in range(self.n):
            self.procs.append(subprocess.Popen([sys.executable, "-c", HOG.format(max_s=self.max_s)],
                                               start_new_session=True))  # fmt: skip
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGKILL)
        for p in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(5)
        self.procs.clear()


def refused_prefix() -> list[str] | None:
    """A command prefix that starts a process without permission for SCHED_FIFO, or None where this host cannot."""
    setpriv = shutil.which("setpriv")
    if setpriv is None or os.geteuid() != 0:
        return None if _may_fifo() else []  # an unprivileged runner is refused anyway
    return ["bash", "-c", 'ulimit -r 0 && exec "$@"', "refused", setpriv, "--bounding-set", "-sys_nice",
            "--inh-caps", "-sys_nice", "--"]  # fmt: skip


def observer_realtime(priority: int = 30) -> str:
    """Make the calling thread (and every thread it starts from now on: call it before a Zenoh session opens)
    SCHED_FIFO ``priority``, below the emulator's board loop, so an observer beside CPU hogs still receives what it
    watches; children start at normal priority (SCHED_RESET_ON_FORK). Returns what was granted, or why not."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return f"normal priority (SCHED_FIFO {priority} refused: {exc})"
    return f"SCHED_FIFO {priority}"


def process_cpu_s(pid: int) -> float:
    """CPU time (user + system, s) of process ``pid`` and its threads so far (/proc; 0.0 where unreadable)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _may_fifo() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except OSError:
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@dataclass
class Measurement:
    seconds: float
    hogs: int
    ticks: int  # the ticks in the window (seq span)
    received: int
    valid: int
    realtime: bool | None  # the core's status
    realtime_reason: str
    truth: dict  # faultkit TruthCheck.summary()
    violations: list = field(default_factory=list)  # VALID samples off the truth: (seq, mm, deg, flags)
    inconsistent: list = field(default_factory=list)  # valid disagreeing with the flags (must be empty)
    load_1min: float = 0.0

    @property
    def received_fraction(self) -> float:
        return self.received / self.ticks if self.ticks else 0.0

    @property
    def valid_fraction(self) -> float:
        return self.valid / self.ticks if self.ticks else 0.0

    def as_dict(self) -> dict:
        return {"seconds": self.seconds, "hogs": self.hogs, "ticks": self.ticks, "received": self.received_fraction,
                "valid": self.valid_fraction, "realtime": self.realtime, "realtime_reason": self.realtime_reason,
                "violations": len(self.violations), "inconsistent": len(self.inconsistent), "truth": self.truth,
                "load_1min": self.load_1min}  # fmt: skip


class LoadedRig:
    """Emulator + core as shipped (see the module docstring); ``core_rt``: "default", "refused" or "off"."""

    def __init__(self, tmp: Path, core_rt: str = "default", geometry: Path | None = None,
                 history_samples: int | None = None) -> None:  # fmt: skip
        self.tmp = Path(tmp)
        self.core_rt = core_rt  # "off+refused": configured off and refused the permission as well
        self.history_samples = history_samples  # the core's pose history (core.pose_history_samples) if given
        # the rig's (true and calibrated) geometry; six strings (Table 2) by default, or a 7- or 8-string file
        self.geometry = Path(geometry or PUBLISHED_CALIBRATION_FILE)
        self.stack = contextlib.ExitStack()
        self.status: Status | None = None

    def __enter__(self) -> LoadedRig:
        try:
            self._start()
        except BaseException:
            self.stack.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.stack.close()

    def _start(self) -> None:
        udp, ep = free_udp_port(), f"tcp/127.0.0.1:{free_tcp_port()}"
        _RIG_COUNT[0] += 1
        self.rig_id = rig = f"load{os.getpid()}x{_RIG_COUNT[0]}"
        self.keys = keys = Keys(rig)
        core_cfg: dict = {}
        prefix: list[str] = []
        modes = set(self.core_rt.split("+"))
        if self.history_samples is not None:
            core_cfg["pose_history_samples"] = int(self.history_samples)
        if "off" in modes:
            core_cfg["realtime_priority"] = 0
        if "refused" in modes:
            p = refused_prefix()
            if p is None:
                raise RuntimeError("this host cannot start a process without SCHED_FIFO permission; use core_rt='off'")
            prefix = p
        name = self.core_rt.replace("+", "-")
        cfg = self.tmp / f"core-{name}.yaml"
        n = load_geometry(self.geometry).n_legs
        first_index = (12.0, 13.5, 11.25, 14.0, 12.75, 13.0, 12.5, 13.25)[:n]
        cfg.write_text(yaml.safe_dump({
            "rig": {"id": rig, "designed_geometry": str(self.geometry),
                    "encoder": {"first_index_mm": list(first_index)}},
            "board": {"port": udp, "channels": list(range(1, n + 1)), "directions": [1] * n},
            "emulator": {"true_geometry": str(self.geometry)}, "zenoh": {"listen": [ep]}, "core": core_cfg,
        }))  # fmt: skip
        core_cmd = stringpose_cmd("core", "--config", str(cfg), "--calibration", str(self.geometry),
                                  "--calibration-id", "truth")  # fmt: skip
        if prefix and prefix[0] == "bash":
            core_cmd = [*prefix, *core_cmd]
        self.core = self.stack.enter_context(spawn(core_cmd, self.tmp, f"core-{name}"))
        self.emulator = self.stack.enter_context(spawn(stringpose_cmd(
            "emulator", "--config", str(cfg), "--port", str(udp), "--rig", rig, "--zenoh-connect", ep,
            "--motion", "walk", "--seed", "5"),
            self.tmp, f"emulator-{name}"))  # fmt: skip
        self.samples = SampleRecorder()
        self.sub = PoseSubscriber(rig, [ep], on_sample=self.samples, stale_after_ms=50, open_timeout_s=60)
        self.stack.callback(self.sub.close)
        self.truth = TruthRecorder(self.sub.session, keys.emulator_truth)
        self.stack.callback(self.truth.close)
        st_sub = self.sub.session.declare_subscriber(keys.status, self._on_status)
        self.stack.callback(st_sub.undeclare)
        wait_until(lambda: self.status is not None and self.status.board_link == "ok", 120, "board identified",
                   self.core)  # fmt: skip
        wait_until(self._emulator_up, 60, "the emulator on Zenoh", self.emulator)
        offsets = self.call(f"{keys.emulator_cmd}/state")["true_homing_offsets_counts"]
        for _ in range(5):  # idempotent; a starved loop may not get to it in time (the API's link retries it too)
            r = self.call(keys.cmd_homing, {"action": "set_offsets", "offsets_counts": offsets})
            if r["ok"] or "did not apply the command within" not in str(r.get("error")):
                break
        assert r["ok"] and r["homed"], (self.core_rt, r)
        wait_until(lambda: (s := self.sub.latest()) is not None and s.valid, 30, "a valid sample", self.core)

    def _on_status(self, sample) -> None:
        with contextlib.suppress(Exception):
            self.status = decode_status(sample.payload.to_bytes())

    def _emulator_up(self) -> bool:
        replies = list(self.sub.session.get(f"{self.keys.emulator_cmd}/state", payload=encode_map({}), timeout=1.0))
        return any(r.ok is not None for r in replies)

    def call(self, key: str, payload: dict | None = None, timeout_s: float = 10.0) -> dict:
        for _ in range(3):  # a loaded host: a query may time out (as the API's link, this retries idempotent ones)
            replies = list(self.sub.session.get(key, payload=encode_map(payload or {}), timeout=timeout_s))
            oks = [r.ok for r in replies if r.ok is not None]
            if oks:
                return msgpack.unpackb(oks[0].payload.to_bytes())
        raise AssertionError(f"no reply from {key}")

    def measure(self, seconds: float, hogs: int = 0, dump: Path | None = None) -> Measurement:
        """Record ``seconds`` of samples and truth (beside ``hogs`` CPU hogs started 1 s before) and judge them."""
        with CpuHogs(hogs, seconds + 10.0):
            if hogs:
                time.sleep(1.0)
            self.samples.take()
            self.truth.take()
            self.samples.active = self.truth.active = True
            time.sleep(seconds)
            self.samples.active = self.truth.active = False
            load = os.getloadavg()[0]
        samples = self.samples.take()
        truth = self.truth.take()
        seqs = sorted({s.seq for s in samples})
        ticks = seqs[-1] - seqs[0] + 1 if seqs else 0
        check = check_against_truth(samples, truth)
        if check.violations and dump is not None:  # the evidence: every sample and the truth, for analysis
            with Path(dump).open("w") as f:
                f.write(json.dumps({"violations": check.violations[:200], "summary": check.summary()}) + "\n")
                for s in samples:
                    f.write(
                        json.dumps(
                            [
                                s.seq,
                                s.t_mono_ns,
                                s.board_ticks,
                                s.flags,
                                s.valid,
                                s.pos_mm,
                                s.euler_zyx_rad,
                                s.lengths_mm,
                            ]
                        )
                        + "\n"
                    )
                for t_ns, pose in zip(truth.t.tolist(), truth.pose.tolist(), strict=True):
                    f.write(json.dumps(["T", t_ns, pose]) + "\n")
        st = self.status
        return Measurement(seconds=seconds, hogs=hogs, ticks=ticks, received=len(seqs),
                           valid=sum(1 for s in samples if s.valid), realtime=None if st is None else st.realtime,
                           realtime_reason="" if st is None else st.realtime_reason, truth=check.summary(),
                           violations=check.violations, inconsistent=inconsistent_validity(samples),
                           load_1min=load)  # fmt: skip

    def record(self, seconds: float, hogs: int = 0, during: Callable[[], None] | None = None) -> Window:
        """``seconds`` of ticks (beside ``hogs`` CPU hogs started 1 s before; ``during()`` runs the window instead
        of a sleep when given) as the core recorded them: the window's seqs read back from its pose history once
        the hogs have ended (tests/support/core_record.py; give the rig ``history_samples`` for the window), with
        the emulator's truth this process received meanwhile."""
        with CpuHogs(hogs, seconds + 10.0):
            if hogs:
                time.sleep(1.0)
            self.samples.take()
            self.truth.take()
            first = self.sub.latest().seq + 1
            self.samples.active = self.truth.active = True
            cpu0, core0 = sum(os.times()[:2]), process_cpu_s(self.core.pid)
            during() if during is not None else time.sleep(seconds)
            cpu, core_cpu = sum(os.times()[:2]) - cpu0, process_cpu_s(self.core.pid) - core0
            self.samples.active = self.truth.active = False
            last = self.sub.latest().seq
            load = os.getloadavg()[0]
        live = {s.seq for s in self.samples.take() if first <= s.seq <= last}
        rec = fetch_history(self.sub.session, self.keys.pose_history, first, last)
        st = self.status
        return Window(seconds, hogs, rec, self.truth.take(), len(live), load, cpu, None if st is None else st.realtime,
                      core_cpu)  # fmt: skip


__all__ = ["PYTHON", "CpuHogs", "LoadedRig", "Measurement", "observer_realtime", "refused_prefix"]
