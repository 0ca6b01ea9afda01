"""Following a control-plane job in the terminal: a progress bar (rich) or a line per change (--plain)."""

from __future__ import annotations

import time
from collections.abc import Callable

from stringpose_client.rest import ApiClient, ApiError, Job, JobFailed

from .common import CliError


def _eta(job: Job) -> str:
    e = job.progress.eta_s
    if e is None:
        return ""
    return f"{e:.0f} s left" if e < 120 else f"{e / 60:.1f} min left"


def follow_job(api: ApiClient, job: Job, *, label: str, plain: bool, timeout_s: float | None = None,
               extra: Callable[[Job], str] | None = None, console=None) -> Job:
    """Wait for ``job`` to end, showing its progress; returns it when it succeeded.

    A failed or cancelled job raises CliError with the server's message. Ctrl-C cancels the job on the server
    (it would otherwise keep moving the robot) and re-raises KeyboardInterrupt."""
    try:
        if plain:
            return _follow_plain(api, job, label, timeout_s, extra)
        return _follow_rich(api, job, label, timeout_s, extra, console)
    except KeyboardInterrupt:
        try:
            api.cancel(job.id)
            print(f"\ncancelled {job.kind} job {job.id} on the server", flush=True)
        except ApiError as exc:
            print(f"\ncould not cancel job {job.id}: {exc}", flush=True)
        raise
    except JobFailed as exc:
        raise CliError(str(exc)) from None
    except TimeoutError as exc:
        raise CliError(str(exc)) from None


def _follow_plain(api, job, label, timeout_s, extra) -> Job:
    last = None
    last_print = 0.0

    def show(j: Job) -> None:
        nonlocal last, last_print
        p = j.progress
        key = (j.state, p.step, p.message)
        now = time.monotonic()
        if key != last and (now - last_print >= 1.0 or j.done or p.step != (last or (0, -1))[1]):
            more = "" if extra is None else f" {extra(j)}"
            eta = _eta(j)
            print(f"{label}: {j.state} {p.step}/{p.total} {p.message}{more}{' (' + eta + ')' if eta else ''}",
                  flush=True)
            last, last_print = key, now

    return api.wait(job.id, timeout_s=timeout_s, on_progress=show)


def _follow_rich(api, job, label, timeout_s, extra, console) -> Job:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    cols = (
        SpinnerColumn(),
        TextColumn(f"[bold]{label}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[eta]}"),
        TextColumn("{task.fields[message]}"),
    )
    with Progress(*cols, console=console, transient=False) as prog:
        task = prog.add_task(label, total=None, eta="", message="")

        def show(j: Job) -> None:
            p = j.progress
            msg = p.message if extra is None else f"{p.message} {extra(j)}"
            prog.update(task, total=p.total or None, completed=p.step, eta=_eta(j), message=msg[:90])

        final = api.wait(job.id, timeout_s=timeout_s, on_progress=show)
        prog.update(task, completed=final.progress.total or final.progress.step, eta="", message="done")
        return final
