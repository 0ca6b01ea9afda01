"""``/api/v1/status``: core alive (liveliness), board link, loop rate and lateness, homed, calibration, sample age."""

from __future__ import annotations

from fastapi import APIRouter, Request

from ..models import StatusReport
from .deps import Svc

router = APIRouter(prefix="/api/v1", tags=["status"])


@router.get("/status", summary="health of the rig as this API sees it", response_model=StatusReport)
async def get_status(svc: Svc, request: Request) -> dict:
    return svc.status_report(request.app.state.positioner_error)
