"""Positioners as the jobs see them, the ring registration, and measuring at a waypoint.

A positioner (Protocol ``JobPositioner``) moves the helmet to ring-frame poses and reports the robot's own
reading of the TCP (= helmet centre) pose in the robot's base frame. The registration ``T_robot_ring`` is
recorded once at the nominal pose, as the paper does: there ``T_ring_helmet = I`` so the robot's reading is
``T_robot_ring``; afterwards every robot reading maps into the ring frame as ``inv(T_robot_ring) @ T_robot_tcp``.

Implementations: ``stringpose.positioner.emulated.EmulatedPositioner`` (the emulator's UR3, through its Zenoh
command queryables, sharing the API's Zenoh session), ``stringpose.positioner.ur.URPositioner`` (a real UR through
ur_rtde), and ``NoPositioner`` (none configured: plan-driven jobs are refused, dataset uploads still work).
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from stringpose_client.messages import Flags

from ..kinematics.pose import invert_transform, pose_from_transform, transform_from_pose
from .errors import CoreLost, JobFailed, PositionerUnavailable
from .link import LENGTH_REJECT_FLAGS, CoreLink


class JobPositioner(Protocol):
    name: str

    async def move_to_ring(self, pose_ring: np.ndarray, speed_mm_s: float | None = None) -> None:
        """Move the helmet to a ring-frame pose; return when the robot has settled there."""

    async def robot_pose(self) -> np.ndarray:
        """(6,) the robot's reported TCP pose, robot base frame, [t_mm, euler_zyx_rad]."""

    async def homing_gesture(self) -> bool:
        """Perform the homing gesture if this positioner can (the emulator); False: the operator must."""

    async def go_nominal(self) -> None: ...


def ring_pose_from_robot_reading(pose_robot: np.ndarray, T_robot_ring: np.ndarray) -> np.ndarray:
    """(..., 6) robot readings (robot frame) + (4, 4) T_robot_ring -> (..., 6) helmet-in-ring poses."""
    return pose_from_transform(invert_transform(T_robot_ring) @ transform_from_pose(pose_robot))


@dataclass(frozen=True)
class Registration:
    """T_robot_ring as recorded at the nominal pose (pose_robot: (6,) the robot's reading there)."""

    pose_robot: tuple[float, ...]
    recorded_ns: int
    positioner: str

    @property
    def T_robot_ring(self) -> np.ndarray:
        return transform_from_pose(np.asarray(self.pose_robot, dtype=float))

    def ring_pose(self, pose_robot: np.ndarray) -> np.ndarray:
        return ring_pose_from_robot_reading(pose_robot, self.T_robot_ring)

    def to_dict(self) -> dict[str, Any]:
        return {"pose_robot": list(self.pose_robot), "recorded_ns": self.recorded_ns, "positioner": self.positioner}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Registration:
        p = [float(v) for v in d["pose_robot"]]
        if len(p) != 6 or not all(math.isfinite(v) for v in p):
            raise ValueError(f"registration pose must be 6 finite numbers, got {p}")
        return cls(tuple(p), int(d["recorded_ns"]), str(d.get("positioner", "")))


class NoPositioner:
    name = "none"

    def _refuse(self):
        raise PositionerUnavailable(
            "no positioner is configured (api.positioner = 'none'); plan-driven jobs need one: set "
            "api.positioner to 'emulated' or 'ur', or upload a recorded dataset instead"
        )

    async def move_to_ring(self, pose_ring, speed_mm_s=None):
        self._refuse()

    async def robot_pose(self):
        self._refuse()

    async def go_nominal(self):
        self._refuse()

    async def homing_gesture(self) -> bool:
        return False


@dataclass
class Measurement:
    """One waypoint: mean raw lengths over the samples, their spread, the robot's reading and its ring pose."""

    raw_lengths_mm: np.ndarray  # (n,) every string's (6; 7 or 8 on a rig with redundant strings)
    raw_std_mm: np.ndarray  # (n,) their spread over the samples
    n_samples: int
    pose_robot: np.ndarray  # (6,)
    pose_ring: np.ndarray  # (6,)
    seq_first: int
    seq_last: int
    # the true helmet pose in the ring frame when the positioner knows it (the emulator's twin: a real robot does
    # not), read after the lengths when ``measure_waypoint(with_truth=True)``; None otherwise
    pose_true_ring: np.ndarray | None = None


async def guarded(link: CoreLink, epoch: int, coro, what: str):
    """Await ``coro`` but fail (CoreLost) as soon as the core's liveliness changes from ``epoch``."""
    if not link.core_alive or link.core_epoch != epoch:
        if asyncio.iscoroutine(coro):
            coro.close()
        raise CoreLost(f"the core went away or restarted before {what}; the job was stopped -- run it again")
    task = asyncio.ensure_future(coro)
    changed = asyncio.ensure_future(link.core_changed.wait())
    try:
        done, _ = await asyncio.wait({task, changed}, return_when=asyncio.FIRST_COMPLETED)
        if task in done:
            return task.result()
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        state = "restarted" if link.core_alive else "went away (its liveliness token was deleted)"
        raise CoreLost(f"the core {state} during {what}; the job was stopped -- check the core and run it again")
    finally:
        changed.cancel()


