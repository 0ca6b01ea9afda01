"""Synthetic recordings for the export tests and bench: written with the recorder's own writer
(``stringpose_client.recording_format.RecordingWriter``), with a known motion, clock and invalid stretches."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from stringpose.kinematics.rotations import quat_wxyz_from_euler_zyx
from stringpose_client.messages import Flags, encode_pose_fields
from stringpose_client.recording_format import T_TRAILER, RecordingWriter, header_map, trailer_map

TICKS_PER_MS = 49_152


def walking(t_s: float) -> tuple[list[float], list[float]]:
    """A head nodding and swaying: (pos_mm, euler_zyx_rad) at t_s."""
    pos = [
        3.0 * math.sin(2 * math.pi * 0.2 * t_s),
        2.0 * math.sin(2 * math.pi * 0.13 * t_s + 1),
        1.5 * math.sin(2 * math.pi * 0.07 * t_s),
    ]
    eul = [
        math.radians(2.0) * math.sin(2 * math.pi * 0.11 * t_s),
        math.radians(1.5) * math.sin(2 * math.pi * 0.17 * t_s),
        math.radians(1.0) * math.sin(2 * math.pi * 0.05 * t_s),
    ]
    return pos, eul


def write_recording(
    path: str | Path,
    n: int,
    *,
    rate_hz: float = 1000.0,
    motion: Callable = walking,
    invalid: tuple[tuple[int, int], ...] = (),
    missing: tuple[tuple[int, int], ...] = (),
    first_board_ticks: int = 1_000_000,
    board_ticks: np.ndarray | None = None,
    trailer: bool = True,
    frames: tuple[tuple[bytes, bytes], ...] = (),
) -> dict:
    """Samples seq 1..n at ``rate_hz`` (board_ticks from ``first_board_ticks``, or the given array), the pose from
    ``motion``; seqs in ``invalid`` [a, b] ranges are flagged BOARD_TIMEOUT (invalid), those in ``missing`` not
    written; ``frames`` (type, body) are written after the samples. Returns the header."""
    header = header_map("rig1", "stringpose/rig1/pose", 1024, {"synthetic": True})
    w = RecordingWriter(path, header)
    period_ticks = 49_152_000 / rate_hz
    bad = set()
    for a, b in invalid:
        bad.update(range(a, b + 1))
    gone = set()
    for a, b in missing:
        gone.update(range(a, b + 1))
    t0 = 1_700_000_000_000_000_000
    for seq in range(1, n + 1):
        if seq in gone:
            continue
        bt = (
            int(board_ticks[seq - 1])
            if board_ticks is not None
            else first_board_ticks + int(round((seq - 1) * period_ticks))
        )
        t_s = (bt - first_board_ticks) / 49_152_000
        pos, eul = motion(t_s)
        q = quat_wxyz_from_euler_zyx(np.asarray(eul)).tolist()
        flags = int(Flags.BOARD_TIMEOUT) if seq in bad else 0
        payload = encode_pose_fields(
            seq,
            t0 + int(t_s * 1e9),
            int(t_s * 1e9) + 5_000_000_000,
            bt,
            pos,
            q,
            eul,
            [500.0] * 6,
            0.001,
            3,
            seq not in bad,
            flags,
            "paper-table2",
        )
        w.write_sample(t0 + int(t_s * 1e9) + 300_000, int(t_s * 1e9) + 5_000_300_000, payload)
    for kind, body in frames:
        w.write_frame(kind, body)
    if trailer:
        stats = {
            "received": n,
            "written": n,
            "dropped": 0,
            "write_errors": 0,
            "error": None,
            "recovered": 0,
            "lost": 0,
            "skipped": 0,
            "duplicates": 0,
        }
        w.write_map(T_TRAILER, trailer_map(stats, 1024, "closed"))
    w.close()
    return header
