"""Shared dependencies of the routers."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from ..auth import require_token
from ..service import RigService

AUTH = [Depends(require_token)]


def service(request: Request) -> RigService:
    return request.app.state.service


def job_ref(job) -> dict:
    return {"id": job.id, "kind": job.kind, "state": job.state, "href": f"/api/v1/jobs/{job.id}"}


Svc = Annotated[RigService, Depends(service)]
