"""Calibration jobs: measure a plan through the positioner, or take an uploaded dataset, solve per-leg
Gauss-Newton off the event loop, store the result (and activate it when asked).

The calibration store (``calibration.store.CalibrationStore``: versioned records, each with its dataset, and the
active pointer) is the one place calibration data lives; this module is the only writer of new records.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np

from ..calibration.solve import model_strings_error, solve_calibration
from ..calibration.store import DESIGNED_ID, dataset_sha256, finite
from .context import RigContext
from .errors import BadInput, Conflict, CoreRefused, CoreUnavailable, JobFailed, PositionerUnavailable
from .jobs import Job
from .models import CalibrationRequest, Dataset, PlanSpec


class CalibrationJobs:
    """Starts calibration jobs for one rig (the guards a calibration needs) and runs them."""

    def __init__(self, svc: RigContext) -> None:
        self.svc = svc

    def start(self, req: CalibrationRequest) -> Job:
        """A dataset is solved even when the core is down (not while homing); a plan needs a homed, idle rig and a
        positioner. Bad input (unknown initial geometry, another rig's dataset, a dataset of another number of strings
        than the initial geometry's) fails before a job exists."""
        svc = self.svc
        initial = svc.store.get(req.initial)  # 404 for an unknown initial geometry, before a job exists
        n_strings = initial.to_geometry().n_legs
        check_model_initial(req.model, initial.id)
        check_model_strings(req.model, initial.id, n_strings)
        if req.dataset is not None:
            check_dataset_fits(req.dataset, svc.rig_id, initial.id, n_strings)
            busy = svc.jobs.running(svc.rig_id)
            if busy is not None and busy.kind == "homing":
                raise Conflict(f"homing job {busy.id} is running; no calibration while homing")
            return svc.jobs.submit(
                "calibration",
                svc.rig_id,
                lambda job: self._dataset_job(job, req, initial.id),
                {"source": "dataset", "n_poses": len(req.dataset.poses), "initial": initial.id},
            )
        svc.require_core()
        svc.require_idle_homed("a calibration")
        if svc.positioner.name == "none":
            raise PositionerUnavailable(
                "no positioner is configured (api.positioner = 'none'); upload a recorded dataset instead"
            )
        poses = plan_poses(req.plan)
        plan_check = None
        geometry = initial.to_geometry()
        if geometry.redundant:  # every string, the extra ones too, inside its window and exercised (plan_n.py)
            poses, plan_check = checked_plan_poses(poses, geometry, svc.settings.rig.encoder)
        return svc.jobs.submit(
            "calibration",
            svc.rig_id,
            lambda job: self._plan_job(job, req, poses, initial.id),
            {
                "source": "plan",
                "n_poses": int(len(poses)),
                "initial": initial.id,
                "plan": req.plan.model_dump(),
                "estimated_duration_s": estimated_plan_duration_s(poses, req.plan, svc.settings),
                **({"plan_check": plan_check} if plan_check is not None else {}),
            },
        )

    async def _plan_job(self, job: Job, req: CalibrationRequest, poses: np.ndarray, initial_id: str) -> dict[str, Any]:
        epoch = self.svc.require_core()
        measurer = self.svc.measurer()
        acq = req.plan.acquisition
        n = len(poses)
        job.progress(0, n, "moving to the nominal pose to register the robot")
        reg = await measurer.register_at_nominal(epoch, acq)
        try:
            meas = await measurer.measure_all(job, epoch, reg, poses, acq, "waypoint")
        finally:
            await measurer.back_to_nominal(acq)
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

    async def _dataset_job(self, job: Job, req: CalibrationRequest, initial_id: str) -> dict[str, Any]:
        L, X = req.dataset.arrays()
        refs = None
        if req.dataset.references is not None:
            from ..calibration.references import corrected_poses, fit_robot_errors

            job.progress(0, 1, "fitting the robot's errors to the references")
            try:
                refs = fit_robot_errors(req.dataset.references.measurements())
            except ValueError as exc:
                raise JobFailed(f"the references could not be solved: {exc}") from None
            X = corrected_poses(X, refs)
        job.progress(0, 1, "solving")
        dataset = {**req.dataset.canonical(), "note": req.dataset.note}
        return await self._solve_and_store(job, L, X, dataset, "dataset", initial_id, req, refs)

    async def _solve_and_store(
        self,
        job: Job,
        L: np.ndarray,
        X: np.ndarray,
        dataset: dict,
        source: str,
        initial_id: str,
        req: CalibrationRequest,
        refs: Any = None,
    ) -> dict[str, Any]:
        """Solve (poses already corrected by ``refs``, a references.RobotErrorFit, when given) and store."""
        svc = self.svc
        initial = svc.geometry_of(initial_id)
        loop = asyncio.get_running_loop()
        # rows averaged over several readings understate a single reading's noise, which the core's test sees: the
        # measured spread of one reading goes into the strings' bounds (seven or eight strings)
        std = None
        if int(dataset.get("samples_per_pose", 1)) > 1 and dataset.get("raw_std_mm"):
            std = np.median(np.asarray(dataset["raw_std_mm"], dtype=float), axis=0)
        try:
            report, geometry = await loop.run_in_executor(
                None, solve_calibration, L, X, initial, req.holdout_every, req.model, initial_id != DESIGNED_ID, std
            )
        except ValueError as exc:
            raise JobFailed(f"the calibration could not be solved: {exc}") from None
        if refs is not None:
            frame = "the ring's: the robot's errors fitted to the references taken out of its reports (references.py)"
            report = {**report, "references": finite(refs.to_dict()), "poses_frame": frame}
        digest = dataset_sha256(dataset)
        rec = svc.store.add(geometry, report, dataset_hash=digest, source=source, note=req.note, dataset=dataset)
        result = {"calibration_id": rec.id, "dataset_sha256": digest, "n_poses": int(len(L)), **report}
        if req.activate:
            try:
                result["activation"] = await svc.activate(rec.id, by=f"job {job.id}")
            except (CoreUnavailable, CoreRefused) as exc:
                result["activation"] = {"error": str(exc)}
        job.progress(1, 1, f"stored as {rec.id}")
        return result


def check_dataset_fits(dataset: Dataset, rig_id: str, initial_id: str, n_strings: int) -> None:
    """An uploaded dataset must come from this rig and have a length column per string of the initial geometry
    (``n_strings``: the designed geometry's, or the ``initial`` calibration's): BadInput naming both otherwise."""
    if dataset.rig_id is not None and dataset.rig_id != rig_id:
        raise BadInput(f"the dataset was recorded on rig {dataset.rig_id!r}, this API serves rig {rig_id!r}")
    if dataset.n_strings != n_strings:
        raise BadInput(
            f"the dataset has {dataset.n_strings} lengths per row (strings) but the initial geometry "
            f"{initial_id!r} has {n_strings} strings; a dataset has one length column per string of the rig "
            "it was recorded on, and is solved from a geometry of as many strings"
        )


def check_model_strings(model: str, initial_id: str, n_strings: int) -> None:
    """Seven or eight strings: only the models that fit every string (calibration/solve.py
    ``MODELS_FOR_ANY_STRINGS``) apply; another is a 422 naming them, before a job exists (the solve refuses it
    too, but only after the plan's minutes)."""
    why = model_strings_error(model, n_strings)
    if why is not None:
        raise BadInput(f"{why} (the initial geometry {initial_id!r} has {n_strings})")


def check_model_initial(model: str, initial_id: str) -> None:
    """A fixed-attachment model holds B_i and H_i at the initial geometry's: they must come from a calibration,
    not the drawings (a 422 naming ``initial`` before a job exists). Every model needs the same dataset columns,
    raw_lengths_mm and poses (calibration/registration_models.py: the robot's reports are the poses)."""
    from ..calibration.models import is_fixed_attachment

    if is_fixed_attachment(model) and initial_id == DESIGNED_ID:
        raise BadInput(
            f"model {model!r} holds the attachment points at the initial geometry's and fits only the robot's "
            "registration, TCP offset, offsets and scales; 'initial' is 'designed', whose attachment points are "
            "nominal, not calibrated: give initial=<a calibration id> of this rig, or use model 'paper'"
        )


def estimated_plan_duration_s(poses: np.ndarray, plan: PlanSpec, settings: Any) -> float:
    """How long the plan takes on the configured positioner: moves at its speed (the request's, else the UR's or the
    emulated UR3's configured one) and the emulated UR3's angular speed, its settling time plus the request's, and
    the samples at 1 kHz (stringpose.calibration.optimal_plan.plan_duration_s)."""
    from ..calibration.optimal_plan import plan_duration_s

    acq = plan.acquisition
    emu = settings.emulator
    ur = settings.api.ur if settings.api.positioner == "ur" else None
    speed = acq.speed_mm_s or (ur.speed_m_s * 1000.0 if ur is not None else emu.robot_speed_mm_s)
    return plan_duration_s(poses, speed, emu.robot_speed_deg_s, emu.robot_settle_s + acq.settle_s, acq.samples / 1000.0)


def plan_poses(plan: PlanSpec) -> np.ndarray:
    """(N, 6) ring-frame waypoints of a plan."""
    if plan.kind == "waypoints":
        return np.asarray(plan.waypoints, dtype=float)
    if plan.kind == "optimal":
        from ..calibration.optimal_plan import d_optimal_plan
        from ..config import designed_geometry

        if plan.n_poses > 3321:
            raise BadInput(f"an optimal plan has at most 3321 poses (the candidates), asked {plan.n_poses}")
        return d_optimal_plan(designed_geometry(), plan.n_poses, plan.optimal_model, plan.optimal_rotation_deg).poses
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


def checked_plan_poses(poses: np.ndarray, geometry, encoder) -> tuple[np.ndarray, dict[str, Any]]:
    """A rig of seven or eight strings: the plan's poses that keep every string inside the encoder's window (and
    the check's report), or BadInput naming the string that leaves it or that the plan does not exercise."""
    from ..calibration.plan_n import PlanError, check_plan

    try:
        check = check_plan(poses, geometry, encoder.min_length_mm, encoder.max_length_mm)
    except PlanError as exc:
        raise BadInput(f"the calibration plan does not suit this rig's {geometry.n_legs} strings: {exc}") from None
    return np.asarray(poses)[check.kept], check.to_dict()


def dataset_model_from_arrays(L: np.ndarray, X: np.ndarray) -> Dataset:
    """A validated Dataset of (N, n) raw lengths (n = 6..8 strings, the array's columns) and (N, 6) poses."""
    return Dataset(raw_lengths_mm=np.asarray(L).tolist(), poses=np.asarray(X).tolist())
