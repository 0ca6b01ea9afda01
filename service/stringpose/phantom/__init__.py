"""The phantom: list-mode events from point sources fixed in the head, for judging motion correction by the image's
own measure (a sharper image of sources fixed in the head is better correction, whatever the pose figures say).
Own code, seeded; no reconstruction program needed.

The API (stable; ``tests/unit/test_phantom.py`` pins it):

* ``build_scanner(radius_mm=150, n_crystals=480, n_rings=40, axial_pitch_mm=2)`` -> :class:`Scanner`
  (``correct/scanner.py``): the cylindrical scanner, crystal ``ring * n_crystals + k`` at angle
  ``2 pi k / n_crystals``, ring centres ``axial_pitch_mm`` apart about z = 0 (z the scanner's axis, scanner
  coordinates in mm). ``scanner.positions_mm`` is the crystal table, ``scanner.endpoints(c1, c2)`` a detector
  pair's crystal centres.
* ``DEFAULT_SOURCES_MM`` -- five point sources in the head (helmet) frame, mm.
* Where the head is: a ``pose(t_ms) -> (n, 4, 4)`` function giving ``T_scanner_helmet`` at list-mode times.
  ``track_pose(track)`` makes one from a recording's :class:`PoseTrack` (``track_from_recording(recording,
  ExportOptions(...))``: the recording read as ``stringpose export`` reads it, on the scanner's clock through the
  sync mapping), interpolated across every gap -- the head's truth as well as the recording knows it;
  ``motion_pose(f, ...)`` from a motion function (``emulator/motion.py``'s ``offset_at(t_s)``, helmet in ring,
  times its own), ``static_pose(T)`` a head held still.
* ``simulate(scanner, pose, sources_mm, t_start_ms, t_stop_ms, n_events, seed)`` -> :class:`Events`: each event
  at a uniformly drawn time on the scanner's clock (``t_ms``, float; a list-mode stamp is ``floor(t_ms)``), from a
  source drawn uniformly (or by ``activity``), placed by the head's pose at that time, emitted in an isotropic
  direction; its line meets the cylinder at two points and is binned to the nearest crystal at each (``c1``,
  ``c2``); lines leaving the axial extent are not detected and are redrawn until ``n_events`` are detected.
  Events are sorted by time.
* ``share_within(p1, p2, points_mm, radius_mm)`` -> float: the share of lines (through p1 and p2, (n, 3) each)
  passing within ``radius_mm`` of any of ``points_mm``. Score a correction with the reference source positions,
  ``reference_points(track.reference, sources)`` (the sources where the head was at the motion's reference,
  the first motion frame): 1.5 mm in CI, 3 mm for the image table.

* ``consumers`` (``phantom/consumers.py``): each export's motion applied to events as its consumer's source does
  -- ``consumers.yrt_pet(text, t_ms, p1, p2)``, ``consumers.castor(dyn_text, conf_text, ...)``,
  ``consumers.petsird(path, ...)`` -> the moved end points (the rules and their citations in its docstring).

Where this sits: above ``correct`` (its scanner and pose track), below ``tools``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..correct.poses import PoseTrack, track_from_recording
from ..correct.scanner import Scanner, cylinder_scanner
from ..kinematics.rotations import matrix_from_euler_zyx

__all__ = [
    "DEFAULT_SOURCES_MM",
    "Events",
    "PoseTrack",
    "Scanner",
    "build_scanner",
    "motion_pose",
    "reference_points",
    "share_within",
    "simulate",
    "static_pose",
    "track_from_recording",
    "track_pose",
]

# five point sources in the head (helmet frame, mm): the centre, and four spread over the brain's extent
DEFAULT_SOURCES_MM = np.array(
    [[0.0, 0.0, 0.0], [45.0, 0.0, 5.0], [-20.0, 40.0, -10.0], [-30.0, -35.0, 15.0], [10.0, -15.0, -20.0]]
)

Pose = Callable[[np.ndarray], np.ndarray]


def build_scanner(
    radius_mm: float = 150.0, n_crystals: int = 480, n_rings: int = 40, axial_pitch_mm: float = 2.0
) -> Scanner:
    """The cylindrical scanner (see the module's docstring)."""
    return cylinder_scanner(radius_mm, n_crystals, n_rings, axial_pitch_mm)


@dataclass
class Events:
    t_ms: np.ndarray  # (n,) float64, the scanner's clock
    c1: np.ndarray  # (n,) int64 crystal ids
    c2: np.ndarray
    source: np.ndarray  # (n,) the source each came from

    def __len__(self) -> int:
        return len(self.t_ms)


def track_pose(track: PoseTrack) -> Pose:
    """The recording's pose at any time, interpolated across every gap (the truth as far as it is known)."""

    def pose(t_ms: np.ndarray) -> np.ndarray:
        return track.at(t_ms, np.inf)[0]

    return pose


def motion_pose(offset_at: Callable[[float], tuple], t0_s: float = 0.0, scanner_from_ring=None) -> Pose:
    """A pose from a motion function ``offset_at(t_s) -> [x, y, z mm, a_z, a_y, a_x rad]`` (helmet in ring,
    emulator/motion.py), list-mode ms ``t`` taken as ``t0_s + t / 1000`` of its time."""
    R = np.eye(4) if scanner_from_ring is None else np.asarray(scanner_from_ring, dtype=np.float64)

    def pose(t_ms: np.ndarray) -> np.ndarray:
        v = np.array([offset_at(t0_s + float(t) / 1000.0) for t in np.asarray(t_ms)], dtype=np.float64)
        T = np.zeros((len(v), 4, 4))
        T[:, :3, :3] = matrix_from_euler_zyx(v[:, 3:]) if len(v) else np.zeros((0, 3, 3))
        T[:, :3, 3] = v[:, :3]
        T[:, 3, 3] = 1.0
        return R[None] @ T

    return pose


def static_pose(T: np.ndarray) -> Pose:
    """The head held still at ``T`` (T_scanner_helmet)."""
    T = np.asarray(T, dtype=np.float64)

    def pose(t_ms: np.ndarray) -> np.ndarray:
        return np.broadcast_to(T, (len(t_ms), 4, 4)).copy()

    return pose


def reference_points(T: np.ndarray, sources_mm: np.ndarray = DEFAULT_SOURCES_MM) -> np.ndarray:
    """The sources in scanner coordinates with the head at ``T``."""
    s = np.asarray(sources_mm, dtype=np.float64)
    return s @ T[:3, :3].T + T[:3, 3]


def simulate(
    scanner: Scanner,
    pose: Pose,
    sources_mm: np.ndarray = DEFAULT_SOURCES_MM,
    t_start_ms: float = 0.0,
    t_stop_ms: float = 10_000.0,
    n_events: int = 100_000,
    seed: int = 0,
    activity: np.ndarray | None = None,
) -> Events:
    """``n_events`` detected coincidences (see the module's docstring), seeded."""
    if not t_stop_ms > t_start_ms or n_events < 0:
        raise ValueError("simulate needs t_stop_ms > t_start_ms and n_events >= 0")
    src = np.asarray(sources_mm, dtype=np.float64).reshape(-1, 3)
    w = np.ones(len(src)) if activity is None else np.asarray(activity, dtype=np.float64)
    w = w / w.sum()
    rng = np.random.default_rng(seed)
    parts: list[tuple[np.ndarray, ...]] = []
    have = 0
    while have < n_events:
        m = max(1024, int(1.3 * (n_events - have) / 0.35))  # about a third of the lines hit the 80 mm extent
        t = rng.uniform(t_start_ms, t_stop_ms, m)
        k = rng.choice(len(src), size=m, p=w)
        T = pose(t)
        x = np.einsum("nij,nj->ni", T[:, :3, :3], src[k]) + T[:, :3, 3]
        u = rng.normal(size=(m, 3))
        u /= np.linalg.norm(u, axis=1)[:, None]
        c1, c2, inside = scanner.rebin(x - u, x + u)
        parts.append((t[inside], c1[inside], c2[inside], k[inside]))
        have += int(inside.sum())
    t, c1, c2, k = (np.concatenate(c) for c in zip(*parts, strict=True))
    t, c1, c2, k = t[:n_events], c1[:n_events], c2[:n_events], k[:n_events]
    order = np.argsort(t, kind="stable")
    return Events(t[order], c1[order], c2[order], k[order])


def share_within(p1: np.ndarray, p2: np.ndarray, points_mm: np.ndarray, radius_mm: float) -> float:
    """The share of lines through p1, p2 ((n, 3)) passing within ``radius_mm`` of any of ``points_mm``."""
    if len(p1) == 0:
        return float("nan")
    p1 = np.asarray(p1, dtype=np.float64)
    d = np.asarray(p2, dtype=np.float64) - p1
    d /= np.linalg.norm(d, axis=1)[:, None]
    near = np.zeros(len(p1), dtype=bool)
    for c in np.asarray(points_mm, dtype=np.float64).reshape(-1, 3):
        v = c - p1
        dist = np.linalg.norm(v - (v * d).sum(axis=1)[:, None] * d, axis=1)
        near |= dist <= radius_mm
    return float(near.mean())
