"""Homing: index latches -> offsets, and knowing whether a saved homing still holds after a core restart.

Offsets (contracts): ``absolute_count = board_count + offset``. Each encoder's first index pulse sits at a
recorded absolute position ``first_index_mm`` (config ``rig.encoder.first_index_mm``), i.e. at absolute count
``round(first_index_mm * counts_per_mm)``. When the board latched its counter ``latched`` at that pulse,

    offset = first_index_abs_counts - latched

Saved homing (``HomingState``): the offsets plus a fingerprint of the board taken right after homing: its
identity (hardware, firmware, board id) and every channel's index-latch state (latch counter = index edges
seen since power-up mod 256, and the counter value latched at the latest edge). A board reset clears those
(counter 0, latched 0) and restarts every counter at 0 wherever the strings are, so the saved offsets would be
wrong. ``board_reset_reason`` compares a fresh counters reply with the fingerprint:

* identity changed -> a different board (or one that re-identified differently): reset;
* a latch counter unchanged but its latched value changed, or a latch counter back at 0: reset;
* a latch counter moved on (a string passed an index since): the new latched count + the saved offset must
  land on one of that encoder's index pulses (within ``tolerance_counts``), else reset.

Without latch data (a stock board whose core does not report latches) nothing can prove the board kept its
counters, so the saved homing is not trusted: a wrong pose must never be valid.

The reset sentinel (see ``stringpose.core.runtime``) is the stronger proof and works on stock boards too: the
core arms a random marker in a spare channel when homing begins and returns it; it is saved here
(``reset_sentinel``) and sent back with the offsets after a core restart, and the core refuses them when the
board no longer reads it. A saved homing with a marker therefore needs no latch fingerprint.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..calibration.store import replace_file_atomic
from ..config import EncoderConfig

N_LEGS = 6
MAX_LEGS = 8  # seven or eight strings on one DQLA
IDENTITY_KEYS = ("hardware", "firmware", "board_id", "node", "n_channels", "has_index_latch")


def first_index_abs_counts(encoder: EncoderConfig) -> np.ndarray:
    """(n,) int64 absolute count of each encoder's first index pulse (one per string)."""
    return np.round(np.asarray(encoder.first_index_mm, dtype=float) * encoder.counts_per_mm).astype(np.int64)


def offsets_from_latches(latched_counts: np.ndarray, encoder: EncoderConfig) -> np.ndarray:
    """(n,) board counts latched at the first index pulses -> (n,) int64 homing offsets (counts)."""
    return first_index_abs_counts(encoder) - np.asarray(latched_counts, dtype=np.int64)


def board_identity(reply: dict[str, Any]) -> dict[str, Any]:
    """The identifying facts of the board from a counters reply's ``board_info`` map (missing keys left out)."""
    info = reply.get("board_info") or {}
    if not isinstance(info, dict):
        return {}
    return {k: info[k] for k in IDENTITY_KEYS if k in info and isinstance(info[k], int | str | bool | float)}


