"""The workspace analysis behind ``GET /api/v1/workspace``: computed off the event loop, once per question.

A report costs seconds of CPU (kinematics/workspace.py), the answer depends only on the geometry (its digest),
the workspace and the query, and the same few questions are asked again and again (a dashboard, the operator's
CLI, the docs): so each is computed once, in a worker thread (``asyncio.to_thread``: the event loop keeps serving
the jobs and the status), with one thread only (the API often shares the host with the 1 kHz core, which must not
lose its CPU to a report), and kept in a small LRU cache. Concurrent requests for the same report wait for the one
computation; a waiter that goes away does not cancel it (the next request gets it).
"""

from __future__ import annotations

import asyncio
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from ..kinematics import workspace as ws
from ..kinematics.geometry import Geometry

DEFAULT_POSES = 2000
SLICE_GRID = 41
MAX_ENTRIES = 32


class WorkspaceAnalyses:
    """Reports and figures per (geometry digest, workspace, query). The configured workspace is fixed per API."""

    def __init__(self, limits: ws.WorkspaceLimits, max_entries: int = MAX_ENTRIES, workers: int = 1) -> None:
        self.limits = limits
        self.max_entries = max_entries
        self.workers = workers
        self._entries: OrderedDict[tuple, asyncio.Task] = OrderedDict()
        self.computed = 0  # computations started (for tests and metrics)

    def _key(self, kind: str, geometry: Geometry, *rest: Any) -> tuple:
        return (kind, geometry.digest(), self.limits.key(), ws.CORE, *rest)

    async def _get(self, key: tuple, fn: Callable[[], Any]) -> tuple[Any, bool]:
        """(value, cached) for ``key``; computes ``fn`` in a thread unless a computation is done or under way."""
        task = self._entries.get(key)
        cached = task is not None and task.done()
        if task is None:
            self.computed += 1
            task = asyncio.get_running_loop().create_task(asyncio.to_thread(fn))
            self._entries[key] = task
            while len(self._entries) > self.max_entries:
                old_key, old = next(iter(self._entries.items()))
                if not old.done():  # never drop one under way (its waiters hold it anyway); the cache may overfill
                    break
                del self._entries[old_key]
        self._entries.move_to_end(key)
        try:
            value = await asyncio.shield(task)
        except Exception:  # a failed computation is not kept (a cancelled waiter is no failure: BaseException)
            if self._entries.get(key) is task:
                del self._entries[key]
            raise
        return value, cached

    async def report(self, geometry: Geometry, n_poses: int = DEFAULT_POSES, seed: int = 0,
                     with_slices: bool = False) -> dict[str, Any]:  # fmt: skip
        """The report of ``kinematics.workspace.analyze`` (the core's seed set), with ``cached``.

        The Monte-Carlo part and the slices are cached apart (the slices do not depend on the number of poses), and
        the geometry's name is not part of a key: two ids of one geometry share a report (the caller names it)."""
        limits, workers = self.limits, self.workers
        mc, cached = await self._get(
            self._key("poses", geometry, int(n_poses), int(seed)),
            lambda: ws.analyze(geometry, limits, n_poses=n_poses, seed=seed, with_slices=False, workers=workers),
        )
        report = {**mc, "timing_s": dict(mc["timing_s"]), "cached": cached}
        if with_slices:

            def compute_slices() -> tuple[list[dict[str, Any]], float]:
                t0 = time.perf_counter()
                return ws.slices(geometry, limits, SLICE_GRID, workers=workers), time.perf_counter() - t0

            (slices, elapsed), slices_cached = await self._get(
                self._key("slices", geometry, SLICE_GRID), compute_slices
            )
            report.update(slices=slices, slice_grid=SLICE_GRID, cached=cached and slices_cached)
            report["timing_s"].update(slices=elapsed, total=report["timing_s"]["poses"] + elapsed)
        return report

    async def plot(self, geometry: Geometry, n_poses: int = DEFAULT_POSES, seed: int = 0) -> bytes:
        """The slices' figure (PNG) of the report with slices."""
        report = await self.report(geometry, n_poses, seed, with_slices=True)

        def draw() -> bytes:
            from ..kinematics.workspace_plot import plot_png

            return plot_png({**report, "geometry": {**report["geometry"], "name": geometry.name}})

        png, _cached = await self._get(self._key("plot", geometry, int(n_poses), int(seed), geometry.name), draw)
        return png
