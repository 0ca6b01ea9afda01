"""The emulator's UR3 as a Positioner, over Zenoh (``stringpose/<rig>/emulator/cmd/...``).

    pos = EmulatedPositioner("rig1", connect=["tcp/127.0.0.1:7447"])
    await pos.connect()
    T_R_B = await pos.register_at_nominal()        # the paper's registration
    await pos.move_to(np.array([5, 0, 0, 0, 0, 0.02]))
    await pos.wait_settled()
    x_r = await pos.read_pose_ring_frame()          # robot-reported pose in the ring frame (X^r)
    await pos.close()

Also offers the URPositioner-style calls (``move_to_ring`` = move and wait, ``robot_pose``, ``go_nominal``,
``stop``, ``homing_gesture``) so either robot can stand in for the other. Zenoh queries block, so they run
on a worker thread; the session is opened with ``stringpose_client.session.open_session`` unless one is given.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from typing import Any

import msgpack
import numpy as np

from stringpose_client.messages import Keys

from ..kinematics.pose import transform_from_pose
from .base import Positioner  # noqa: F401  (re-exported for type checkers)


class EmulatorCommandError(RuntimeError):
    """The emulator answered a command with ok = false, or did not answer."""


def _ring_from_robot(pose_robot: np.ndarray, T_R_B: np.ndarray) -> np.ndarray:
    from ..kinematics.pose import invert_transform, pose_from_transform

    return pose_from_transform(invert_transform(T_R_B) @ transform_from_pose(pose_robot))


class EmulatorCommands:
    """Blocking request/reply to the emulator's command queryables (used by tests and the positioner)."""

    def __init__(self, rig: str, session: Any = None, *, connect: Sequence[str] = ("tcp/127.0.0.1:7447",),
                 mode: str = "peer", timeout_s: float = 5.0) -> None:
        self.keys = Keys(rig)
        self.timeout_s = timeout_s
        self._own = session is None
        if session is None:
            from stringpose_client.session import open_session

            session = open_session(mode, list(connect), [])
        self.session = session

    def call(self, verb: str, payload: dict | None = None, *, timeout_s: float | None = None) -> dict:
        """Send one command; return the reply map (``ok`` true). Raises EmulatorCommandError otherwise."""
        key = f"{self.keys.emulator_cmd}/{verb}"
        body = msgpack.packb({"v": 1, **(payload or {})}, use_bin_type=True)
        t = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + t
        last = "no reply"
        while True:
            for r in self.session.get(key, payload=body, timeout=t):
                if r.ok is None:
                    last = f"error reply: {r.err.payload.to_bytes()!r}"
                    continue
                m = msgpack.unpackb(r.ok.payload.to_bytes(), raw=False)
                if not m.get("ok"):
                    raise EmulatorCommandError(f"emulator {verb}: {m.get('error', m)}")
                return m
            # no queryable yet (emulator still starting / routes not set up): retry until the deadline
            if time.monotonic() >= deadline:
                raise EmulatorCommandError(f"emulator {verb}: {last} on {key} within {t:g} s (is `stringpose "
                                           f"emulator` running and connected to the same Zenoh endpoint?)")
            time.sleep(0.05)

    def close(self) -> None:
        if self._own and self.session is not None:
            self.session.close()
            self.session = None