async def move_and_settle(positioner, pose_ring: np.ndarray, speed_mm_s: float | None, timeout_s: float = 30.0):
    """Move and return once settled. With the Positioner protocol (move_to -> expected settle time, wait_settled)
    the move's expected duration is slept through before polling; otherwise ``move_to_ring`` (blocking)."""
    if hasattr(positioner, "move_to") and hasattr(positioner, "wait_settled"):
        expected_s = await positioner.move_to(pose_ring, speed_mm_s=speed_mm_s)
        if isinstance(expected_s, int | float) and 0.0 < expected_s < timeout_s:
            await asyncio.sleep(max(0.0, float(expected_s) - 0.005))
        if not await positioner.wait_settled(timeout_s):
            raise JobFailed(f"the robot did not settle within {timeout_s:g} s at {np.round(pose_ring, 4).tolist()}")
        return
    await positioner.move_to_ring(pose_ring, speed_mm_s)


# A waypoint's samples are taken with the helmet still: over them every string stays within this spread (about 6
# counts at 60 counts/mm; a still string reads within a count or two). Wider, the helmet was moving while they were
# taken (or they were taken before the robot settled and reached the control plane late, on a busy host), and their
# average is no single pose's lengths: with strings ~40 mm long, averaging over 1 mm of travel puts the lengths
# ~0.01 mm off each other, the size of the redundant strings' error bounds. Below it the effect is under 0.001 mm.
STILL_SPREAD_MM = 0.1
STILL_TRIES = 3


async def _still_samples(link: CoreLink, samples: int, settle_s: float, timeout_s: float, epoch: int, what: str):
    """``samples`` samples with trustworthy lengths taken with the helmet still (every string's spread at most
    STILL_SPREAD_MM), waiting ``settle_s`` before each try -> (the samples, their lengths (k, n) mm); JobFailed after
    STILL_TRIES tries or when the core does not deliver them."""
    spread = np.zeros(0)
    for _try in range(STILL_TRIES):
        if settle_s > 0:
            await asyncio.sleep(settle_s)
        got = await _sample(link, samples, timeout_s, epoch, what)
        L = np.array([s.all_lengths_mm for s in got], dtype=float)  # every string: seven or eight on a redundant rig
        spread = L.max(axis=0) - L.min(axis=0)
        if spread.max() <= STILL_SPREAD_MM:
            return got, L
    k = int(np.argmax(spread))
    raise JobFailed(
        f"at {what}: the strings moved while measured in {STILL_TRIES} tries (string {k + 1} spread "
        f"{spread[k]:.3f} mm over {samples} samples, more than {STILL_SPREAD_MM:g} mm): is the helmet held still "
        "by the robot, and the robot settled when it says so?"
    )


async def _sample(link: CoreLink, samples: int, timeout_s: float, epoch: int, what: str):
    try:
        got = await guarded(link, epoch, link.collect(samples, timeout_s, LENGTH_REJECT_FLAGS), f"sampling at {what}")
    except TimeoutError as exc:
        last = link.pose.flags if link.pose is not None else 0
        if last & Flags.LENGTH_JUMP:
            hint = (
                "the core latched a length jump (a string slipped, detached or glitched) and trusts no reading "
                "until the encoders are homed again: check the strings, run POST /api/v1/homing, then this job again"
            )
        elif last & Flags.NOT_HOMED:
            hint = "the rig is not homed (or in homing mode): run POST /api/v1/homing"
        elif last & (Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR):
            hint = "the board is not answering: check its link (GET /api/v1/status)"
        else:
            hint = "is the rig homed and the board answering?"
        raise JobFailed(f"at {what}: {exc}; {hint}") from None
    return got


async def measure_waypoint(
    link: CoreLink,
    positioner: JobPositioner,
    registration: Registration,
    pose_ring: np.ndarray,
    *,
    samples: int,
    settle_s: float,
    speed_mm_s: float | None,
    sample_timeout_s: float,
    epoch: int,
    what: str,
    with_truth: bool = False,
) -> Measurement:
    """Visit a waypoint, wait, average ``samples`` valid fresh samples' raw lengths, read the robot; with_truth: also
    the true pose where the positioner has one (``true_pose_ring_frame``: the emulator's twin)."""
    await guarded(link, epoch, move_and_settle(positioner, pose_ring, speed_mm_s), f"the move to {what}")
    got, L = await _still_samples(link, samples, settle_s, sample_timeout_s, epoch, what)
    pose_robot = await guarded(link, epoch, positioner.robot_pose(), f"reading the robot at {what}")
    pose_true = None
    if with_truth and hasattr(positioner, "true_pose_ring_frame"):
        pose_true = await guarded(link, epoch, positioner.true_pose_ring_frame(), f"reading the twin's truth at {what}")
    return Measurement(
        raw_lengths_mm=L.mean(axis=0),
        raw_std_mm=L.std(axis=0),
        n_samples=len(got),
        pose_robot=pose_robot,
        pose_ring=registration.ring_pose(pose_robot),
        seq_first=got[0].seq,
        seq_last=got[-1].seq,
        pose_true_ring=None if pose_true is None else np.asarray(pose_true, dtype=float),
    )
