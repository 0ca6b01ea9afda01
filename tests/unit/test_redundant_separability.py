"""Separability of single-string faults (kinematics/redundant_design.py): which pairs one reading tells apart.

Seeded small samples on the shipped 8-string proposal and on synthetic geometries where the answer is known: a
string doubled (its fault line is the other's), seven strings (one residual dimension), and the fault size checked
against an exact feasibility test (a linear program over the error box) at the poses of the sample.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog

from stringpose.config import REPO_ROOT, load_geometry
from stringpose.kinematics import redundant as rd
from stringpose.kinematics import redundant_design as rdd
from stringpose.kinematics import redundant_parity as rp
from stringpose.kinematics.geometry import Geometry

SHIPPED = load_geometry(REPO_ROOT / "config" / "geometry-table2-plus-2.yaml")
SPACE = rdd.DesignSpace(poses=16, seed=3)
POSES = rdd.sample_poses(SPACE, SPACE.poses, SPACE.seed)


def _with_string(g: Geometry, base_mm, helmet_mm) -> Geometry:
    return Geometry(np.vstack([g.base_mm, base_mm]), np.vstack([g.helmet_mm, helmet_mm]), np.r_[g.dl_mm, 0.0])


def test_a_doubled_string_leaves_the_other_six_inseparable_and_is_told_from_its_twin():
    # Faults on j and k look alike exactly where the six strings without both cannot fix the pose: with string 8 a
    # twin of string 1, every six without two of the others hold both twins (rank 5), so every pair of strings 2-7
    # has one fault line; the twins themselves are told apart (the residual's sign across the two)
    seven = SHIPPED.subset(range(7))
    twin = _with_string(seven, seven.base_mm[0], seven.helmet_mm[0])
    s = rdd.separability(twin, POSES, SPACE)
    others = np.ix_(range(1, 7), range(1, 7))
    off = ~np.eye(6, dtype=bool)
    assert np.all(s.sine[others][off] < 1e-6) and np.all(np.isinf(s.fault_mm[others][off]))
    assert s.sine[0, 7] > 0.0 and np.isfinite(s.fault_mm[0, 7])
    assert s.worst_sine < 1e-6 and s.worst_fault_mm == np.inf and s.separable == 0.0
    assert np.all(s.sine[0, 1:7] > 0.0)  # string 1 against the others: the six without it are Table 2 less one


def test_seven_strings_have_one_fault_line_for_all():
    s = rdd.separability(SHIPPED.subset(range(7)), POSES, SPACE)
    off = ~np.eye(7, dtype=bool)
    assert np.all(s.sine[off] < 1e-6) and np.all(np.isinf(s.fault_mm[off]))
    assert rdd.separation_score(SHIPPED.subset(range(7)), POSES, SPACE) == 0.0


def test_the_sine_is_the_angle_between_the_projected_columns():
    M = rdd.residual_projectors(SHIPPED, POSES)
    J = np.array([rdd.inverse_jacobian(x, SHIPPED) for x in POSES])
    P = np.eye(8)[None] - J @ np.linalg.pinv(J)
    assert np.allclose(M, P, atol=1e-9)
    sine = rdd._pair_sines(M)
    for p, j, k in ((0, 0, 5), (5, 2, 3), (11, 6, 7)):
        a, b = P[p][:, j], P[p][:, k]
        c = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
        assert abs(sine[p, j, k] - np.sqrt(1 - c * c)) < 1e-9


def _explained_by(Q: np.ndarray, eb: np.ndarray, p: np.ndarray, k: int) -> bool:
    """Exact: is there a fault g on string k and errors |e_l| <= eb_l with p = g Q_k + sum_l e_l Q_l?"""
    n = Q.shape[0]
    A = np.hstack([Q[k][:, None], (Q * eb[:, None]).T])
    res = linprog(np.zeros(n + 1), A_eq=A, b_eq=p, bounds=[(None, None)] + [(-1.0, 1.0)] * n, method="highs")
    return res.status == 0


def test_the_fault_size_is_where_one_reading_is_sure_to_tell_the_pair_apart():
    rng = np.random.default_rng(7)
    eb = np.full(8, 0.5 / 60.0 + 0.02)  # a box of errors: bound_along's worst case, exact for the LP
    M = rdd.residual_projectors(SHIPPED, POSES[:6])
    F = rdd._pair_faults_mm(M, eb)
    Q = np.linalg.eigh(M)[1][:, :, -2:]
    tight = 0
    for p in range(6):
        for j, k in ((0, 5), (2, 3), (1, 6)):
            f = F[p, j, k]
            assert np.isfinite(f) and f == F[p, k, j]
            for a, b in ((j, k), (k, j)):  # above the size, no error in the box explains one fault as the other
                for _ in range(4):
                    e = rng.uniform(-1.0, 1.0, 8) * eb
                    assert not _explained_by(Q[p], eb, (1.01 * f * np.eye(8)[a] + e) @ Q[p], b)
            # at under half of it, without errors, one of the two is explained by the other (the figure is tight)
            tight += _explained_by(Q[p], eb, 0.49 * f * Q[p][j], k) or _explained_by(Q[p], eb, 0.49 * f * Q[p][k], j)
    assert tight == 18


def test_the_bound_along_rows_is_the_compiled_bound():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(5, 8))
    for eb in (rd.error_model_mm(8, 60.0, 0.02), np.full(8, 0.03)):
        want = [rp.bound_along(np.ascontiguousarray(a), eb) for a in A]
        assert np.allclose(rdd._bound_along_rows(A, eb), want, rtol=1e-12)


def test_the_shipped_geometry_shows_strings_1_and_6_on_the_walk():
    from tests.unit.test_core_redundant_tick import _truth

    walk = np.array([_truth(k) for k in range(0, 260, 10)])
    s = rdd.separability(SHIPPED, walk, SPACE)
    f = s.fault_mm.copy()
    np.fill_diagonal(f, 0.0)
    assert s.worst_fault_pair == (0, 5) and f[0, 5] > 1.5  # a 1.5 mm slip on string 1 is not told from string 6
    assert np.sort(f[np.triu_indices(8, 1)])[-2] < f[0, 5] / 2  # and no other pair comes close


def test_an_eighth_strings_candidates_score_their_separation():
    coarse = rdd.DesignSpace(angle_step_deg=90.0, offsets_deg=(0.0, 45.0), heights=(-1.0, 0.0, 1.0), poses=8)
    poses = rdd.sample_poses(coarse, coarse.poses, 0)
    seven = SHIPPED.subset(range(7))
    best = rdd.best_candidates(seven, coarse, poses, keep=50)
    assert best and [c.score for c in best] == sorted((c.score for c in best), reverse=True)
    for c in best:
        assert 0.0 < c.separation <= 1.0
        assert c.separation == rdd.separation_score(rdd.add_string(seven, c), poses, coarse)
    assert all(c.separation == 0.0 for c in rdd.best_candidates(SHIPPED.subset(range(6)), coarse, poses, keep=3))


def test_the_table_reports_separability_for_seven_and_eight_strings():
    space = rdd.DesignSpace(poses=6, seed=2)
    poses = rdd.sample_poses(space, space.poses, space.seed)
    table = {n: rdd.classify(SHIPPED.subset(range(n)), poses, space) for n in (6, 7, 8)}
    assert table[6]["separability"] is None
    assert table[7]["separability"]["pair_fault_mm_median"] is None and table[7]["separability"]["worst_pair"] is None
    eight = table[8]["separability"]
    assert 0.0 < eight["pair_fault_mm_median"] < np.inf and len(eight["worst_pair"]) == 2
    report = rdd.design_report(rdd.DesignResult(SHIPPED, [], table, 0.0), SHIPPED.subset(range(6)), space)
    text = rdd.summary_text(report)
    assert "never (one fault line)" in text and "separable" in text
