"""The real-time core end to end: `stringpose emulator` + `stringpose core` processes on free loopback ports and a
PoseSubscriber in the test. The emulator's truth is paper Table 2 and the core is given that geometry as its
calibration, so the poses must track the emulator's ground truth to within what quantization allows.

The tests share the processes (module scope) and run in file order: homing and tracking -> calm seq ->
commands -> calibration swap -> detach -> emulator stop/restart -> core killed.
"""

from __future__ import annotations

import bisect
import contextlib
import math
import threading
import time

import msgpack
import numpy as np
import pytest

from stringpose.config import PUBLISHED_CALIBRATION_FILE, published_calibration
from stringpose_client.messages import INVALIDATING_FLAGS, Flags, Keys, decode_status, encode_map
from stringpose_client.subscriber import PoseSubscriber
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration

RIG = "coretest"
KEYS = Keys(RIG)


class Rig:
    def __init__(self, tmp, stack: contextlib.ExitStack) -> None:
        self.tmp = tmp
        self.stack = stack
        self.udp = free_udp_port()
        self.zport = free_tcp_port()
        self.ep = f"tcp/127.0.0.1:{self.zport}"
        self.emulator = None
        self.n_emulators = 0
        self.core = stack.enter_context(
            spawn(
                stringpose_cmd(
                    "core", "--rig", RIG, "--board-port", str(self.udp), "--zenoh-listen", self.ep,
                    "--calibration", str(PUBLISHED_CALIBRATION_FILE), "--calibration-id", "table2",
                ),
                tmp,
                "core",
            )
        )  # fmt: skip
        self.start_emulator()
        self.sub = PoseSubscriber(RIG, [self.ep], stale_after_ms=100, open_timeout_s=30)
        stack.callback(self.sub.close)
        self.status = None
        self.truth: list[dict] = []
        self.collect_truth = False
        self.truth_count = 0
        s = self.sub.session
        stack.callback(s.declare_subscriber(KEYS.status, self._on_status).undeclare)
        self._truth_sub = None

    def subscribe_truth(self, on: bool) -> None:
        """The 1 kHz truth only while a test needs it (it doubles the traffic and callbacks of this process)."""
        if on and self._truth_sub is None:
            self._truth_sub = self.sub.session.declare_subscriber(KEYS.emulator_truth, self._on_truth)
        elif not on and self._truth_sub is not None:
            self._truth_sub.undeclare()
            self._truth_sub = None

    def emulator_reachable(self) -> bool:
        replies = list(self.sub.session.get(f"{KEYS.emulator_cmd}/state", payload=encode_map({}), timeout=1.0))
        return any(r.ok is not None for r in replies)

    def start_emulator(self) -> None:
        self.n_emulators += 1
        cm = spawn(
            stringpose_cmd(
                "emulator", "--port", str(self.udp), "--rig", RIG, "--zenoh-connect", self.ep, "--motion", "walk",
                "--seed", "11",
            ),
            self.tmp,
            f"emulator-{self.n_emulators}",
        )  # fmt: skip
        self.emulator = cm.__enter__()
        self._emulator_cm = cm
        self.stack.callback(cm.__exit__, None, None, None)

    def stop_emulator(self) -> None:
        self.emulator.stop()

    def _on_status(self, sample) -> None:
        with contextlib.suppress(Exception):
            self.status = decode_status(sample.payload.to_bytes())

    def _on_truth(self, sample) -> None:
        self.truth_count += 1
        if self.collect_truth:
            self.truth.append(msgpack.unpackb(sample.payload.to_bytes()))

    def call(self, key: str, payload: dict | None = None, timeout_s: float = 5.0) -> dict:
        replies = list(self.sub.session.get(key, payload=encode_map(payload or {}), timeout=timeout_s))
        oks = [r.ok for r in replies if r.ok is not None]
        assert oks, f"no reply from {key}: {[r.err.payload.to_bytes() for r in replies if r.err is not None]}"
        return msgpack.unpackb(oks[0].payload.to_bytes())

    def collect(self, seconds: float) -> list:
        out = []
        lock = threading.Lock()
        stream_stop = threading.Event()

        def on(s):
            with lock:
                out.append(s)

        self.sub.on_sample = on
        try:
            stream_stop.wait(seconds)
        finally:
            self.sub.on_sample = None
        return out

    def home(self) -> list[int]:
        offsets = self.call(f"{KEYS.emulator_cmd}/state")["true_homing_offsets_counts"]
        r = self.call(KEYS.cmd_homing, {"action": "set_offsets", "offsets_counts": offsets})
        assert r["ok"] and r["homed"], r
        return offsets


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("core-rig")
    with contextlib.ExitStack() as stack:
        r = Rig(tmp, stack)
        wait_until(lambda: r.sub.latest() is not None, 60, "first pose sample", r.core)
        wait_until(lambda: r.status is not None and r.status.board_link == "ok", 30, "board identified", r.core)
        wait_until(r.emulator_reachable, 30, "the emulator on Zenoh", r.emulator)
        yield r


