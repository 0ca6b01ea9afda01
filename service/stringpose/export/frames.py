"""Motion frames: the samples cut where the head moved more than a threshold from the frame's start.

A frame starts at a valid sample and takes the following valid samples while the head stays within
``max_mm`` (the helmet origin's displacement in scanner coordinates) and ``max_deg`` (the rotation angle) of the
frame's first sample -- or, with ``max_eps_mm``, while the paper's combined measure of that displacement stays
within it: eps = d + lever * tan(theta) (calibration/metrics.py ``combined_error_mm``, lever 100 mm, the largest
head radius: about how far a point on the head's surface moved). An invalid sample, a missing seq or a jump of
the clock by more than ``max_gap_ms`` ends the frame: the stretch up to the next valid sample is a
:class:`Gap` -- never bridged, always reported. A frame's transform is its mean pose (mean position; the
normalised mean of the sign-aligned quaternions). Its interval is [first sample, last sample + one sample period)
on the export's clock; a frame ended by motion stops where the next one starts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..calibration.metrics import HEAD_RADIUS_MM, combined_error_mm
from ..kinematics.rotations import matrix_from_quat_wxyz, quat_wxyz_from_matrix


def moved_beyond(dist_mm: float, angle_deg: float, max_mm: float, max_deg: float, max_eps_mm: float | None) -> bool:
    """Has the head moved beyond the frame thresholds? (``max_eps_mm``: the combined eps instead of mm/deg.)"""
    if max_eps_mm is not None:
        return motion_eps_mm(dist_mm, angle_deg) > max_eps_mm
    return dist_mm > max_mm or angle_deg > max_deg


def motion_eps_mm(dist_mm: float, angle_deg: float) -> float:
    """The paper's eps of a displacement: d + lever * tan(theta), lever the head radius (100 mm)."""
    return combined_error_mm(dist_mm, math.radians(min(angle_deg, 89.0)), HEAD_RADIUS_MM)


@dataclass(frozen=True)
class Frame:
    start_ms: float
    stop_ms: float
    n_samples: int
    first_seq: int
    last_seq: int
    T: np.ndarray  # (4, 4) mean T_scanner_helmet over the frame
    spread_mm: float  # largest distance of a sample's position from the mean
    spread_deg: float  # largest rotation of a sample from the mean


@dataclass(frozen=True)
class Gap:
    start_ms: float  # the last good sample before it (or the first sample of the recording)
    stop_ms: float  # the first good sample after it
    first_seq: int
    last_seq: int
    invalid_samples: int
    missing_samples: int
    reason: str


def _angle_deg(q0, q1) -> float:
    d = abs(q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3])
    return math.degrees(2.0 * math.acos(min(1.0, d)))


def _runs(t_ms: np.ndarray, seq: np.ndarray, valid: np.ndarray, max_gap_ms: float) -> list[tuple[int, int]]:
    """[first, last] index pairs of the maximal runs of valid samples with consecutive seqs and no clock jump."""
    n = len(seq)
    cut = np.zeros(n, bool)  # a run cannot continue from i - 1 to i
    cut[0] = True
    cut[1:] = (np.diff(seq) != 1) | (np.diff(t_ms) > max_gap_ms) | (np.diff(t_ms) <= 0) | ~valid[:-1]
    cut &= valid
    starts = np.nonzero(cut)[0]
    runs = []
    for a in starts.tolist():
        b = a
        while b + 1 < n and valid[b + 1] and seq[b + 1] == seq[b] + 1 and 0 < t_ms[b + 1] - t_ms[b] <= max_gap_ms:
            b += 1
        runs.append((a, b))
    return runs


def _gap(t_ms, seq, valid, a: int, b: int, start_ms: float, stop_ms: float) -> Gap:
    """The gap between good samples a and b (indices; -1 / len: the recording's ends)."""
    inner = slice(a + 1, b)
    invalid = int((~valid[inner]).sum())
    s0 = int(seq[a]) if a >= 0 else int(seq[0]) - 1
    s1 = int(seq[b]) if b < len(seq) else int(seq[-1]) + 1
    missing = (s1 - s0 - 1) - (b - a - 1)
    reasons = [r for r, c in (("invalid samples", invalid), ("missing samples", missing)) if c]
    return Gap(start_ms, stop_ms, s0 + 1, s1 - 1, invalid, missing, " and ".join(reasons) or "clock jump")


