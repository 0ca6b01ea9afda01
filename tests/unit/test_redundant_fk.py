"""FK over 7 or 8 strings (kinematics/redundant.py): least squares, the consistency test and leave-one-out.

Seeded sweeps over the 15 mm / 15 deg workspace with lengths quantised at 60 counts/mm plus noise inside the bound:
no false alarm; single-string faults are named right or the sample is INCONSISTENT -- never pinned on a good string.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from stringpose.config import published_calibration
from stringpose.kinematics import redundant as rd
from stringpose.kinematics.fk import BAD_INPUT, CONVERGED, ForwardKinematics, fk_solve, poses_from_lengths
from stringpose.kinematics.geometry import Geometry
from stringpose.kinematics.ik import lengths_from_pose

T2 = published_calibration()
CPM = 60.0
NOISE_MM = 0.01  # the bound the tests' noise stays inside (uniform +-0.005 mm on top of the quantisation)
# the seed: the last pose, 1 ms before at the helmet's top speeds (500 mm/s, 180 deg/s) -- as the core tracks
STEP = np.array([0.3, -0.3, 0.3, math.radians(0.17), -math.radians(0.17), math.radians(0.17)])


def _extra(th_deg: float, ph_deg: float, zb: float = -71.0, zh: float = -42.0) -> tuple[list[float], list[float]]:
    t, p = math.radians(th_deg), math.radians(ph_deg)
    return [127.0 * math.cos(t), 127.0 * math.sin(t), zb], [113.0 * math.cos(p), 113.0 * math.sin(p), zh]


def _geometry(n: int) -> Geometry:
    """Table 2 plus strings on the ring's lower edge (a test geometry, not the shipped proposal)."""
    extras = [_extra(90, 60), _extra(270, 300)][: n - 6]
    b = np.vstack([T2.base_mm] + [e[0] for e in extras])
    h = np.vstack([T2.helmet_mm] + [e[1] for e in extras])
    return Geometry(b, h, np.r_[T2.dl_mm, np.zeros(n - 6)], f"test-{n}")


def _poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = rng.normal(size=(n, 3))
    t *= (rng.uniform(0, 1, (n, 1)) ** (1 / 3) * 15.0) / np.linalg.norm(t, axis=1, keepdims=True)
    return np.hstack([t, np.radians(rng.uniform(-15, 15, (n, 3)))])


def _measured(g: Geometry, x: np.ndarray, rng) -> np.ndarray:
    raw = lengths_from_pose(x, g) - g.dl_mm
    return (np.floor(raw * CPM) + 0.5) / CPM + g.dl_mm + rng.uniform(-0.005, 0.005, g.n_legs)


def test_geometry_takes_six_to_eight_strings_and_the_six_string_fk_refuses_more():
    assert _geometry(7).n_legs == 7 and _geometry(8).redundant and not T2.redundant
    for n in (5, 9):
        with pytest.raises(ValueError, match="6..8"):
            Geometry(np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n))
    with pytest.raises(ValueError, match=r"got \(7, 3\), \(6, 3\)"):
        Geometry(np.zeros((7, 3)), np.zeros((6, 3)), np.zeros(7))  # a helmet point short
    with pytest.raises(ValueError, match="8 strings"):
        ForwardKinematics(_geometry(8))
    with pytest.raises(ValueError, match="8 strings"):
        poses_from_lengths(np.zeros((2, 8)), _geometry(8))
    g = _geometry(8)
    assert Geometry.from_params(g.params).digest() == g.digest()
    assert g.subset(range(6)).digest() == T2.digest()
    assert len(g.to_dict()["legs"]) == 8


def test_least_squares_on_six_strings_finds_the_square_solve_pose():
    opts = np.array([0.01, 50, 5.0, math.radians(5), 8, 60.0, math.radians(45)])
    B, H = np.ascontiguousarray(T2.base_mm), np.ascontiguousarray(T2.helmet_mm)
    for x in _poses(20, 1) * 0.6:
        L = lengths_from_pose(x, T2)
        xa, xb, r = np.empty(6), np.empty(6), np.empty(6)
        st, _it, _res = fk_solve(B, H, L, np.zeros(6), opts, xa)
        st2, _it2, res2 = rd.fk_solve_lsq(B, H, L, np.ones(6, np.int64), np.zeros(6), opts, xb, r)
        assert st == CONVERGED and st2 == CONVERGED
        assert np.abs(xb - xa).max() < 1e-2 and np.abs(xb - x).max() < 1e-4 and res2 < 1e-5  # fk_solve: 0.01 mm


