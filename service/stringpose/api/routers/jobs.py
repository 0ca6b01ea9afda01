"""``/api/v1/jobs``: progress, result, error and cancel of any job."""

from __future__ import annotations

from fastapi import APIRouter, Query

from ..models import CancelResponse, JobInfo, JobList
from .deps import AUTH, Svc

router = APIRouter(prefix="/api/v1/jobs", tags=["jobs"])


@router.get("", summary="all jobs since the API started (newest last)", response_model=JobList)
async def list_jobs(svc: Svc) -> dict:
    return {"jobs": [j.to_dict(with_result=False) for j in svc.jobs_since_start()]}


@router.get("/{job_id}", summary="a job: state, progress (k of n, time left), result or error", response_model=JobInfo)
async def get_job(svc: Svc, job_id: str, wait_s: float = Query(0.0, ge=0.0, le=30.0)) -> dict:
    return (await svc.job(job_id, wait_s)).to_dict()


@router.delete("/{job_id}", dependencies=AUTH, summary="cancel a job", response_model=CancelResponse)
async def delete_job(svc: Svc, job_id: str) -> dict:
    return _cancel(job_id, svc)


@router.post("/{job_id}/cancel", dependencies=AUTH, summary="cancel a job", response_model=CancelResponse)
async def cancel_job(svc: Svc, job_id: str) -> dict:
    return _cancel(job_id, svc)


def _cancel(job_id: str, svc) -> dict:
    job = svc.cancel_job(job_id)
    return {"id": job.id, "state": job.state, "cancel_requested": True}
