"""The board as the core sees it: where the core's modules get the board's interface and types from.

(The other imports of the fpga package in the core: main.py, the composition root, builds the BoardClient, and
homing_state.py uses the pure first-index algorithm of fpga/index_watch.py; sync_out.py the digital output's
register encoding of fpga/registers.py.)

The Protocol is the FPGA package's (``stringpose.fpga.board.Board``: open, close, identify, read_block_now,
read_block, fileno, take_replies, preload, read_latches, the reset sentinel, stats, has_index_latch, index_source,
on_reset); ``stringpose.fpga.client.BoardClient`` implements it over UDP, and a test may pass any object with those
members. The core never touches bytes: its tick calls ``read_block_now()`` once (the reply waited for in the tick's
thread) and gets unwrapped counts in leg order, or ``ok=False`` with the reason (a ``ReadFailure``). A board that
also has ``wait_reply_now``, ``reply_kernel_args``, ``finish_reply``, ``complete_reply`` and ``single_board`` (the
board client) serves the one compiled call instead (core/reply_tick.py); the reply's bytes then go from the client
straight into that call, never through the core's Python. Calls that
wait for the board pass their own timeout: the core never changes a board's settings around a call. What a read
gives, ``BlockRead``, is imported from its one module, fpga/types.py.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..fpga.board import Board
from ..fpga.types import BoardError, ReadFailure

__all__ = ["Board", "BoardError", "ReadFailure", "board_info_dict"]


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
