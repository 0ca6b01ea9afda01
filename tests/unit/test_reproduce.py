"""The paper reproduction: runs end to end, its JSON has the agreed shape, and calibration helps a lot; the
paper-budget profile (the default) reproduces Tables 3 and 4 shell by shell about as the fit says."""

import json

import numpy as np
import pytest

from stringpose.calibration import reproduce
from stringpose.cli import COMMANDS


@pytest.fixture(scope="module")
def out():
    return reproduce.run(seed=0, profile="ideal")


@pytest.fixture(scope="module")
def budget():
    return reproduce.run(seed=0)


def test_command_is_registered():
    assert COMMANDS["reproduce-paper"][0] == "stringpose.calibration.reproduce"


def test_json_shape(out):
    d = json.loads(json.dumps(out))
    for label in ("uncalibrated", "calibrated"):
        for kind in ("translation", "rotation"):
            row = d[label][kind]
            assert {"dt_mm", "dtheta_deg", "epsilon_mm"} <= set(row)
            assert len(row["rows"]) == 10
    assert len(d["parameters"]) == 6
    p = d["parameters"][0]
    assert {"B_mm", "H_mm", "dL_mm", "std_errors", "truth"} <= set(p)
    assert d["plan"]["n_poses"] == 738 and d["plan"]["paper_reported_n_poses"] == 732
    assert d["uncalibrated"]["tare"]["applied"] is True and d["calibrated"]["tare"]["applied"] is False
    assert d["uncalibrated"]["tare"]["nominal_reading_translation_norm_mm"] > 5.0  # the ~9 mm offset


def test_calibration_improves_accuracy(out):
    assert out["calibration"]["converged"]
    for kind in ("translation", "rotation"):
        unc, cal = out["uncalibrated"][kind], out["calibrated"][kind]
        assert cal["epsilon_mm"] < 0.5 * unc["epsilon_mm"]
        assert cal["epsilon_mm"] < 0.5  # the paper's requirement
        assert cal["fk_not_converged"] == 0
        # every excluded pose is listed, and the counts add up
        assert unc["n"] + unc["fk_not_converged"] == 140 == len(unc["fk_failures"]) + unc["n"]
        for f in unc["fk_failures"]:  # genuinely unsolvable with Table 1, not an FK weakness
            assert f["least_squares_residual_mm"] > 0.01
    for p in out["parameters"]:
        assert max(abs(e) for e in p["error_over_se"]) < 4.0


def test_text_report_has_the_three_tables(out):
    text = reproduce.format_report(out)
    for needle in ("Table 2", "Table 3", "Table 4", "Overall RMS", "[0.59]", "[0.44]", "TARED", "738", "732"):
        assert needle in text


def test_cli_json(capsys):
    import argparse

    p = argparse.ArgumentParser()
    reproduce.configure(p)
    assert reproduce.main(p.parse_args(["--json", "--seed", "2"])) == 0
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert d["seed"] == 2


def test_default_profile_is_paper_budget(budget):
    assert budget["simulation"]["profile"] == "paper-budget"
    assert budget["simulation"]["errors"]["exit_guide_radius_mm"] > 0


def test_differences_are_ours_minus_paper_per_shell(budget):
    d = budget["paper_differences"]
    for label, off in (("uncalibrated", 0), ("calibrated", 3)):
        for kind, paper in (("translation", reproduce.PAPER_TABLE3), ("rotation", reproduce.PAPER_TABLE4)):
            rows = budget[label][kind]["rows"]
            got = d["per_shell"][label][kind]
            assert len(got["dt_mm"]) == len(got["dtheta_deg"]) == 10
            for k in (0, 4, 9):
                assert got["dt_mm"][k] == pytest.approx(rows[k]["dt_mm"] - paper[k, off])
                assert got["dtheta_deg"][k] == pytest.approx(rows[k]["dtheta_deg"] - paper[k, off + 1])
        both = np.array(d["per_shell"][label]["translation"]["dt_mm"] + d["per_shell"][label]["rotation"]["dt_mm"])
        assert d["rms_20_shells"][label]["dt_mm"] == pytest.approx(float(np.sqrt(np.mean(both**2))))
        assert d["meets_targets"][label]["dt_mm"] == (d["rms_20_shells"][label]["dt_mm"] <= 0.05)


