"""The FastAPI app factory: lifespan (store, Zenoh link, positioner, service), state on ``app.state``,
one router per concern, domain errors mapped to HTTP codes, a body-size limit and the bearer-token gate.

``create_app(settings, link=..., positioner=...)``: tests inject a fake link and positioner; by default the
lifespan opens a Zenoh client session to the core (``api.zenoh_connect`` or the core's endpoint).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from ..calibration.store import CalibrationStore, StoreError, seed_paper_calibrations
from ..config import Settings
from .auth import Token
from .errors import ApiError, status_of_store_error
from .jobs import JobManager
from .link import CoreLink
from .positioning import NoPositioner

log = logging.getLogger("stringpose.api")

API_VERSION = "1"
MUTATING = {"POST", "PUT", "PATCH", "DELETE"}


def core_endpoints(settings: Settings) -> list[str]:
    """Where the API connects: api.zenoh_connect, else zenoh.connect, else the core's zenoh.listen."""
    return list(settings.api.zenoh_connect or settings.zenoh.connect or settings.zenoh.listen)


def build_positioner(settings: Settings, link: CoreLink):
    """The configured positioner; the emulated one shares the link's (open) Zenoh session."""
    kind = settings.api.positioner
    if kind == "emulated":
        from ..positioner.emulated import EmulatedPositioner

        return EmulatedPositioner(settings.rig.id, session=link.session, connect=link.connect, mode="client")
    if kind == "ur":
        from ..positioner.ur import URPositioner, UrSettings

        u = settings.api.ur
        return URPositioner(
            UrSettings(
                host=u.host,
                nominal_tcp_pose=u.nominal_tcp_pose,
                tcp_offset=u.tcp_offset,
                speed_m_s=u.speed_m_s,
                acceleration_m_s2=u.acceleration_m_s2,
                frequency_hz=u.frequency_hz,
                max_translation_mm=u.max_translation_mm,
                max_rotation_deg=u.max_rotation_deg,
            )
        )
    return NoPositioner()


class _LatePositioner(NoPositioner):
    """Placeholder until the link is open."""


def _error(status: int, code: str, message: str, detail: dict[str, Any] | None = None, headers=None) -> JSONResponse:
    return JSONResponse({"error": message, "code": code, "detail": detail or {}}, status_code=status, headers=headers)


