"""The correction itself, format-free: each event's line of response moved by the head's pose at its time back
to the reference, then re-binned to the nearest detector pair.

For an event at list-mode time t with crystals (c1, c2): the head's pose ``T(t)`` (``poses.PoseTrack.at``, no
pose where the recording has none), ``M(t)^-1 = T_ref T(t)^-1`` (export/transforms.py: the inverse of the head's
motion since the reference), both crystal centres moved by it, the moved line intersected with the detector
cylinder and each end binned to the nearest crystal (``scanner.Scanner.rebin``). Three outcomes, each counted:

* ``CORRECTED`` -- the new pair is written in place of the old;
* ``NO_POSE`` -- the event lies where the recording has no valid pose (a gap longer than ``max_interp_ms``, or
  outside the recording): never corrected with an invented pose; the caller leaves it out or writes it apart,
  uncorrected, as asked;
* ``LEFT_SCANNER`` -- the moved line misses the scanner's axial extent (or grazes one crystal): a line the
  still head would have sent out of the scanner; it cannot be binned and is counted, not written.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .poses import PoseTrack
from .scanner import Scanner

CORRECTED, NO_POSE, LEFT_SCANNER = 0, 1, 2


@dataclass
class Moved:
    c1: np.ndarray  # (n,) new crystal ids (-1 where not corrected)
    c2: np.ndarray
    status: np.ndarray  # (n,) CORRECTED / NO_POSE / LEFT_SCANNER
    swapped: np.ndarray  # (n,) bool: the ends came out the other way round (only with ordered=True)


def inverse_motion(track: PoseTrack, t_ms: np.ndarray, max_interp_ms: float) -> tuple[np.ndarray, np.ndarray]:
    """(M^-1 (n, 4, 4), ok (n,)) at the events' times: ``T_ref @ inv(T(t))``."""
    T, ok = track.at(t_ms, max_interp_ms)
    R = np.swapaxes(T[:, :3, :3], 1, 2)
    inv = np.zeros_like(T)
    inv[:, :3, :3] = R
    inv[:, :3, 3] = -np.einsum("nij,nj->ni", R, T[:, :3, 3])
    inv[:, 3, 3] = 1.0
    return track.reference[None] @ inv, ok


def move_events(
    scanner: Scanner,
    track: PoseTrack,
    t_ms: np.ndarray,
    c1: np.ndarray,
    c2: np.ndarray,
    *,
    max_interp_ms: float,
    ordered: bool = False,
    chunk: int = 200_000,
) -> Moved:
    """Move and re-bin events (times on the recording's export clock, crystal ids of ``scanner``). With
    ``ordered`` the new pair is put in the order ``c1 >= c2`` (PETSIRD's rule for one module type), and
    ``swapped`` says where that exchanged the ends (a TOF index must then be mirrored)."""
    n = len(t_ms)
    out1 = np.full(n, -1, dtype=np.int64)
    out2 = np.full(n, -1, dtype=np.int64)
    status = np.full(n, NO_POSE, dtype=np.int8)
    swapped = np.zeros(n, dtype=bool)
    for a in range(0, n, chunk):
        s = slice(a, min(n, a + chunk))
        Minv, ok = inverse_motion(track, np.asarray(t_ms[s], dtype=np.float64), max_interp_ms)
        p1, p2 = scanner.endpoints(c1[s], c2[s])
        q1 = np.einsum("nij,nj->ni", Minv[:, :3, :3], p1) + Minv[:, :3, 3]
        q2 = np.einsum("nij,nj->ni", Minv[:, :3, :3], p2) + Minv[:, :3, 3]
        r1, r2, inside = scanner.rebin(q1, q2)
        st = np.where(ok, np.where(inside, CORRECTED, LEFT_SCANNER), NO_POSE).astype(np.int8)
        good = st == CORRECTED
        r1 = np.where(good, r1, -1)
        r2 = np.where(good, r2, -1)
        if ordered:
            sw = good & (r1 < r2)
            r1, r2 = np.where(sw, r2, r1), np.where(sw, r1, r2)
            swapped[s] = sw
        out1[s], out2[s], status[s] = r1, r2, st
    return Moved(out1, out2, status, swapped)


def per_frame(t_ms: np.ndarray, status: np.ndarray, frame_ms: float) -> list[dict]:
    """Counts per reconstruction frame of ``frame_ms`` (from 0 on the list-mode clock): events, corrected, no
    pose, left the scanner, and the share that left the scanner (of the events that had a pose)."""
    if len(t_ms) == 0:
        return []
    k = np.floor(np.asarray(t_ms) / frame_ms).astype(np.int64)
    out = []
    for f in np.unique(k):
        m = k == f
        n = int(m.sum())
        corr = int((status[m] == CORRECTED).sum())
        nop = int((status[m] == NO_POSE).sum())
        left = int((status[m] == LEFT_SCANNER).sum())
        out.append(
            {
                "start_ms": float(f * frame_ms),
                "stop_ms": float((f + 1) * frame_ms),
                "events": n,
                "corrected": corr,
                "no_pose": nop,
                "left_scanner": left,
                "left_scanner_share": (left / (corr + left)) if corr + left else 0.0,
            }
        )
    return out
