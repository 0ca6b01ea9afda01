"""The tests' judge of VALID samples against the emulator's truth (tests/support/faultkit.py) dates each sample by
the board's clock; a stretch of samples the subscriber did not receive must not misdate the samples after it.

The board clock's sum (a sample's ``board_ticks``) loses the interval of every reply the core did not see; a
failed read in the received samples ends the judge's run there. When a starved subscriber also lost the failed
reads (it loses samples when the host starves, which is when the core's reads fail), the run used to go on across
the gap with the offset of before it, dating every sample after the gap too early by the lost intervals: honest
samples of a walking head reported as VALID samples far off the truth (a 60 s walk beside CPU hogs at load 27
reported 2200). A wrong pose must still be found after such a gap.
"""

from __future__ import annotations

from stringpose_client.messages import Flags, PoseSample
from tests.support.faultkit import BOARD_NS_PER_TICK, TruthIndex, check_against_truth

MS = 1_000_000
SPEED_MM_PER_MS = 0.05  # a walking head's peak speed, 50 mm/s
T0 = 10_000 * MS
LATENCY_NS = 80_000


def _x(t_ns: int) -> float:
    return SPEED_MM_PER_MS * (t_ns - T0) / MS


def _truth(n_ms: int) -> TruthIndex:
    return TruthIndex([{"t_mono_ns": T0 + k * MS, "pose": [_x(T0 + k * MS), 0, 0, 0, 0, 0]} for k in range(n_ms)])


def _sample(seq: int, sampled_ns: int, board_ns: float, valid: bool, x_mm: float) -> PoseSample:
    ticks = round(board_ns / BOARD_NS_PER_TICK)
    return PoseSample(seq=seq, t_ns=0, t_mono_ns=sampled_ns + LATENCY_NS, board_ticks=ticks,
                      pos_mm=[x_mm, 0.0, 0.0], quat_wxyz=[1.0, 0.0, 0.0, 0.0], euler_zyx_rad=[0.0, 0.0, 0.0],
                      lengths_mm=[0.0] * 6, residual_mm=0.0, iterations=1, valid=valid,
                      flags=0 if valid else int(Flags.BOARD_TIMEOUT), calibration="c")  # fmt: skip


def _walk(wrong_after_gap_mm: float = 0.0) -> list[PoseSample]:
    """300 ticks at 1 kHz; ticks 100-129 timed out (their intervals lost to the board clock's sum) and the
    subscriber received none of ticks 95-134; every received sample's pose is the truth when the board sampled it
    (plus ``wrong_after_gap_mm`` after the gap)."""
    out = []
    board_ns = 0.0
    for k in range(1, 300):
        t = T0 + k * MS
        if not 100 <= k < 130:  # a timed-out reply's interval is never added (the next one covers only its own)
            board_ns += MS
        if 95 <= k < 135:
            continue
        out.append(_sample(k, t, board_ns, True, _x(t) + (wrong_after_gap_mm if k >= 135 else 0.0)))
    return out


def test_a_gap_in_the_received_samples_ends_the_judge_s_run():
    check = check_against_truth(_walk(), _truth(320))
    assert check.n_valid == len(_walk()) and check.n_unmatched == 0
    assert check.violations == [], check.violations[:3]
    assert check.summary()["max_mm"] < 0.1


def test_a_wrong_pose_after_the_gap_is_still_found():
    check = check_against_truth(_walk(wrong_after_gap_mm=0.8), _truth(320))
    assert len(check.violations) == 300 - 135