def test_paper_budget_is_close_to_the_paper_and_far_closer_than_the_ideal_twin(budget, out):
    """The profile fitted to the mean over seeds 0-4 gives on seed 0 the shell-by-shell RMS differences
    docs/accuracy.md quotes (0.034 mm / 0.017 deg uncalibrated, 0.048 mm / 0.017 deg calibrated): within the
    targets on this seed; the ideal twin misses by several times."""
    fit, ideal = budget["paper_differences"]["rms_20_shells"], out["paper_differences"]["rms_20_shells"]
    for label in ("uncalibrated", "calibrated"):
        assert fit[label]["dt_mm"] < 0.055
        assert fit[label]["dtheta_deg"] < 0.02
        assert ideal[label]["dt_mm"] > 2.0 * fit[label]["dt_mm"]
        assert ideal[label]["dtheta_deg"] > 2.0 * fit[label]["dtheta_deg"]


def test_fit_function_runs_the_same_experiment_as_the_command(budget):
    """calibration/paper_budget.py (what the fit evaluates) gives the command's columns exactly."""
    from stringpose.calibration import paper_budget
    from stringpose.rig.errors import PAPER_BUDGET

    cols = paper_budget.simulated_columns(PAPER_BUDGET, seed=0)
    for label, tag in (("uncalibrated", "unc"), ("calibrated", "cal")):
        for kind in ("translation", "rotation"):
            rows = budget[label][kind]["rows"]
            np.testing.assert_allclose(cols[kind][f"dt_{tag}"], [r["dt_mm"] for r in rows], atol=1e-12)
            np.testing.assert_allclose(cols[kind][f"dth_{tag}"], [r["dtheta_deg"] for r in rows], atol=1e-12)


def test_text_report_prints_the_differences(budget):
    text = reproduce.format_report(budget)
    assert "Differences from the paper" in text and "RMS over the 20 shells, calibrated" in text
    assert "profile paper-budget" in text


def test_cli_profile_and_robot_noise_override(capsys):
    import argparse

    p = argparse.ArgumentParser()
    reproduce.configure(p)
    assert reproduce.main(p.parse_args(["--json", "--profile", "ideal", "--robot-error-mm", "0.05"])) == 0
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert d["simulation"]["profile"] == "ideal"
    assert d["simulation"]["robot_error_mm_rms"] == 0.05 and d["simulation"]["robot_error_deg_rms"] == 0.02


def test_models_section_compares_the_paper_model_with_the_scale_model(budget, out):
    """The paper-budget rig has encoder scale errors: held-out selection picks paper+scale there, and not on the
    ideal rig; both models are scored on the shells out to the workspace edge."""
    m = budget["models"]
    assert m["selection"]["chosen"] == "paper+scale"
    assert out["models"]["selection"]["chosen"] == "paper"
    assert m["shells"] == [float(r) for r in range(1, 16)]
    for name in ("paper", "paper+scale"):
        for kind in ("translation", "rotation"):
            assert len(m["calibrated"][name][kind]["epsilon_mm"]) == 15
    # the same geometry as the Table 3 calibrated column, scored on fresh noise draws: about the same errors
    a = np.array(m["calibrated"]["paper"]["translation"]["epsilon_mm"][:10])
    b = np.array([r["epsilon_mm"] for r in budget["calibrated"]["translation"]["rows"]])
    assert np.abs(a - b).max() < 0.5 * b.max()
    assert "Calibration models on this rig" in reproduce.format_report(budget)


