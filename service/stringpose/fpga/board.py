"""The board interface the core depends on: the hardware behind a small Protocol.

:class:`stringpose.fpga.client.BoardClient` implements it over UDP, against a real dVRK FPGA board or the
emulator process (``stringpose emulator``, which speaks the same protocol); a test may substitute any object
with these members. The core never imports the emulator, and uses nothing of a board beyond these members.
The types and errors they use are in :mod:`stringpose.fpga.types`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from .types import BlockRead, BoardInfo

__all__ = ["Board"]


@runtime_checkable
class Board(Protocol):
    """Six string encoders on one DQLA or two QLA boards.

    Lifecycle: ``await open()``, ``await identify()``, then a real-time read every tick; ``await close()``. The
    core's tick calls ``read_block_now()``, which waits for the reply in the caller's thread (no event loop); the
    awaited ``read_block()`` is the same read for a caller beside other tasks (the homing-mode extra reads). Neither
    raises for transport trouble (BlockRead.ok / .error, a ReadFailure, counted in ``stats``). Between its reads
    the core waits on ``fileno()`` beside its timer, and hands what arrived there to ``take_replies()`` (replies
    nobody waits for any more: late, duplicated, foreign), as the event loop's reader would.
    Every call that waits for the board takes its own ``timeout_s`` (per attempt) and ``retries`` when given, else
    the board's defaults: a caller never changes the board's settings around a call.

    Reset detection: the board calls ``on_reset(node, reason)`` (when set) on the loop thread when it sees a board
    restart, before the reading that shows it is returned. The reset sentinel (``arm_reset_sentinel``,
    ``verify_reset_sentinel``, ``reset_sentinel_marker``, ``reset_sentinel_capable``) proves between two calls that
    the board was not reset (fpga/reset_detect.py).
    """

    on_reset: Callable[[int, str], None] | None

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    async def identify(self, *, timeout_s: float | None = None, retries: int | None = None) -> BoardInfo: ...

    async def read_block(self, out: BlockRead | None = None, *, timeout_s: float | None = None,
                         retries: int | None = None) -> BlockRead: ...

    def read_block_now(self, out: BlockRead | None = None, *, timeout_s: float | None = None,
                       retries: int | None = None) -> BlockRead: ...

    def fileno(self) -> int: ...  # the descriptor its replies arrive on (-1 when closed)

    def take_replies(self) -> None: ...  # handle every reply queued there (as the event loop's reader does)

    async def preload(self, leg_index: int, value_counts: int) -> None: ...

    async def write_quadlet(self, node: int, address: int, value: int) -> None: ...  # no reply (sync out)

    async def read_latches(self, timeout_s: float | None = None) -> tuple[np.ndarray, np.ndarray] | None: ...

    async def arm_reset_sentinel(self, attempts: int = 3) -> int | None: ...

    async def verify_reset_sentinel(self, marker: int) -> str | None: ...

    @property
    def stats(self) -> dict[str, int]: ...

    @property
    def has_index_latch(self) -> bool: ...

    @property
    def index_source(self) -> Literal["latch", "live"]: ...

    @property
    def reset_sentinel_marker(self) -> int | None: ...

    @property
    def reset_sentinel_capable(self) -> bool: ...
