"""The board interface the core depends on: the hardware behind a small Protocol.

:class:`stringpose.fpga.client.BoardClient` implements it over UDP, against a real dVRK FPGA board or the
emulator process (``stringpose emulator``, which speaks the same protocol); a test may substitute any object
with these members. The core never imports the emulator.
"""

from __future__ import annotations

from typing import Literal, Protocol, runtime_checkable

import numpy as np

from .client import BlockRead, BoardInfo


@runtime_checkable
class Board(Protocol):
    """Six string encoders on one DQLA or two QLA boards.

    Lifecycle: ``await open()``, ``await identify()``, then ``await read_block()`` every tick; ``await close()``.
    read_block never raises for transport trouble (BlockRead.ok / .error, counted in ``stats``).
    """

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    async def identify(self) -> BoardInfo: ...

    async def read_block(self, out: BlockRead | None = None) -> BlockRead: ...

    async def preload(self, leg_index: int, value_counts: int) -> None: ...

    async def read_latches(self, timeout_s: float | None = None) -> tuple[np.ndarray, np.ndarray] | None: ...

    @property
    def stats(self) -> dict[str, int]: ...

    @property
    def has_index_latch(self) -> bool: ...

    @property
    def index_source(self) -> Literal["latch", "live"]: ...
