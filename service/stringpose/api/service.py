"""The rig service: what the control plane does (jobs, activation, resync after a core restart).

One RigService per API process (one rig). Routers stay thin and call into it. Jobs run on the event loop; the
calibration solve and the evaluation's batch FK run in the default executor (off the loop).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..calibration.store import DESIGNED_ID, CalibrationStore, dataset_sha256, replace_file_atomic
from ..config import Settings
from ..kinematics.geometry import Geometry
from .errors import BadInput, Conflict, CoreRefused, CoreUnavailable, JobFailed, NotFound
from .evaluation import evaluation_report
from .homing import (
    HomingState,
    HomingStateFile,
    board_identity,
    board_reset_reason,
    latches_of,
    offsets_from_latches,
)
from .jobs import Job, JobManager
from .link import CoreLink
from .models import Acquisition, CalibrationRequest, Dataset, EvaluationRequest, HomingRequest, PlanSpec
from .positioning import JobPositioner, Measurement, Registration, guarded, measure_waypoint, move_and_settle

log = logging.getLogger("stringpose.api")


class RigService:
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
        self.evaluations_dir = self.rig_dir / "evaluations"
        self.evaluations_dir.mkdir(exist_ok=True)
        self.homing_file = HomingStateFile(self.state_dir, self.rig_id)
        self.registration_path = self.rig_dir / "registration.json"
        self.resync_log: list[dict[str, Any]] = []
        self._resync_lock = asyncio.Lock()
        self.homing_timeout_s = 120.0
        self.poll_s = 0.05
        self.live_gesture_attempts = 3  # stock board: emulated gestures per homing job at most (see _homing_job)

    # ------------------------------------------------------------------ helpers
    def _require_core(self) -> int:
        if not self.link.core_alive:
            raise CoreUnavailable(
                f"the core of rig {self.rig_id!r} is not alive (no liveliness token on {self.link.keys.alive}); "
                f"start it (stringpose core) and check the API connects to {', '.join(self.link.connect)}"
            )
        return self.link.core_epoch

    async def counters(self) -> dict[str, Any]:
        return await self.link.core_command("counters", {"latches": True})

    def _require_idle_homed(self, what: str) -> None:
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

    def geometry_of(self, cal_id: str) -> Geometry:
        return self.store.get(cal_id).to_geometry()

    # ------------------------------------------------------------------ activation
    async def activate(self, cal_id: str, by: str = "api") -> dict[str, Any]:
        rec = self.store.get(cal_id)  # 404 before anything is sent
        self._require_core()
        payload: dict[str, Any] = {"id": rec.id}
        if rec.id != DESIGNED_ID:
            payload["geometry"] = rec.geometry
        reply = await self.link.core_command("activate_calibration", payload)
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
        payload: dict[str, Any] = {"id": rec.id}
        if rec.id != DESIGNED_ID:
            payload["geometry"] = rec.geometry
        return await self.link.core_command("activate_calibration", payload)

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
                    entry["homing"] = await self._resync_homing()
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

    async def _resync_homing(self) -> str:
        saved = self.homing_file.load()
        if saved is None:
            return "no saved homing"
        epoch = self.link.core_epoch
        deadline = time.monotonic() + 15.0
        while True:  # a freshly started core identifies the board first; latches read only on a live link
            reply = await guarded(self.link, epoch, self.counters(), "waiting for the core's board link")
            if reply.get("board_link", "ok") == "ok" or time.monotonic() > deadline:
                break
            await asyncio.sleep(0.1)
        reply, lat = await self._latches_retry(epoch, "reading the latches after a core start")
        if reply.get("homed"):
            if list(reply.get("offsets_counts") or []) == list(saved.offsets_counts):
                return "core already homed with the saved offsets"
            return "core already homed (with other offsets); saved homing left alone"
        if saved.reset_sentinel is not None:
            # the core checks the board still holds the marker armed when homing began, before it takes the offsets
            try:
                await self.link.core_command("homing", {"action": "set_offsets", "offsets_counts": list(
                    saved.offsets_counts), "reset_sentinel": saved.reset_sentinel})
            except CoreRefused as exc:
                if str(exc).rstrip().endswith("-- retry"):  # the board did not answer: nothing proven either way
                    return f"saved homing kept but NOT re-sent: {exc}; restart the core to retry, or home again"
                self.homing_file.drop()
                log.warning("saved homing dropped: %s", exc)
                return f"saved homing dropped: {exc}; home again (POST /api/v1/homing)"
            return "saved homing offsets re-sent (the board still holds its reset sentinel)"
        info = reply.get("board_info") or {}
        if lat is None and info.get("has_index_latch", True) and saved.latch_counter is not None:
            # a latch board whose latches did not read just now: nothing is proven either way; keep the saved
            # homing (not sent) rather than lose it to a transient failure
            why = reply.get("latches_error") or "no latch fields in the counters reply"
            return (
                f"saved homing kept but NOT re-sent: the index latches could not be read to verify the board ({why}); "
                "restart the core to retry, or home again"
            )
        reason = board_reset_reason(saved, reply, self.settings.rig.encoder)
        if reason is not None:
            self.homing_file.drop()
            log.warning("saved homing dropped: %s", reason)
            return f"saved homing dropped: {reason}; home again (POST /api/v1/homing)"
        await self.link.core_command("homing", {"action": "set_offsets", "offsets_counts": list(saved.offsets_counts)})
        return "saved homing offsets re-sent (the board kept its counters)"

    async def _resync_calibration(self) -> str:
        active = self.store.active_id()
        if active is None:
            return "no active calibration in the store"
        st = self.link.status
        if st is not None and st.calibration == active:
            return f"core already runs {active}"
        await self._send_activation(active)
        return f"active calibration {active} re-sent"

    # ------------------------------------------------------------------ homing
    def start_homing(self, req: HomingRequest) -> Job:
        self._require_core()
        st = self.link.status
        if st is None:
            raise CoreUnavailable("no status from the core yet; wait a moment and retry")
        return self.jobs.submit("homing", self.rig_id, lambda job: self._homing_job(job, req), req.model_dump())

    async def _latches_retry(self, epoch: int, what: str, attempts: int = 10):
        """(counters reply, latches or None): a latch read that failed once is retried a few times (not on a
        stock board, which has none)."""
        for _ in range(attempts):
            reply = await guarded(self.link, epoch, self.counters(), what)
            lat = latches_of(reply)
            if lat is not None or reply.get("index_source") == "live":
                return reply, lat
            await asyncio.sleep(self.poll_s)
        return reply, None

    async def _homing_job(self, job: Job, req: HomingRequest) -> dict[str, Any]:
        """Wait for every string's first index pulse, then offsets -> core, saved with the board's fingerprint.

        The index pulses come from the board's index latches (the latch extension), or on a stock board from the
        core's watch of the live I bit (``index_watch`` in the counters reply: each first pulse's centre, the
        index count, with its uncertainty); either way ``offset = first index (absolute) - count at the index``.
        """
        link, enc = self.link, self.settings.rig.encoder
        epoch = self._require_core()
        before, latches0 = await self._latches_retry(epoch, "reading the latches before homing")
        live = latches0 is None and before.get("index_source") == "live"
        if latches0 is None and not live:
            why = before.get("latches_error") or "the counters reply has no latch_counter/latched_counts"
            raise JobFailed(f"the core cannot read the index latches ({why}); homing needs them")
        observe = _LiveIndexObserver() if live else _LatchObserver(latches0[0])
        entered_reply = await guarded(link, epoch, link.core_command("homing", {"action": "enter"}),
                                      "entering homing mode")
        marker = entered_reply.get("reset_sentinel") if isinstance(entered_reply, dict) else None
        entered = True
        gesture_task: asyncio.Task | None = None
        try:
            # the gesture (emulator only) runs beside the polling, so progress shows each string passing its index
            gestures = 0
            if req.gesture:
                gesture_task = asyncio.ensure_future(self.positioner.homing_gesture())
                gestures = 1
                await asyncio.sleep(0)
            gesture = False
            hint = (
                "the emulated rig is performing the homing gesture"
                if req.gesture and getattr(self.positioner, "name", "") not in ("ur", "none")
                else "draw each string back towards its encoder body past its first index pulse, then let it out"
            )
            deadline = time.monotonic() + req.timeout_s
            quiet_s = 0.5
            last_change = time.monotonic()
            prev_key = None
            while True:
                reply = await guarded(link, epoch, self.counters(), "homing")
                obs = observe(reply)
                if obs is None:
                    await asyncio.sleep(self.poll_s)
                    continue
                done, key, strings = obs
                gesture_running = gesture_task is not None and not gesture_task.done()
                if gesture_task is not None and gesture_task.done():
                    exc = gesture_task.exception()
                    if exc is not None:
                        raise JobFailed(f"the positioner's homing gesture failed: {exc}")
                    gesture = bool(gesture_task.result())
                if key != prev_key:
                    last_change, prev_key = time.monotonic(), key
                live_i = reply.get("index_live") or [False] * 6
                n_done = int(sum(done))
                job.progress(
                    n_done, 6, f"{n_done} of 6 strings passed their first index pulse; {hint}", strings=strings
                )
                quiet = time.monotonic() - last_change >= quiet_s
                if all(done) and quiet and not any(live_i) and not gesture_running:
                    break
                if live and gesture and not gesture_running and quiet and gestures < self.live_gesture_attempts:
                    # A stock board sees a pulse only if a reading falls inside it (5 counts, ~3 ms at 30 mm/s): a
                    # host that stalls the core that long can miss it on both passes. Latches never miss one; here
                    # the emulated gesture is simply repeated (the watch keeps what it has seen).
                    missing = [i + 1 for i in range(6) if not done[i]]
                    log.warning("homing (live I bit): string(s) %s not seen after gesture %d; repeating it",
                                missing, gestures)
                    gesture_task = asyncio.ensure_future(self.positioner.homing_gesture())
                    gestures += 1
                    gesture = False
                    await asyncio.sleep(self.poll_s)
                    continue
                if time.monotonic() > deadline:
                    missing = [i + 1 for i in range(6) if not done[i]]
                    coarse = observe.coarse_text() if live else ""
                    if coarse:
                        raise JobFailed(coarse)
                    if missing:
                        raise JobFailed(
                            f"homing timed out after {req.timeout_s:g} s: string(s) {missing} never passed their "
                            "first index pulse; draw them back towards the encoder body and run homing again"
                        )
                    raise JobFailed(
                        f"homing timed out after {req.timeout_s:g} s: every string latched but the index pulses kept "
                        "changing (strings still moving?); hold the helmet still and run homing again"
                    )
                await asyncio.sleep(self.poll_s)
            index_counts = observe.index_counts(reply)  # (6,) int64 board (leg) counts at the first index pulses
            offsets = offsets_from_latches(index_counts, enc)
            await guarded(
                link,
                epoch,
                link.core_command("homing", {"action": "set_offsets", "offsets_counts": [int(v) for v in offsets],
                                             **({} if marker is None else {"reset_sentinel": int(marker)})}),
                "sending the offsets",
            )
            await guarded(link, epoch, link.core_command("homing", {"action": "leave"}), "leaving homing mode")
            entered = False
            # the reset sentinel proves the board's counters over a core restart, latch board or stock; without one a
            # stock board has no latches to fingerprint it with, and a core restart will not trust this homing
            after, lat_after = await self._latches_retry(epoch, "reading the latches after homing")
            state = HomingState(
                offsets_counts=tuple(int(v) for v in offsets),
                homed_ns=time.time_ns(),
                board=board_identity(after),
                latch_counter=None if lat_after is None else tuple(int(v) for v in lat_after[0]),
                latched_counts=None if lat_after is None else tuple(int(v) for v in lat_after[1]),
                job_id=job.id,
                reset_sentinel=None if marker is None else int(marker),
            )
            self.homing_file.save(state)
            counts = after.get("counts") or [0] * 6
            readings = [(int(c) + int(o) + 0.5) / enc.counts_per_mm for c, o in zip(counts, offsets, strict=True)]
            job.progress(6, 6, "homed", strings=strings)
            return {
                "offsets_counts": [int(v) for v in offsets],
                "latched_counts": [int(v) for v in index_counts],
                "first_index_mm": list(enc.first_index_mm),
                "readings_mm": readings,
                "gesture": gesture,
                "board": state.board,
                "index_source": "live" if live else "latch",
                "gestures": gestures,
                **observe.result_extra(reply),
            }
        finally:
            if gesture_task is not None and not gesture_task.done():
                gesture_task.cancel()
                await asyncio.gather(gesture_task, return_exceptions=True)
            if entered:
                with contextlib.suppress(Exception):
                    await link.core_command("homing", {"action": "leave"}, timeout_s=1.0)

    async def _back_to_nominal(self, acq: Acquisition) -> None:
        """After a plan (finished, failed or cancelled) the helmet goes back to the nominal pose (best effort)."""
        with contextlib.suppress(Exception):
            await asyncio.wait_for(move_and_settle(self.positioner, np.zeros(6), acq.speed_mm_s), 15.0)

    # ------------------------------------------------------------------ registration
    def load_registration(self) -> Registration | None:
        try:
            return Registration.from_dict(json.loads(self.registration_path.read_bytes()))
        except (FileNotFoundError, ValueError, KeyError, TypeError):
            return None

    async def _register_at_nominal(self, epoch: int, acq: Acquisition) -> Registration:
        link, pos = self.link, self.positioner
        await guarded(link, epoch, move_and_settle(pos, np.zeros(6), acq.speed_mm_s), "the move to the nominal pose")
        if acq.settle_s:
            await asyncio.sleep(acq.settle_s)
        reading = await guarded(link, epoch, pos.robot_pose(), "reading the robot at nominal")
        reg = Registration(tuple(float(v) for v in reading), time.time_ns(), pos.name)
        replace_file_atomic(self.registration_path, json.dumps(reg.to_dict(), indent=1).encode())
        return reg

    async def _measure_all(
        self,
        job: Job,
        epoch: int,
        reg: Registration,
        poses: np.ndarray,
        acq: Acquisition,
        label: str,
        step0: int = 0,
        total: int | None = None,
    ) -> list[Measurement]:
        out = []
        total = total or len(poses)
        for k, pose in enumerate(poses):
            what = f"{label} {k + 1} of {len(poses)} ({np.round(pose, 4).tolist()})"
            m = await measure_waypoint(
                self.link, self.positioner, reg, pose,
                samples=acq.samples, settle_s=acq.settle_s, speed_mm_s=acq.speed_mm_s,
                sample_timeout_s=acq.sample_timeout_s, epoch=epoch, what=what,
            )  # fmt: skip
            out.append(m)
            job.progress(step0 + k + 1, total, f"{label} {k + 1} of {len(poses)}")
        return out

    # ------------------------------------------------------------------ calibration
    def start_calibration(self, req: CalibrationRequest) -> Job:
        initial = self.store.get(req.initial)  # 404 for an unknown initial geometry, before a job exists
        if req.dataset is not None:
            if req.dataset.rig_id is not None and req.dataset.rig_id != self.rig_id:
                raise BadInput(
                    f"the dataset was recorded on rig {req.dataset.rig_id!r}, this API serves rig {self.rig_id!r}"
                )
            busy = self.jobs.running(self.rig_id)
            if busy is not None and busy.kind == "homing":
                raise Conflict(f"homing job {busy.id} is running; no calibration while homing")
            return self.jobs.submit(
                "calibration",
                self.rig_id,
                lambda job: self._calibration_dataset_job(job, req, initial.id),
                {"source": "dataset", "n_poses": len(req.dataset.poses), "initial": initial.id},
            )
        self._require_core()
        self._require_idle_homed("a calibration")
        if self.positioner.name == "none":
            from .errors import PositionerUnavailable

            raise PositionerUnavailable(
                "no positioner is configured (api.positioner = 'none'); upload a recorded dataset instead"
            )
        poses = plan_poses(req.plan)
        return self.jobs.submit(
            "calibration",
            self.rig_id,
            lambda job: self._calibration_plan_job(job, req, poses, initial.id),
            {"source": "plan", "n_poses": int(len(poses)), "initial": initial.id, "plan": req.plan.model_dump()},
        )

    async def _calibration_plan_job(
        self, job: Job, req: CalibrationRequest, poses: np.ndarray, initial_id: str
    ) -> dict[str, Any]:
        epoch = self._require_core()
        acq = req.plan.acquisition
        n = len(poses)
        job.progress(0, n, "moving to the nominal pose to register the robot")
        reg = await self._register_at_nominal(epoch, acq)
        try:
            meas = await self._measure_all(job, epoch, reg, poses, acq, "waypoint")
        finally:
            await self._back_to_nominal(acq)
        L = np.array([m.raw_lengths_mm for m in meas])
        X = np.array([m.pose_ring for m in meas])
        dataset = {
            "raw_lengths_mm": L.tolist(),
            "poses": X.tolist(),
            "commanded_poses": np.asarray(poses).tolist(),
            "raw_std_mm": [m.raw_std_mm.tolist() for m in meas],
            "samples_per_pose": acq.samples,
            "registration": reg.to_dict(),
        }
        job.progress(n, n, "solving")
        return await self._solve_and_store(job, L, X, dataset, "plan", initial_id, req)

    async def _calibration_dataset_job(self, job: Job, req: CalibrationRequest, initial_id: str) -> dict[str, Any]:
        L, X = req.dataset.arrays()
        job.progress(0, 1, "solving")
        dataset = {**req.dataset.canonical(), "note": req.dataset.note}
        return await self._solve_and_store(job, L, X, dataset, "dataset", initial_id, req)

    async def _solve_and_store(
        self,
        job: Job,
        L: np.ndarray,
        X: np.ndarray,
        dataset: dict,
        source: str,
        initial_id: str,
        req: CalibrationRequest,
    ) -> dict[str, Any]:
        initial = self.geometry_of(initial_id)
        loop = asyncio.get_running_loop()
        try:
            report, geometry = await loop.run_in_executor(None, solve_calibration, L, X, initial, req.holdout_every)
        except ValueError as exc:
            raise JobFailed(f"the calibration could not be solved: {exc}") from None
        digest = dataset_sha256(dataset)
        rec = self.store.add(geometry, report, dataset_hash=digest, source=source, note=req.note, dataset=dataset)
        result = {"calibration_id": rec.id, "dataset_sha256": digest, "n_poses": int(len(L)), **report}
        if req.activate:
            try:
                result["activation"] = await self.activate(rec.id, by=f"job {job.id}")
            except (CoreUnavailable, CoreRefused) as exc:
                result["activation"] = {"error": str(exc)}
        job.progress(1, 1, f"stored as {rec.id}")
        return result

    # ------------------------------------------------------------------ evaluation
    def start_evaluation(self, req: EvaluationRequest) -> Job:
        cal_id = req.calibration_id or self.store.active_id()
        if cal_id is None:
            raise Conflict("no calibration is active and none was given (calibration_id); activate one first")
        self.store.get(cal_id)  # 404
        self._require_core()
        self._require_idle_homed("an evaluation")
        if self.positioner.name == "none":
            from .errors import PositionerUnavailable

            raise PositionerUnavailable("no positioner is configured (api.positioner = 'none'); cannot evaluate")
        return self.jobs.submit(
            "evaluation",
            self.rig_id,
            lambda job: self._evaluation_job(job, req, cal_id),
            {**req.model_dump(), "calibration_id": cal_id},
        )

    async def _evaluation_job(self, job: Job, req: EvaluationRequest, cal_id: str) -> dict[str, Any]:
        from ..calibration.plans import rotation_test_set, translation_test_set

        epoch = self._require_core()
        acq = req.acquisition
        radii = tuple(float(r) for r in req.shells)
        sets = {"translation": translation_test_set(radii), "rotation": rotation_test_set(radii)}
        sets = {k: v for k, v in sets.items() if k in req.motions}
        total = 1 + sum(len(s.poses) for s in sets.values())
        reg = self.load_registration()
        if reg is None or reg.positioner != self.positioner.name:
            job.progress(0, total, "registering the robot at the nominal pose")
            reg = await self._register_at_nominal(epoch, acq)
        recordings: dict[str, dict[str, np.ndarray]] = {}
        try:
            nominal = await measure_waypoint(
                self.link, self.positioner, reg, np.zeros(6), samples=acq.samples, settle_s=acq.settle_s,
                speed_mm_s=acq.speed_mm_s, sample_timeout_s=acq.sample_timeout_s, epoch=epoch, what="the nominal pose",
            )  # fmt: skip
            step = 1
            for kind, ts in sets.items():
                meas = await self._measure_all(job, epoch, reg, ts.poses, acq, f"{kind} pose", step, total)
                step += len(ts.poses)
                recordings[kind] = {
                    "displacement": ts.displacement,
                    "commanded": ts.poses,
                    "raw_lengths_mm": np.array([m.raw_lengths_mm for m in meas]),
                    "truth_ring": np.array([m.pose_ring for m in meas]),
                }
        finally:
            await self._back_to_nominal(acq)
        calibrated = self.geometry_of(cal_id)
        designed = self.geometry_of(DESIGNED_ID) if self.store.exists(DESIGNED_ID) else _designed(self.settings)
        loop = asyncio.get_running_loop()
        from ..kinematics.workspace import WorkspaceLimits

        limits = WorkspaceLimits.from_settings(self.settings)  # the test poses' regions: the core's workspace and gate
        try:
            report = await loop.run_in_executor(
                None, evaluation_report, recordings, nominal.raw_lengths_mm, calibrated, designed, limits
            )
        except ValueError as exc:
            raise JobFailed(f"the evaluation could not be computed: {exc}") from None
        report = _finite(
            {
                "id": job.id,
                "rig_id": self.rig_id,
                "calibration_id": cal_id,
                "created_ns": time.time_ns(),
                "registration": reg.to_dict(),
                "acquisition": acq.model_dump(),
                **report,
            }
        )
        path = self.evaluations_dir / f"{job.id}.json"
        replace_file_atomic(path, json.dumps(report, allow_nan=False).encode())
        return {"evaluation_id": job.id, "calibration_id": cal_id, "summary": report["summary"]}

    def evaluation(self, eval_id: str) -> dict[str, Any]:
        if not eval_id.replace("-", "").isalnum():
            raise NotFound(f"no evaluation {eval_id!r}")
        path = self.evaluations_dir / f"{eval_id}.json"
        try:
            return json.loads(path.read_bytes())
        except FileNotFoundError:
            raise NotFound(
                f"no evaluation {eval_id!r} for rig {self.rig_id!r}; GET /api/v1/evaluations lists them"
            ) from None

    def evaluations(self) -> list[str]:
        return sorted(p.stem for p in self.evaluations_dir.glob("*.json") if not p.name.startswith("."))


def _designed(settings: Settings) -> Geometry:
    from ..config import load_geometry

    return load_geometry(settings.rig.designed_geometry).with_name(DESIGNED_ID)


def plan_poses(plan: PlanSpec) -> np.ndarray:
    """(N, 6) ring-frame waypoints of a plan."""
    if plan.kind == "waypoints":
        return np.asarray(plan.waypoints, dtype=float)
    from ..calibration.plans import calibration_plan

    p = calibration_plan(
        plan.seed,
        spacing_mm=plan.spacing_mm,
        radius_mm=plan.radius_mm,
        passes=plan.rotation_sets + 1,
        rotation_sigma_deg=plan.rotation_sigma_deg,
        rotation_per=plan.rotation_per,
    )
    return p.poses


def solve_calibration(
    L: np.ndarray, X: np.ndarray, initial: Geometry, holdout_every: int
) -> tuple[dict[str, Any], Geometry]:
    """Fit on all but every ``holdout_every``-th pose, validate on those -> (report, geometry). Off the loop."""
    from ..calibration.gauss_newton import CalibrationInputError, calibrate, validate

    n = len(L)
    held = np.zeros(n, dtype=bool)
    held[holdout_every - 1 :: holdout_every] = True
    try:
        res = calibrate(L[~held], X[~held], initial)
        v_cal = validate(res.geometry, L[held], X[held])
        v_init = validate(initial.with_name("initial"), L[held], X[held]) if held.any() else None
    except CalibrationInputError as exc:
        raise ValueError(str(exc)) from None
    if not res.converged:
        bad = [leg.leg for leg in res.legs if not leg.converged]
        raise ValueError(f"Gauss-Newton did not converge for leg(s) {bad}; check the dataset")
    d = res.to_dict()
    report = {
        "kind": "per-leg Gauss-Newton",
        "initial": initial.name,
        "n_fit": int((~held).sum()),
        "n_holdout": int(held.sum()),
        "holdout_every": holdout_every,
        "parameters": [
            {
                "leg": leg["leg"],
                "B_mm": leg["B_mm"],
                "H_mm": leg["H_mm"],
                "dL_mm": leg["dL_mm"],
                "std_errors": leg["std_errors"],
            }
            for leg in d["legs"]
        ],  # fmt: skip
        "legs": d["legs"],
        "converged": d["converged"],
        "elapsed_ms": d["elapsed_ms"],
        "rotation_spread_deg": d["rotation_spread_deg"],
        "translation_spread_mm": d["translation_spread_mm"],
        "validation": {"calibrated": v_cal.to_dict(), "initial": None if v_init is None else v_init.to_dict()},
    }
    return _finite(report), res.geometry


def _finite(obj: Any) -> Any:
    """Replace non-finite floats by None so reports are valid JSON."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def dataset_model_from_arrays(L: np.ndarray, X: np.ndarray) -> Dataset:
    return Dataset(raw_lengths_mm=np.asarray(L).tolist(), poses=np.asarray(X).tolist())


