"""bench/fit_paper_budget.py's fit over seeds: the residual is the paper's columns against the mean over the seeds
of each shell's column, and the wall-time cap ends a fit with the best evaluation seen, not a half-done one."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from stringpose.calibration import paper_budget as pb
from stringpose.rig.errors import PAPER_BUDGET

BENCH = Path(__file__).resolve().parents[2] / "bench" / "fit_paper_budget.py"


@pytest.fixture(scope="module")
def fit():
    spec = importlib.util.spec_from_file_location("fit_paper_budget_under_test", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


def test_mean_columns_average_each_shell_over_the_seeds(fit):
    one, two = pb.simulated_columns(PAPER_BUDGET, seed=0), pb.simulated_columns(PAPER_BUDGET, seed=1)
    mean = fit.mean_columns(PAPER_BUDGET, seeds=(0, 1))
    for kind in ("translation", "rotation"):
        for name, _ in pb.COLUMNS:
            np.testing.assert_allclose(mean[kind][name], 0.5 * (one[kind][name] + two[kind][name]), atol=1e-12)
            # the seeds differ in their draws, so the mean is not either seed's column
            assert not np.allclose(mean[kind][name], one[kind][name], atol=1e-9)


def test_the_residual_is_the_mean_minus_the_paper_over_the_target(fit, monkeypatch):
    monkeypatch.setattr(fit, "SEEDS", (0, 1))
    r = fit.residual_vector(PAPER_BUDGET, calibrated_weight=1.0)
    res = pb.residuals(fit.mean_columns(PAPER_BUDGET, seeds=(0, 1)))
    assert r[0] == pytest.approx(res["translation"]["dt_unc"][0] / 0.05)
    assert r[10 * 3] == pytest.approx(res["translation"]["dth_cal"][0] / 0.02)
    assert r.size == 2 * 4 * 10


def test_the_wall_time_cap_stops_the_fit_with_the_best_evaluation(fit, monkeypatch):
    calls = []

    def fake_residual(model, calibrated_weight):
        calls.append(model)
        return np.full(80, 3.0) if len(calls) == 1 else np.full(80, 1.0)

    monkeypatch.setattr(fit, "residual_vector", fake_residual)
    tracker = fit._Tracker(3600.0)
    x = fit.vector_from_model(PAPER_BUDGET)
    tracker.residual(x, 1.0)
    tracker.residual(x + 0.5, 1.0)
    assert tracker.best_cost == pytest.approx(40.0) and np.allclose(tracker.best_x, x + 0.5)
    tracker.deadline = 0.0  # passed
    with pytest.raises(fit.WallTimeExceeded):
        tracker.residual(x, 1.0)
    assert len(calls) == 2 and tracker.evaluations == 2


@pytest.fixture(scope="module")
def five_seeds():
    return [pb.simulated_columns(PAPER_BUDGET, seed=s) for s in range(5)]


def _both_tables(runs, name):
    """(seeds, 20): one column's value per seed and shell, Table 3's shells then Table 4's."""
    return np.stack([np.concatenate([r[k][name] for k in ("translation", "rotation")]) for r in runs])


def test_the_profile_fitted_over_seeds_meets_three_targets_on_the_mean(five_seeds):
    """docs/accuracy.md, the fit over seeds: the mean over seeds 0-4 of each shell's column against the paper's
    meets the uncalibrated targets and the calibrated dtheta one; the calibrated dt misses (0.060 mm)."""
    paper = pb.paper_tables()
    both = {name: np.concatenate([paper[k][:, idx] for k in ("translation", "rotation")]) for name, idx in pb.COLUMNS}
    rms = {n: float(np.sqrt(np.mean((_both_tables(five_seeds, n).mean(axis=0) - both[n]) ** 2))) for n in both}
    assert rms["dt_unc"] <= 0.05 and rms["dth_unc"] <= 0.02 and rms["dth_cal"] <= 0.02
    assert 0.05 < rms["dt_cal"] < 0.065


def test_the_calibrated_columns_spread_over_seeds_by_about_the_target(five_seeds):
    """Why the calibrated targets are not a property one seed can show: the standard deviation over the seeds of one
    shell's calibrated value, as an RMS over the 20 shells, is of the size of the target (dtheta: above it), while
    the uncalibrated columns barely move from seed to seed."""
    spread = {n: float(np.sqrt(np.mean(_both_tables(five_seeds, n).std(axis=0, ddof=1) ** 2))) for n, _ in pb.COLUMNS}
    assert spread["dt_unc"] < 0.01 and spread["dth_unc"] < 0.005
    assert 0.025 < spread["dt_cal"] < 0.05
    assert spread["dth_cal"] > 0.02