def latches_of(reply: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
    """(latch_counter (n,), latched_counts (n,)) from a counters reply, or None when it has no latch data."""
    lc, lv = reply.get("latch_counter"), reply.get("latched_counts")
    if not isinstance(lc, list | tuple) or not isinstance(lv, list | tuple) or len(lc) != len(lv):
        return None
    if not N_LEGS <= len(lc) <= MAX_LEGS:
        return None
    if any(v is None for v in list(lc) + list(lv)):
        return None
    return np.asarray(lc, dtype=np.int64), np.asarray(lv, dtype=np.int64)


@dataclass(frozen=True)
class HomingState:
    """A completed homing, as saved by the API."""

    offsets_counts: tuple[int, ...]
    homed_ns: int
    board: dict[str, Any]
    latch_counter: tuple[int, ...] | None
    latched_counts: tuple[int, ...] | None
    job_id: str = ""
    reset_sentinel: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "offsets_counts": list(self.offsets_counts),
            "homed_ns": self.homed_ns,
            "board": self.board,
            "latch_counter": None if self.latch_counter is None else list(self.latch_counter),
            "latched_counts": None if self.latched_counts is None else list(self.latched_counts),
            "job_id": self.job_id,
            "reset_sentinel": self.reset_sentinel,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HomingState:
        off = [int(v) for v in d["offsets_counts"]]
        if not N_LEGS <= len(off) <= MAX_LEGS:
            raise ValueError(f"saved homing has {len(off)} offsets, expected {N_LEGS} to {MAX_LEGS}")
        lc, lv = d.get("latch_counter"), d.get("latched_counts")
        return cls(
            offsets_counts=tuple(off),
            homed_ns=int(d["homed_ns"]),
            board=dict(d.get("board") or {}),
            latch_counter=None if lc is None else tuple(int(v) for v in lc),
            latched_counts=None if lv is None else tuple(int(v) for v in lv),
            job_id=str(d.get("job_id", "")),
            reset_sentinel=None if d.get("reset_sentinel") is None else int(d["reset_sentinel"]),
        )


def board_reset_reason(
    saved: HomingState, reply: dict[str, Any], encoder: EncoderConfig, tolerance_counts: int = 3
) -> str | None:
    """None when the board demonstrably kept its counters since ``saved``; else why it must be re-homed."""
    ident = board_identity(reply)
    for k, v in saved.board.items():
        if k in ident and ident[k] != v:
            return f"the board's {k} is now {ident[k]!r}, it was {v!r} when homed: a different or reset board"
    if saved.latch_counter is None or saved.latched_counts is None:
        return "the saved homing has no index-latch fingerprint, so a board reset cannot be ruled out"
    now = latches_of(reply)
    if now is None:
        return "the core reports no index-latch data, so a board reset cannot be ruled out"
    lc_now, lv_now = now
    lc_then = np.asarray(saved.latch_counter, dtype=np.int64)
    lv_then = np.asarray(saved.latched_counts, dtype=np.int64)
    off = np.asarray(saved.offsets_counts, dtype=np.int64)
    index_abs = first_index_abs_counts(encoder)
    pulses = index_abs[:, None] + encoder.index_spacing_counts * np.arange(3)[None, :]
    if len(off) != len(index_abs) or len(lc_now) != len(off):
        return f"the saved homing has {len(off)} strings; the rig now has {len(index_abs)}: re-home"
    for i in range(len(off)):
        leg = i + 1
        if lc_then[i] != 0 and lc_now[i] == 0:
            return f"leg {leg}'s index-latch counter went back to 0 (it was {lc_then[i]}): the board was reset"
        if lc_now[i] == lc_then[i]:
            if lv_now[i] != lv_then[i]:
                return (
                    f"leg {leg}'s latched count changed ({lv_then[i]} -> {lv_now[i]}) with no new index edge: "
                    "the board was reset"
                )
            continue
        # new index edges since homing: the latest must sit on one of this encoder's pulses
        abs_latched = lv_now[i] + off[i]
        if int(np.min(np.abs(pulses[i] - abs_latched))) > tolerance_counts:
            return (
                f"leg {leg} latched a new index edge at absolute count {abs_latched} with the saved offset, "
                f"which is no index pulse of that encoder ({pulses[i].tolist()}): the counters restarted"
            )
    return None


class HomingStateFile:
    """The saved homing of one rig: ``<state_dir>/<rig>/homing.json`` (written atomically)."""

    def __init__(self, state_dir: Path, rig_id: str) -> None:
        self.path = Path(state_dir) / rig_id / "homing.json"

    def load(self) -> HomingState | None:
        try:
            return HomingState.from_dict(json.loads(self.path.read_bytes()))
        except FileNotFoundError:
            return None
        except (ValueError, KeyError, TypeError):
            return None

    def save(self, state: HomingState) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        replace_file_atomic(self.path, json.dumps(state.to_dict(), indent=1).encode())

    def drop(self) -> None:
        if self.path.exists():
            self.path.unlink()
