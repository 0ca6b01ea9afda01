"""An in-process stand-in for the core + emulator, behind the CoreLink interface the API uses.

It models what the API relies on: board counts from a RigModel (truth = paper Table 2) relative to a power-up
pose, index latches that a homing gesture sets, the core's homing/offsets/activation commands, pose samples
whose lengths_mm are raw homed readings, and the emulated UR3 (virtual time: moves complete instantly).
Used to unit-test the jobs' logic fast; the integration tests run the real processes.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any

import numpy as np

from stringpose.api.errors import CoreRefused, CoreUnavailable, JobFailed
from stringpose.config import published_calibration
from stringpose.emulator.robot import EmulatedUR3
from stringpose.rig.model import RigModel
from stringpose_client.messages import Flags, Keys, PoseSample, Status


class FakeRig:
    def __init__(self, seed: int = 3, noise_mm: float = 0.002, latches: bool = True) -> None:
        self.model = RigModel(published_calibration(), noise_mm=noise_mm, seed=seed)
        self.robot = EmulatedUR3(seed=seed)
        self.t_s = 0.0
        self.model.power_on(np.array([1.0, -2.0, 0.5, 0.01, 0.0, -0.02]))  # board powered up off nominal
        self.robot.move_to([1.0, -2.0, 0.5, 0.01, 0.0, -0.02], 0.0)
        self.t_s = 5.0
        self.offsets: np.ndarray | None = None
        self.homing_mode = False
        self.calibration = "designed"
        self.latch_counter = np.zeros(6, dtype=np.int64)
        self.latched = np.zeros(6, dtype=np.int64)
        self.latches = latches
        self.seq = 0
        self.gesture_legs = list(range(6))  # which strings pass their index in a gesture
        self.board_id = 5

    # ---- truth
    def pose(self) -> np.ndarray:
        return np.asarray(self.robot.actual_pose_at(self.t_s), dtype=float)

    def board_counts(self, noisy: bool = True) -> np.ndarray:
        abs_c = self.model.abs_counts_from_raw_mm(self.model.true_raw_lengths_mm(self.pose()), noisy)
        return self.model.board_counts_from_abs(abs_c)

    def gesture(self) -> None:
        first = self.model.encoder.index_counts_abs()[:, 0]
        for i in self.gesture_legs:
            self.latch_counter[i] = (self.latch_counter[i] + 2) % 256
            self.latched[i] = first[i] - self.model.power_on_abs_counts[i]

    def power_cycle(self) -> None:
        self.model.power_on(self.pose())
        self.latch_counter[:] = 0
        self.latched[:] = 0

    def sample(self) -> PoseSample:
        self.seq += 1
        valid = self.offsets is not None and not self.homing_mode
        lengths = [0.0] * 6
        if self.offsets is not None:
            lengths = ((self.board_counts() + self.offsets + 0.5) / 60.0).tolist()
        flags = 0 if valid else int(Flags.NOT_HOMED)
        return PoseSample(
            seq=self.seq, t_ns=0, t_mono_ns=0, board_ticks=0, pos_mm=[0.0] * 3, quat_wxyz=[1.0, 0, 0, 0],
            euler_zyx_rad=[0.0] * 3, lengths_mm=lengths, residual_mm=0.0, iterations=1, valid=valid,
            flags=flags, calibration=self.calibration,
        )  # fmt: skip


class FakeLink:
    """Implements the parts of api.link.CoreLink that RigService and the routers use."""

    def __init__(self, rig: FakeRig, rig_id: str = "rig1", emulator: bool = True) -> None:
        self.rig = rig
        self.keys = Keys(rig_id)
        self.rig_id = rig_id
        self.connect = ["tcp/127.0.0.1:0"]
        self.core_alive = False
        self.core_epoch = 0
        self.core_changed = asyncio.Event()
        self.on_core_up: list = []
        self.on_core_down: list = []
        self.commands_sent = 0
        self.command_failures = 0
        self.emulator = emulator
        self.log: list[tuple[str, dict]] = []
        self.fail_after_collects: int | None = None  # simulate a core restart after this many collects
        self.collects = 0

    # ---- lifecycle
    async def open(self) -> None:
        self.core_changed = asyncio.Event()
        self.core_up()

    async def close(self) -> None:
        pass

    def _fire(self) -> None:
        ev, self.core_changed = self.core_changed, asyncio.Event()
        ev.set()

    def core_up(self) -> None:
        self.core_alive = True
        self.core_epoch += 1
        self._fire()
        for cb in self.on_core_up:
            r = cb(self.core_epoch)
            if asyncio.iscoroutine(r):
                asyncio.get_running_loop().create_task(r)

    def core_down(self) -> None:
        """The core process died: its state (offsets, homing mode, calibration) is gone."""
        self.core_alive = False
        self.rig.offsets = None
        self.rig.homing_mode = False
        self.rig.calibration = "designed"
        self._fire()

    # ---- state
    @property
    def status(self) -> Status | None:
        if not self.core_alive:
            return None
        r = self.rig
        return Status(
            t_ns=0, seq=r.seq, rate_hz=1000.0, target_rate_hz=1000.0, lateness_p50_us=10.0, lateness_p99_us=40.0,
            lateness_max_us=90.0, missed_ticks=0, late_ticks=0, board_timeouts=0, board_errors=0, fk_failures=0,
            valid_fraction=1.0, homed=r.offsets is not None, homing_mode=r.homing_mode, calibration=r.calibration,
            board_link="ok", board_info={"board_id": r.board_id},
        )  # fmt: skip

    @property
    def pose(self) -> PoseSample | None:
        return self.rig.sample() if self.core_alive else None

    def snapshot(self) -> dict[str, Any]:
        return {
            "core_alive": self.core_alive, "core_epoch": self.core_epoch, "status": self.status,
            "status_age_s": 0.1 if self.core_alive else None, "pose": self.rig.sample() if self.core_alive else None,
            "pose_age_s": 0.001, "pose_count": self.rig.seq, "status_count": 1,
        }  # fmt: skip

    # ---- commands
    async def query(self, key: str, payload: dict | None = None, timeout_s: float | None = None) -> dict:
        payload = payload or {}
        self.commands_sent += 1
        self.log.append((key, payload))
        await asyncio.sleep(0)
        if key.startswith(self.keys.emulator_cmd + "/"):
            if not self.emulator:
                raise CoreUnavailable(f"no answer from {key}")
            return self._emulator(key.rsplit("/", 1)[1], payload)
        if not self.core_alive:
            self.command_failures += 1
            raise CoreUnavailable(f"no answer from {key} within 1 s")
        verb = key.rsplit("/", 1)[1]
        try:
            return self._core(verb, payload)
        except ValueError as exc:
            self.command_failures += 1
            raise CoreRefused(f"{key} refused: {exc}") from None

    async def core_command(self, verb: str, payload: dict | None = None, timeout_s: float | None = None) -> dict:
        return await self.query(f"{self.keys.cmd}/{verb}", payload, timeout_s)

    def _core(self, verb: str, m: dict) -> dict:
        r = self.rig
        if verb == "homing":
            a = m["action"]
            if a == "enter":
                r.homing_mode = True
            elif a == "leave":
                r.homing_mode = False
            elif a == "clear":
                r.offsets = None
            elif a == "set_offsets":
                off = np.asarray(m["offsets_counts"], dtype=np.int64)
                readings = (r.board_counts(False) + off + 0.5) / 60.0
                if np.any(readings < 0) or np.any(readings > 200):
                    raise ValueError(f"offsets put a reading outside 0..200 mm: {readings.tolist()}")
                r.offsets = off
            return {"ok": True, "homed": r.offsets is not None, "homing_mode": r.homing_mode}
        if verb == "counters":
            counts = r.board_counts(False)
            out = {
                "ok": True, "counts": counts.tolist(), "index_live": [False] * 6, "homed": r.offsets is not None,
                "homing_mode": r.homing_mode, "offsets_counts": None if r.offsets is None else r.offsets.tolist(),
                "board_info": {"hardware": 0x44514C41, "firmware": 9, "board_id": r.board_id},
            }  # fmt: skip
            if r.latches:
                out["latch_counter"] = r.latch_counter.tolist()
                out["latched_counts"] = r.latched.tolist()
            return out
        if verb == "activate_calibration":
            if m["id"] != "designed" and "geometry" not in m:
                raise ValueError("geometry missing")
            prev, r.calibration = r.calibration, m["id"]
            return {"ok": True, "id": m["id"], "previous": prev}
        raise ValueError(f"unknown verb {verb}")

    def _emulator(self, verb: str, m: dict) -> dict:
        r = self.rig
        if verb == "move":
            d = r.robot.move_to(m["pose"], r.t_s, m.get("speed_mm_s"))
            r.t_s += d + 1e-3  # virtual time: the move is over
            return {"ok": True, "settle_s": 0.0}
        if verb == "robot_pose":
            return {"ok": True, "pose_robot_frame": list(r.robot.reported_pose_robot_frame(r.t_s)), "settled": True}
        if verb == "gesture":
            r.gesture()
            return {"ok": True, "duration_s": 0.0}
        if verb == "state":  # the part of the emulator's state the tests read: the true helmet pose
            return {"ok": True, "truth": {"pose": r.pose().tolist()}}
        raise ValueError(verb)

    # ---- samples
    async def collect(self, n: int, timeout_s: float, reject_flags: int | None = None) -> list[PoseSample]:
        self.collects += 1
        if self.fail_after_collects is not None and self.collects > self.fail_after_collects:
            self.fail_after_collects = None
            self.core_down()
            await asyncio.sleep(10)  # never returns in time: the guard sees the liveliness change
        out = []
        while len(out) < n:
            s = self.rig.sample()
            if (not s.valid) if reject_flags is None else (s.flags & reject_flags):
                raise TimeoutError(f"got 0 of {n} valid pose samples (flags {s.flags})")
            out.append(s)
        await asyncio.sleep(0)
        return out


def offsets_truth(rig: FakeRig) -> list[int]:
    return rig.model.true_homing_offsets_counts().tolist()


def approx_deg(x: float) -> float:
    return math.degrees(x)


class LinkEmulatorPositioner:
    """The emulator's UR3 commands sent through a (fake) link's query(), for the in-process tests."""

    name = "emulated"

    def __init__(self, link, settle_timeout_s: float = 30.0, poll_s: float = 0.01) -> None:
        self.link = link
        self.settle_timeout_s = settle_timeout_s
        self.poll_s = poll_s

    async def _cmd(self, verb: str, payload: dict[str, Any] | None = None) -> dict[str, Any]:
        return await self.link.query(f"{self.link.keys.emulator_cmd}/{verb}", payload or {})

    async def move_to_ring(self, pose_ring: np.ndarray, speed_mm_s: float | None = None) -> None:
        payload: dict[str, Any] = {"pose": [float(v) for v in np.asarray(pose_ring, dtype=float)]}
        if speed_mm_s is not None:
            payload["speed_mm_s"] = float(speed_mm_s)
        reply = await self._cmd("move", payload)
        wait = reply.get("settle_s", reply.get("duration_s"))
        if isinstance(wait, int | float) and 0 < wait < self.settle_timeout_s:
            await asyncio.sleep(float(wait))
        deadline = time.monotonic() + self.settle_timeout_s
        while True:
            r = await self._cmd("robot_pose")
            if r.get("settled", True):
                return
            if time.monotonic() > deadline:
                raise JobFailed(f"the emulated robot did not settle within {self.settle_timeout_s:g} s of a move")
            await asyncio.sleep(self.poll_s)

    async def go_nominal(self) -> None:
        await self.move_to_ring(np.zeros(6))

    async def robot_pose(self) -> np.ndarray:
        r = await self._cmd("robot_pose")
        p = np.asarray(r.get("pose_robot_frame"), dtype=float)
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            raise JobFailed(f"the emulated robot reported an unusable pose {r.get('pose_robot_frame')!r}")
        return p

    async def homing_gesture(self) -> bool:
        await self._cmd("gesture", {"kind": "homing"})
        return True

    async def true_pose_ring_frame(self) -> np.ndarray:
        """The twin's true pose (as EmulatedPositioner: the emulator's state)."""
        return np.asarray((await self._cmd("state"))["truth"]["pose"], dtype=float)
