"""The evaluation job (the paper's accuracy test through the positioner) and the stored evaluation reports.

The job measures the nominal pose and the translation / rotation test sets, computes the report off the event
loop (``evaluation.evaluation_report``: batch FK with the calibrated and the designed geometry) and stores it;
``EvaluationStore`` is where those reports live.
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..calibration.evaluation import evaluation_report, model_comparison
from ..calibration.store import DESIGNED_ID, finite, replace_file_atomic
from ..config import Settings
from ..kinematics.geometry import Geometry
from .context import RigContext
from .errors import Conflict, JobFailed, NotFound, PositionerUnavailable
from .jobs import Job
from .measuring import Measurer
from .models import EvaluationRequest
from .positioning import Registration


class EvaluationStore:
    """The rig's evaluation reports, ``<state_dir>/<rig>/evaluations/<job id>.json`` (written atomically)."""

    def __init__(self, rig_dir: Path, rig_id: str) -> None:
        self.rig_id = rig_id
        self.dir = Path(rig_dir) / "evaluations"
        self.dir.mkdir(parents=True, exist_ok=True)

    def save(self, eval_id: str, report: dict[str, Any]) -> None:
        replace_file_atomic(self.dir / f"{eval_id}.json", json.dumps(report, allow_nan=False).encode())

    def get(self, eval_id: str) -> dict[str, Any]:
        """The report; NotFound for an unknown id (and for one that is not a job id, so no path escapes)."""
        if not eval_id.replace("-", "").isalnum():
            raise NotFound(f"no evaluation {eval_id!r}")
        try:
            return json.loads((self.dir / f"{eval_id}.json").read_bytes())
        except FileNotFoundError:
            raise NotFound(
                f"no evaluation {eval_id!r} for rig {self.rig_id!r}; GET /api/v1/evaluations lists them"
            ) from None

    def ids(self) -> list[str]:
        return sorted(p.stem for p in self.dir.glob("*.json") if not p.name.startswith("."))