@pytest.mark.parametrize("n", [7, 8])
def test_exact_lengths_give_the_pose_and_noise_inside_the_bound_is_never_a_false_alarm(n):
    g = _geometry(n)
    fk = rd.RedundantFk(g, CPM, NOISE_MM)
    rng = np.random.default_rng(n)
    outcomes = []
    for x in _poses(150, 10 + n):
        exact = fk.solve(lengths_from_pose(x, g), x + STEP)
        assert exact.status == CONVERGED
        assert np.abs(exact.pose - x).max() < 1e-5 and np.abs(exact.residual_mm).max() < 1e-5
        res = fk.solve(_measured(g, x, rng), x + STEP)
        outcomes.append(res.outcome)
        # consistent lengths: never INCONSISTENT, never a string excluded (UNPROTECTED and ILL_CONDITIONED are about
        # the pose, not the lengths)
        assert res.outcome in (rd.R_CONSISTENT, rd.R_ILL_CONDITIONED, rd.R_UNPROTECTED), res.outcome_name
        assert np.all(np.abs(res.residual_mm) <= res.tolerance_mm)
    assert outcomes.count(rd.R_CONSISTENT) >= (0.5 if n == 8 else 0.05) * len(outcomes)


def test_a_faulty_string_among_eight_is_named_or_the_sample_is_inconsistent_never_a_good_one_named():
    g = _geometry(8)
    fk = rd.RedundantFk(g, CPM, NOISE_MM)
    rng = np.random.default_rng(5)
    named = tried = hidden = 0
    for x in _poses(60, 21):
        lm = _measured(g, x, rng)
        seed = x + STEP
        for k in range(8):
            for fault_mm in (1.0, -2.0, 5.0):
                lf = lm.copy()
                lf[k] += fault_mm
                res = fk.solve(lf, seed)
                tried += 1
                if res.outcome == rd.R_EXCLUDED:
                    assert res.excluded == k
                    assert np.abs(res.pose[:3] - x[:3]).max() < 0.1
                    assert abs(res.residual_mm[k] - fault_mm) < 0.5  # the named string's residual is its fault
                    named += 1
                elif res.outcome == rd.R_CONSISTENT and np.linalg.norm(res.pose[:3] - x[:3]) > 0.5:
                    # a consistent pose off the truth: never within reach of the last pose (the tracker's continuity
                    # rejects it: another branch of the faulty lengths near a singular surface, not a small fault)
                    assert np.linalg.norm(res.pose[:3] - seed[:3]) > 1.0
                    hidden += 1
    assert named >= 0.3 * tried  # this test geometry; the shipped proposal: docs/redundant-strings.md
    assert hidden <= 0.01 * tried


def test_seven_strings_detect_a_fault_but_never_name_one():
    g = _geometry(7)
    fk = rd.RedundantFk(g, CPM, NOISE_MM)
    rng = np.random.default_rng(7)
    inconsistent = 0
    for x in _poses(40, 31):
        lm = _measured(g, x, rng)
        for k in range(7):
            lf = lm.copy()
            lf[k] += 3.0
            res = fk.solve(lf, x + STEP)
            assert res.outcome != rd.R_EXCLUDED
            inconsistent += res.outcome == rd.R_INCONSISTENT
    assert inconsistent >= 0.5 * 40 * 7


def test_an_excluded_string_is_left_out_of_the_solve_and_bad_input_is_refused():
    g = _geometry(8)
    fk = rd.RedundantFk(g, CPM, NOISE_MM)
    x = _poses(1, 3)[0] * 0.5
    lm = lengths_from_pose(x, g)
    lm[6] = math.nan  # a string already excluded may read anything
    res = fk.solve(lm, x, excluded=[6])
    assert res.outcome in (rd.R_CONSISTENT, rd.R_UNPROTECTED) and np.abs(res.pose - x).max() < 1e-5
    bad = fk.solve(lm, x)
    assert bad.outcome == rd.R_NOT_CONVERGED and bad.status == BAD_INPUT and not bad.has_pose


def test_files_and_the_store_take_eight_strings_and_the_six_string_core_and_emulator_refuse_them(tmp_path):
    from stringpose.calibration.store import geometry_from_dict
    from stringpose.config import REPO_ROOT, load_geometry
    from stringpose.core.commands import CommandError, check_geometry

    g = _geometry(8)
    back = geometry_from_dict(g.to_dict())
    assert back.n_legs == 8 and back.digest() == g.digest()
    with pytest.raises(ValueError, match="6 to 8"):
        geometry_from_dict({"legs": g.to_dict()["legs"] * 2})
    shipped = load_geometry(REPO_ROOT / "config" / "geometry-table2-plus-2.yaml")
    assert shipped.n_legs == 8 and shipped.subset(range(6)).digest() == T2.digest()
    with pytest.raises(CommandError, match="8 strings; this rig has 6"):
        check_geometry(shipped, 2.0, 198.0)  # a six-string rig refuses it by name
    check_geometry(shipped, 2.0, 198.0, 8)  # an eight-string rig takes it
