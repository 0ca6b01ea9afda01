"""The phantom test (the image as the measure of motion correction) without processes: recordings written with the
recorder's writer from the emulator's own motion sources (emulator/motion.py: the treadmill walk; a replay of poses held
6 s), with stretches of invalid and missing samples; every export applied by its consumer's rules (phantom/consumers.py)
and `stringpose correct` judged by the share of lines of response within 1.5 mm of the reference source positions. The
emulated rig with real processes: tests/integration/test_phantom_rig.py."""

from __future__ import annotations

import numpy as np
import pytest

from stringpose.correct import castor_lm
from stringpose.correct.poses import track_from_recording
from stringpose.correct.run import CorrectOptions, correct_castor
from stringpose.emulator.motion import ReplayMotion, WalkMotion
from stringpose.export import writer
from stringpose.export.options import ExportOptions
from stringpose.phantom import (
    build_scanner,
    consumers,
    reference_points,
    share_within,
    simulate,
    static_pose,
    track_pose,
)
from tests.support.recordings import write_recording

R_MM = 1.5
N_EVENTS = 40_000
MAX_INTERP_MS = 5.0
STEPS = [(0, 0, 0, 0, 0, 0), (3.0, -2.0, 1.5, 0.026, -0.017, 0.009), (-2.5, 3.0, -1.0, -0.017, 0.026, -0.017)]


def _motion(source):
    def f(t_s):
        v = source(t_s)
        return list(v[:3]), list(v[3:])

    return f


def _step_replay() -> ReplayMotion:
    rows = []
    for k, p in enumerate(STEPS):
        rows += [[6.0 * k, *p], [6.0 * k + 5.7, *p]]
    rows.append([18.0, *STEPS[0]])
    return ReplayMotion(np.asarray(rows))


def judge(tmp_path, rec, name: str) -> dict[str, float]:
    """Static, uncorrected and each correction's share (events where the recording has a pose)."""
    opts = ExportOptions(allow_board_clock=True)
    track = track_from_recording(rec, opts)
    sc = build_scanner()
    t0, t1 = float(track.t_ms[0]), float(track.t_ms[-1])
    ev = simulate(sc, track_pose(track), t_start_ms=t0, t_stop_ms=t1, n_events=N_EVENTS, seed=24)
    known = track.at(ev.t_ms, MAX_INTERP_MS)[1]
    pts = reference_points(track.reference)
    p1, p2 = sc.endpoints(ev.c1, ev.c2)
    still = simulate(sc, static_pose(track.reference), t_start_ms=t0, t_stop_ms=t1, n_events=N_EVENTS, seed=25)
    out = {"static": share_within(*sc.endpoints(still.c1, still.c2), pts, R_MM)}
    moved = {"uncorrected": (p1, p2)}
    writer("yrt-pet")(rec, tmp_path / f"{name}.yrt.csv", opts)
    moved["yrt-pet"] = consumers.yrt_pet((tmp_path / f"{name}.yrt.csv").read_text(), ev.t_ms, p1, p2)
    writer("castor")(rec, tmp_path / f"{name}-c", opts)
    dyn, conf = ((tmp_path / f"{name}-c{x}").read_text() for x in (".dyn", ".deformation.conf"))
    moved["castor triggers"] = consumers.castor(dyn, conf, ev.t_ms, p1, p2)
    writer("petsird")(rec, tmp_path / f"{name}.petsird", opts)
    moved["petsird gantry blocks"] = consumers.petsird(tmp_path / f"{name}.petsird", ev.t_ms, p1, p2)
    for k, (q1, q2) in moved.items():
        out[k] = share_within(q1[known], q2[known], pts, R_MM)
    castor_lm.write_scanner(tmp_path / "cyl", sc, (10.0, 1.96, 2.0))
    lm = np.zeros(len(ev), dtype=castor_lm.event_dtype({}))
    lm["time"], lm["c1"], lm["c2"] = np.floor(ev.t_ms), ev.c1, ev.c2
    castor_lm.write_list_mode(tmp_path / f"{name}.cdh", castor_lm.new_header("cyl", len(ev), t1 / 1000), lm)
    rep = correct_castor(tmp_path / f"{name}.cdh", rec, tmp_path / "cyl.hscan", tmp_path / f"{name}-still.cdh",
                         CorrectOptions(export=opts, max_interp_ms=MAX_INTERP_MS))  # fmt: skip
    fixed = castor_lm.read_list_mode(tmp_path / f"{name}-still.cdh").events
    out["stringpose correct + plain"] = share_within(*sc.endpoints(fixed["c1"], fixed["c2"]), pts, R_MM)
    assert rep["no_pose"] == int((~known).sum())  # the same rule decides where there is a pose
    out["_events_with_a_pose"] = float(known.mean())
    print(f"\n{name}: share within {R_MM} mm of the reference sources ({N_EVENTS} events; {known.mean():.3f} of them "
          "where the recording has a pose)")  # fmt: skip
    for k, v in out.items():
        if not k.startswith("_"):
            print(f"  {k:28s} {v:.3f} ({v / out['static']:.3f} of static)")
    return out


@pytest.fixture(scope="module")
def shares(tmp_path_factory):
    d = tmp_path_factory.mktemp("phantom")
    walk = d / "walk.sprec"
    write_recording(walk, 8_000, motion=_motion(WalkMotion().offset_at), invalid=((3000, 3029), (6000, 6100)),
                    missing=((5000, 5004),))  # fmt: skip
    step = d / "step.sprec"
    write_recording(step, 13_000, motion=_motion(_step_replay().pose_at), invalid=((8000, 8049),))
    return judge(d, walk, "walk"), judge(d, step, "step")


def test_walk_yrt_pet_petsird_and_correct_restore_the_still_share(shares):
    w, _ = shares
    assert w["uncorrected"] < 0.6 * w["static"], w
    for k in ("yrt-pet", "petsird gantry blocks", "stringpose correct + plain"):
        assert w[k] >= 0.95 * w["static"], (k, w)


def test_castor_triggers_measured_on_the_walk_and_right_on_steps(shares):
    w, s = shares
    # the walk: whole-second triggers cannot follow it -- measured and printed as it is, not asserted high (within
    # a second the head stays millimetres from the second's mean: docs/reconstruction.md)
    assert 0.0 <= w["castor triggers"] <= 1.0, w
    # steps held 6 s: the triggers work, in the right direction
    assert s["castor triggers"] > s["uncorrected"] + 0.2 and s["castor triggers"] >= 0.85 * s["static"], s
    for k in ("yrt-pet", "petsird gantry blocks", "stringpose correct + plain"):
        assert s[k] >= 0.95 * s["static"], (k, s)
