"""The image is the measure: recordings from the emulated rig (walking; step motion: poses held 6 s),
exported to every format and corrected with `stringpose correct`; the phantom (service/stringpose/phantom: five
point sources fixed in the head, list-mode events placed by the recorded head pose at each event's time) is
corrected by each format's rules as its consumer's source applies them (phantom/consumers.py) and scored by the
share of lines of response within 1.5 mm of the reference source positions: static, uncorrected and corrected side
by side.

The recorded pose is the truth here (interpolated across the recording's gaps): this measures what each format and
`stringpose correct` do with the poses, not the rig's accuracy (docs/accuracy.md) nor the clock sync
(test_reconstruction_rig.py: the list mode here runs on the board's clock, `--board-clock`, so that a host loaded
by other test runs -- which starves the sync of edges -- cannot fail this test for a reason it does not test)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from stringpose.correct import castor_lm
from stringpose.correct.poses import track_from_recording
from stringpose.export import writer
from stringpose.export.options import ExportOptions
from stringpose.export.samples import read_samples
from stringpose.phantom import (
    build_scanner,
    consumers,
    reference_points,
    share_within,
    simulate,
    static_pose,
    track_pose,
)
from stringpose_client.messages import flag_names
from tests.support.processes import stringpose_cmd
from tests.support.recording_rig import recording_rig, run_cli

pytestmark = pytest.mark.integration

WALK_S = 15
STEP_S = 18
N_EVENTS = 150_000
R_MM = 1.5
MAX_INTERP_MS = 5.0  # stringpose correct's default (reconstruction.frame_max_gap_ms)


def _step_table() -> list[list[float]]:
    """Absolute helmet poses (ring frame, mm and rad): three poses held 6 s each (0.3 s moves between them)."""
    poses = [(0, 0, 0, 0, 0, 0), (3.0, -2.0, 1.5, 0.026, -0.017, 0.009), (-2.5, 3.0, -1.0, -0.017, 0.026, -0.017)]
    rows = []
    for k, p in enumerate(poses):
        rows.append([6.0 * k, *p])
        rows.append([6.0 * k + 5.7, *p])
    rows.append([18.0, *poses[0]])
    return rows


def _judge(tmp_path, cfg, rec, name) -> dict:
    opts = ExportOptions(allow_board_clock=True)
    track = track_from_recording(rec, opts)
    sc = build_scanner()
    t0 = max(0.0, float(track.t_ms[0]))
    t1 = float(track.t_ms[-1])
    ev = simulate(sc, track_pose(track), t_start_ms=t0, t_stop_ms=t1, n_events=N_EVENTS, seed=24)
    # where the recording knows the pose (valid samples at most MAX_INTERP_MS apart): the truth there is measured;
    # in the recording's gaps it is interpolated by the simulator, and no format can know it
    known = track.at(ev.t_ms, MAX_INTERP_MS)[1]
    assert known.sum() >= 2000, (
        f"{name}: only {int(known.sum())} of {N_EVENTS} events fall where the recording has a pose -- the host was "
        "too loaded for the rig to record (see the core's log)"
    )
    pts = reference_points(track.reference)
    p1, p2 = sc.endpoints(ev.c1, ev.c2)
    still = simulate(sc, static_pose(track.reference), t_start_ms=t0, t_stop_ms=t1, n_events=N_EVENTS, seed=25)
    moved: dict[str, tuple[np.ndarray, np.ndarray]] = {"uncorrected": (p1, p2)}
    # each export, applied by its consumer's rules
    yrt = tmp_path / f"{name}.yrt.csv"
    export_rep = writer("yrt-pet")(rec, yrt, opts)
    moved["yrt-pet"] = consumers.yrt_pet(yrt.read_text(), ev.t_ms, p1, p2)
    base = tmp_path / f"{name}-castor"
    writer("castor")(rec, base, opts)
    dyn = base.with_name(base.name + ".dyn").read_text()
    conf = base.with_name(base.name + ".deformation.conf").read_text()
    moved["castor triggers"] = consumers.castor(dyn, conf, ev.t_ms, p1, p2)
    ps = tmp_path / f"{name}.petsird"
    writer("petsird")(rec, ps, opts)
    moved["petsird gantry blocks"] = consumers.petsird(ps, ev.t_ms, p1, p2)
    out = {"static": share_within(*sc.endpoints(still.c1, still.c2), pts, R_MM)}
    every = dict(out)
    for k, (q1, q2) in moved.items():
        out[k] = share_within(q1[known], q2[known], pts, R_MM)
        every[k] = share_within(q1, q2, pts, R_MM)
    # stringpose correct (the command, a real process) on CASToR list mode, then a plain back-projection
    castor_lm.write_scanner(tmp_path / "phantom-scanner", sc, (10.0, 1.96, 2.0))
    lm = np.zeros(len(ev), dtype=castor_lm.event_dtype({}))
    lm["time"], lm["c1"], lm["c2"] = np.floor(ev.t_ms), ev.c1, ev.c2
    castor_lm.write_list_mode(tmp_path / f"{name}.cdh", castor_lm.new_header("phantom", len(ev), t1 / 1000), lm)
    r = run_cli(stringpose_cmd("correct", str(tmp_path / f"{name}.cdh"), "--recording", str(rec), "--scanner",
                               str(tmp_path / "phantom-scanner.hscan"), "-o", str(tmp_path / f"{name}-still.cdh"),
                               "--max-interp-ms", str(MAX_INTERP_MS), "--board-clock",
                               "--config", str(cfg)))  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(r.stdout)
    fixed = castor_lm.read_list_mode(tmp_path / f"{name}-still.cdh").events
    assert len(fixed) == rep["corrected"] and rep["events"] == len(ev)
    # its events without a pose are exactly the simulator's events outside the recording's known stretches
    assert abs(rep["no_pose"] - int((~known).sum())) <= 0.002 * len(ev), (rep["no_pose"], int((~known).sum()))
    out["stringpose correct + plain"] = share_within(*sc.endpoints(fixed["c1"], fixed["c2"]), pts, R_MM)
    every["stringpose correct + plain"] = float("nan")  # events without a pose are not written (counted)
    samples, _ = read_samples(rec)
    bad = samples.flags[~samples.valid]
    names, counts = np.unique([",".join(flag_names(int(f))) for f in bad], return_counts=True)
    out["_recording"] = {
        "samples": export_rep.samples,
        "valid_fraction": round(export_rep.valid_samples / max(1, export_rep.samples), 3),
        "span_s": round((t1 - float(track.t_ms[0])) / 1000, 2),
        "gaps": len(export_rep.gaps),
        "events_with_a_pose": round(float(known.mean()), 3),
        "left_scanner_share": round(rep["left_scanner_share"], 4),
        "invalid_flags": dict(sorted(zip(names.tolist(), counts.tolist(), strict=True), key=lambda x: -x[1])[:4]),
    }
    print(f"\n{name}: share of LORs within {R_MM} mm of the reference sources ({N_EVENTS} events; the events where "
          f"the recording has a pose / every event)")  # fmt: skip
    for k, v in out.items():
        if not k.startswith("_"):
            print(f"  {k:28s} {v:.3f} ({v / out['static']:.3f} of static)   every event {every[k]:.3f}")
    print(f"  recording: {out['_recording']}")
    return out


def _rig(tmp_path, name, seconds, emulator_args):
    """A recording from its own emulated rig: (config, recording)."""
    # the homing offsets are given at start, before the reset sentinel is armed: on a host loaded by other test
    # runs a read outage of a few tens of ms then unhomes (20 ms by default). This test is about the reconstruction
    # hand-off, so it allows 1 s there (docs/reliability.md covers the unhoming itself)
    cfg = tmp_path / f"{name}.yaml"
    cfg.write_text(yaml.safe_dump({"core": {"unverified_outage_unhome_ms": 1000.0}}))
    with recording_rig(tmp_path, cfg, seconds, emulator_args=emulator_args, name=name) as (_, rec):
        pass
    return cfg, rec


@pytest.mark.timeout(480)  # two rigs started and recorded (15 s, 18 s), plus the scoring: 1-3 minutes
def test_phantom_through_every_format_on_the_emulated_rig(tmp_path):
    # (two rigs: switching the emulator from walking to a replay would jump the helmet, which the core rightly
    # latches as LENGTH_JUMP)
    table = tmp_path / "steps.csv"
    np.savetxt(table, np.asarray(_step_table()), delimiter=",")
    walk = _rig(tmp_path, "walk", WALK_S, ("--motion", "walk", "--seed", "4"))
    step = _rig(tmp_path, "step", STEP_S, ("--motion", "replay", "--replay-file", str(table), "--seed", "4"))
    w = _judge(tmp_path, *walk, "walk")
    s = _judge(tmp_path, *step, "step")
    # the walk: each format whose consumer follows motion in time restores the still head's share
    assert w["uncorrected"] < 0.6 * w["static"], w
    assert w["yrt-pet"] >= 0.95 * w["static"], w
    assert w["petsird gantry blocks"] >= 0.95 * w["static"], w
    assert w["stringpose correct + plain"] >= 0.95 * w["static"], w
    # CASToR's whole-second triggers cannot follow a walking head (measured and reported, not asserted high); on
    # held poses they do, in the right direction
    assert s["castor triggers"] > s["uncorrected"] + 0.2, s
    assert s["yrt-pet"] >= 0.95 * s["static"] and s["stringpose correct + plain"] >= 0.95 * s["static"], s