class EvaluationJobs:
    """Starts evaluation jobs for one rig (a calibration to evaluate, a homed idle rig, a positioner) and runs them."""

    def __init__(self, svc: RigContext, reports: EvaluationStore) -> None:
        self.svc = svc
        self.reports = reports

    def start(self, req: EvaluationRequest) -> Job:
        svc = self.svc
        cal_id = req.calibration_id or svc.store.active_id()
        if cal_id is None:
            raise Conflict("no calibration is active and none was given (calibration_id); activate one first")
        svc.store.get(cal_id)  # 404
        for other in req.compare_calibration_ids:
            svc.store.get(other)  # 404 before a job exists
        svc.require_core()
        svc.require_idle_homed("an evaluation")
        if svc.positioner.name == "none":
            raise PositionerUnavailable("no positioner is configured (api.positioner = 'none'); cannot evaluate")
        return svc.jobs.submit(
            "evaluation",
            svc.rig_id,
            lambda job: self._job(job, req, cal_id),
            {**req.model_dump(), "calibration_id": cal_id},
        )

    async def _job(self, job: Job, req: EvaluationRequest, cal_id: str) -> dict[str, Any]:
        svc = self.svc
        epoch = svc.require_core()
        measurer = svc.measurer()
        reg, nominal_raw, recordings = await self._measure(job, epoch, measurer, req)
        calibrated = svc.geometry_of(cal_id)
        designed = svc.geometry_of(DESIGNED_ID) if svc.store.exists(DESIGNED_ID) else _designed(svc.settings)
        from ..kinematics.workspace import WorkspaceLimits

        limits = WorkspaceLimits.from_settings(svc.settings)  # the test poses' regions: the core's workspace and gate
        loop = asyncio.get_running_loop()
        try:
            report = await loop.run_in_executor(
                None, evaluation_report, recordings, nominal_raw, calibrated, designed, limits
            )
            entries = self._compared(cal_id, calibrated, req.compare_calibration_ids)
            report["models"] = await loop.run_in_executor(None, model_comparison, recordings, nominal_raw, entries)
        except ValueError as exc:
            raise JobFailed(f"the evaluation could not be computed: {exc}") from None
        report = finite(
            {
                "id": job.id,
                "rig_id": svc.rig_id,
                "calibration_id": cal_id,
                "created_ns": time.time_ns(),
                "registration": reg.to_dict(),
                "acquisition": req.acquisition.model_dump(),
                **report,
            }
        )
        self.reports.save(job.id, report)
        return {"evaluation_id": job.id, "calibration_id": cal_id, "summary": report["summary"]}

    def _compared(self, cal_id: str, calibrated: Geometry, others: list[str]) -> list[dict[str, Any]]:
        """The geometries the report puts side by side: the evaluated calibration, every other model its job fitted
        (its report's model_selection, each with the geometry it would have stored), then the calibrations asked
        for by id."""
        from ..calibration.store import geometry_from_dict

        svc = self.svc
        rec = svc.store.get(cal_id)
        chosen = rec.report.get("model", "paper")
        entries: list[dict[str, Any]] = [
            {
                "label": f"{chosen} ({cal_id})",
                "model": chosen,
                "calibration_id": cal_id,
                "source": "evaluated",
                "geometry": calibrated,
            }
        ]
        fitted = (rec.report.get("model_selection") or {}).get("models") or {}
        for name, m in fitted.items():
            if name == chosen or "geometry" not in m:
                continue  # reports stored before the geometries were kept have none
            entries.append(
                {
                    "label": f"{name} (fitted in {cal_id})",
                    "model": name,
                    "calibration_id": cal_id,
                    "source": "fitted with the evaluated calibration, not stored",
                    "geometry": geometry_from_dict(m["geometry"], name=f"{cal_id}:{name}"),
                }
            )
        for other in others:
            orec = svc.store.get(other)
            model = orec.report.get("model", "paper")
            entries.append(
                {
                    "label": f"{model} ({other})",
                    "model": model,
                    "calibration_id": other,
                    "source": "compared",
                    "geometry": svc.geometry_of(other),
                }
            )
        return entries

    async def _measure(
        self, job: Job, epoch: int, measurer: Measurer, req: EvaluationRequest
    ) -> tuple[Registration, np.ndarray, dict[str, dict[str, np.ndarray]]]:
        """(registration, nominal raw lengths, recordings per motion): the saved registration when it was taken
        with this positioner (else a new one at nominal), the nominal pose, then every test pose."""
        from ..calibration.plans import rotation_test_set, translation_test_set

        acq = req.acquisition
        radii = tuple(float(r) for r in req.shells)
        sets = {"translation": translation_test_set(radii), "rotation": rotation_test_set(radii)}
        sets = {k: v for k, v in sets.items() if k in req.motions}
        total = 1 + sum(len(s.poses) for s in sets.values())
        reg = measurer.registrations.load()
        if reg is None or reg.positioner != measurer.positioner.name:
            job.progress(0, total, "registering the robot at the nominal pose")
            reg = await measurer.register_at_nominal(epoch, acq)
        recordings: dict[str, dict[str, np.ndarray]] = {}
        try:
            nominal = await measurer.measure(epoch, reg, np.zeros(6), acq, "the nominal pose")
            step = 1
            for kind, ts in sets.items():
                meas = await measurer.measure_all(
                    job, epoch, reg, ts.poses, acq, f"{kind} pose", step, total, with_truth=True
                )
                step += len(ts.poses)
                recordings[kind] = {
                    "displacement": ts.displacement,
                    "commanded": ts.poses,
                    "raw_lengths_mm": np.array([m.raw_lengths_mm for m in meas]),
                    "truth_ring": np.array([m.pose_ring for m in meas]),
                }
                if meas and all(m.pose_true_ring is not None for m in meas):
                    recordings[kind]["true_pose_ring"] = np.array([m.pose_true_ring for m in meas])
        finally:
            await measurer.back_to_nominal(acq)
        return reg, nominal.raw_lengths_mm, recordings


def _designed(settings: Settings) -> Geometry:
    from ..config import load_geometry

    return load_geometry(settings.rig.designed_geometry).with_name(DESIGNED_ID)
