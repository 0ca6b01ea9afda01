"""Small HTTP helpers for tests that drive a running `stringpose api` process (httpx, loopback)."""

from __future__ import annotations

import json
import time

import httpx


def http_ok(url: str, timeout_s: float = 0.5) -> bool:
    """GET ``url`` answers 200 (False on any connection error: the server is not up yet)."""
    try:
        return httpx.get(url, timeout=timeout_s).status_code == 200
    except httpx.HTTPError:
        return False


def api_status(c: httpx.Client) -> dict:
    """GET /api/v1/status as a dict, or {} while the API does not answer."""
    try:
        return c.get("/api/v1/status").json()
    except (httpx.HTTPError, ValueError):
        return {}


def wait_job(c: httpx.Client, job_id: str, timeout_s: float, proc=None) -> dict:
    """Long-poll a job until it ends -> its JSON; fails if ``proc`` (the API's Proc) dies or the time runs out."""
    deadline = time.monotonic() + timeout_s
    j: dict = {}
    while time.monotonic() < deadline:
        j = c.get(f"/api/v1/jobs/{job_id}", params={"wait_s": 2.0}).json()
        if j["state"] in ("succeeded", "failed", "cancelled"):
            return j
        if proc is not None and not proc.alive():
            raise AssertionError(f"API died: {proc.log()[-3000:]}")
    raise AssertionError(f"job {job_id} not done after {timeout_s} s: {json.dumps(j)[:2000]}")
