"""Measuring through the positioner, shared by the calibration and the evaluation jobs: the ring registration
(recorded at the nominal pose, saved per rig), a pose list visited and measured one waypoint after another, and
the way back to the nominal pose afterwards.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from pathlib import Path

import numpy as np

from ..calibration.store import replace_file_atomic
from .jobs import Job
from .link import CoreLink
from .models import Acquisition
from .positioning import JobPositioner, Measurement, Registration, guarded, measure_waypoint, move_and_settle


class RegistrationFile:
    """The rig's ring registration, ``<state_dir>/<rig>/registration.json`` (written atomically).

    A plan-driven calibration records it; an evaluation reuses it when it was taken with the same positioner, so
    the test poses are measured in the frame the calibration was measured in.
    """

    def __init__(self, rig_dir: Path) -> None:
        self.path = Path(rig_dir) / "registration.json"

    def load(self) -> Registration | None:
        """The saved registration, or None when there is none or it cannot be read."""
        try:
            return Registration.from_dict(json.loads(self.path.read_bytes()))
        except (FileNotFoundError, ValueError, KeyError, TypeError):
            return None

    def save(self, reg: Registration) -> None:
        replace_file_atomic(self.path, json.dumps(reg.to_dict(), indent=1).encode())


class Measurer:
    """One job's view of the positioner and the core: register, visit and measure waypoints, go back to nominal.

    Built when the job starts, with the positioner configured then (the app installs it once the link is open).
    """

    def __init__(self, link: CoreLink, positioner: JobPositioner, registrations: RegistrationFile) -> None:
        self.link = link
        self.positioner = positioner
        self.registrations = registrations

    async def register_at_nominal(self, epoch: int, acq: Acquisition) -> Registration:
        """Move to the nominal pose, read the robot there (= T_robot_ring) and save it as the registration."""
        link, pos = self.link, self.positioner
        await guarded(link, epoch, move_and_settle(pos, np.zeros(6), acq.speed_mm_s), "the move to the nominal pose")
        if acq.settle_s:
            await asyncio.sleep(acq.settle_s)
        reading = await guarded(link, epoch, pos.robot_pose(), "reading the robot at nominal")
        reg = Registration(tuple(float(v) for v in reading), time.time_ns(), pos.name)
        self.registrations.save(reg)
        return reg

    async def measure(
        self, epoch: int, reg: Registration, pose: np.ndarray, acq: Acquisition, what: str, with_truth: bool = False
    ):
        """One waypoint measured as ``acq`` says (``measure_waypoint``; with_truth: the twin's true pose too)."""
        return await measure_waypoint(
            self.link, self.positioner, reg, pose,
            samples=acq.samples, settle_s=acq.settle_s, speed_mm_s=acq.speed_mm_s,
            sample_timeout_s=acq.sample_timeout_s, epoch=epoch, what=what, with_truth=with_truth,
        )  # fmt: skip

    async def measure_all(
        self,
        job: Job,
        epoch: int,
        reg: Registration,
        poses: np.ndarray,
        acq: Acquisition,
        label: str,
        step0: int = 0,
        total: int | None = None,
        with_truth: bool = False,
    ) -> list[Measurement]:
        """Every pose in turn, the job's progress advanced after each (steps ``step0 + 1 ..`` of ``total``)."""
        out = []
        total = total or len(poses)
        for k, pose in enumerate(poses):
            what = f"{label} {k + 1} of {len(poses)} ({np.round(pose, 4).tolist()})"
            out.append(await self.measure(epoch, reg, pose, acq, what, with_truth))
            job.progress(step0 + k + 1, total, f"{label} {k + 1} of {len(poses)}")
        return out

    async def back_to_nominal(self, acq: Acquisition) -> None:
        """After a plan (finished, failed or cancelled) the helmet goes back to the nominal pose (best effort)."""
        with contextlib.suppress(Exception):
            await asyncio.wait_for(move_and_settle(self.positioner, np.zeros(6), acq.speed_mm_s), 15.0)