def test_models_section_has_both_judges_and_the_choice_by_shells(budget):
    """Every model judged against the robot and against the truth, on the same measurements; the choice by eps per
    held-out shell for each judge; what the plan determines of the robot's errors."""
    m = budget["models"]
    assert m["models"] == [
        "paper", "paper+scale", "paper+scale+k_r", "paper+guide", "paper+scale+guide", "paper+scale+guide+axis",
        "paper+refs", "paper+scale+refs", "paper+guide+refs", "paper+scale+guide+refs",
    ]  # fmt: skip
    for key in ("calibrated", "calibrated_truth", "calibrated_robot_referenced"):
        for name in m["models"]:
            for kind in ("translation", "rotation"):
                assert len(m[key][name][kind]["epsilon_mm"]) == 15
    # the same FK poses, two references: the paper-budget robot's errors make them differ
    a = np.array(m["calibrated"]["paper"]["rotation"]["epsilon_mm"][:10])
    b = np.array(m["calibrated_truth"]["paper"]["rotation"]["epsilon_mm"][:10])
    assert np.all(b > a)
    for judge in ("robot", "truth", "robot+refs"):
        ss = m["shell_selection"][judge]
        assert ss["judge"] == judge and ss["baseline"] == "paper"
        assert ss["chosen"] in m["models"] and ss["chosen"] not in ss["rejected"]
        for name, why in ss["rejected"].items():
            assert why and f"{name} not chosen" in ss["reason"]
    assert m["chosen"] == m["shell_selection"]["truth"]["chosen"]
    ident = m["robot_errors"]["identifiability"]
    assert ident["paper+scale"]["determined"] == ["k_r", "a_rx", "a_ry"]
    assert ident["paper"]["determined"] == ["k_t", "k_r", "a_rx", "a_ry"]
    # the exit guide (3.5 mm in the profile) is found by both guide models, and against the robot the one with a
    # scale too halves the paper model's eps in every translation shell 1..10; in rotation the robot's rotation
    # scale by axis, which no rig parameter follows, leaves it an error growing with the angle, which the references
    # take out (against the truth the referenced model's is flat)
    r = np.array(m["guide"]["paper+scale+guide"]["guide_radius_mm"])
    assert np.all((r > 2.5) & (r < 4.5))
    assert max(m["epsilon_ratio_over_paper"]["robot"]["paper+scale+guide"]["translation"][:10]) < 0.5
    rot = np.array(m["calibrated"]["paper+scale+guide"]["rotation"]["epsilon_mm"][:10])
    assert rot[9] > 3.0 * rot[0]
    ref = np.array(m["calibrated_truth"]["paper+scale+guide+refs"]["rotation"]["epsilon_mm"][:10])
    assert ref[9] < 2.0 * ref[0]
    text = reproduce.format_report(budget)
    assert "Choice by eps per held-out shell" in text and "gauge freedoms" in text


def test_with_the_labs_references_the_truth_targets_are_met(budget):
    """The twin's reference procedures (pivot, seat, length and angle standards; calibration/twin_references.py)
    fix the robot's registration, TCP offset and scales; the exit-guide model with a scale per leg fitted to the
    corrected poses then halves the paper model's eps against the truth in every shell 1..10 of both tables, stays
    below 0.5 mm, is chosen by the truth judge and by a rig that judges against the corrected robot."""
    m = budget["models"]
    refs = m["references"]
    assert refs["not_determined"] == [] and refs["procedures"] == ["pivot", "seat", "length_standard", "angle_standard"]
    for name, truth in refs["profile"].items():
        assert abs(refs["values"][name] - truth) < 4 * refs["std_errors"][name] + 0.02, name
    best = "paper+scale+guide+refs"
    assert m["shell_selection"]["truth"]["chosen"] == best and m["chosen"] == best
    assert m["shell_selection"]["robot+refs"]["chosen"] == best
    for kind in ("translation", "rotation"):
        assert max(m["epsilon_ratio_over_paper"]["truth"][best][kind][:10]) <= 0.5
        assert max(m["calibrated_truth"][best][kind]["epsilon_mm"][:10]) < 0.5
    # the axis of the guide as a parameter: determined by the plan to a fraction of a degree
    g = m["guide"]["paper+scale+guide+axis"]
    assert np.max(g["axis_tilt_std_errors_deg"]) < 0.5
    assert "references" in reproduce.format_report(budget)