def euler_error_deg(a, b) -> float:
    return math.degrees(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))))


# ---------------------------------------------------------------- tests, in order
def test_before_homing_samples_are_not_homed_and_never_valid(rig):
    got = rig.collect(0.3)
    assert got and all(not s.valid and s.flags & Flags.NOT_HOMED for s in got)
    assert all(s.pos_mm == [0.0, 0.0, 0.0] and s.lengths_mm == [0.0] * 6 for s in got)
    assert rig.status.homed is False and rig.status.calibration == "table2" and not rig.status.uncalibrated


MATCH_MM = 0.1  # a sample's lengths fit the truth at its sampling instant to within quantization and noise


def truth_at_sampling(s, truth, tt):
    """The emulator's true pose when the board sampled ``s``, or None when no instant fits.

    The sample's t_mono_ns is when the core handled the reply; a loaded host may do that milliseconds after the
    board sampled. So the instant is located by the strings themselves: the truth (1 kHz, interpolated) within
    [t - 50 ms, t] whose exact raw lengths are closest to the measured ones, accepted when they agree within
    MATCH_MM. The pose is then compared at that instant: FK and calibration error, not host delay."""
    lo = bisect.bisect_left(tt, s.t_mono_ns - 50_000_000)
    hi = min(bisect.bisect_right(tt, s.t_mono_ns + 500_000), len(tt) - 1)
    L = np.asarray(s.lengths_mm)
    best = None
    for i in range(max(lo, 0), hi):
        a = np.asarray(truth[i]["raw_lengths_mm"])
        d = np.asarray(truth[i + 1]["raw_lengths_mm"]) - a
        f = float(np.clip(np.dot(L - a, d) / max(float(np.dot(d, d)), 1e-12), 0.0, 1.0))
        r = float(np.max(np.abs(L - (a + f * d))))
        if best is None or r < best[0]:
            best = (r, i, f)
    if best is None or best[0] > MATCH_MM:
        return None
    _, i, f = best
    pa, pb = np.asarray(truth[i]["pose"]), np.asarray(truth[i + 1]["pose"])
    return pa + f * (pb - pa)


def test_homed_poses_track_the_emulator_truth(rig):
    rig.home()
    wait_until(lambda: rig.sub.latest().valid, 10, "valid samples after homing", rig.core)
    rig.truth.clear()
    rig.subscribe_truth(True)
    rig.collect_truth = True
    try:
        poses = rig.collect(1.5)
        time.sleep(0.05)
    finally:
        rig.collect_truth = False
        rig.subscribe_truth(False)
    truth = sorted(rig.truth, key=lambda m: m["t_mono_ns"])
    tt = [m["t_mono_ns"] for m in truth]
    valid = [s for s in poses if s.valid]
    # (a loaded CI host makes some board replies miss their tick: those samples are BOARD_TIMEOUT, not wrong)
    assert len(valid) > 0.5 * len(poses), f"{len(poses) - len(valid)} of {len(poses)} invalid"
    errs_mm, errs_deg = [], []
    unmatched = 0
    for s in valid:
        true_pose = truth_at_sampling(s, truth, tt)
        if true_pose is None:
            unmatched += 1
            continue
        errs_mm.append(float(np.linalg.norm(np.asarray(s.pos_mm) - true_pose[:3])))
        errs_deg.append(euler_error_deg(s.euler_zyx_rad, true_pose[3:]))
    assert len(errs_mm) > 300 and unmatched <= 0.02 * len(valid), (len(errs_mm), unmatched)
    travel = np.ptp([m["pose"][:3] for m in truth], axis=0)
    assert travel.max() > 2.0, f"the helmet hardly moved ({travel} mm): the test would prove nothing"
    print(f"\ntracking: {len(errs_mm)} poses, max error {max(errs_mm):.4f} mm, {max(errs_deg):.4f} deg; "
          f"median {np.median(errs_mm):.4f} mm, {np.median(errs_deg):.4f} deg")  # fmt: skip
    # true geometry as calibration: quantization (1/60 mm) and 5 um noise are all that is left (measured here:
    # max ~0.02 mm / 0.013 deg); the bounds leave room for the FK's amplification of a worst-case reading
    assert max(errs_mm) < 0.08 and max(errs_deg) < 0.04
    assert np.median(errs_mm) < 0.02 and np.median(errs_deg) < 0.01


