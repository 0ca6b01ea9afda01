"""``/healthz``: the process is up (no dependency on the core)."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request

from ..models import Health

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="the API process is up", response_model=Health)
async def healthz(request: Request) -> dict:
    started = getattr(request.app.state, "started_mono", None)
    return {"ok": True, "uptime_s": None if started is None else time.monotonic() - started}
