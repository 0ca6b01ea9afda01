"""Jobs: tracked asyncio tasks with ids, progress, cancel, result and error; one job at a time per rig.

A job function is ``async def fn(job: Job) -> dict`` (its result). It reports progress with
``job.progress(step, total, message, **detail)`` and may call ``job.check()`` to fail early. Raising
``JobFailed`` ends the job as failed with that message; any other exception too, with its type and text;
cancelling (``JobManager.cancel``) ends it as cancelled. Finished jobs are kept (the last ``keep`` of them).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import uuid
from collections import OrderedDict
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from .errors import Conflict, JobFailed, NotFound
from .link import retry_listener

log = logging.getLogger("stringpose.api.jobs")

QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED = "queued", "running", "succeeded", "failed", "cancelled"
FINAL_STATES = (SUCCEEDED, FAILED, CANCELLED)
MAX_NOTES = 50


@dataclass
class Progress:
    step: int = 0
    total: int = 0
    message: str = ""
    eta_s: float | None = None
    detail: dict[str, Any] = field(default_factory=dict)

    @property
    def fraction(self) -> float:
        return 0.0 if self.total <= 0 else min(1.0, self.step / self.total)


@dataclass
class Job:
    id: str
    kind: str
    rig_id: str
    params: dict[str, Any]
    state: str = QUEUED
    created_ns: int = field(default_factory=time.time_ns)
    started_ns: int | None = None
    finished_ns: int | None = None
    result: dict[str, Any] | None = None
    error: str | None = None
    _progress: Progress = field(default_factory=Progress)
    _task: asyncio.Task | None = None
    _t0_mono: float = 0.0
    _cancel_reason: str = ""
    notes: list[str] = field(default_factory=list)  # what the job met on the way (a command retried), in order

    def note(self, message: str) -> None:
        """Something the job's messages must say (a core command retried after a timeout); kept in order (at most
        MAX_NOTES) and shown in ``progress.detail.notes``."""
        if len(self.notes) < MAX_NOTES:
            self.notes.append(message)
        log.info("job %s: %s", self.id, message)

    def progress(self, step: int, total: int, message: str = "", **detail: Any) -> None:
        """Report step k of n; the time left is extrapolated from the time per step so far."""
        eta = None
        if step > 0 and total > 0 and self._t0_mono:
            elapsed = time.monotonic() - self._t0_mono
            eta = max(0.0, elapsed / step * (total - step))
        self._progress = Progress(step, total, message, eta, detail)

    def set_detail(self, **detail: Any) -> None:
        self._progress.detail.update(detail)

    @property
    def done(self) -> bool:
        return self.state in FINAL_STATES

    def to_dict(self, with_result: bool = True) -> dict[str, Any]:
        p = self._progress
        d = {
            "id": self.id,
            "kind": self.kind,
            "rig_id": self.rig_id,
            "state": self.state,
            "params": self.params,
            "created_ns": self.created_ns,
            "started_ns": self.started_ns,
            "finished_ns": self.finished_ns,
            "progress": {
                "step": p.step,
                "total": p.total,
                "fraction": p.fraction,
                "message": p.message,
                "eta_s": p.eta_s,
                "detail": {**p.detail, "notes": list(self.notes)} if self.notes else p.detail,
            },
            "error": self.error,
            "result": self.result if with_result else None,
        }
        return d


JobFn = Callable[[Job], Awaitable[dict[str, Any]]]


class JobManager:
    def __init__(self, keep: int = 100) -> None:
        self.keep = keep
        self._jobs: OrderedDict[str, Job] = OrderedDict()
        self._running: dict[str, Job] = {}  # rig id -> its running job
        self.counts: dict[str, int] = {}  # "<kind>_<state>" -> n, for /metrics
        self.listeners: list[Callable[[Job], None]] = []

    def running(self, rig_id: str) -> Job | None:
        j = self._running.get(rig_id)
        return j if j is not None and not j.done else None

    def submit(self, kind: str, rig_id: str, fn: JobFn, params: dict[str, Any] | None = None) -> Job:
        """Start a job; Conflict if the rig already runs one."""
        busy = self.running(rig_id)
        if busy is not None:
            raise Conflict(
                f"rig {rig_id!r} is busy with {busy.kind} job {busy.id} ({busy.state}); wait for it to finish "
                f"or cancel it (POST /api/v1/jobs/{busy.id}/cancel)",
                job_id=busy.id,
            )
        job = Job(id=f"{kind[:4]}-{uuid.uuid4().hex[:12]}", kind=kind, rig_id=rig_id, params=params or {})
        self._jobs[job.id] = job
        self._running[rig_id] = job
        job._task = asyncio.get_running_loop().create_task(self._run(job, fn), name=f"job-{job.id}")
        self._trim()
        return job

    async def _run(self, job: Job, fn: JobFn) -> None:
        job.state, job.started_ns, job._t0_mono = RUNNING, time.time_ns(), time.monotonic()
        retry_listener.set(job.note)  # this task's context: the link says here when it sent a command again
        try:
            result = await fn(job)
        except asyncio.CancelledError:
            job.state = CANCELLED
            job.error = job._cancel_reason or "cancelled"
        except JobFailed as exc:
            job.state, job.error = FAILED, str(exc)
        except Exception as exc:  # a bug or an unexpected failure: the job fails, the server stays up
            log.exception("job %s (%s) failed", job.id, job.kind)
            job.state, job.error = FAILED, f"{type(exc).__name__}: {exc}"
        else:
            job.state, job.result = SUCCEEDED, result
        finally:
            job.finished_ns = time.time_ns()
            if self._running.get(job.rig_id) is job:
                del self._running[job.rig_id]
            key = f"{job.kind}_{job.state}"
            self.counts[key] = self.counts.get(key, 0) + 1
            for cb in list(self.listeners):
                with contextlib.suppress(Exception):
                    cb(job)

    def get(self, job_id: str) -> Job:
        try:
            return self._jobs[job_id]
        except KeyError:
            raise NotFound(
                f"no job {job_id!r} (jobs are kept in memory until the API restarts; GET /api/v1/jobs lists them)"
            ) from None

    def list(self) -> list[Job]:
        return list(self._jobs.values())

    def cancel(self, job_id: str, reason: str = "cancelled by request") -> Job:
        job = self.get(job_id)
        if job.done:
            raise Conflict(f"job {job_id} already ended ({job.state}); nothing to cancel")
        job._cancel_reason = reason
        if job._task is not None:
            job._task.cancel()
        return job

    async def wait(self, job_id: str, timeout_s: float | None = None) -> Job:
        job = self.get(job_id)
        if job._task is not None:
            with contextlib.suppress(asyncio.CancelledError, asyncio.TimeoutError):
                await asyncio.wait_for(asyncio.shield(job._task), timeout_s)
        return job

    async def shutdown(self) -> None:
        tasks = [j._task for j in self._jobs.values() if j._task is not None and not j.done]
        for j in self._jobs.values():
            if not j.done:
                j._cancel_reason = "the API is shutting down"
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)

    def _trim(self) -> None:
        while len(self._jobs) > self.keep:
            oldest_id = next(iter(self._jobs))
            if not self._jobs[oldest_id].done:
                break
            del self._jobs[oldest_id]
