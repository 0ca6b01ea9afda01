"""``/api/v1/calibrations``: the versioned store, calibration jobs (plan or dataset), activation and rollback."""

from __future__ import annotations

from fastapi import APIRouter, Query, Request
from fastapi.responses import PlainTextResponse

from ..datasets import csv_from_dataset, dataset_from_upload
from ..models import (
    ActivateResponse,
    ActiveCalibration,
    CalibrationList,
    CalibrationModelName,
    CalibrationRecordOut,
    CalibrationRequest,
    JobRef,
    StoredDataset,
)
from .deps import AUTH, Svc, job_ref

router = APIRouter(prefix="/api/v1/calibrations", tags=["calibrations"])


@router.get("", summary="every stored calibration (oldest first) and which is active", response_model=CalibrationList)
async def list_calibrations(svc: Svc) -> dict:
    return svc.calibrations()


@router.get("/active", summary="the active calibration (pointer and record)", response_model=ActiveCalibration)
async def active_calibration(svc: Svc) -> dict:
    return svc.active_calibration()


@router.post(
    "",
    status_code=202,
    dependencies=AUTH,
    summary="start a calibration job: a plan or a dataset",
    response_model=JobRef,
)
async def start_calibration(svc: Svc, req: CalibrationRequest) -> dict:
    return job_ref(svc.start_calibration(req))


@router.post(
    "/upload",
    status_code=202,
    dependencies=AUTH,
    summary="upload a dataset (application/json or text/csv body) and solve it offline",
    response_model=JobRef,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/Dataset"}},
                "text/csv": {"schema": {"type": "string"}},
            },
        }
    },
)
async def upload_dataset(
    svc: Svc,
    request: Request,
    holdout_every: int = Query(5, ge=2, le=100),
    activate: bool = Query(False),
    initial: str = Query("designed", max_length=96),
    note: str = Query("", max_length=2000),
    model: CalibrationModelName = Query("paper", description="calibration model (see CalibrationRequest.model)"),  # noqa: B008 (a Literal alias)
) -> dict:
    body = await request.body()
    ds = dataset_from_upload(body, request.headers.get("content-type", ""))
    req = CalibrationRequest(
        dataset=ds, holdout_every=holdout_every, activate=activate, initial=initial, note=note, model=model
    )
    return job_ref(svc.start_calibration(req))


@router.get("/{cal_id}", summary="one calibration: geometry, dataset hash, report", response_model=CalibrationRecordOut)
async def get_calibration(svc: Svc, cal_id: str) -> dict:
    return svc.calibration(cal_id)


@router.get(
    "/{cal_id}/dataset",
    summary="the dataset a calibration was solved from (JSON, or CSV with ?format=csv)",
    response_model=StoredDataset,
    responses={200: {"content": {"text/csv": {"schema": {"type": "string"}}}}},
)
async def get_dataset(svc: Svc, cal_id: str, format: str = Query("json", pattern="^(json|csv)$")):
    ds = svc.calibration_dataset(cal_id)
    if format == "csv":
        return PlainTextResponse(csv_from_dataset(ds["raw_lengths_mm"], ds["poses"]), media_type="text/csv")
    return ds


@router.post(
    "/{cal_id}/activate",
    dependencies=AUTH,
    summary="activate a stored calibration (or roll back to one)",
    response_model=ActivateResponse,
)
async def activate(svc: Svc, cal_id: str) -> dict:
    return await svc.activate(cal_id)
