"""Emulator motion sources, the emulated UR3 and the twin's kinematics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stringpose.config import published_calibration
from stringpose.emulator.motion import (
    HELMET_RIM_MM,
    ReplayMotion,
    WalkMotion,
    WalkParams,
    offsets_from_times,
    replay_from_file,
    rim_displacements_mm,
)
from stringpose.emulator.robot import (
    EmulatedUR3,
    registration_from_nominal_reading,
    ring_pose_from_robot_pose,
)
from stringpose.emulator.twin import RigTwin
from stringpose.kinematics.ik import raw_lengths_from_pose
from stringpose.rig.model import RigModel


# ---------------------------------------------------------------- walking
def test_walking_stays_inside_the_clearance():
    w = WalkMotion()
    t = np.arange(0.0, 60.0, 0.002)
    x = offsets_from_times(w, t)
    assert np.abs(x[:, 0:3]).max() <= 15.0
    assert rim_displacements_mm(x).max() <= 15.0
    # and it is walking: vertical bob at the step frequency, lateral sway at half of it
    f = np.fft.rfftfreq(len(t), 0.002)
    for axis, f_expected in ((2, 1.9), (1, 0.95)):
        spec = np.abs(np.fft.rfft(x[:, axis] - x[:, axis].mean()))
        spec[f < 0.3] = 0  # ignore the slow drift
        assert f[np.argmax(spec)] == pytest.approx(f_expected, abs=0.05)
    assert 2.0 < np.ptp(x[:, 2]) < 8.0 and 4.0 < np.ptp(x[:, 1]) < 12.0  # a few mm
    assert 1.0 < np.degrees(np.ptp(x[:, 4])) < 6.0  # a degree or two of nodding


def test_walking_starts_from_zero_and_is_configurable():
    assert np.allclose(WalkMotion().offset_at(0.0), 0.0, atol=1e-12)
    w = WalkMotion(WalkParams.from_dict({"step_hz": 1.8, "bob_mm": 1.0, "sway_mm": 2.0}))
    x = offsets_from_times(w, np.arange(0, 10, 0.005))
    assert np.ptp(x[:, 2]) < 2.5


def test_walking_amplitudes_beyond_the_clearance_are_refused():
    with pytest.raises(ValueError, match="clearance"):
        WalkMotion(WalkParams(sway_mm=14.0, bob_mm=5.0))
    with pytest.raises(ValueError, match="unknown parameter"):
        WalkParams.from_dict({"bobb_mm": 1.0})
    with pytest.raises(ValueError, match="step_hz"):
        WalkMotion(WalkParams(step_hz=30.0))


def test_rim_displacement_of_a_pure_rotation():
    d = rim_displacements_mm(np.array([[0, 0, 0, 0, 0, math.radians(1.0)]]))  # 1 deg about x
    assert d[0, 2] == pytest.approx(HELMET_RIM_MM[2, 1] * math.radians(1.0), rel=1e-3)


# ---------------------------------------------------------------- replay
def test_replay_csv_and_npy(tmp_path):
    table = np.array([[0.0, 0, 0, 0, 0, 0, 0], [1.0, 2, 0, 0, 0, 0, 0.01], [2.0, 2, 4, 0, 0, 0, 0.0]])
    csv = tmp_path / "head.csv"
    csv.write_text("# recorded head motion\nt_s,x,y,z,a_z,a_y,a_x\n" + "\n".join(",".join(map(str, r)) for r in table))
    npy = tmp_path / "head.npy"
    np.save(npy, table)
    for path in (csv, npy):
        m = replay_from_file(path)
        assert m.pose_at(0.5) == pytest.approx((1, 0, 0, 0, 0, 0.005))
        assert m.pose_at(2.5) == pytest.approx(m.pose_at(0.5))  # loops
    m = replay_from_file(npy, loop=False)
    assert m.pose_at(5.0) == pytest.approx(table[-1, 1:])


def test_replay_bad_files_say_what_is_wrong(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        replay_from_file(tmp_path / "missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0,0,0,0,0,0\n0,1,0,0,0,0,0\n")
    with pytest.raises(ValueError, match="increase strictly"):
        replay_from_file(bad)
    with pytest.raises(ValueError, match="7 columns"):
        ReplayMotion(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="radians"):
        ReplayMotion(np.array([[0, 0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 10.0, 0, 0]]))


# ---------------------------------------------------------------- the emulated UR3
def test_robot_moves_at_finite_speed_and_settles():
    r = EmulatedUR3(seed=1)
    settle = r.move_to([10.0, 0, 0, 0, 0, 0], 0.0, speed_mm_s=20.0)
    duration = 1.875 * 10.0 / 20.0
    assert settle == pytest.approx(duration + r.settle_s)
    xs = np.array([r.actual_pose_at(t)[0] for t in np.arange(0, duration, 0.001)])
    v = np.diff(xs) / 0.001
    assert v.max() <= 20.0 + 1e-6 and np.all(v >= -1e-9)  # monotonic, speed limit
    assert not r.settled_at(duration)
    assert abs(r.actual_pose_at(duration + 0.01)[0] - 10.0) > 1e-5  # still ringing
    assert r.settled_at(settle) and r.actual_pose_at(settle)[0] == 10.0


def test_robot_reports_with_robot_level_error():
    r = EmulatedUR3(seed=2)
    errs = []
    for k in range(300):
        target = [math.sin(k), math.cos(k), 0.5, 0.0, 0.01, 0.0]
        r.move_to(target, 10.0 * k, speed_mm_s=100)
        rep = np.array(r.reported_pose_ring_frame(10.0 * k + 5.0))
        errs.append(np.linalg.norm(rep[0:3] - np.array(target[0:3])))
    rms = float(np.sqrt(np.mean(np.square(errs))))
    assert 0.07 < rms < 0.13  # about 0.1 mm


def test_robot_frames_and_registration():
    reg = (-300.0, 250.0, 150.0, math.pi / 2, 0.1, -0.05)
    r = EmulatedUR3(reg, error_mm=0.0, error_rad=0.0, jitter_mm=0.0)
    # at the nominal pose the reading is T_R_B (paper: store it once as the registration)
    T_R_B = registration_from_nominal_reading(np.array(r.reported_pose_robot_frame(0.0)))
    assert np.allclose(T_R_B, r.T_R_B, atol=1e-9)
    target = [4.0, -3.0, 2.0, 0.05, -0.02, 0.03]
    r.move_to(target, 0.0)
    reading = np.array(r.reported_pose_robot_frame(100.0))
    assert not np.allclose(reading, target, atol=1.0)  # the robot frame is not the ring frame
    assert np.allclose(ring_pose_from_robot_pose(reading, T_R_B), target, atol=1e-9)


def test_robot_refuses_targets_outside_the_workspace():
    r = EmulatedUR3()
    with pytest.raises(ValueError, match="workspace"):
        r.move_to([30.0, 0, 0, 0, 0, 0], 0.0)
    with pytest.raises(ValueError, match="6 finite"):
        r.move_to([0, 0, float("nan"), 0, 0, 0], 0.0)
    with pytest.raises(ValueError, match="speed_mm_s"):
        r.move_to([1, 0, 0, 0, 0, 0], 0.0, speed_mm_s=-1)


def test_robot_before_its_move_was_commanded_is_at_the_moves_start():
    """The robot keeps no history of earlier moves: a time before the current move is that move's start pose --
    also for a zero-length move, whose duration is 0 (a time before one was a ZeroDivisionError once: the
    twin asked the robot at its power-up move for a time before the twin's start)."""
    r = EmulatedUR3(seed=1)
    assert r.actual_pose_at(-940.0) == (0.0,) * 6  # before the power-up "move" (zero length, at t = 0)
    target = (3.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    r.move_to(list(target), 10.0)
    assert r.actual_pose_at(9.0) == (0.0,) * 6
    r.move_to(list(target), 20.0)  # already there: duration 0
    assert r.actual_pose_at(19.0) == r.actual_pose_at(20.0) == target


# ---------------------------------------------------------------- twin
def test_twin_before_its_start_answers_with_its_start_state():
    """Documented choice (twin module docstring): a time before ``epoch_ns`` is answered with the state at the
    start -- lengths, knot and model time of ``epoch_ns`` -- and counted in ``before_start``; never an exception.
    Found on a freshly booted machine: a test's fake clock started at 1000 s while the UDP endpoint stamped
    datagrams with the real monotonic clock of a machine up for 60 s, and the twin raised ZeroDivisionError."""
    g = published_calibration()
    epoch = 10**12

    def walking_twin() -> RigTwin:
        twin = RigTwin(RigModel(g), EmulatedUR3(), epoch_ns=epoch)
        twin.set_motion(WalkMotion(), epoch)  # lengths change with time: an unclamped answer would differ
        return twin

    at_start = walking_twin().lengths_now(epoch)
    twin = walking_twin()
    for t in (epoch - 1, epoch - 940 * 10**9, 0):
        assert twin.lengths_now(t) == at_start
    assert twin.t_s(epoch - 10**9) == 0.0
    t_k, pose, lengths = twin.tick(epoch - 5_000_000)
    assert (t_k, lengths) == (epoch, at_start) and pose == twin.pose_at(0.0)
    assert twin.before_start == 4
    later = twin.lengths_now(epoch + 300_000_000)  # and on from there as if nothing happened
    assert later == walking_twin().lengths_now(epoch + 300_000_000) and later != at_start


def test_twin_pure_python_ik_matches_the_kinematics_package():
    g = published_calibration()
    twin = RigTwin(RigModel(g), EmulatedUR3(), epoch_ns=0)
    rng = np.random.default_rng(4)
    for _ in range(50):
        x = np.concatenate([rng.uniform(-15, 15, 3), rng.uniform(-0.2, 0.2, 3)])
        assert np.allclose(twin.pose_raw_lengths(tuple(x)), raw_lengths_from_pose(x, g), atol=1e-9)