class EmulatedPositioner:
    """The emulated UR3 behind the Positioner protocol (see module docstring)."""

    name = "emulated-ur3"

    def __init__(self, rig: str = "rig1", *, session: Any = None, connect: Sequence[str] = ("tcp/127.0.0.1:7447",),
                 mode: str = "peer", registration_T_R_B: np.ndarray | None = None,
                 default_speed_mm_s: float | None = None, timeout_s: float = 5.0) -> None:
        self.rig = rig
        self._session = session
        self._connect = tuple(connect)
        self._mode = mode
        self._timeout_s = timeout_s
        self.default_speed_mm_s = default_speed_mm_s
        self.T_R_B = None if registration_T_R_B is None else np.asarray(registration_T_R_B, dtype=float)
        self._cmd: EmulatorCommands | None = None

    # ---------------------------------------------------------------- link
    async def connect(self) -> None:
        if self._cmd is None:
            self._cmd = await asyncio.to_thread(EmulatorCommands, self.rig, self._session, connect=self._connect,
                                                mode=self._mode, timeout_s=self._timeout_s)

    async def close(self) -> None:
        cmd, self._cmd = self._cmd, None
        if cmd is not None:
            await asyncio.to_thread(cmd.close)

    async def _call(self, verb: str, payload: dict | None = None) -> dict:
        if self._cmd is None:
            raise RuntimeError("the emulated positioner is not connected (await connect() first)")
        return await asyncio.to_thread(self._cmd.call, verb, payload)

    # ---------------------------------------------------------------- Positioner
    async def move_to(self, pose_ring_frame: np.ndarray, *, speed_mm_s: float | None = None) -> float:
        x = np.asarray(pose_ring_frame, dtype=float)
        if x.shape != (6,) or not np.all(np.isfinite(x)):
            raise ValueError(f"move_to: pose must be 6 finite numbers [t_mm(3), euler_zyx_rad(3)], got {x.tolist()}")
        payload: dict = {"pose": x.tolist()}
        speed = self.default_speed_mm_s if speed_mm_s is None else speed_mm_s
        if speed is not None:
            payload["speed_mm_s"] = float(speed)
        try:
            r = await self._call("move", payload)
        except EmulatorCommandError as exc:
            if "workspace" in str(exc) or "must be" in str(exc):
                raise ValueError(str(exc)) from None
            raise
        return float(r["duration_s"])

    async def wait_settled(self, timeout_s: float = 30.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            r = await self._call("robot_pose")
            if r.get("settled"):
                return True
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(0.02)

    async def read_pose_robot_frame(self) -> np.ndarray:
        r = await self._call("robot_pose")
        return np.asarray(r["pose_robot_frame"], dtype=float)

    async def read_pose_ring_frame(self) -> np.ndarray:
        if self.T_R_B is None:
            raise RuntimeError("read_pose_ring_frame needs the registration T_R_B: call register_at_nominal() first")
        return _ring_from_robot(await self.read_pose_robot_frame(), self.T_R_B)

    async def true_pose_ring_frame(self) -> np.ndarray:
        """(6,) the twin's true helmet pose in the ring frame now (the emulator's truth; a real robot has none):
        what an evaluation's second judge compares against."""
        r = await self._call("state")
        return np.asarray(r["truth"]["pose"], dtype=float)

    async def register_at_nominal(self) -> np.ndarray:
        await self.move_to(np.zeros(6))
        if not await self.wait_settled():
            raise RuntimeError("register_at_nominal: the robot did not settle at the nominal pose")
        self.T_R_B = transform_from_pose(await self.read_pose_robot_frame())
        return self.T_R_B

    # ---------------------------------------------------------------- URPositioner-style conveniences
    async def move_to_ring(self, pose_ring: np.ndarray, speed_mm_s: float | None = None) -> None:
        """Move and return when settled (like URPositioner.move_to_ring)."""
        duration = await self.move_to(pose_ring, speed_mm_s=speed_mm_s)
        if not await self.wait_settled(timeout_s=max(5.0, 3.0 * duration)):
            raise RuntimeError(f"the emulated robot did not settle at {np.round(pose_ring, 4).tolist()}")

    async def go_nominal(self) -> None:
        await self.move_to_ring(np.zeros(6))

    async def robot_pose(self) -> np.ndarray:
        return await self.read_pose_robot_frame()

    async def stop(self) -> None:
        """Stop where it is: a move to the current reported target is a no-op, so nothing to do."""

    async def homing_gesture(self, speed_mm_s: float = 30.0) -> bool:
        """Run the emulator's homing gesture (strings drawn back past their first index and returned); returns
        True when it has finished."""
        r = await self._call("gesture", {"kind": "homing", "speed_mm_s": speed_mm_s})
        await asyncio.sleep(float(r["duration_s"]) + 0.05)
        return True
