"""``/api/v1/workspace``: the workspace analysis of a calibration's geometry (read-only; kinematics/workspace.py)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from ...kinematics.workspace import WorkspaceLimits
from ..models import ErrorBody, WorkspaceReport
from ..workspace import DEFAULT_POSES, WorkspaceAnalyses
from .deps import Svc

router = APIRouter(prefix="/api/v1/workspace", tags=["workspace"])

CalibrationId = Annotated[
    str | None,
    Query(max_length=96, description="calibration id (default: the active one; the designed geometry if none is)"),
]
Poses = Annotated[int, Query(ge=100, le=5000, description="uniform random poses of the workspace")]
NOT_FOUND = {404: {"model": ErrorBody, "description": "no such calibration"}}


def analyses(request: Request) -> WorkspaceAnalyses:
    """One per app, for the workspace and gate the core runs with (``core.*`` of the API's config)."""
    a = getattr(request.app.state, "workspace_analyses", None)
    if a is None:
        a = request.app.state.workspace_analyses = WorkspaceAnalyses(
            WorkspaceLimits.from_settings(request.app.state.settings)
        )
    return a


@router.get(
    "",
    summary="where the calibration's poses are singular, ambiguous or valid; sensitivity; quantization region",
    response_model=WorkspaceReport,
    responses=NOT_FOUND,
)
async def get_workspace(
    svc: Svc,
    request: Request,
    calibration: CalibrationId = None,
    poses: Poses = DEFAULT_POSES,
    slices: Annotated[bool, Query(description="include the 2-D slices (41 x 41 cells each)")] = False,
) -> dict[str, Any]:
    cal_id, geometry = svc.calibration_or_active(calibration)  # unknown id: 404
    report = await analyses(request).report(geometry, n_poses=poses, with_slices=slices)
    return {**report, "calibration_id": cal_id, "geometry": {**report["geometry"], "name": cal_id}}


@router.get(
    "/plot.png",
    summary="the workspace's slices as a figure: region per cell, quantization contours",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "a PNG"}, **NOT_FOUND},
)
async def get_workspace_plot(svc: Svc, request: Request, calibration: CalibrationId = None) -> Response:
    cal_id, geometry = svc.calibration_or_active(calibration)  # unknown id: 404
    png = await analyses(request).plot(geometry.with_name(cal_id))
    return Response(png, media_type="image/png")
