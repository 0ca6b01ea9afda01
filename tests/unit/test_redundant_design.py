"""Where to put strings 7 and 8 (kinematics/redundant_design.py): constraints hold, the measures measure.

Small seeded samples: a coarse candidate grid on Table 2, and the shipped proposal (config/geometry-table2-plus-2.yaml)
classified against its first six strings.
"""

from __future__ import annotations

import numpy as np
import yaml

from stringpose.config import REPO_ROOT, GeometryFile, load_geometry, published_calibration
from stringpose.kinematics import redundant_design as rdd
from stringpose.kinematics.ik import lengths_from_pose

T2 = published_calibration()
SHIPPED = load_geometry(REPO_ROOT / "config" / "geometry-table2-plus-2.yaml")
COARSE = rdd.DesignSpace(angle_step_deg=90.0, offsets_deg=(0.0, 45.0), heights=(-1.0, 0.0, 1.0), poses=12)


def test_every_proposed_string_keeps_the_window_the_clearance_and_out_of_the_helmet():
    poses = rdd.sample_poses(COARSE, COARSE.poses, 0)
    best = rdd.best_candidates(T2, COARSE, poses, keep=50)
    assert best, "the coarse grid has feasible candidates"
    assert [c.score for c in best] == sorted((c.score for c in best), reverse=True)
    _rr, _rw, hr, hh = rdd._surfaces(T2, COARSE)
    allowed = 1.0 + max(rdd.helmet_depth_mm(T2.base_mm[i], T2.helmet_mm[i], poses, hr, hh) for i in range(6))
    for c in best:
        g = rdd.add_string(T2, c)
        L = lengths_from_pose(poses, g)[:, 6]
        assert L.min() >= COARSE.min_length_mm + COARSE.length_margin_mm
        assert L.max() <= COARSE.max_length_mm - COARSE.length_margin_mm
        assert c.clearance_mm >= COARSE.clearance_mm
        assert rdd.helmet_depth_mm(c.base_mm, c.helmet_mm, poses, hr, hh) <= allowed
        assert 0.0 <= c.conditioned <= 1.0 and 0.0 <= c.identifiability <= 1.0


def test_the_shipped_proposal_is_unique_where_six_strings_are_ambiguous():
    space = rdd.DesignSpace(poses=24, seed=4)
    poses = rdd.sample_poses(space, space.poses, space.seed)
    six = rdd.classify(SHIPPED.subset(range(6)), poses, space)
    eight = rdd.classify(SHIPPED, poses, space)
    assert six["ambiguous"] + six["singular"] > 0.2  # Table 2 alone: about half the workspace
    assert eight["valid"] >= 0.95 and eight["ambiguous"] == 0.0
    assert eight["worst_mm_per_count"] < six["worst_mm_per_count"]


def test_the_design_writes_a_geometry_file_the_config_reads():
    c = rdd.best_candidates(T2, COARSE, rdd.sample_poses(COARSE, COARSE.poses, 0), keep=1)[0]
    g = rdd.add_string(T2, c)
    result = rdd.DesignResult(g, [c], {6: rdd.classify(T2, np.zeros((1, 6)), COARSE)}, 0.0)
    report = rdd.design_report(result, T2, COARSE)
    text = rdd.geometry_yaml(report, T2, "t2-plus-1")
    back = GeometryFile.model_validate(yaml.safe_load(text)).to_geometry()
    assert back.n_legs == 7 and back.subset(range(6)).digest() == T2.digest()
    assert np.allclose(back.base_mm[6], c.base_mm, atol=0.005)
    assert "string 7" in rdd.summary_text(report)


def test_per_leg_gauss_newton_calibrates_each_of_eight_strings_and_six_are_unchanged():
    from stringpose.calibration import calibrate, calibration_plan
    from stringpose.config import designed_geometry
    from stringpose.kinematics import raw_lengths_from_pose

    plan = calibration_plan(seed=0)
    truth = SHIPPED  # Table 2 + 2; the new strings' dL 0, give them one to recover
    truth = type(truth)(truth.base_mm, truth.helmet_mm, np.r_[truth.dl_mm[:6], 2.5, -1.5], name="truth8")
    designed = designed_geometry()
    # a designed start for eight strings: Table 1's six, the new two 1 mm off their true points
    start = type(truth)(np.vstack([designed.base_mm, truth.base_mm[6:] + 1.0]),
                        np.vstack([designed.helmet_mm, truth.helmet_mm[6:] - 1.0]), np.zeros(8))  # fmt: skip
    raw = raw_lengths_from_pose(plan.poses, truth)
    r = calibrate(raw, plan.poses, start)
    assert r.converged and r.geometry.n_legs == 8 and len(r.legs) == 8
    np.testing.assert_allclose(r.geometry.params, truth.params, atol=1e-5, rtol=0)
    r6 = calibrate(raw[:, :6], plan.poses, designed)
    np.testing.assert_array_equal(r6.geometry.params, r.geometry.params[:6])  # each string on its own


def test_the_workspace_command_designs_writes_a_geometry_and_a_figure_and_refuses_bad_options(tmp_path, capsys):
    import json

    from stringpose import cli

    cfg = tmp_path / "config.yaml"
    cfg.write_text(yaml.safe_dump({"core": {"calibration_store": str(tmp_path / "store")}}))
    out, png = tmp_path / "g.yaml", tmp_path / "d.png"
    argv = ["workspace", "--config", str(cfg), "--calibration", "paper-table2", "--design", "--strings", "7",
            "--design-poses", "6", "--design-step-deg", "90", "--poses", "6", "--write-geometry", str(out),
            "--plot", str(png), "--json"]  # fmt: skip
    assert cli.main(argv) == 0
    r = json.loads(capsys.readouterr().out)
    assert set(r["table"]) == {"6", "7"} and len(r["added"]) == 1 and r["added"][0]["string"] == 7
    g = load_geometry(out)
    assert g.n_legs == 7 and g.subset(range(6)).digest() == T2.digest()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # an 8-string file gets the table, not the six-string analysis
    assert cli.main(["workspace", "--config", str(cfg), "--geometry", str(out), "--poses", "6"]) == 0
    assert "strings   valid" in capsys.readouterr().out
    # refused by name, nothing written
    assert cli.main(["workspace", "--config", str(cfg), "--write-geometry", str(tmp_path / "x.yaml")]) == 2
    assert cli.main(["workspace", "--config", str(cfg), "--geometry", str(out), "--design"]) == 2
    assert not (tmp_path / "x.yaml").exists()
    err = capsys.readouterr().err
    assert "add --design" in err and "six-string geometry" in err


def test_a_held_out_evaluation_of_eight_strings_solves_over_all_of_them():
    from stringpose.calibration import validate
    from stringpose.calibration.plans import rotation_test_set
    from stringpose.kinematics import raw_lengths_from_pose

    poses = rotation_test_set().poses[:40]
    raw = raw_lengths_from_pose(poses, SHIPPED)
    rep = validate(SHIPPED, raw, poses)
    assert rep.fk_converged == len(poses) and rep.translation_rms_mm < 1e-4
    raw_bad = raw.copy()
    raw_bad[:, 7] += 0.5  # string 8 off: the least squares spreads it, the residual of leg 8 shows it
    rep2 = validate(SHIPPED, raw_bad, poses)
    assert rep2.residual_rms_mm[7] > 0.4 and rep2.translation_rms_mm > 1e-3
