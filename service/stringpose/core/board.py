"""The board as the core sees it: a small Protocol (the FPGA client and test fakes implement it).

The shape is the one agreed in the interface contract between the work streams; the real implementation is
``stringpose.fpga.client.BoardClient``. The core never touches bytes: it awaits ``read_block()`` once per tick
and gets unwrapped counts in leg order, or ``ok=False`` with the reason.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


class BlockReadLike(Protocol):
    """One real-time block read.

    ok:          True when a well-formed reply arrived for this request
    error:       'timeout' | 'malformed' | 'dropped' | None
    counts:      (6,) int64 unwrapped continuous board counts, leg order, sign per configured direction
    index_live:  (6,) bool live index (I) level
    board_ticks: board timestamp (49.152 MHz ticks since the previous block read)
    t_ns:        host wall clock (time.time_ns) when the reply arrived (or when the read gave up)
    t_mono_ns:   host monotonic clock (time.monotonic_ns), same instant
    """

    ok: bool
    error: str | None
    counts: np.ndarray
    index_live: np.ndarray
    board_ticks: int
    t_ns: int
    t_mono_ns: int


@runtime_checkable
class Board(Protocol):
    """What the core needs from a board (real client or fake)."""

    async def open(self) -> None: ...
    async def close(self) -> None: ...
    async def identify(self) -> Any: ...
    async def read_block(self) -> BlockReadLike: ...
    async def read_latches(self) -> tuple[np.ndarray, np.ndarray]: ...


def board_info_dict(info: Any) -> dict[str, Any]:
    """A BoardInfo (dataclass or similar) -> a plain msgpack-able dict (for status and /config)."""
    if info is None:
        return {}
    if isinstance(info, dict):
        items = info.items()
    elif hasattr(info, "__dataclass_fields__"):
        items = ((k, getattr(info, k)) for k in info.__dataclass_fields__)
    else:
        items = ((k, v) for k, v in vars(info).items() if not k.startswith("_"))
    out: dict[str, Any] = {}
    for k, v in items:
        if isinstance(v, bool | int | float | str) or v is None:
            out[k] = v
        elif isinstance(v, np.integer | np.floating | np.bool_):
            out[k] = v.item()
        elif isinstance(v, list | tuple | np.ndarray):
            out[k] = [x.item() if hasattr(x, "item") else x for x in v]
        else:
            out[k] = str(v)
    return out
