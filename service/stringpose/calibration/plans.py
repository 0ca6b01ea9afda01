"""Calibration waypoints and the accuracy test sets of the paper, generated explicitly.

Poses are 6-vectors ``[t_mm(3), euler_zyx_rad(3)]`` of the helmet in the ring frame (T_base_helmet),
relative to the nominal position (identity).

Calibration plan (paper, "Calibration procedure")
    "all the points within a 15 mm radius from the nominal position, with one at the center, and the rest
    equally spaced 5 mm apart", first with the identity rotation, then the same waypoints five more times,
    each time with a random rotation whose Euler angles are drawn from N(0, 3 deg).

    The points of a 5 mm cubic lattice inside the *closed* 15 mm ball are the integer points (i, j, k) with
    i^2 + j^2 + k^2 <= 9, scaled by 5 mm: there are exactly 123 of them (1 centre, 6 at 5 mm, 12 at 7.07 mm,
    8 at 8.66 mm, 6 at 10 mm, 24 at 11.18 mm, 24 at 12.25 mm, 12 at 14.14 mm, 30 at 15 mm). Six passes give
    123 * 6 = **738 poses**. The paper reports 732 (= 122 * 6), one waypoint fewer per pass, so it most
    likely dropped one point per pass (or counted the centre apart); neither the closed ball (123) nor the
    open one (93) holds 122 lattice points. We generate the 738 poses the stated rule produces and say so;
    ``calibration_plan(...)`` never silently trims to 732.

    "each time with a different rotation" is read per pass by default: one rotation drawn per pass, held
    for all 123 waypoints of that pass (``rotation_per="pass"``). ``rotation_per="pose"`` draws a fresh
    rotation for every waypoint (more rotation diversity, better conditioned B/H separation).

Accuracy test set (paper, "String encoder measurement accuracy evaluation")
    10 spherical shells, r = 1 .. 10, 14 points each: the 6 axis points (+-r e_x, +-r e_y, +-r e_z) and one
    point in the middle of each octant. The paper prints the octant coordinates as +-sqrt(r/3); that is a
    typo: the point (sqrt(r/3), sqrt(r/3), sqrt(r/3)) has norm sqrt(r), which equals r only for r = 1, so
    for r = 2..10 those points would not lie on the shell (at r = 10 it would sit at 3.16 instead of 10).
    The point on the shell along an octant diagonal is (r/sqrt(3)) * (+-1, +-1, +-1), norm exactly r.
    We use +-r/sqrt(3). 140 points in all; interpreted as translations in mm (identity rotation) they are
    the translational test set, as ZYX Euler angles [a_z, a_y, a_x] in degrees (zero translation) the
    rotational one. (For the rotational set the shell radius is in Euler-angle space: the rotation angle
    ||log R|| of an octant point is close to, but not exactly, r degrees.)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

CALIBRATION_SPACING_MM = 5.0
CALIBRATION_RADIUS_MM = 15.0
CALIBRATION_PASSES = 6
CALIBRATION_ROTATION_SIGMA_DEG = 3.0
PAPER_REPORTED_CALIBRATION_POSES = 732

TEST_SHELL_RADII = tuple(float(r) for r in range(1, 11))
TEST_POINTS_PER_SHELL = 14


def lattice_points_in_ball(
    spacing_mm: float = CALIBRATION_SPACING_MM, radius_mm: float = CALIBRATION_RADIUS_MM
) -> np.ndarray:
    """Points of a cubic lattice (spacing_mm) inside the closed ball of radius_mm around 0 -> (M, 3) mm.

    The centre comes first; the rest are sorted by distance, then lexicographically (deterministic).
    A 1e-9 relative tolerance keeps points exactly on the sphere (e.g. (15, 0, 0)) inside.
    """
    if not (spacing_mm > 0 and radius_mm >= 0):
        raise ValueError(f"lattice needs spacing_mm > 0 and radius_mm >= 0, got {spacing_mm}, {radius_mm}")
    n = int(math.floor(radius_mm / spacing_mm + 1e-9))
    k = np.arange(-n, n + 1)
    grid = np.stack(np.meshgrid(k, k, k, indexing="ij"), axis=-1).reshape(-1, 3)
    r2 = (grid**2).sum(axis=1)
    keep = r2 * spacing_mm**2 <= radius_mm**2 * (1 + 1e-9)
    grid = grid[keep]
    r2 = r2[keep]
    order = np.lexsort((grid[:, 2], grid[:, 1], grid[:, 0], r2))
    return grid[order].astype(float) * spacing_mm


@dataclass(frozen=True)
class CalibrationPlan:
    """The calibration waypoints.

    poses:    (N, 6) commanded poses [t_mm, euler_zyx_rad], pass after pass
    pass_index: (N,) which pass (0 = identity rotation) each pose belongs to
    waypoints_mm: (M, 3) the lattice points of one pass
    seed, rotation_sigma_deg, rotation_per: how the rotations were drawn
    """

    poses: np.ndarray
    pass_index: np.ndarray
    waypoints_mm: np.ndarray
    seed: int
    rotation_sigma_deg: float
    rotation_per: str

    @property
    def n_poses(self) -> int:
        return int(self.poses.shape[0])

    def describe(self) -> str:
        m, p = self.waypoints_mm.shape[0], int(self.pass_index.max()) + 1
        return (
            f"{m} lattice points x {p} passes = {self.n_poses} poses "
            f"(the paper reports {PAPER_REPORTED_CALIBRATION_POSES}; see stringpose.calibration.plans)"
        )


def calibration_plan(
    seed: int = 0,
    *,
    spacing_mm: float = CALIBRATION_SPACING_MM,
    radius_mm: float = CALIBRATION_RADIUS_MM,
    passes: int = CALIBRATION_PASSES,
    rotation_sigma_deg: float = CALIBRATION_ROTATION_SIGMA_DEG,
    rotation_per: Literal["pass", "pose"] = "pass",
) -> CalibrationPlan:
    """The paper's calibration waypoints -> CalibrationPlan with (passes * M, 6) poses (738 by default).

    Pass 0 has the identity rotation; passes 1.. draw each ZYX Euler angle from N(0, rotation_sigma_deg)
    with ``numpy.random.default_rng(seed)``: once per pass (``rotation_per="pass"``, the default reading of
    the paper) or once per pose (``"pose"``).
    """
    if passes < 1:
        raise ValueError(f"a calibration plan needs at least 1 pass, got {passes}")
    if rotation_per not in ("pass", "pose"):
        raise ValueError(f"rotation_per must be 'pass' or 'pose', got {rotation_per!r}")
    pts = lattice_points_in_ball(spacing_mm, radius_mm)
    m = pts.shape[0]
    rng = np.random.default_rng(seed)
    sigma = math.radians(rotation_sigma_deg)
    blocks = []
    for p in range(passes):
        if p == 0:
            rot = np.zeros((m, 3))
        elif rotation_per == "pass":
            rot = np.broadcast_to(rng.normal(0.0, sigma, 3), (m, 3))
        else:
            rot = rng.normal(0.0, sigma, (m, 3))
        blocks.append(np.concatenate([pts, rot], axis=1))
    poses = np.concatenate(blocks, axis=0)
    pass_index = np.repeat(np.arange(passes), m)
    return CalibrationPlan(
        poses=poses,
        pass_index=pass_index,
        waypoints_mm=pts,
        seed=seed,
        rotation_sigma_deg=rotation_sigma_deg,
        rotation_per=rotation_per,
    )


def shell_points(radii: tuple[float, ...] = TEST_SHELL_RADII) -> tuple[np.ndarray, np.ndarray]:
    """The accuracy test points -> (points (10 * 14, 3), radius (140,)).

    Per shell: +x, -x, +y, -y, +z, -z, then the 8 octant points (r/sqrt(3)) * (sx, sy, sz) in the order
    (+,+,+), (+,+,-), (+,-,+), (+,-,-), (-,+,+), ... Units follow the interpretation (mm or deg).
    """
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
    octants = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=float)
    unit = np.concatenate([axes, octants / math.sqrt(3.0)], axis=0)
    pts = np.concatenate([r * unit for r in radii], axis=0)
    rad = np.repeat(np.asarray(radii, dtype=float), unit.shape[0])
    return pts, rad


@dataclass(frozen=True)
class AccuracyTestSet:
    """One interpretation of the 140 shell points.

    kind: "translation" (points are mm) or "rotation" (points are ZYX Euler angles in degrees)
    poses: (140, 6) poses [t_mm, euler_zyx_rad]
    displacement: (140,) shell radius (mm or deg) of each pose
    unit: "mm" or "deg"
    """

    kind: str
    poses: np.ndarray
    displacement: np.ndarray
    unit: str


def translation_test_set(radii: tuple[float, ...] = TEST_SHELL_RADII) -> AccuracyTestSet:
    """Shell points as translations in mm, identity rotation -> AccuracyTestSet (140 poses)."""
    pts, rad = shell_points(radii)
    poses = np.concatenate([pts, np.zeros_like(pts)], axis=1)
    return AccuracyTestSet("translation", poses, rad, "mm")


def rotation_test_set(radii: tuple[float, ...] = TEST_SHELL_RADII) -> AccuracyTestSet:
    """Shell points as ZYX Euler angles [a_z, a_y, a_x] in degrees, zero translation -> AccuracyTestSet."""
    pts, rad = shell_points(radii)
    poses = np.concatenate([np.zeros_like(pts), np.radians(pts)], axis=1)
    return AccuracyTestSet("rotation", poses, rad, "deg")


def held_out_test_set(kind: str, seed: int, radii: tuple[float, ...] = TEST_SHELL_RADII) -> AccuracyTestSet:
    """The shells of the accuracy test set with their 14 directions turned by one seeded random rotation: other
    poses on the same shells, for choosing a model without touching the test poses (judges.select_by_shells).
    kind: "translation" (mm) or "rotation" (ZYX Euler angles, deg). A rotation that maps a direction onto a test
    direction is possible but has probability zero."""
    if kind not in ("translation", "rotation"):
        raise ValueError(f"kind must be 'translation' or 'rotation', got {kind!r}")
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    turn = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    pts, rad = shell_points(radii)
    pts = pts @ turn.T
    if kind == "translation":
        return AccuracyTestSet("translation", np.concatenate([pts, np.zeros_like(pts)], axis=1), rad, "mm")
    return AccuracyTestSet("rotation", np.concatenate([np.zeros_like(pts), np.radians(pts)], axis=1), rad, "deg")