class BodySizeLimit:
    """Pure ASGI middleware: 413 for a request body larger than ``max_bytes`` (declared or streamed)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_bytes
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    declared = int(v)
                except ValueError:
                    declared = 0
                if declared > limit:
                    await _error(413, "payload_too_large", _too_large(declared, limit))(scope, receive, send)
                    return
        seen = 0
        too_big = False

        async def limited_receive() -> Message:
            nonlocal seen, too_big
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    too_big = True
                    raise _BodyTooLarge(seen, limit)
            return msg

        started = False

        async def tracking_send(msg: Message) -> None:
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _BodyTooLarge:
            if not started and too_big:
                await _error(413, "payload_too_large", _too_large(seen, limit))(scope, receive, send)


class RequestCounter:
    """Pure ASGI middleware: counts requests by (method, route template, status) for /metrics."""

    def __init__(self, app: ASGIApp, counts: dict) -> None:
        self.app = app
        self.counts = counts

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500

        async def tracking_send(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
            await send(msg)

        try:
            await self.app(scope, receive, tracking_send)
        finally:
            key = (scope["method"], getattr(scope.get("route"), "path", "unmatched"), status)
            self.counts[key] = self.counts.get(key, 0) + 1


class _BodyTooLarge(HTTPException):
    """Raised from the limited receive(); FastAPI passes HTTPExceptions through body parsing unchanged."""

    def __init__(self, seen: int = 0, limit: int = 0) -> None:
        super().__init__(413, _too_large(seen, limit))


def _too_large(n: int, limit: int) -> str:
    return f"the request body has {n} bytes or more; the limit is {limit} bytes (api.max_upload_bytes)"


class TokenGate:
    """Pure ASGI middleware: every mutating request under /api/ needs the bearer token (401 before anything else,
    so a bad request without a token is a 401, not a validation error that would leak what the API accepts)."""

    def __init__(self, app: ASGIApp, get_token: Callable[[], Token | None]) -> None:
        self.app = app
        self.get_token = get_token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] in MUTATING and scope["path"].startswith("/api/"):
            token = self.get_token()
            auth = dict(scope.get("headers", [])).get(b"authorization", b"").decode(errors="replace")
            scheme, _, given = auth.partition(" ")
            hdr = {"WWW-Authenticate": "Bearer"}
            if token is None:
                msg = (
                    "this API has no token configured, so nothing may be changed through it; set "
                    "STRINGPOSE_API_TOKEN (or api.token_file) and restart the API"
                )
                await _error(401, "unauthorized", msg, headers=hdr)(scope, receive, send)
                return
            if scheme.lower() != "bearer" or not given:
                msg = "this endpoint changes the rig and needs 'Authorization: Bearer <token>'"
                await _error(401, "unauthorized", msg, headers=hdr)(scope, receive, send)
                return
            if not token.matches(given.strip()):
                await _error(401, "unauthorized", "the bearer token is not the configured API token", headers=hdr)(
                    scope, receive, send
                )
                return
        await self.app(scope, receive, send)


def _make_lifespan(
    settings: Settings, link: Any | None, positioner: Any | None, store_root: Path | None, state_dir: Path | None
):
    """The app's lifespan: the store, the link, the service (``app.state``), the positioner once the link is open;
    on shutdown the jobs, the positioner and the link are closed in that order."""

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        the_link, the_positioner, service = _build_state(app, settings, link, positioner, store_root, state_dir)
        pending: list[asyncio.Task] = []
        install = _positioner_installer(app, settings, the_link, service)
        if isinstance(the_positioner, _LatePositioner) and settings.api.positioner == "emulated" and link is None:
            # the emulated positioner shares the link's session: build it when the session opens
            app.state.positioner_error = "waiting for the Zenoh session"
            the_link.on_session.append(
                lambda _s: pending.append(asyncio.get_running_loop().create_task(install(the_positioner)))
            )
            await the_link.open()
        else:
            await the_link.open()
            await install(the_positioner)
        try:
            yield
        finally:
            await app.state.jobs.shutdown()
            for t in pending:
                t.cancel()
            p = app.state.positioner
            if hasattr(p, "close"):
                try:
                    await p.close()
                except Exception as exc:
                    log.warning("closing the positioner: %s", exc)
            await the_link.close()

    return lifespan


def _build_state(app: FastAPI, settings: Settings, link, positioner, store_root, state_dir):
    """Open the store (seeding the paper's calibrations), make the link, the jobs and the service; on app.state."""
    from .service import RigService

    root = Path(store_root or settings.core.calibration_store)
    store = CalibrationStore.open(root, settings.rig.id)
    seeded = seed_paper_calibrations(store, settings.rig.designed_geometry)
    if seeded:
        log.info("seeded calibrations %s into %s", seeded, store.dir)
    the_link = link if link is not None else CoreLink(
        settings.rig.id, core_endpoints(settings), config_file=settings.zenoh.config_file
    )
    jobs = JobManager()
    # the positioner is built once the link's session is open (the emulated one shares it)
    the_positioner = positioner if positioner is not None else _LatePositioner()
    service = RigService(settings, the_link, store, jobs, the_positioner, Path(state_dir or settings.api.state_dir))
    service.homing_timeout_s = settings.api.homing_timeout_s
    the_link.on_core_up.append(service.on_core_up)
    app.state.store = store
    app.state.link = the_link
    app.state.positioner = the_positioner
    app.state.jobs = jobs
    app.state.service = service
    app.state.started_mono = time.monotonic()
    return the_link, the_positioner, service


def _positioner_installer(app: FastAPI, settings: Settings, the_link, service):
    """``install(p)``: build the configured positioner in place of the placeholder, and connect it; a positioner
    that does not connect leaves the API up (``/status`` shows why; plan-driven jobs fail clearly)."""

    async def install_positioner(p) -> None:
        if isinstance(p, _LatePositioner):
            p = build_positioner(settings, the_link)
            service.positioner = app.state.positioner = p
        if hasattr(p, "connect"):
            try:
                await p.connect()
                app.state.positioner_error = None
            except Exception as exc:  # the API stays up (status shows it); plan-driven jobs fail clearly
                app.state.positioner_error = f"{type(exc).__name__}: {exc}"
                log.error("positioner %s did not connect: %s", getattr(p, "name", "?"), exc)

    return install_positioner


def _install_error_handlers(app: FastAPI) -> None:
    """Domain errors -> HTTP codes, every error body ``{error, code, detail}`` with a message that says what was
    wrong."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError):
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return _error(exc.status, exc.code, exc.message, dict(exc.detail), headers)

    @app.exception_handler(StoreError)
    async def _store_error(request: Request, exc: StoreError):
        status, code = status_of_store_error(exc)
        return _error(status, code, str(exc))

    @app.exception_handler(_BodyTooLarge)
    async def _too_big(request: Request, exc: _BodyTooLarge):
        return _error(413, "payload_too_large", str(exc.detail))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 404:
            msg = f"no such resource {request.url.path!r}; the API is described at /docs"
        elif exc.status_code == 405:
            msg = f"{request.method} is not allowed on {request.url.path!r}"
        else:
            msg = str(exc.detail)
        return _error(exc.status_code, "http_error", msg, headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errs = []
        for e in exc.errors()[:10]:
            loc = ".".join(str(p) for p in e.get("loc", ()))
            msg = str(e.get("msg", "")).removeprefix("Value error, ")
            errs.append({"loc": loc, "msg": msg})
        text = "; ".join(f"{e['loc']}: {e['msg']}" for e in errs) or "invalid request"
        return _error(422, "invalid_input", f"invalid request: {text}", {"errors": errs})


def create_app(
    settings: Settings | None = None,
    *,
    token: Token | None = None,
    link: Any | None = None,
    positioner: Any | None = None,
    store_root: Path | None = None,
    state_dir: Path | None = None,
) -> FastAPI:
    """The control-plane app. ``token`` None means no mutating endpoint can be used (all 401)."""
    settings = settings or Settings()

    app = FastAPI(
        title="stringpose control plane",
        version=API_VERSION,
        description=(
            "Homing, calibration, evaluation and health of a stringpose rig. Reads are open; every request that "
            "changes anything needs `Authorization: Bearer <token>` (STRINGPOSE_API_TOKEN or api.token_file)."
        ),
        lifespan=_make_lifespan(settings, link, positioner, store_root, state_dir),
    )
    app.state.settings = settings
    app.state.token = token
    app.state.positioner_error = None
    app.state.http_requests = {}
    app.state.console_streams = 0  # open console streams (/metrics)
    app.state.shutting_down = lambda: False  # the server replaces it (streams end when it stops)
    _install_error_handlers(app)

    from fastapi.staticfiles import StaticFiles

    from .console import STATIC_DIR
    from .routers import calibrations, console, evaluations, health, homing, jobs, metrics, status, workspace

    for r in (health, status, homing, calibrations, evaluations, workspace, jobs, metrics, console):
        app.include_router(r.router)
    app.mount("/console/static", StaticFiles(directory=STATIC_DIR), name="console-static")

    # added last = outermost: request counting, the size limit, the token gate, then the app
    app.add_middleware(TokenGate, get_token=lambda: app.state.token)
    app.add_middleware(BodySizeLimit, max_bytes=settings.api.max_upload_bytes)
    app.add_middleware(RequestCounter, counts=app.state.http_requests)
    return app