# ---------------------------------------------------------------------- homing observers (one counters reply each)
class _LatchObserver:
    """Index pulses from the latch extension: a string is done once its latch counter moved since the start."""

    def __init__(self, lc0: np.ndarray) -> None:
        self.lc0 = np.asarray(lc0, dtype=np.int64)
        self.misses = 0
        self.lv: np.ndarray | None = None

    def __call__(self, reply: dict[str, Any]) -> tuple[list[bool], Any, list[dict]] | None:
        lat = latches_of(reply)
        if lat is None:  # a latch read can fail now and then (a lost datagram): tolerate a few in a row
            self.misses += 1
            if self.misses > 20:
                why = reply.get("latches_error") or "no latch fields in the counters reply"
                raise JobFailed(f"the core stopped reporting index latches during homing ({why})")
            return None
        self.misses = 0
        lc, lv = lat
        self.lv = lv
        latched = lc != self.lc0
        live = reply.get("index_live") or [False] * 6
        strings = [
            {
                "leg": i + 1,
                "latched": bool(latched[i]),
                "index_edges": int((lc[i] - self.lc0[i]) % 256),
                "latched_count": int(lv[i]) if latched[i] else None,
                "index_live": bool(live[i]),
            }
            for i in range(6)
        ]
        return [bool(v) for v in latched], tuple(int(v) for v in lc), strings

    def index_counts(self, reply: dict[str, Any]) -> np.ndarray:
        assert self.lv is not None
        return np.asarray(self.lv, dtype=np.int64)

    def result_extra(self, reply: dict[str, Any]) -> dict[str, Any]:
        return {}


