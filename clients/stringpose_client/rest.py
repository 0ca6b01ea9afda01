"""A small REST client of the stringpose control plane (``stringpose api``), with typed errors.

    from stringpose_client.rest import ApiClient, Conflict

    with ApiClient("http://127.0.0.1:8000") as api:          # token: $STRINGPOSE_API_TOKEN or token_file=...
        print(api.status()["homed"])
        job = api.start_homing()
        job = api.wait(job.id, on_progress=lambda j: print(j.progress.message))
        api.activate("paper-table2")

Only httpx is needed (nothing of the service). Every error the server gives becomes an :class:`ApiError`
subclass carrying the server's message (``str(exc)``), its machine-readable ``code``, the HTTP ``status`` and
``detail``: :class:`Unauthorized` (401), :class:`NotFound` (404), :class:`Conflict` (409: busy, not homed,
homing mode), :class:`BadRequest` (400/422: invalid input), :class:`PayloadTooLarge` (413),
:class:`UnsupportedMediaType` (415), :class:`CoreRefused` (502), :class:`Unavailable` (503: the core or the
positioner), :class:`ServerError` (other 5xx). When no server answers at all: :class:`ApiUnreachable`.
A job that ends badly raises :class:`JobFailed` / :class:`JobCancelled` from :meth:`ApiClient.wait`.

Reads need no token; anything that changes the rig needs ``Authorization: Bearer <token>``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

DEFAULT_URL = "http://127.0.0.1:8000"
TOKEN_ENV = "STRINGPOSE_API_TOKEN"
FINAL_STATES = ("succeeded", "failed", "cancelled")


# ---------------------------------------------------------------------------------------------------- errors
class ApiError(Exception):
    """An error answer of the API. ``str(exc)`` is the server's message (what was wrong and what to do)."""

    status: int = 0

    def __init__(self, message: str, *, status: int = 0, code: str = "", detail: Mapping[str, Any] | None = None,
                 method: str = "", url: str = "") -> None:
        super().__init__(message)
        self.message = message
        self.status = status or type(self).status
        self.code = code
        self.detail = dict(detail or {})
        self.method = method
        self.url = url


class BadRequest(ApiError):
    """400 / 422: the request was invalid (the message says which value and why); nothing was changed."""

    status = 422


class Unauthorized(ApiError):
    """401: no or a wrong bearer token."""

    status = 401


class Forbidden(ApiError):
    status = 403


class NotFound(ApiError):
    """404: unknown id or path."""

    status = 404


class MethodNotAllowed(ApiError):
    status = 405


class Conflict(ApiError):
    """409: the rig is busy with another job, not homed, in homing mode, or the thing already exists."""

    status = 409


class PayloadTooLarge(ApiError):
    status = 413


class UnsupportedMediaType(ApiError):
    status = 415


class ServerError(ApiError):
    """5xx other than 502/503: a bug or a damaged store on the server."""

    status = 500


class CoreRefused(ServerError):
    """502: the core answered a command with ok = false."""

    status = 502


class Unavailable(ServerError):
    """503: the core (or the positioner) is not reachable from the API."""

    status = 503


class ApiUnreachable(ApiError):
    """No HTTP answer at all (connection refused, timeout)."""


class JobFailed(ApiError):
    """A job ended as failed; ``job`` holds its last state, ``str(exc)`` its error message."""

    def __init__(self, message: str, job: Job) -> None:
        super().__init__(message, code="job_failed")
        self.job = job


class JobCancelled(JobFailed):
    pass


_BY_STATUS: dict[int, type[ApiError]] = {
    400: BadRequest,
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    405: MethodNotAllowed,
    409: Conflict,
    413: PayloadTooLarge,
    415: UnsupportedMediaType,
    422: BadRequest,
    502: CoreRefused,
    503: Unavailable,
}


def error_from_response(resp: httpx.Response) -> ApiError:
    """The typed error for a non-2xx response (the API's ``{"error", "code", "detail"}`` body, or FastAPI's)."""
    message, code, detail = "", "", {}
    try:
        body = resp.json()
    except ValueError:
        body = None
    if isinstance(body, dict):
        if isinstance(body.get("error"), str):
            message = body["error"]
            code = str(body.get("code", ""))
            detail = body.get("detail") if isinstance(body.get("detail"), dict) else {}
        elif "detail" in body:  # FastAPI's default shape
            d = body["detail"]
            message = d if isinstance(d, str) else json.dumps(d)[:2000]
    if not message:
        message = (resp.text or resp.reason_phrase or "no message")[:2000]
    cls = _BY_STATUS.get(resp.status_code) or (ServerError if resp.status_code >= 500 else ApiError)
    req = resp.request
    return cls(message, status=resp.status_code, code=code, detail=detail, method=req.method, url=str(req.url))


