"""``/api/v1/homing``: start a homing job; read the saved homing."""

from __future__ import annotations

from fastapi import APIRouter

from ..models import HomingInfo, HomingRequest, JobRef
from .deps import AUTH, Svc, job_ref

router = APIRouter(prefix="/api/v1/homing", tags=["homing"])


@router.post("", status_code=202, dependencies=AUTH, summary="start a homing job", response_model=JobRef)
async def start_homing(svc: Svc, req: HomingRequest | None = None) -> dict:
    job = svc.start_homing(req or HomingRequest(timeout_s=svc.homing_timeout_s))
    return job_ref(job)


@router.get("", summary="saved homing and the core's homing state", response_model=HomingInfo)
async def get_homing(svc: Svc) -> dict:
    return svc.homing_info()
