"""A real Universal Robots arm as the ground-truth positioner, through ur_rtde (optional extra ``ur``).

The robot's tool centre point (TCP) is set at the helmet's centre, as in the paper, so the robot's reported
TCP pose is the helmet's pose in the robot's base frame. The ring (base) frame is registered once at the
nominal pose: there ``T_ring_helmet = I``, so ``T_robot_ring = T_robot_tcp(nominal)``; afterwards

    T_ring_helmet = inv(T_robot_ring) @ T_robot_tcp          (what the robot says, in the ring frame)
    T_robot_tcp   = T_robot_ring @ T_ring_helmet             (where to send the robot for a ring-frame pose)

Poses here are stringpose 6-vectors ``[t_mm(3), euler_zyx_rad(3)]``; ur_rtde speaks ``[x, y, z (m),
rx, ry, rz (rotation vector, rad)]``. The conversions are pure functions, unit-tested with a fake robot.
ur_rtde is imported only when a URPositioner connects. Its calls block, so they run on one worker thread.

Safety: every commanded ring-frame pose is checked against the workspace limits (the helmet has ~15 mm of
clearance to the detector) before anything is sent; a pose outside them is refused with a ValueError.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ..kinematics.pose import invert_transform, pose_from_transform, transform_from_pose
from ..kinematics.rotations import (
    euler_zyx_from_matrix,
    matrix_from_euler_zyx,
    matrix_from_rotvec,
    rotvec_from_matrix,
)


# ---------------------------------------------------------------- pure frame math
def ur_vector_from_pose(pose: np.ndarray) -> np.ndarray:
    """(..., 6) [t_mm, euler_zyx_rad] -> (..., 6) ur_rtde pose [x, y, z (m), rotation vector (rad)]."""
    x = np.asarray(pose, dtype=float)
    rv = rotvec_from_matrix(matrix_from_euler_zyx(x[..., 3:6]))
    return np.concatenate([x[..., 0:3] / 1000.0, rv], axis=-1)


def pose_from_ur_vector(v: np.ndarray) -> np.ndarray:
    """(..., 6) ur_rtde pose [m, rotation vector] -> (..., 6) [t_mm, euler_zyx_rad]."""
    u = np.asarray(v, dtype=float)
    e = euler_zyx_from_matrix(matrix_from_rotvec(u[..., 3:6]))
    return np.concatenate([u[..., 0:3] * 1000.0, e], axis=-1)


def ring_pose_from_robot_pose(pose_robot: np.ndarray, T_robot_ring: np.ndarray) -> np.ndarray:
    """(..., 6) helmet (TCP) poses in the robot frame + (4, 4) T_robot_ring -> (..., 6) helmet-in-ring poses."""
    T = np.einsum("ij,...jk->...ik", invert_transform(T_robot_ring), transform_from_pose(pose_robot))
    return pose_from_transform(T)


def robot_pose_from_ring_pose(pose_ring: np.ndarray, T_robot_ring: np.ndarray) -> np.ndarray:
    """(..., 6) helmet-in-ring poses + (4, 4) T_robot_ring -> (..., 6) TCP poses in the robot frame."""
    T = np.einsum("ij,...jk->...ik", np.asarray(T_robot_ring, dtype=float), transform_from_pose(pose_ring))
    return pose_from_transform(T)


def check_workspace(pose_ring: np.ndarray, max_translation_mm: float, max_rotation_rad: float) -> None:
    """Refuse (ValueError) a ring-frame pose outside the helmet's clearance, or a non-finite one."""
    x = np.asarray(pose_ring, dtype=float)
    if x.shape != (6,) or not np.all(np.isfinite(x)):
        raise ValueError(f"a pose needs 6 finite numbers [t_mm(3), euler_zyx_rad(3)], got {x.tolist()}")
    t = float(np.linalg.norm(x[0:3]))
    a = float(np.linalg.norm(rotvec_from_matrix(matrix_from_euler_zyx(x[3:6]))))
    if t > max_translation_mm or a > max_rotation_rad:
        raise ValueError(
            f"pose {np.round(x, 4).tolist()} is {t:.2f} mm / {math.degrees(a):.2f} deg from nominal; the limits are "
            f"{max_translation_mm:g} mm / {math.degrees(max_rotation_rad):g} deg (helmet clearance); not moving"
        )


# ---------------------------------------------------------------- the robot, behind a Protocol
class RtdeLike(Protocol):
    """The subset of ur_rtde's RTDEControlInterface + RTDEReceiveInterface used here (a fake implements it)."""

    def moveL(self, pose: Sequence[float], speed: float, acceleration: float) -> bool: ...  # noqa: N802
    def getActualTCPPose(self) -> list[float]: ...  # noqa: N802
    def stopL(self, acceleration: float) -> Any: ...  # noqa: N802