def test_seq_is_contiguous_in_a_calm_run_and_every_gap_is_a_counted_missed_tick(rig):
    before = rig.sub.stats
    got = rig.collect(2.0)
    seqs = [s.seq for s in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    gaps = [(a, b) for a, b in zip(got, got[1:], strict=False) if b.seq != a.seq + 1]
    # a gap is a tick the core skipped, and it says so on the next sample (LATE); Zenoh drops a sample (congestion
    # control DROP: a slow subscriber never stalls the core) only when this process falls behind, rare even here
    unflagged = [(a.seq, b.seq) for a, b in gaps if not b.flags & Flags.LATE]
    assert len(unflagged) <= max(2, 0.01 * len(got)), unflagged
    # contiguous but for ticks the core itself reports as skipped (a loaded CI host preempts it now and then;
    # on a quiet machine there are next to none)
    assert len(gaps) <= 0.2 * len(got), f"{len(gaps)} gaps in {len(got)} samples"
    assert sum(s.valid for s in got) >= 0.5 * len(got)
    assert rig.sub.stats["decode_errors"] == before["decode_errors"]


def test_commands_refuse_bad_input_and_change_nothing(rig):
    cfg = rig.call(KEYS.config)
    r = rig.call(KEYS.cmd_homing, {"action": "sideways"})
    assert r["ok"] is False and "action must be one of" in r["error"]
    r = rig.call(KEYS.cmd_homing, {"action": "set_offsets", "offsets_counts": [1, 2, 3]})
    assert r["ok"] is False and "6 integers" in r["error"]
    bad = published_calibration().to_dict()
    bad["legs"] = bad["legs"][:5]
    r = rig.call(KEYS.cmd_activate_calibration, {"id": "five-legs", "geometry": bad})
    assert r["ok"] is False and "malformed" in r["error"]
    r = rig.call(KEYS.cmd_tare, {"action": "tilt"})
    assert r["ok"] is False
    after = rig.call(KEYS.config)
    assert after["calibration"] == cfg["calibration"] == "table2"
    assert after["offsets_counts"] == cfg["offsets_counts"] and after["tared"] is False
    latest = rig.sub.session.get(KEYS.pose_latest, timeout=5.0)
    assert any(rep.ok is not None for rep in latest)
    c = rig.call(KEYS.cmd_counters)
    assert c["ok"] and c["counters"]["samples"] > 0 and len(c["counts"]) == 6 and len(c["latch_counter"]) == 6


def test_activating_a_calibration_mid_stream_leaves_no_gap(rig):
    """Ten activations, alternating the designed geometry and Table 2: each swap happens between two ticks, so the
    sample with the new id follows the last one with the old id without a gap (a loaded CI host may still preempt
    the core at one of them: that one is then a LATE-flagged skip like any other)."""
    out = []
    geometry = published_calibration().to_dict()
    expected = []
    rig.sub.on_sample = out.append
    try:
        time.sleep(0.1)
        for k in range(10):
            cal_id = "designed" if k % 2 == 0 else f"table2-{k}"
            r = rig.call(
                KEYS.cmd_activate_calibration, {"id": cal_id} if k % 2 == 0 else {"id": cal_id, "geometry": geometry}
            )
            assert r["ok"] and r["uncalibrated"] == (k % 2 == 0), r
            expected.append(cal_id)
            time.sleep(0.05)
        time.sleep(0.1)
    finally:
        rig.sub.on_sample = None
    switches = [(i, a, b) for i, (a, b) in enumerate(zip(out, out[1:], strict=False)) if a.calibration != b.calibration]
    assert [b.calibration for _, _, b in switches] == expected
    gapless = [b.seq == a.seq + 1 for _, a, b in switches]
    for (i, a, b), ok in zip(switches, gapless, strict=True):
        assert ok or b.flags & Flags.LATE, (a.seq, b.seq, b.flags)
        # Valid, or what a loaded host makes of any sample: a late reply (BOARD_TIMEOUT), or the hold after a blind
        # gap (AFTER_GAP: the product holds the readings after >2.5 ms without one) -- and then a gap must be there
        # to explain it: a missed tick, a LATE wake-up or a failed read among the samples just before.
        why = Flags(b.flags & INVALIDATING_FLAGS & ~(Flags.BOARD_TIMEOUT | Flags.AFTER_GAP))
        assert b.valid or not why, (b.seq, b.flags)
        if b.flags & Flags.AFTER_GAP:
            before = out[max(0, i - 10) : i + 2]
            assert any(y.seq > x.seq + 1 or y.flags & (Flags.LATE | Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR)
                       for x, y in zip(before, before[1:], strict=False)), [(s.seq, s.flags) for s in before]
    assert sum(gapless) >= 8, [(a.seq, b.seq) for _, a, b in switches]
    assert all(s.flags & Flags.UNCALIBRATED for s in out if s.calibration == "designed")
    r = rig.call(KEYS.cmd_activate_calibration, {"id": "table2", "geometry": geometry})
    assert r["ok"]


def test_a_detached_string_gives_flagged_samples_that_are_never_valid(rig):
    """Detach string 3 (the emulator reels it in at 500 mm/s). The emulator applies the fault some time around its
    reply (a loaded host delays it), so the test does not guess when: it finds the first flagged sample and checks
    that (1) it comes soon after the command, (2) no sample after it is valid, (3) every valid sample before it is
    still right -- its pose matches the truth at its sampling instant within 0.3 mm (nothing wrong slipped
    through)."""
    wait_until(lambda: rig.sub.latest().valid, 10, "valid before the fault")
    rig.truth.clear()
    rig.subscribe_truth(True)
    rig.collect_truth = True
    out = []
    rig.sub.on_sample = out.append
    try:
        time.sleep(0.1)
        t_cmd = time.monotonic_ns()
        r = rig.call(f"{KEYS.emulator_cmd}/fault", {"kind": "detach", "leg": 2})
        assert r["ok"], r
        time.sleep(0.6)
    finally:
        rig.sub.on_sample = None
        rig.collect_truth = False
        rig.subscribe_truth(False)
    bad = Flags.LENGTH_JUMP | Flags.LENGTH_OUT_OF_RANGE | Flags.OUT_OF_WORKSPACE | Flags.FK_NOT_CONVERGED
    first = next((i for i, s in enumerate(out) if s.flags & bad and s.t_mono_ns > t_cmd), None)
    assert first is not None, "the detach was never flagged"
    assert out[first].t_mono_ns - t_cmd < 200_000_000
    print(f"\ndetach flagged at seq {out[first].seq}: {Flags(out[first].flags)!r}, {out[first].calibration}")
    after = out[first:]
    assert len(after) > 100 and not any(s.valid for s in after), [(s.seq, s.flags) for s in after if s.valid][:5]
    truth = sorted(rig.truth, key=lambda m: m["t_mono_ns"])
    tt = [m["t_mono_ns"] for m in truth]
    for s in out[:first]:
        if s.valid and s.t_mono_ns > t_cmd - 20_000_000:
            true_pose = truth_at_sampling(s, truth, tt)
            if true_pose is not None:
                # an onset caught one tick late (the first ~0.2 mm of reel-in look like noise) is still accurate
                assert np.linalg.norm(np.asarray(s.pos_mm) - true_pose[:3]) < 0.3, (s.seq, s.pos_mm, true_pose)
    # reattached, the latch stays until the strings are homed again
    assert rig.call(f"{KEYS.emulator_cmd}/fault", {"kind": "clear"})["ok"]
    time.sleep(1.0)
    assert not rig.sub.latest().valid and rig.sub.latest().flags & Flags.LENGTH_JUMP
    rig.home()
    wait_until(lambda: rig.sub.latest().valid, 10, "valid again after re-homing", rig.core)


def test_stopping_the_board_gives_timeouts_and_a_restart_recovers_without_restarting_the_core(rig):
    core_pid = rig.core.pid
    rig.stop_emulator()
    wait_until(lambda: rig.sub.latest().flags & Flags.BOARD_TIMEOUT, 10, "BOARD_TIMEOUT samples", rig.core)
    got = rig.collect(0.5)
    assert len(got) > 100 and all(not s.valid and s.flags & Flags.BOARD_TIMEOUT for s in got)
    assert all(s.pos_mm == [0.0, 0.0, 0.0] and s.quat_wxyz == [1.0, 0.0, 0.0, 0.0] for s in got)
    assert [s.seq for s in got] == sorted(s.seq for s in got)  # the loop keeps ticking
    wait_until(lambda: rig.status.board_link == "connecting", 10, "link seen lost")
    time.sleep(0.8)  # silent for > outage_unhome_ms (1 s): the board may have been power-cycled
    rig.start_emulator()
    wait_until(lambda: rig.status.board_link == "ok", 30, "board identified again", rig.core)
    wait_until(rig.emulator_reachable, 30, "the new emulator on Zenoh", rig.emulator)
    wait_until(lambda: not rig.sub.latest().flags & Flags.BOARD_TIMEOUT, 10, "no more timeouts", rig.core)
    s = rig.sub.latest()
    assert s.flags & Flags.NOT_HOMED and not s.valid  # homing was cleared: the counters restarted
    assert "silent" in rig.status.homing_lost_reason
    rig.home()
    wait_until(lambda: rig.sub.latest().valid, 10, "valid after re-homing", rig.core)
    assert rig.core.alive() and rig.core.pid == core_pid


def test_killing_the_core_removes_its_liveliness_token(rig):
    assert rig.sub.core_alive is True
    rig.core.kill()
    wait_until(lambda: rig.sub.core_alive is False, 15, "liveliness token gone")
    assert rig.sub.stale and rig.sub.latest_valid() is None