class _LiveIndexObserver:
    """Index pulses from the core's watch of the live I bit (a stock board): a string is done once its first pulse
    was passed through (both edges bracketed, ``fpga.index_watch``); the index count is the pulse's centre."""

    max_uncertainty_counts = 2.0  # 1/30 mm: coarser means the string moved faster than a pulse width per read

    def __init__(self) -> None:
        self.legs: list[dict | None] = [None] * 6

    @staticmethod
    def _legs(reply: dict[str, Any]) -> list[dict | None] | None:
        w = reply.get("index_watch")
        legs = w.get("legs") if isinstance(w, dict) else None
        if not isinstance(legs, list) or len(legs) != 6:
            return None
        return [e if isinstance(e, dict) else None for e in legs]

    def __call__(self, reply: dict[str, Any]) -> tuple[list[bool], Any, list[dict]] | None:
        legs = self._legs(reply)
        if legs is None:
            raise JobFailed("the core reports no index_watch (live I bit) in its counters reply: a core too old "
                            "for stock-board homing; update the core")
        self.legs = legs
        # done: passed through the pulse, its centre known well enough (a coarse one waits for more readings:
        # the way back up, a repeated gesture)
        done = [bool(e is not None and e.get("complete") and e["uncertainty_counts"] <= self.max_uncertainty_counts)
                for e in legs]
        live = reply.get("index_live") or [False] * 6
        strings = []
        for i, e in enumerate(legs):
            e = e or {}
            strings.append({
                "leg": i + 1,
                "latched": done[i],
                "index_count": e.get("index_count"),
                "uncertainty_counts": e.get("uncertainty_counts"),
                "rise_count": e.get("rise_count"),
                "rise_direction": e.get("rise_direction"),
                "readings_high": e.get("readings_high", 0),
                "index_live": bool(live[i]),
            })
        key = tuple((e or {}).get(k) for e in legs for k in ("index_count", "high_lo", "high_hi", "low_below",
                                                             "low_above"))
        return done, key, strings

    def coarse_text(self) -> str:
        """Why the job cannot use the pulses seen ("" when none is too coarse)."""
        coarse = [
            f"{i + 1} (±{e['uncertainty_counts']:g} counts)"
            for i, e in enumerate(self.legs)
            if e is not None and e.get("complete") and e["uncertainty_counts"] > self.max_uncertainty_counts
        ]
        if not coarse:
            return ""
        return (
            f"the first index pulse of string(s) {', '.join(coarse)} was seen too coarsely (more than "
            f"±{self.max_uncertainty_counts:g} counts): the string moved past it too fast for the live I bit; "
            "draw the strings back more slowly (a few cm/s) and run homing again"
        )

    def index_counts(self, reply: dict[str, Any]) -> np.ndarray:
        coarse = self.coarse_text()
        if coarse:  # never reached through the job's loop (a coarse pulse is not done); kept as the last guard
            raise JobFailed(coarse)
        return np.floor(np.asarray([e["index_count"] for e in self.legs], dtype=float) + 0.5).astype(np.int64)

    def result_extra(self, reply: dict[str, Any]) -> dict[str, Any]:
        w = reply.get("index_watch") or {}
        return {
            "index_counts": [e["index_count"] for e in self.legs],
            # the pulse centre's uncertainty plus the rounding to a whole count
            "offset_uncertainty_counts": [e["uncertainty_counts"] + 0.5 for e in self.legs],
            "index_watch": {k: w.get(k) for k in ("readings", "extra_reads", "extra_failed", "inconsistent")},
        }
