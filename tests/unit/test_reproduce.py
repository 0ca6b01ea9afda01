"""The paper reproduction: runs end to end, its JSON has the agreed shape, and calibration helps a lot."""

import json

import pytest

from stringpose.calibration import reproduce
from stringpose.cli import COMMANDS


@pytest.fixture(scope="module")
def out():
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
