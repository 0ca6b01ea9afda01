"""Calibration and evaluation for seven or eight strings: the accuracy evaluation scores the least squares over
all strings, the workspace analysis classifies their regions, and ``reproduce-paper --geometry`` runs the paper's
experiment on the proposed 8-string rig (both tables, every string calibrated on its own)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stringpose.calibration import reproduce
from stringpose.calibration.evaluation import evaluate_geometry
from stringpose.calibration.plans import translation_test_set
from stringpose.config import REPO_ROOT, load_geometry, published_calibration
from stringpose.kinematics import workspace as ws
from stringpose.kinematics.ik import lengths_from_pose
from stringpose.kinematics.pose import NOMINAL_POSE

PLUS2 = REPO_ROOT / "config" / "geometry-table2-plus-2.yaml"
G8 = load_geometry(PLUS2)


def test_the_evaluation_of_eight_strings_scores_their_least_squares_pose():
    test = translation_test_set()
    raw = lengths_from_pose(test.poses, G8) - G8.dl_mm
    nominal_raw = lengths_from_pose(NOMINAL_POSE, G8) - G8.dl_mm
    run = evaluate_geometry(G8, raw, test.poses, test.displacement, nominal_raw, tare=False)
    assert run.converged.all() and run.fk.poses.shape == (140, 6)
    assert np.abs(run.poses - test.poses).max() < 1e-6
    assert run.table.overall.epsilon_mm < 1e-4
    # one string off by 0.2 mm everywhere: the least squares spreads it, and the error shows
    bad = raw.copy()
    bad[:, 6] += 0.2
    run_bad = evaluate_geometry(G8, bad, test.poses, test.displacement, nominal_raw, tare=False)
    assert run_bad.converged.all() and run_bad.table.overall.epsilon_mm > 0.01


def test_the_workspace_analysis_classifies_eight_strings_and_six_as_before():
    poses = np.array([NOMINAL_POSE, [3.0, -2.0, 1.0, 0.05, -0.1, 0.08], [30.0, 0, 0, 0, 0, 0]])
    c = ws.classify(G8, poses, ws.WorkspaceLimits(), workers=1)
    assert [ws.REGION_NAMES[k] for k in c.region] == ["valid", "valid", "outside"]
    assert np.all(c.n_solutions[:2] == 1) and np.all(np.isfinite(c.translation_mm_per_count[:2]))
    c6 = ws.classify(published_calibration(), poses[:1], ws.WorkspaceLimits(), workers=1)
    assert ws.REGION_NAMES[int(c6.region[0])] == "valid"


@pytest.fixture(scope="module")
def out8():
    return reproduce.run(seed=0, profile="ideal", geometry=str(PLUS2))


def test_the_paper_experiment_runs_on_eight_strings_and_calibrates_each(out8):
    d = json.loads(json.dumps(out8))
    assert len(d["parameters"]) == 8 and d["calibration"]["converged"]
    for p in d["parameters"]:
        assert max(abs(e) for e in p["error_over_se"]) < 4.0, p  # every string's recovery within 4 SE of its truth
    truth, nominal = reproduce.redundant_rig(str(PLUS2), 0)
    assert np.abs(truth.params[6:, :6] - nominal.params[6:, :6]).max() > 0.1  # strings 7, 8 start off their truth
    for kind in ("translation", "rotation"):
        unc, cal = d["uncalibrated"][kind], d["calibrated"][kind]
        assert len(cal["rows"]) == 10 and cal["fk_not_converged"] == 0
        assert cal["epsilon_mm"] < 0.5 * unc["epsilon_mm"] and cal["epsilon_mm"] < 0.5
    assert "models" not in d  # the comparison of calibration models is the six-string rig's
    text = reproduce.format_report(out8)
    for needle in ("Table 2", "Table 3", "Table 4", "Overall RMS", "8 legs"):
        assert needle in text


def test_reproduce_refuses_a_geometry_that_is_not_table2_plus_strings(tmp_path):
    f = tmp_path / "g.yaml"
    f.write_text(PLUS2.read_text().replace("dL_mm: 1.49", "dL_mm: 1.50"))
    with pytest.raises(ValueError, match="first six strings are Table 2"):
        reproduce.redundant_rig(str(f))
