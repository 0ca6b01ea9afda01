"""The ground-truth positioner interface: a robot that holds the helmet (TCP at the helmet centre).

Frames (paper, "Transformation between robot and string encoder system"):
    B ring (base) frame, H helmet frame, R robot base frame.
    The robot reports T_R_H (its TCP pose in its base frame). The ring is fixed to the robot: T_R_B constant.
    Helmet-in-ring: T_B_H = inv(T_R_B) @ T_R_H. Registration: at the nominal pose T_B_H = I, so one reading
    there gives T_R_B (``register_at_nominal``).
Poses are stringpose 6-vectors ``[t_mm(3), euler_zyx_rad(3)]``.

Implementations: ``stringpose.positioner.emulated.EmulatedPositioner`` (the emulator's UR3 over Zenoh) and
``stringpose.positioner.ur.URPositioner`` (a real UR through ur_rtde).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Positioner(Protocol):
    """What calibration and evaluation need from the robot. All methods are coroutines."""

    name: str

    async def connect(self) -> None:
        """Open the link to the robot."""

    async def close(self) -> None:
        """Close the link (idempotent)."""

    async def move_to(self, pose_ring_frame: np.ndarray, *, speed_mm_s: float | None = None) -> float:
        """Start moving the helmet to ``pose_ring_frame`` (T_B_H, (6,)); returns the expected time to settle (s).
        Raises ValueError for a pose outside the workspace (nothing moves)."""

    async def wait_settled(self, timeout_s: float = 30.0) -> bool:
        """Wait until the robot has stopped and settled at its target; False on timeout."""

    async def read_pose_robot_frame(self) -> np.ndarray:
        """(6,) the TCP pose the robot reports, T_R_H, in the robot's base frame."""

    async def read_pose_ring_frame(self) -> np.ndarray:
        """(6,) the robot's reading expressed in the ring frame, inv(T_R_B) @ T_R_H (the paper's X^r).
        Needs the registration (``register_at_nominal`` or one given at construction)."""

    async def register_at_nominal(self) -> np.ndarray:
        """Move to the nominal pose, settle, read T_R_H and keep it as T_R_B; returns T_R_B (4, 4)."""