# ---------------------------------------------------------------------------------------------------- jobs
@dataclass(frozen=True)
class Progress:
    step: int = 0
    total: int = 0
    fraction: float = 0.0
    message: str = ""
    eta_s: float | None = None
    detail: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Job:
    """A job as the API reports it (``GET /api/v1/jobs/{id}``)."""

    id: str
    kind: str
    state: str  # queued | running | succeeded | failed | cancelled
    progress: Progress = Progress()
    result: dict[str, Any] | None = None
    error: str | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def done(self) -> bool:
        return self.state in FINAL_STATES

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Job:
        p = d.get("progress") or {}
        return cls(
            id=str(d["id"]),
            kind=str(d.get("kind", "")),
            state=str(d.get("state", "")),
            progress=Progress(
                step=int(p.get("step", 0) or 0),
                total=int(p.get("total", 0) or 0),
                fraction=float(p.get("fraction", 0.0) or 0.0),
                message=str(p.get("message", "") or ""),
                eta_s=p.get("eta_s"),
                detail=dict(p.get("detail") or {}),
            ),
            result=d.get("result"),
            error=d.get("error"),
            raw=dict(d),
        )


def load_token(token: str | None = None, token_file: str | Path | None = None, env: str = TOKEN_ENV) -> str | None:
    """The bearer token: ``token``, else the first line of ``token_file``, else ``$STRINGPOSE_API_TOKEN``."""
    if token:
        return token.strip()
    if token_file:
        p = Path(token_file)
        try:
            lines = p.read_text().splitlines()
        except OSError as exc:
            raise ValueError(f"cannot read the API token file {p}: {exc.strerror}") from None
        if not lines or not lines[0].strip():
            raise ValueError(f"the API token file {p} is empty; its first line must be the token")
        return lines[0].strip()
    value = os.environ.get(env, "").strip()
    return value or None


