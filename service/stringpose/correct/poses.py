"""The head's pose at any list-mode time: a recording's samples on the scanner's clock, interpolated only where
that is not inventing.

:class:`PoseTrack` holds the valid samples (time on the export's clock, ``T_scanner_helmet``) of a recording read
exactly as ``stringpose export`` reads it (``export/options.py`` ``prepare``: the sync mapping, the registration,
samples without a scanner time invalid). :meth:`PoseTrack.at` gives the pose at each time ``t``: between two valid
samples no more than ``max_interp_ms`` apart it interpolates (position linearly, rotation by the normalised
blend of the sign-aligned quaternions -- at 1 kHz the two differ by hundredths of a degree); anywhere else (a gap
longer than that, before the first or after the last valid sample by more than half a sample period) there is
no pose and ``ok`` is False. ``max_interp_ms=inf`` interpolates across every gap (what the phantom uses as the
truth of where the head was; never what a correction may do).

The reference the motion is taken from is the export's: the mean pose of the first motion frame
(``export/frames.py``), so `stringpose correct` and every export agree on where "still" is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..export.options import ExportOptions, frames_of, prepare
from ..kinematics.rotations import matrix_from_quat_wxyz, quat_wxyz_from_matrix


@dataclass
class PoseTrack:
    t_ms: np.ndarray  # (n,) increasing, the valid samples' times on the export's clock
    T: np.ndarray  # (n, 4, 4) T_scanner_helmet of those samples
    reference: np.ndarray  # (4, 4) T_scanner_helmet the motion is taken from
    period_ms: float = 1.0
    clock: str = "scanner"

    def __post_init__(self) -> None:
        self.t_ms = np.asarray(self.t_ms, dtype=np.float64)
        if len(self.t_ms) == 0:
            raise ValueError("a pose track needs at least one valid sample")
        if np.any(np.diff(self.t_ms) <= 0):
            raise ValueError("a pose track's times must increase")
        q = quat_wxyz_from_matrix(self.T[:, :3, :3])
        # one hemisphere, sample to sample, so neighbours blend the short way
        for i in range(1, len(q)):
            if q[i] @ q[i - 1] < 0:
                q[i] = -q[i]
        self._q = q

    def at(self, t_ms: np.ndarray, max_interp_ms: float) -> tuple[np.ndarray, np.ndarray]:
        """(T (n, 4, 4), ok (n,)) at times ``t_ms``; where ``ok`` is False T is the identity (no pose)."""
        t = np.asarray(t_ms, dtype=np.float64)
        n = len(self.t_ms)
        j = np.searchsorted(self.t_ms, t, side="right")  # t_ms[j-1] <= t < t_ms[j]
        i0 = np.clip(j - 1, 0, n - 1)
        i1 = np.clip(j, 0, n - 1)
        t0, t1 = self.t_ms[i0], self.t_ms[i1]
        span = t1 - t0
        w = np.where(span > 0, (t - t0) / np.where(span > 0, span, 1.0), 0.0)
        w = np.clip(w, 0.0, 1.0)
        half = 0.5 * self.period_ms
        inner = (j > 0) & (j < n) & (span <= max_interp_ms)
        edge = ((j == 0) & (t >= self.t_ms[0] - half)) | ((j == n) & (t <= self.t_ms[-1] + half))
        ok = inner | edge
        q = (1 - w)[:, None] * self._q[i0] + w[:, None] * self._q[i1]
        q /= np.linalg.norm(q, axis=1)[:, None]
        T = np.zeros((len(t), 4, 4))
        T[:, :3, :3] = matrix_from_quat_wxyz(q) if len(t) else np.zeros((0, 3, 3))
        T[:, :3, 3] = (1 - w)[:, None] * self.T[i0, :3, 3] + w[:, None] * self.T[i1, :3, 3]
        T[:, 3, 3] = 1.0
        T[~ok] = np.eye(4)
        return T, ok

    def valid_intervals(self, max_interp_ms: float) -> list[tuple[float, float]]:
        """[start, stop) list-mode ms where :meth:`at` has a pose with this ``max_interp_ms``."""
        half = 0.5 * self.period_ms
        breaks = np.nonzero(np.diff(self.t_ms) > max_interp_ms)[0]
        starts = np.concatenate([[0], breaks + 1])
        stops = np.concatenate([breaks, [len(self.t_ms) - 1]])
        return [(float(self.t_ms[a] - half), float(self.t_ms[b] + half)) for a, b in zip(starts, stops, strict=True)]


def track_from_recording(recording: str | Path, options: ExportOptions) -> PoseTrack:
    """The recording's valid samples on the export's clock (the sync mapping in ``options``, or the board's clock
    with ``allow_board_clock``), in scanner coordinates, with the export's reference (first motion frame)."""
    p = prepare(recording, options)
    frames, _ = frames_of(p, options)
    if not frames:
        raise ValueError(f"{recording}: no valid sample with a time: no pose to correct with")
    v = p.samples.valid
    t = p.t_ms[v]
    T = p.T_scanner_helmet[v]
    order = np.argsort(t, kind="stable")
    t, T = t[order], T[order]
    keep = np.concatenate([[True], np.diff(t) > 0])  # a repeated time (never expected) keeps its first sample
    period = float(np.median(np.diff(p.t_ms))) if len(p.t_ms) > 1 else 1.0
    return PoseTrack(t[keep], T[keep], frames[0].T.copy(), period_ms=period, clock=p.clock)
