"""`stringpose correct` (correct/): each event's LOR moved by the head's pose at its time and re-binned, judged on
the phantom (phantom/): the geometry, the pose at an event's time (interpolated only across short gaps), events
without a pose never corrected, events leaving the scanner counted, CASToR and PETSIRD list mode in and out."""

from __future__ import annotations

import json
import math

import numpy as np
import petsird
import pytest

from stringpose.cli import main as cli
from stringpose.correct import castor_lm, petsird_lm
from stringpose.correct.events import CORRECTED, LEFT_SCANNER, NO_POSE, move_events, per_frame
from stringpose.correct.poses import PoseTrack, track_from_recording
from stringpose.correct.run import CorrectError, CorrectOptions, correct_castor, correct_petsird
from stringpose.export.options import ExportOptions
from stringpose.kinematics.rotations import matrix_from_euler_zyx
from stringpose.phantom import build_scanner, reference_points, share_within, simulate, static_pose, track_pose
from tests.support.recordings import write_recording


def _T(x, y, z, az=0.0, ay=0.0, ax=0.0):
    T = np.eye(4)
    T[:3, :3] = matrix_from_euler_zyx(np.radians([[az, ay, ax]]))[0]
    T[:3, 3] = [x, y, z]
    return T


def _step_track(moved: np.ndarray, gap: tuple[float, float] | None = None) -> PoseTrack:
    """1 kHz samples over [0, 2000) ms: the reference pose (identity) for 1 s, then ``moved``; ``gap``: no samples."""
    t = np.arange(0.0, 2000.0)
    if gap is not None:
        t = t[(t < gap[0]) | (t >= gap[1])]
    T = np.stack([np.eye(4) if ti < 1000 else moved for ti in t])
    return PoseTrack(t, T, np.eye(4))


def test_moving_back_by_the_pose_restores_the_static_share():
    sc = build_scanner()
    moved = _T(5.0, -4.0, 3.0, 3.0, -2.0, 1.5)
    track = _step_track(moved)
    ev = simulate(sc, track_pose(track), t_start_ms=0, t_stop_ms=1999, n_events=40_000, seed=3)
    pts = reference_points(np.eye(4))
    raw = share_within(*sc.endpoints(ev.c1, ev.c2), pts, 1.5)
    mv = move_events(sc, track, ev.t_ms, ev.c1, ev.c2, max_interp_ms=5.0)
    good = mv.status == CORRECTED
    fixed = share_within(*sc.endpoints(mv.c1[good], mv.c2[good]), pts, 1.5)
    still = simulate(sc, static_pose(np.eye(4)), t_stop_ms=2000, n_events=40_000, seed=4)
    static = share_within(*sc.endpoints(still.c1, still.c2), pts, 1.5)
    assert raw < 0.7 and fixed >= 0.95 * static, (raw, fixed, static)
    # re-binning the unmoved half is the identity (from 999 ms on the pose is interpolated towards the step)
    early = ev.t_ms < 999.0
    assert (mv.c1[early] == ev.c1[early]).all() and (mv.c2[early] == ev.c2[early]).all()
    # a few lines leave the scanner when moved back: counted, never written
    assert (mv.status == LEFT_SCANNER).sum() > 0 and not (mv.status == NO_POSE).any()
    frames = per_frame(ev.t_ms, mv.status, 1000.0)
    assert [f["events"] for f in frames] == [int((ev.t_ms < 1000).sum()), int((ev.t_ms >= 1000).sum())]
    assert not ((mv.status == LEFT_SCANNER) & early).any() and frames[1]["left_scanner_share"] > 0.01


def test_no_pose_in_a_long_gap_interpolated_across_a_short_one():
    sc = build_scanner()
    moved = _T(0.0, 0.0, 0.0, 4.0)
    long_gap = _step_track(moved, gap=(1200.0, 1300.0))
    t = np.array([1100.2, 1250.0, 1299.0, 1350.7])
    c = np.array([0, 0, 0, 0])
    d = np.array([240, 240, 240, 240])
    mv = move_events(sc, long_gap, t, c, d, max_interp_ms=5.0)
    assert mv.status.tolist() == [CORRECTED, NO_POSE, NO_POSE, CORRECTED]
    assert (mv.c1[mv.status == NO_POSE] == -1).all()
    short = _step_track(moved, gap=(1200.0, 1203.0))  # 4 ms between valid samples: bridged
    T, ok = short.at(np.array([1201.5]), 5.0)
    assert ok.all() and np.allclose(T[0], moved)
    T, ok = short.at(np.array([1201.5]), 3.0)
    assert not ok.any()
    assert short.valid_intervals(5.0) == [(-0.5, 1999.5)]
    # outside the recording (beyond half a sample period) there is no pose
    assert not long_gap.at(np.array([-2.0, 2001.0]), 5.0)[1].any()


