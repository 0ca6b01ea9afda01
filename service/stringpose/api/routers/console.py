"""The operator console: the page (``/console/``), its static assets (``/console/static/...``), its settings, a
token check for the login form, and the decimated live stream (``/api/v1/console/stream``, server-sent events).

Every URL the page uses is relative, so a reverse proxy may serve the API under any sub-path. The stream samples
the API's own latest pose and status (``CoreLink``) at ``rate_hz`` (1-60, default 30): whatever a browser does,
the core sees one more Zenoh subscriber (the API), never the browser.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator

from fastapi import APIRouter, Query, Request
from fastapi.responses import FileResponse, RedirectResponse, Response, StreamingResponse

from ..console import STATIC_DIR
from ..console.frames import DEFAULT_RATE_HZ, MAX_RATE_HZ, MIN_RATE_HZ, STALE_AFTER_S, LengthWindow, build_frame
from ..models import ConsoleLogin, ConsoleSettings
from .deps import AUTH, Svc

router = APIRouter(tags=["console"])

NO_CACHE = {"Cache-Control": "no-cache"}


@router.get("/", include_in_schema=False)
async def root_redirect() -> Response:
    # a person who opens the API's address lands on the console (relative, as below)
    return RedirectResponse("console/", status_code=307)


@router.get("/console", include_in_schema=False)
async def console_redirect() -> Response:
    # relative, so that behind a proxy at /some/prefix/console the browser goes to /some/prefix/console/
    return RedirectResponse("console/", status_code=307)


@router.get("/console/", include_in_schema=False)
async def console_page() -> Response:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html", headers=NO_CACHE)


def _window(svc) -> LengthWindow:
    enc = svc.settings.rig.encoder
    return LengthWindow(min_length_mm=enc.min_length_mm, max_length_mm=enc.max_length_mm)


@router.get(
    "/api/v1/console/settings", summary="what the operator console needs to know", response_model=ConsoleSettings
)
async def console_settings(svc: Svc, request: Request) -> dict:
    w = _window(svc)
    return {
        "rig_id": svc.rig_id,
        "token_configured": request.app.state.token is not None,
        "stream_rate_hz": DEFAULT_RATE_HZ,
        "max_stream_rate_hz": MAX_RATE_HZ,
        "stale_after_s": STALE_AFTER_S,
        "min_length_mm": w.min_length_mm,
        "max_length_mm": w.max_length_mm,
    }


@router.post(
    "/api/v1/console/login",
    summary="check the bearer token (changes nothing): 200 when it is the API's token, else 401",
    response_model=ConsoleLogin,
    dependencies=AUTH,
)
async def console_login(svc: Svc) -> dict:
    return {"ok": True, "rig_id": svc.rig_id}


async def _frames(request: Request, svc, period_s: float, limit: int | None) -> AsyncIterator[str]:
    app = request.app
    window = _window(svc)
    loop = asyncio.get_running_loop()
    app.state.console_streams = getattr(app.state, "console_streams", 0) + 1
    try:
        yield "retry: 1000\n\n"
        next_t = loop.time()
        sent = 0
        while not app.state.shutting_down() and (limit is None or sent < limit):
            frame = build_frame(svc.link_snapshot(), window)
            yield "event: frame\ndata: " + json.dumps(frame, separators=(",", ":"), allow_nan=False) + "\n\n"
            sent += 1
            if sent == limit:
                break
            next_t += period_s
            delay = next_t - loop.time()
            if delay < 0:  # behind (a stalled host): skip the missed frames rather than burst them
                next_t, delay = loop.time(), 0.0
            await asyncio.sleep(delay)
    finally:
        app.state.console_streams -= 1


# Not in the OpenAPI document: an event stream has no end, so a generic client (or a fuzzer) that GETs every
# documented path would hang on it. Described in docs/console.md; tested in tests/unit/test_console.py.
@router.get("/api/v1/console/stream", response_class=StreamingResponse, include_in_schema=False)
async def console_stream(
    svc: Svc,
    request: Request,
    rate_hz: float = Query(DEFAULT_RATE_HZ, ge=MIN_RATE_HZ, le=MAX_RATE_HZ, description="frames per second"),
    limit: int | None = Query(None, ge=1, le=1_000_000, description="end after this many frames (default: never)"),
) -> StreamingResponse:
    headers = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}  # nginx: do not buffer the stream
    return StreamingResponse(
        _frames(request, svc, 1.0 / rate_hz, limit), media_type="text/event-stream", headers=headers
    )