# ---------------------------------------------------------------------------------------------------- the client
class ApiClient:
    """Synchronous client of the control plane.

    url:        base URL (default http://127.0.0.1:8000)
    token:      bearer token; else ``token_file``'s first line; else $STRINGPOSE_API_TOKEN; None: reads only
    timeout_s:  per request (long-polls add their wait)
    """

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None, *, token_file: str | Path | None = None,
                 timeout_s: float = 10.0, transport: httpx.BaseTransport | None = None) -> None:
        self.url = url.rstrip("/")
        self.token = load_token(token, token_file)
        self.timeout_s = timeout_s
        self._http = httpx.Client(base_url=self.url, timeout=timeout_s, transport=transport)

    # ------------------------------------------------------------------ plumbing
    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> ApiClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _headers(self, auth: bool) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if auth and self.token else {}

    def request(self, method: str, path: str, *, auth: bool = False, timeout_s: float | None = None,
                **kwargs: Any) -> httpx.Response:
        """One request; a non-2xx answer raises its typed ApiError, no answer raises ApiUnreachable."""
        headers = {**self._headers(auth), **kwargs.pop("headers", {})}
        try:
            resp = self._http.request(method, path, headers=headers, timeout=timeout_s or self.timeout_s, **kwargs)
        except httpx.TimeoutException:
            raise ApiUnreachable(
                f"the API at {self.url} did not answer {method} {path} within {timeout_s or self.timeout_s:g} s; "
                "is it overloaded or stuck? (check its log)", method=method, url=self.url + path) from None
        except httpx.TransportError as exc:
            raise ApiUnreachable(
                f"no API answered at {self.url} ({type(exc).__name__}: {exc}); is `stringpose api` (or "
                "`stringpose run`) running there?", method=method, url=self.url + path) from None
        if resp.status_code >= 400:
            raise error_from_response(resp)
        return resp

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self.request(method, path, **kwargs).json()

    # ------------------------------------------------------------------ health
    def healthz(self) -> dict[str, Any]:
        return self._json("GET", "/healthz")

    def status(self) -> dict[str, Any]:
        """``/api/v1/status``: core alive, board link, loop rate/lateness, homed, calibration, last sample."""
        return self._json("GET", "/api/v1/status")

    def metrics(self) -> str:
        return self.request("GET", "/metrics").text

    # ------------------------------------------------------------------ homing
    def start_homing(self, *, timeout_s: float | None = None, gesture: bool = True) -> Job:
        body: dict[str, Any] = {"gesture": gesture}
        if timeout_s is not None:
            body["timeout_s"] = timeout_s
        return self._job_ref(self._json("POST", "/api/v1/homing", json=body, auth=True))

    def homing(self) -> dict[str, Any]:
        """The saved homing (offsets, board fingerprint) and the core's homing state."""
        return self._json("GET", "/api/v1/homing")

    # ------------------------------------------------------------------ calibrations
    def calibrations(self) -> dict[str, Any]:
        """``{"active": id, "calibrations": [summary...], "problems": [...]}``."""
        return self._json("GET", "/api/v1/calibrations")

    def calibration(self, cal_id: str) -> dict[str, Any]:
        return self._json("GET", f"/api/v1/calibrations/{_seg(cal_id)}")

    def active_calibration(self) -> dict[str, Any]:
        return self._json("GET", "/api/v1/calibrations/active")

    def calibration_dataset(self, cal_id: str, fmt: str = "json") -> Any:
        r = self.request("GET", f"/api/v1/calibrations/{_seg(cal_id)}/dataset", params={"format": fmt})
        return r.text if fmt == "csv" else r.json()

    def calibrate_plan(self, plan: Mapping[str, Any] | None = None, *, holdout_every: int = 5,
                       activate: bool = False, initial: str = "designed", note: str = "", model: str = "paper") -> Job:
        """Start a calibration through the positioner; ``plan`` as the API's PlanSpec (default: the paper's);
        ``model``: paper | paper+scale | offsets[+registration][+tcp][+scale] | select (the API's
        CalibrationRequest.model)."""
        body = {"plan": dict(plan or {}), "holdout_every": holdout_every, "activate": activate,
                "initial": initial, "note": note, "model": model}
        return self._job_ref(self._json("POST", "/api/v1/calibrations", json=body, auth=True))

    def calibrate_dataset(self, dataset: Mapping[str, Any], *, holdout_every: int = 5, activate: bool = False,
                          initial: str = "designed", note: str = "", model: str = "paper") -> Job:
        """Solve offline from ``{"raw_lengths_mm": [[n]...], "poses": [[6]...]}`` (n: the rig's strings, 6-8)."""
        body = {"dataset": dict(dataset), "holdout_every": holdout_every, "activate": activate,
                "initial": initial, "note": note, "model": model}
        return self._job_ref(self._json("POST", "/api/v1/calibrations", json=body, auth=True))

    def upload_dataset(self, data: bytes | str | Path, *, content_type: str | None = None, holdout_every: int = 5,
                       activate: bool = False, initial: str = "designed", note: str = "",
                       model: str = "paper") -> Job:
        """Upload a dataset file (JSON or CSV; a Path's suffix picks the type) and solve it offline."""
        if isinstance(data, Path):
            if content_type is None:
                content_type = "text/csv" if data.suffix.lower() == ".csv" else "application/json"
            try:
                data = data.read_bytes()
            except OSError as exc:
                raise ValueError(f"cannot read the dataset file {data}: {exc.strerror}") from None
        if isinstance(data, str):
            data = data.encode()
        ctype = content_type or ("application/json" if data.lstrip()[:1] in (b"{", b"[") else "text/csv")
        params = {"holdout_every": holdout_every, "activate": str(activate).lower(), "initial": initial, "note": note,
                  "model": model}
        return self._job_ref(self._json("POST", "/api/v1/calibrations/upload", content=data, params=params,
                                        headers={"Content-Type": ctype}, auth=True))

    def activate(self, cal_id: str) -> dict[str, Any]:
        """Send a stored calibration to the core (it switches between two ticks); any earlier id rolls back."""
        return self._json("POST", f"/api/v1/calibrations/{_seg(cal_id)}/activate", auth=True)

    # ------------------------------------------------------------------ evaluations
    def start_evaluation(self, *, calibration_id: str | None = None, shells: list[int] | None = None,
                         motions: list[str] | None = None, acquisition: Mapping[str, Any] | None = None) -> Job:
        """The paper's accuracy test (140 + 140 poses by default) with a calibration and the designed geometry."""
        body: dict[str, Any] = {}
        if calibration_id is not None:
            body["calibration_id"] = calibration_id
        if shells is not None:
            body["shells"] = list(shells)
        if motions is not None:
            body["motions"] = list(motions)
        if acquisition is not None:
            body["acquisition"] = dict(acquisition)
        return self._job_ref(self._json("POST", "/api/v1/evaluations", json=body, auth=True))

    def evaluations(self) -> list[Any]:
        return self._json("GET", "/api/v1/evaluations").get("evaluations", [])

    def evaluation(self, eval_id: str) -> dict[str, Any]:
        return self._json("GET", f"/api/v1/evaluations/{_seg(eval_id)}")

    def evaluation_table(self, eval_id: str) -> str:
        return self.request("GET", f"/api/v1/evaluations/{_seg(eval_id)}/table").text

    def evaluation_plot(self, eval_id: str) -> bytes:
        """The PNG of error against displacement, before and after calibration."""
        return self.request("GET", f"/api/v1/evaluations/{_seg(eval_id)}/plot.png", timeout_s=60.0).content

    # ------------------------------------------------------------------ workspace analysis
    def workspace(
        self, *, calibration: str | None = None, poses: int | None = None, slices: bool = False, timeout_s: float = 60.0
    ) -> dict[str, Any]:
        """Where a calibration's poses are singular, ambiguous or valid, the sensitivity and the quantization
        region, over the API's configured workspace (default: the active calibration). Seconds of CPU on the
        server the first time (then cached): hence the longer timeout."""
        params: dict[str, Any] = {"slices": str(slices).lower()}
        if calibration is not None:
            params["calibration"] = calibration
        if poses is not None:
            params["poses"] = poses
        return self._json("GET", "/api/v1/workspace", params=params, timeout_s=timeout_s)

    def workspace_plot(self, *, calibration: str | None = None, timeout_s: float = 60.0) -> bytes:
        """The PNG of the workspace's slices (region per cell, quantization contours)."""
        params = {"calibration": calibration} if calibration is not None else None
        return self.request("GET", "/api/v1/workspace/plot.png", params=params, timeout_s=timeout_s).content

    # ------------------------------------------------------------------ jobs
    def jobs(self) -> list[Job]:
        return [Job.from_dict(j) for j in self._json("GET", "/api/v1/jobs").get("jobs", [])]

    def job(self, job_id: str, *, wait_s: float = 0.0) -> Job:
        """A job's state; with ``wait_s`` the server holds the answer up to that long until the job ends."""
        params = {"wait_s": wait_s} if wait_s > 0 else None
        d = self._json("GET", f"/api/v1/jobs/{_seg(job_id)}", params=params, timeout_s=self.timeout_s + wait_s)
        return Job.from_dict(d)

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self._json("POST", f"/api/v1/jobs/{_seg(job_id)}/cancel", auth=True)

    def wait(self, job_id: str, *, timeout_s: float | None = None, poll_s: float = 0.5,
             on_progress: Callable[[Job], None] | None = None) -> Job:
        """Follow a job until it ends; returns it when it succeeded.

        Raises JobFailed / JobCancelled (with the job's error message) when it did not, TimeoutError after
        ``timeout_s`` (the job keeps running on the server: cancel it if you want it stopped).
        ``on_progress(job)`` is called with every state seen (about every ``poll_s``)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        job: Job | None = None
        while True:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                seen = "not seen" if job is None else f"still {job.state} ({job.progress.message})"
                raise TimeoutError(f"job {job_id} {seen} after {timeout_s:g} s; it keeps running on the server: "
                                   f"cancel it with POST /api/v1/jobs/{job_id}/cancel")
            job = self.job(job_id, wait_s=min(poll_s, left) if left is not None else poll_s)
            if on_progress is not None:
                on_progress(job)
            if job.state == "succeeded":
                return job
            if job.state == "cancelled":
                raise JobCancelled(f"{job.kind} job {job.id} was cancelled: {job.error or 'cancelled'}", job)
            if job.state == "failed":
                raise JobFailed(f"{job.kind} job {job.id} failed: {job.error or 'no message'}", job)

    @staticmethod
    def _job_ref(d: Mapping[str, Any]) -> Job:
        return Job.from_dict(d)


def _seg(s: str) -> str:
    """A path segment, percent-encoded (ids are plain names, but never let one change the path)."""
    from urllib.parse import quote

    return quote(str(s), safe="")