def test_castor_list_mode_round_trip_and_rules(tmp_path):
    sc = build_scanner()
    castor_lm.write_scanner(tmp_path / "cyl", sc, (10.0, 1.9, 2.0))
    again = castor_lm.read_scanner(tmp_path / "cyl.hscan")
    assert np.abs(again.positions_mm - sc.positions_mm).max() < 1e-3
    # events with attenuation and TOF fields, carried over unchanged
    keys = {"Attenuation correction flag": "1", "TOF information flag": "1"}
    dt = castor_lm.event_dtype(keys)
    assert dt.itemsize == 4 + 4 + 4 + 8 and dt.names == ("time", "atn", "tof", "c1", "c2")
    ev = np.zeros(3, dtype=dt)
    ev["time"], ev["atn"], ev["tof"], ev["c1"], ev["c2"] = (
        [5, 6, 7],
        [1.5, 2.5, 3.5],
        [10, -20, 30],
        [0, 1, 2],
        [240, 241, 242],
    )
    header = castor_lm.new_header("cyl", 3, 1.0) + [(k, v) for k, v in keys.items()]
    castor_lm.write_list_mode(tmp_path / "a.cdh", header, ev)
    lm = castor_lm.read_list_mode(tmp_path / "a.cdh")
    assert (lm.events == ev).all()
    # CASToR's size check
    (tmp_path / "a.cdf").write_bytes((tmp_path / "a.cdf").read_bytes()[:-3])
    with pytest.raises(castor_lm.CastorError, match="bytes"):
        castor_lm.read_list_mode(tmp_path / "a.cdh")
    (tmp_path / "b.cdh").write_text("Data filename: a.cdf\nNumber of events: 1\nMaximum number of lines per event: 2\n")
    with pytest.raises(castor_lm.CastorError, match="more than one line"):
        castor_lm.read_list_mode(tmp_path / "b.cdh")


def _fast_walk(t_s: float):
    """A treadmill-like head: mm and degrees at ~2 Hz (faster than tests/support's walking())."""
    w = 2 * math.pi * 1.9
    pos = [1.5 * math.sin(w * t_s), 4.0 * math.sin(w / 2 * t_s), 3.0 * math.sin(w * t_s + 0.5)]
    eul = [math.radians(1.0) * math.sin(w / 2 * t_s), math.radians(1.5) * math.sin(w * t_s),
           math.radians(1.5) * math.sin(w / 2 * t_s + 1)]  # fmt: skip
    return pos, eul


@pytest.fixture()
def walk_rec(tmp_path):
    rec = tmp_path / "walk.sprec"
    write_recording(rec, 4000, motion=_fast_walk, invalid=((2000, 2199),))  # 200 ms without a valid pose
    return rec


