"""The rig service: what the control plane does for one rig, as guards, activation, resync and dispatch.

One RigService per API process (one rig). Routers stay thin and call into it; the jobs themselves live in their
own modules (``homing_job``, ``calibration_jobs``, ``evaluation_job``), each with its own storage. Jobs run on
the event loop; the calibration solve and the evaluation's batch FK run in the default executor (off the loop).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from stringpose_client.messages import ActivateCalibrationCommand, CountersCommand, flag_names

from ..calibration.store import DESIGNED_ID, CalibrationStore
from ..config import Settings
from ..kinematics.geometry import Geometry
from .calibration_jobs import CalibrationJobs
from .console.frames import LOOP_FIELDS
from .errors import Conflict, CoreUnavailable, NotFound
from .evaluation_job import EvaluationJobs, EvaluationStore
from .homing import HomingStateFile
from .homing_job import HomingJob, _LatchObserver, _LiveIndexObserver, resync_saved_homing  # noqa: F401
from .jobs import Job, JobManager
from .link import CoreLink
from .measuring import Measurer, RegistrationFile
from .models import CalibrationRequest, EvaluationRequest, HomingRequest
from .positioning import JobPositioner

log = logging.getLogger("stringpose.api")


class RigService:
    """The control plane of one rig: the guards every job and command shares (core alive, rig idle and homed),
    calibration activation kept consistent between the core and the store, the resync of a restarted core, and
    the dispatch of homing, calibration and evaluation jobs to their modules.

    State on disk, one storage class per kind: the calibration store (``store``), the saved homing
    (``homing_file``), the ring registration (``registrations``) and the evaluation reports (``evaluation_store``).
    """

    def __init__(
        self,
        settings: Settings,
        link: CoreLink,
        store: CalibrationStore,
        jobs: JobManager,
        positioner: JobPositioner,
        state_dir: Path,
    ) -> None:
        self.settings = settings
        self.rig_id = settings.rig.id
        self.link = link
        self.store = store
        self.jobs = jobs
        self.positioner = positioner
        self.state_dir = Path(state_dir)
        self.rig_dir = self.state_dir / self.rig_id
        self.rig_dir.mkdir(parents=True, exist_ok=True)
        self.homing_file = HomingStateFile(self.state_dir, self.rig_id)
        self.registrations = RegistrationFile(self.rig_dir)
        self.evaluation_store = EvaluationStore(self.rig_dir, self.rig_id)
        self.calibration_jobs = CalibrationJobs(self)
        self.evaluation_jobs = EvaluationJobs(self, self.evaluation_store)
        self.resync_log: list[dict[str, Any]] = []
        self._resync_lock = asyncio.Lock()
        self.homing_timeout_s = 120.0
        self.poll_s = 0.05
        self.live_gesture_attempts = 3  # stock board: emulated gestures per homing job at most (see homing_job)

    # ------------------------------------------------------------------ guards and core access
    def require_core(self) -> int:
        """The core's epoch; CoreUnavailable (503) when it is not alive, saying how to start or reach it."""
        if not self.link.core_alive:
            raise CoreUnavailable(
                f"the core of rig {self.rig_id!r} is not alive (no liveliness token on {self.link.keys.alive}); "
                f"start it (stringpose core) and check the API connects to {', '.join(self.link.connect)}"
            )
        return self.link.core_epoch

    def require_idle_homed(self, what: str) -> None:
        """A job that moves the rig needs it free (no other job), out of homing mode and homed: else 409/503."""
        busy = self.jobs.running(self.rig_id)
        if busy is not None:
            raise Conflict(
                f"rig {self.rig_id!r} is busy with {busy.kind} job {busy.id}; {what} must wait (or cancel it: "
                f"POST /api/v1/jobs/{busy.id}/cancel)",
                job_id=busy.id,
            )
        st = self.link.status
        if st is None:
            raise CoreUnavailable("no status from the core yet; wait a moment and retry")
        if st.homing_mode:
            raise Conflict(f"the core is in homing mode; {what} is not possible while homing")
        if not st.homed:
            raise Conflict(f"rig {self.rig_id!r} is not homed; run POST /api/v1/homing before {what}")

    async def command(self, cmd: Any, timeout_s: float | None = None) -> dict[str, Any]:
        """Send a typed core command (``stringpose_client.messages``) and return the core's reply map."""
        if timeout_s is None:
            return await self.link.core_command(cmd.VERB, cmd.to_map())
        return await self.link.core_command(cmd.VERB, cmd.to_map(), timeout_s=timeout_s)

    async def counters(self) -> dict[str, Any]:
        """The core's counters reply with the index latches: what homing and the resync read the board by."""
        return await self.command(CountersCommand(latches=True))

    def geometry_of(self, cal_id: str) -> Geometry:
        """A stored calibration's geometry (NotFound for an unknown id)."""
        return self.store.get(cal_id).to_geometry()

    def measurer(self) -> Measurer:
        """For a job that measures through the positioner: the one configured now."""
        return Measurer(self.link, self.positioner, self.registrations)

    # ------------------------------------------------------------------ activation
    async def activate(self, cal_id: str, by: str = "api") -> dict[str, Any]:
        """Activate on the core first, then in the store; should the store fail, the core gets the previous
        calibration back, so the two never disagree about what runs."""
        rec = self.store.get(cal_id)  # 404 before anything is sent
        self.require_core()
        reply = await self._send_activation(rec.id)
        try:
            pointer = self.store.set_active(rec.id, by=by)
        except Exception:
            # keep the core and the store consistent: put the previous calibration back on the core
            prev = self.store.active_id()
            if prev and prev != rec.id:
                with contextlib.suppress(Exception):
                    await self._send_activation(prev)
            raise
        return {
            "id": rec.id,
            "previous": pointer.get("previous"),
            "activated_at": pointer["activated_at"],
            "core_reply": {k: v for k, v in reply.items() if isinstance(v, str | int | float | bool | type(None))},
        }

    async def _send_activation(self, cal_id: str) -> dict[str, Any]:
        rec = self.store.get(cal_id)
        geometry = None if rec.id == DESIGNED_ID else rec.geometry
        return await self.command(ActivateCalibrationCommand(id=rec.id, geometry=geometry))

    # ------------------------------------------------------------------ resync after a core (re)start
    async def on_core_up(self, epoch: int) -> None:
        """Re-send the saved homing (if the board kept its counters) and the active calibration."""
        async with self._resync_lock:
            entry: dict[str, Any] = {"epoch": epoch, "t_ns": time.time_ns()}
            for attempt in range(5):
                try:
                    await asyncio.sleep(0.2 * (attempt + 1))  # let the core's queryables come up with its token
                    if self.link.core_epoch != epoch or not self.link.core_alive:
                        entry["error"] = "the core went away again before the resync"
                        break
                    # the calibration first: once homed, a restarted core (which starts with the designed
                    # geometry) must not publish valid poses of the wrong geometry, not even for a moment
                    entry["calibration"] = await self._resync_calibration()
                    entry["homing"] = await resync_saved_homing(self)
                    entry.pop("error", None)
                    break
                except CoreUnavailable as exc:  # queryables not up yet: retry
                    entry["error"] = f"{type(exc).__name__}: {exc}"
                except Exception as exc:  # never let a resync failure kill the API; report it in /status
                    entry["error"] = f"{type(exc).__name__}: {exc}"
                    break
            if "error" in entry:
                log.warning("resync with the core (epoch %d) failed: %s", epoch, entry["error"])
            self.resync_log = (self.resync_log + [entry])[-20:]

    async def _resync_calibration(self) -> str:
        active = self.store.active_id()
        if active is None:
            return "no active calibration in the store"
        st = self.link.status
        if st is not None and st.calibration == active:
            return f"core already runs {active}"
        await self._send_activation(active)
        return f"active calibration {active} re-sent"

    # ------------------------------------------------------------------ dispatch
    def start_homing(self, req: HomingRequest) -> Job:
        """Homing needs a live core that has sent its status, and no homed rig (it is what homes it); the job
        manager still runs one job per rig."""
        self.require_core()
        if self.link.status is None:
            raise CoreUnavailable("no status from the core yet; wait a moment and retry")
        return self.jobs.submit("homing", self.rig_id, lambda job: HomingJob(self, job, req).run(), req.model_dump())

    def start_calibration(self, req: CalibrationRequest) -> Job:
        """A calibration job (``calibration_jobs``): a plan through the positioner or an uploaded dataset."""
        return self.calibration_jobs.start(req)

    def start_evaluation(self, req: EvaluationRequest) -> Job:
        """An evaluation job (``evaluation_job``) of the given or the active calibration."""
        return self.evaluation_jobs.start(req)

    def evaluation(self, eval_id: str) -> dict[str, Any]:
        """A stored evaluation report (NotFound for an unknown id)."""
        return self.evaluation_store.get(eval_id)

    def evaluations(self) -> list[str]:
        """The stored evaluation ids."""
        return self.evaluation_store.ids()

    # ------------------------------------------------------------------ what the routers read
    def link_snapshot(self) -> dict[str, Any]:
        """What the API last heard from the core (``CoreLink.snapshot``): liveliness, status, last pose, ages."""
        return self.link.snapshot()

    def command_counts(self) -> tuple[int, int, int]:
        """(Zenoh commands sent, failed, retried) since the API started."""
        return self.link.commands_sent, self.link.command_failures, getattr(self.link, "command_retries", 0)

    def calibrations(self) -> dict[str, Any]:
        """Every stored calibration's summary (oldest first), the active id and the records that failed to load."""
        records, problems = self.store.list()
        return {"active": self.store.active_id(), "calibrations": [r.summary() for r in records], "problems": problems}

    def active_calibration(self) -> dict[str, Any]:
        """The active pointer and its record; NotFound when nothing was ever activated."""
        pointer = self.store.active()
        if pointer is None:
            raise NotFound("no calibration has been activated yet; POST /api/v1/calibrations/{id}/activate")
        return {"pointer": pointer, "calibration": self.store.get(pointer["id"]).to_dict()}

    def calibration(self, cal_id: str) -> dict[str, Any]:
        """A stored calibration record (NotFound for an unknown id)."""
        return self.store.get(cal_id).to_dict()

    def calibration_dataset(self, cal_id: str) -> dict[str, Any]:
        """The dataset a calibration was solved from; NotFound for an unknown id or an imported calibration."""
        rec = self.store.get(cal_id)
        if rec.source == "import":
            raise NotFound(f"calibration {cal_id!r} was imported from a file; it has no dataset")
        return self.store.get_dataset(rec.dataset_sha256)

    def calibration_or_active(self, cal_id: str | None) -> tuple[str, Geometry]:
        """(id, geometry) of the given calibration, else the active one, else the designed geometry (NotFound for
        an unknown id)."""
        cal_id = cal_id or self.store.active_id() or DESIGNED_ID
        return cal_id, self.geometry_of(cal_id)

    def jobs_since_start(self) -> list[Job]:
        """Every job the API kept since it started (newest last)."""
        return self.jobs.list()

    async def job(self, job_id: str, wait_s: float = 0.0) -> Job:
        """A job (NotFound for an unknown id), after waiting up to ``wait_s`` for it to finish."""
        job = self.jobs.get(job_id)
        if wait_s > 0 and not job.done:
            await self.jobs.wait(job_id, wait_s)
        return job

    def cancel_job(self, job_id: str) -> Job:
        """Ask a job to stop (NotFound for an unknown id)."""
        return self.jobs.cancel(job_id)

    def running_job(self) -> Job | None:
        """The job running on this rig, if any."""
        return self.jobs.running(self.rig_id)

    def job_counts(self) -> dict[str, int]:
        """Finished jobs by ``<kind>_<state>``."""
        return dict(self.jobs.counts)

    def homing_info(self) -> dict[str, Any]:
        """The saved homing and the core's homing state as its last status says."""
        saved = self.homing_file.load()
        st = self.link.status
        return {
            "saved": None if saved is None else saved.to_dict(),
            "core": None if st is None else {"homed": st.homed, "homing_mode": st.homing_mode},
        }

    def status_report(self, positioner_error: str | None) -> dict[str, Any]:
        """``/api/v1/status``: the rig's health as this API sees it (``models.StatusReport``)."""
        snap = self.link.snapshot()
        st, pose, running = snap["status"], snap["pose"], self.running_job()
        saved_homing = self.homing_file.load()
        try:
            active = self.store.active_id()
        except Exception as exc:  # a damaged pointer shows here rather than breaking /status
            active = f"<unreadable: {exc}>"
        out = {
            "rig_id": self.rig_id,
            "t_ns": time.time_ns(),
            "core": {
                "alive": snap["core_alive"],
                "epoch": snap["core_epoch"],
                "liveliness_key": self.link.keys.alive,
                "status_age_s": snap["status_age_s"],
                "endpoints": self.link.connect,
                "zenoh_connected": snap.get("zenoh_connected", True),
                "zenoh_error": snap.get("zenoh_error"),
            },
            "board_link": st.board_link if st else None,
            "board_info": st.board_info if st else None,
            "loop": None if st is None else {k: getattr(st, k) for k in LOOP_FIELDS},
            "homed": st.homed if st else None,
            "homing_mode": st.homing_mode if st else None,
            "saved_homing": None if saved_homing is None else saved_homing.to_dict(),
            "calibration": {"core": st.calibration if st else None, "store_active": active},
            "last_sample": None if pose is None else _last_sample(pose, snap["pose_age_s"]),
            "samples_received": snap["pose_count"],
            "job": None if running is None else {"id": running.id, "kind": running.kind, "state": running.state},
            "positioner": {"kind": getattr(self.positioner, "name", "?"), "error": positioner_error},
            "resync": self.resync_log[-1] if self.resync_log else None,
            # the core's tick thread: SCHED_FIFO granted or not, and why not (docs/realtime.md); None before a status
            "realtime": None
            if st is None
            else {
                "granted": st.realtime,
                "priority": st.realtime_priority,
                "reason": st.realtime_reason,
            },
        }
        if st is not None:
            out["core_status"] = {k: v for k, v in asdict(st).items() if k not in ("board_info",)}
        return out


def _last_sample(pose: Any, age_s: float | None) -> dict[str, Any]:
    return {
        "age_s": age_s,
        "seq": pose.seq,
        "valid": pose.valid,
        "flags": pose.flags,
        "flag_names": flag_names(pose.flags),
        "calibration": pose.calibration,
        "wall_clock_age_s": (time.time_ns() - pose.t_ns) / 1e9,
    }