class _RtdePair:
    """Joins ur_rtde's control and receive interfaces behind RtdeLike."""

    def __init__(self, host: str, tcp_offset: Sequence[float] | None, frequency_hz: float) -> None:
        try:
            import rtde_control
            import rtde_receive
        except ImportError:
            raise RuntimeError(
                "the UR positioner needs ur_rtde; install the optional extra: pip install 'stringpose[ur]'"
            ) from None
        self.control = rtde_control.RTDEControlInterface(host, frequency_hz)
        self.receive = rtde_receive.RTDEReceiveInterface(host, frequency_hz)
        if tcp_offset is not None:
            self.control.setTcp(list(tcp_offset))

    def moveL(self, pose, speed, acceleration):  # noqa: N802
        return self.control.moveL(list(pose), speed, acceleration)

    def getActualTCPPose(self):  # noqa: N802
        return self.receive.getActualTCPPose()

    def stopL(self, acceleration):  # noqa: N802
        return self.control.stopL(acceleration)

    def close(self) -> None:
        for iface in (self.control, self.receive):
            with contextlib.suppress(Exception):  # already gone
                iface.disconnect()


@dataclass(frozen=True)
class UrSettings:
    """host: the robot's address; nominal_tcp_pose: the TCP pose (ur_rtde vector, robot base frame) with the
    helmet at the nominal pose in the ring; tcp_offset: set with setTcp at connect (None: as taught)."""

    host: str
    nominal_tcp_pose: tuple[float, float, float, float, float, float]
    tcp_offset: tuple[float, float, float, float, float, float] | None = None
    speed_m_s: float = 0.02
    acceleration_m_s2: float = 0.2
    frequency_hz: float = 125.0
    max_translation_mm: float = 15.0
    max_rotation_deg: float = 15.0


class URPositioner:
    """Moves the helmet to ring-frame poses with moveL and reads the robot's TCP pose (robot frame, mm/rad).

    ``robot`` injects an RtdeLike (a fake in tests); by default ur_rtde connects to ``settings.host``.
    """

    name = "ur"

    def __init__(self, settings: UrSettings, robot: RtdeLike | None = None) -> None:
        self.settings = settings
        self._robot = robot
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="ur-rtde")
        self.T_robot_ring = transform_from_pose(pose_from_ur_vector(np.asarray(settings.nominal_tcp_pose, float)))

    async def _call(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    async def connect(self) -> None:
        if self._robot is None:
            s = self.settings
            self._robot = await self._call(_RtdePair, s.host, s.tcp_offset, s.frequency_hz)

    async def close(self) -> None:
        robot, self._robot = self._robot, None
        if robot is not None and hasattr(robot, "close"):
            await self._call(robot.close)
        self._pool.shutdown(wait=False)

    def _require(self) -> RtdeLike:
        if self._robot is None:
            raise RuntimeError("the UR positioner is not connected (call connect())")
        return self._robot

    async def move_to_ring(self, pose_ring: np.ndarray, speed_mm_s: float | None = None) -> None:
        """Move (blocking moveL, on the worker thread) so the helmet is at ``pose_ring``; returns when done."""
        s = self.settings
        check_workspace(pose_ring, s.max_translation_mm, math.radians(s.max_rotation_deg))
        target = ur_vector_from_pose(robot_pose_from_ring_pose(np.asarray(pose_ring, float), self.T_robot_ring))
        speed = s.speed_m_s if speed_mm_s is None else speed_mm_s / 1000.0
        robot = self._require()
        ok = await self._call(robot.moveL, target.tolist(), speed, s.acceleration_m_s2)
        if ok is False:
            raise RuntimeError(f"the UR robot refused moveL to {np.round(target, 6).tolist()} (protective stop?)")

    async def go_nominal(self) -> None:
        await self.move_to_ring(np.zeros(6))

    async def robot_pose(self) -> np.ndarray:
        """(6,) the TCP pose the robot reports, robot base frame, [t_mm, euler_zyx_rad]."""
        v = await self._call(self._require().getActualTCPPose)
        return pose_from_ur_vector(np.asarray(v, dtype=float))

    # ---- the Positioner protocol of stringpose.positioner.base
    async def move_to(self, pose_ring_frame: np.ndarray, *, speed_mm_s: float | None = None) -> float:
        """Move (moveL blocks until the robot arrives) -> 0.0 s left to settle. ValueError outside the workspace."""
        await self.move_to_ring(pose_ring_frame, speed_mm_s)
        return 0.0

    async def wait_settled(self, timeout_s: float = 30.0) -> bool:
        """moveL returned, so the robot has stopped."""
        return True

    async def read_pose_robot_frame(self) -> np.ndarray:
        return await self.robot_pose()

    async def read_pose_ring_frame(self) -> np.ndarray:
        """(6,) the robot's reading in the ring frame with the current registration T_robot_ring."""
        return ring_pose_from_robot_pose(await self.robot_pose(), self.T_robot_ring)

    async def register_at_nominal(self) -> np.ndarray:
        """Move to the configured nominal TCP pose, read the robot there and keep the reading as T_robot_ring."""
        await self.go_nominal()
        self.T_robot_ring = transform_from_pose(await self.robot_pose())
        return self.T_robot_ring

    async def stop(self) -> None:
        if self._robot is not None:
            await self._call(self._robot.stopL, 0.5)

    async def homing_gesture(self) -> bool:
        """A real rig has no automatic homing gesture: the operator draws the strings back. Returns False."""
        return False
