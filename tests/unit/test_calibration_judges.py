"""Selection by the paper's eps per shell (calibration/judges.py) and the held-out shells (plans.py): a model worse
than the baseline in any shell by more than the SE is not chosen and the reason names the shell; FK failures count
against a model; the held-out shells are other poses on the same shells."""

import numpy as np
import pytest

from stringpose.calibration.judges import epsilon_mm, select_by_shells
from stringpose.calibration.plans import held_out_test_set, rotation_test_set, translation_test_set


def _noisy(poses: np.ndarray, sigma_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """poses with translation noise sigma_mm per pose (no rotation error)."""
    out = poses.copy()
    out[:, 0:3] += rng.normal(size=(poses.shape[0], 3)) * sigma_mm[:, None]
    return out


@pytest.fixture()
def shells():
    test = translation_test_set((1.0, 2.0, 3.0))
    return test.poses, test.displacement


def test_a_uniformly_better_model_is_chosen(shells):
    poses, d = shells
    rng = np.random.default_rng(1)
    ok = np.ones(d.size, dtype=bool)
    measured = {
        "paper": {"translation": (_noisy(poses, np.full(d.size, 0.3), rng), ok)},
        "better": {"translation": (_noisy(poses, np.full(d.size, 0.1), rng), ok)},
    }
    sel = select_by_shells(measured, {"translation": poses}, {"translation": d}, judge="truth", seed=0)
    assert sel.chosen == "better"
    assert sel.mean_ratio["better"] < 0.6 and sel.mean_ratio["paper"] == 1.0
    assert not sel.rejected
    assert sel.to_dict()["models"]["better"]["translation"]["shells"] == [1.0, 2.0, 3.0]


def test_a_model_worse_in_one_shell_is_not_chosen_and_the_reason_names_the_shell(shells):
    poses, d = shells
    rng = np.random.default_rng(2)
    ok = np.ones(d.size, dtype=bool)
    sigma = np.where(d == 2.0, 0.8, 0.05)  # far better at 1 and 3 mm, far worse at 2 mm
    measured = {
        "paper": {"translation": (_noisy(poses, np.full(d.size, 0.3), rng), ok)},
        "uneven": {"translation": (_noisy(poses, sigma, rng), ok)},
    }
    sel = select_by_shells(measured, {"translation": poses}, {"translation": d}, seed=0)
    assert sel.mean_ratio["uneven"] < 1.5  # its mean alone would not say no
    assert sel.chosen == "paper"
    assert "uneven" in sel.rejected and len(sel.rejected["uneven"]) == 1
    assert sel.rejected["uneven"][0].startswith("translation 2 mm")
    assert "uneven not chosen" in sel.reason and "translation 2 mm" in sel.reason
    diff = sel.differences["uneven"]["translation"]
    assert diff.lost().tolist() == [False, True, False]
    assert np.all(diff.difference_se_mm > 0)


def test_fk_failures_count_against_a_model(shells):
    poses, d = shells
    rng = np.random.default_rng(3)
    ok = np.ones(d.size, dtype=bool)
    bad = ok.copy()
    bad[np.flatnonzero(d == 3.0)[:2]] = False
    measured = {
        "paper": {"translation": (_noisy(poses, np.full(d.size, 0.3), rng), ok)},
        "fails": {"translation": (_noisy(poses, np.full(d.size, 0.05), rng), bad)},
    }
    sel = select_by_shells(measured, {"translation": poses}, {"translation": d}, seed=0)
    assert sel.chosen == "paper"
    assert any("FK failed on 2 poses" in x for x in sel.rejected["fails"])
    # the paired eps leaves those poses out for both models
    assert sel.differences["fails"]["translation"].n_used.tolist() == [14, 14, 12]


def test_the_baseline_must_be_measured(shells):
    poses, d = shells
    ok = np.ones(d.size, dtype=bool)
    with pytest.raises(ValueError, match="baseline"):
        select_by_shells({"other": {"translation": (poses, ok)}}, {"translation": poses}, {"translation": d})


def test_epsilon_is_the_papers_measure():
    dt = np.array([0.1, -0.1, 0.1, -0.1])
    dth = np.radians(np.array([0.01, 0.01, -0.01, -0.01]))
    assert epsilon_mm(dt, dth) == pytest.approx(0.1 + 100 * np.tan(np.radians(0.01)))


def test_held_out_shells_are_other_poses_on_the_same_shells():
    for kind, test in (("translation", translation_test_set()), ("rotation", rotation_test_set())):
        held = held_out_test_set(kind, seed=7)
        again = held_out_test_set(kind, seed=7)
        other = held_out_test_set(kind, seed=8)
        assert np.array_equal(held.poses, again.poses) and not np.allclose(held.poses, other.poses)
        assert np.array_equal(held.displacement, test.displacement)
        cols = slice(0, 3) if kind == "translation" else slice(3, 6)
        zero = slice(3, 6) if kind == "translation" else slice(0, 3)
        assert np.allclose(np.linalg.norm(held.poses[:, cols], axis=1), np.linalg.norm(test.poses[:, cols], axis=1))
        assert np.all(held.poses[:, zero] == 0)
        # no held-out pose is a test pose
        dist = np.linalg.norm(held.poses[:, None, cols] - test.poses[None, :, cols], axis=-1)
        assert dist.min() > 1e-3 * (np.pi / 180 if kind == "rotation" else 1.0)
    with pytest.raises(ValueError, match="kind"):
        held_out_test_set("both", seed=0)
