"""What a job module needs of the rig service (``service.RigService`` implements it), as a Protocol: the job
modules type against this, so they need not import the service that dispatches to them (no import cycle)."""

from __future__ import annotations

from typing import Any, Protocol

from ..calibration.store import CalibrationStore
from ..config import Settings
from ..kinematics.geometry import Geometry
from .homing import HomingStateFile
from .jobs import JobManager
from .link import CoreLink
from .measuring import Measurer
from .positioning import JobPositioner


class RigContext(Protocol):
    """The rig's state and guards as the homing, calibration and evaluation jobs use them."""

    settings: Settings
    rig_id: str
    link: CoreLink
    store: CalibrationStore
    jobs: JobManager
    positioner: JobPositioner
    homing_file: HomingStateFile
    poll_s: float
    live_gesture_attempts: int

    def require_core(self) -> int: ...

    def require_idle_homed(self, what: str) -> None: ...

    async def command(self, cmd: Any, timeout_s: float | None = None) -> dict[str, Any]: ...

    async def counters(self) -> dict[str, Any]: ...

    def geometry_of(self, cal_id: str) -> Geometry: ...

    def measurer(self) -> Measurer: ...

    async def activate(self, cal_id: str, by: str = "api") -> dict[str, Any]: ...