def motion_frames(
    t_ms: np.ndarray,
    seq: np.ndarray,
    valid: np.ndarray,
    T: np.ndarray,
    *,
    max_mm: float = 1.0,
    max_deg: float = 1.0,
    max_gap_ms: float = 5.0,
    min_samples: int = 1,
    max_eps_mm: float | None = None,
) -> tuple[list[Frame], list[Gap]]:
    """Frames and gaps of samples (sorted by seq) with times ``t_ms``, validity and T_scanner_helmet ``T``."""
    if max_mm <= 0 or max_deg <= 0:
        raise ValueError("frame thresholds max_mm and max_deg must be > 0")
    if max_eps_mm is not None and not max_eps_mm > 0:
        raise ValueError("the frame threshold max_eps_mm must be > 0")
    n = len(seq)
    if n == 0:
        return [], []
    t_ms = np.asarray(t_ms, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    period = float(np.median(np.diff(t_ms))) if n > 1 else 1.0
    pos = T[:, :3, 3].tolist()
    quat_arr = quat_wxyz_from_matrix(T[:, :3, :3])
    quat = quat_arr.tolist()
    frames: list[Frame] = []
    gaps: list[Gap] = []
    prev_end = -1
    for a, b in _runs(t_ms, seq, valid, max_gap_ms):
        gap_from = float(t_ms[prev_end]) + period if prev_end >= 0 else float(t_ms[0])
        if prev_end >= 0 or a > 0:  # runs are maximal: whatever lies between two of them is a gap
            gaps.append(_gap(t_ms, seq, valid, prev_end, a, gap_from, float(t_ms[a])))
        for start, stop, stop_ms in _still_stretches(pos, quat, t_ms, a, b, period, max_mm, max_deg, max_eps_mm):
            if stop - start + 1 >= min_samples:
                frames.append(_mean_frame(T, quat_arr, t_ms, seq, start, stop, stop_ms))
        prev_end = b
    if prev_end < n - 1:
        gap_from = float(t_ms[prev_end]) + period if prev_end >= 0 else float(t_ms[0])
        gaps.append(_gap(t_ms, seq, valid, prev_end, n, gap_from, float(t_ms[-1]) + period))
    return frames, gaps


def _still_stretches(pos, quat, t_ms, a: int, b: int, period: float, max_mm, max_deg, max_eps_mm):
    """The run a..b cut where the head moved beyond the thresholds from a stretch's first sample -> (first, last,
    stop time (ms)) of each stretch, in order."""
    start = a
    for i in range(a + 1, b + 1):
        if moved_beyond(math.dist(pos[i], pos[start]), _angle_deg(quat[start], quat[i]), max_mm, max_deg, max_eps_mm):
            yield start, i - 1, float(t_ms[i])
            start = i
    yield start, b, float(t_ms[b]) + period


def _mean_frame(T, quat_arr, t_ms, seq, a: int, b: int, stop_ms: float) -> Frame:
    """The frame of samples a..b: their mean pose (quaternions on one hemisphere, averaged) and its spread."""
    q = quat_arr[a : b + 1].copy()
    q *= np.where(q @ q[0] < 0, -1.0, 1.0)[:, None]
    qm = q.mean(axis=0)
    qm /= np.linalg.norm(qm)
    Tm = np.eye(4)
    Tm[:3, :3] = matrix_from_quat_wxyz(qm)
    p = T[a : b + 1, :3, 3]
    Tm[:3, 3] = p.mean(axis=0)
    spread_mm = float(np.linalg.norm(p - Tm[:3, 3], axis=1).max())
    spread_deg = float(np.degrees(2 * np.arccos(np.clip(np.abs(q @ qm), 0, 1))).max())
    return Frame(float(t_ms[a]), stop_ms, b - a + 1, int(seq[a]), int(seq[b]), Tm, spread_mm, spread_deg)
