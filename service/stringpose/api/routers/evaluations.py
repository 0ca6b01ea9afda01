"""``/api/v1/evaluations``: the paper's accuracy test through the positioner; report as JSON, table, PNG."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse, Response

from ...calibration.evaluation import plot_png, table_text
from ..models import EvaluationList, EvaluationReport, EvaluationRequest, JobRef
from .deps import AUTH, Svc, job_ref

router = APIRouter(prefix="/api/v1/evaluations", tags=["evaluations"])


@router.post(
    "",
    status_code=202,
    dependencies=AUTH,
    summary="start an evaluation job (140 + 140 poses by default)",
    response_model=JobRef,
)
async def start_evaluation(svc: Svc, req: EvaluationRequest | None = None) -> dict:
    return job_ref(svc.start_evaluation(req or EvaluationRequest()))


@router.get("", summary="stored evaluation ids", response_model=EvaluationList)
async def list_evaluations(svc: Svc) -> dict:
    return {"evaluations": svc.evaluations()}


@router.get("/{eval_id}", summary="an evaluation report (JSON)", response_model=EvaluationReport)
async def get_evaluation(svc: Svc, eval_id: str) -> dict:
    return svc.evaluation(eval_id)


@router.get("/{eval_id}/table", summary="the report in the paper's table layout", response_class=PlainTextResponse)
async def get_table(svc: Svc, eval_id: str) -> PlainTextResponse:
    return PlainTextResponse(table_text(svc.evaluation(eval_id)))


@router.get(
    "/{eval_id}/plot.png",
    summary="error against displacement, before and after calibration",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "a PNG"}},
)
async def get_plot(svc: Svc, eval_id: str) -> Response:
    import asyncio

    report = svc.evaluation(eval_id)
    png = await asyncio.get_running_loop().run_in_executor(None, plot_png, report)
    return Response(png, media_type="image/png")