def test_correct_castor_and_petsird_on_a_walking_phantom(walk_rec, tmp_path):
    opts = CorrectOptions(export=ExportOptions(allow_board_clock=True), max_interp_ms=5.0, invalid="separate")
    track = track_from_recording(walk_rec, opts.export)
    sc = build_scanner()
    ev = simulate(sc, track_pose(track), t_start_ms=0, t_stop_ms=3990, n_events=15_000, seed=5)
    pts = reference_points(track.reference)
    castor_lm.write_scanner(tmp_path / "cyl", sc, (10.0, 1.9, 2.0))
    lm = np.zeros(len(ev), dtype=castor_lm.event_dtype({}))
    lm["time"], lm["c1"], lm["c2"] = np.floor(ev.t_ms), ev.c1, ev.c2
    castor_lm.write_list_mode(tmp_path / "in.cdh", castor_lm.new_header("cyl", len(ev), 4.0), lm)
    rep = correct_castor(tmp_path / "in.cdh", walk_rec, tmp_path / "cyl.hscan", tmp_path / "out.cdh", opts)
    out = castor_lm.read_list_mode(tmp_path / "out.cdh").events
    apart = castor_lm.read_list_mode(tmp_path / "out.no-pose.cdh").events
    assert rep["events"] == len(ev) == rep["corrected"] + rep["no_pose"] + rep["left_scanner"]
    assert len(out) == rep["corrected"] and len(apart) == rep["no_pose"] > 0
    # the events without a pose are those in the 200 ms gap (seq 2000..2199: board ms 1999..2198), uncorrected
    assert ((apart["time"] >= 1998) & (apart["time"] <= 2199)).all()
    assert sum(f["no_pose"] for f in rep["frames"]) == rep["no_pose"]
    raw = share_within(*sc.endpoints(ev.c1, ev.c2), pts, 1.5)
    fixed = share_within(*sc.endpoints(out["c1"], out["c2"]), pts, 1.5)
    still = simulate(sc, static_pose(track.reference), t_stop_ms=3990, n_events=15_000, seed=6)
    static = share_within(*sc.endpoints(still.c1, still.c2), pts, 1.5)
    assert raw < 0.5 and fixed >= 0.95 * static, (raw, fixed, static)
    # the same through PETSIRD (1 ms event blocks; the header carries the scanner)
    header = petsird_lm.cylinder_header(40, 480, 150.0, 2.0)
    petsird_lm.write_events(tmp_path / "in.petsird", header, ev.t_ms, ev.c1, ev.c2)
    rep_p = correct_petsird(tmp_path / "in.petsird", walk_rec, tmp_path / "out.petsird", opts)
    s = petsird_lm.read_stream(tmp_path / "out.petsird")
    assert len(s.c1) == rep_p["corrected"] and rep_p["longest_event_block_ms"] == 1.0
    assert (s.c1 >= s.c2).all()  # PETSIRD's order within a module type
    fixed_p = share_within(*sc.endpoints(s.c1, s.c2), pts, 1.5)
    assert fixed_p >= 0.95 * static, (fixed_p, static)
    assert rep_p["no_pose"] == len(petsird_lm.read_stream(tmp_path / "out.no-pose.petsird").c1) > 0
    with petsird.BinaryPETSIRDReader(str(tmp_path / "out.petsird")) as r:
        assert r.read_header().scanner.model_name == header.scanner.model_name
        list(r.read_time_blocks())
    # nothing is overwritten without being asked
    with pytest.raises(CorrectError, match="exists"):
        correct_petsird(tmp_path / "in.petsird", walk_rec, tmp_path / "out.petsird", opts)


def test_correct_command_line(walk_rec, tmp_path, capsys):
    sc = build_scanner(n_rings=10)
    castor_lm.write_scanner(tmp_path / "cyl", sc, (10.0, 1.9, 2.0))
    track = track_from_recording(walk_rec, ExportOptions(allow_board_clock=True))
    ev = simulate(sc, track_pose(track), t_stop_ms=3990, n_events=3000, seed=7)
    lm = np.zeros(len(ev), dtype=castor_lm.event_dtype({}))
    lm["time"], lm["c1"], lm["c2"] = np.floor(ev.t_ms), ev.c1, ev.c2
    castor_lm.write_list_mode(tmp_path / "in.cdh", castor_lm.new_header("cyl", len(ev), 4.0), lm)
    args = ["correct", str(tmp_path / "in.cdh"), "--recording", str(walk_rec), "-o", str(tmp_path / "o.cdh")]
    assert cli(args + ["--scanner", str(tmp_path / "cyl.hscan")]) == 2  # no mapping, no --board-clock
    assert "stringpose sync" in capsys.readouterr().err and not (tmp_path / "o.cdh").exists()
    assert cli(args + ["--board-clock"]) == 2 and "--scanner" in capsys.readouterr().err
    assert cli(args + ["--scanner", str(tmp_path / "cyl.hscan"), "--board-clock"]) == 0
    out = capsys.readouterr()
    rep = json.loads(out.out)  # stdout is the JSON report only
    assert rep["format"] == "castor" and rep["no_pose"] > 0 and rep["no_pose_handling"] == "drop"
    assert "no valid pose" in out.err
    assert len(castor_lm.read_list_mode(tmp_path / "o.cdh").events) == rep["corrected"]
    assert not (tmp_path / "o.no-pose.cdh").exists()
    assert cli(args + ["--scanner", str(tmp_path / "cyl.hscan"), "--board-clock"]) == 2  # exists
    assert "exists" in capsys.readouterr().err
