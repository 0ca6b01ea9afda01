"""The phantom simulator's API (phantom/__init__.py) and the scanner geometry it shares with `stringpose correct`
(correct/scanner.py): the share of lines near the sources is high for a still head, low for a moved one, and high
again once each line is moved back by the exact inverse motion."""

from __future__ import annotations

import numpy as np
import pytest

from stringpose.correct.scanner import GeometryError, Scanner
from stringpose.kinematics.rotations import matrix_from_euler_zyx
from stringpose.phantom import (
    DEFAULT_SOURCES_MM,
    build_scanner,
    motion_pose,
    reference_points,
    share_within,
    simulate,
    static_pose,
)


def _T(x, y, z, az, ay, ax):
    T = np.eye(4)
    T[:3, :3] = matrix_from_euler_zyx(np.radians([[az, ay, ax]]))[0]
    T[:3, 3] = [x, y, z]
    return T


def test_scanner_geometry():
    sc = build_scanner()
    assert sc.n_crystals_total == 480 * 40
    assert np.allclose(np.hypot(sc.positions_mm[:, 0], sc.positions_mm[:, 1]), 150.0)
    assert sc.z_min_mm == -40.0 and sc.z_max_mm == 40.0
    # a crystal-to-crystal line re-bins to the same pair
    rng = np.random.default_rng(3)
    c1 = rng.integers(0, sc.n_crystals_total, 500)
    c2 = (c1 + 240 + rng.integers(-100, 100, 500)) % 480 + (rng.integers(0, 40, 500) * 480)
    a, b = sc.endpoints(c1, c2)
    r1, r2, inside = sc.rebin(a, b)
    assert inside.all() and (r1 == c1).all() and (r2 == c2).all()
    # a line steeper than the axial extent allows leaves the scanner: no pair, counted by the caller
    r1, r2, inside = sc.rebin(np.array([[0.0, 0.0, 0.0]]), np.array([[10.0, 0.0, 30.0]]))
    assert not inside[0] and r1[0] == -1 and r2[0] == -1
    # the same table read back as a crystal table is the same cylinder; a box is refused
    again = Scanner.from_positions(sc.positions_mm)
    assert abs(again.radius_mm - 150.0) < 1e-9 and again.z_max_mm == pytest.approx(40.0)
    with pytest.raises(GeometryError):
        Scanner.from_positions(np.array([[100.0, 0, 0], [0, 200.0, 0], [-100.0, 0, 0], [0, -150.0, 0]]))


def test_static_moved_and_corrected_shares():
    sc = build_scanner()
    ref = np.eye(4)
    pts = reference_points(ref)
    still = simulate(sc, static_pose(ref), t_stop_ms=1000, n_events=20_000, seed=1)
    assert len(still) == 20_000 and np.all(np.diff(still.t_ms) >= 0)
    assert share_within(*sc.endpoints(still.c1, still.c2), pts, 1.5) > 0.98
    moved_T = _T(4.0, -3.0, 2.0, 2.0, -1.5, 1.0)
    moved = simulate(sc, static_pose(moved_T), t_stop_ms=1000, n_events=20_000, seed=2)
    p1, p2 = sc.endpoints(moved.c1, moved.c2)
    assert share_within(p1, p2, pts, 1.5) < 0.3
    # the exact inverse motion, applied to both end points (yrt-pet's rule with M^-1)
    Minv = ref @ np.linalg.inv(moved_T)
    q1 = p1 @ Minv[:3, :3].T + Minv[:3, 3]
    q2 = p2 @ Minv[:3, :3].T + Minv[:3, 3]
    assert share_within(q1, q2, pts, 1.5) > 0.98


def test_seeded_and_driven_by_a_motion_function():
    sc = build_scanner(n_rings=20)
    a = simulate(sc, static_pose(np.eye(4)), n_events=3000, seed=7)
    b = simulate(sc, static_pose(np.eye(4)), n_events=3000, seed=7)
    assert (a.c1 == b.c1).all() and (a.t_ms == b.t_ms).all()

    def offset_at(t_s):  # 10 mm along x after 0.5 s
        return (10.0 if t_s >= 0.5 else 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    ev = simulate(sc, motion_pose(offset_at), t_stop_ms=1000, n_events=6000, seed=8)
    p1, p2 = sc.endpoints(ev.c1, ev.c2)
    early = ev.t_ms < 500
    pts = reference_points(np.eye(4), DEFAULT_SOURCES_MM)
    assert share_within(p1[early], p2[early], pts, 1.5) > 0.95
    assert share_within(p1[~early], p2[~early], pts, 1.5) < 0.3
