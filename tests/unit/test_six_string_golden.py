"""The 6-string path bit for bit as before redundant strings (issue 27): same samples on the same inputs.

The batch-FK digest was taken from the code on main before N > 6 strings existed (commit 92826fb). The samples'
digest was taken from the same code with only the reworked hold after a gap merged (branch issue-25, 002fcc0: a
gap during a hold carries the reel-in test instead of restarting it, which changes this scenario's held samples by
design), so it pins the 6-string samples against everything else merged beside it. Both by this file's own scenario: a walking helmet read through the core's sample builder (``Acquisition``) with failed reads, a host
stall (a blind gap and its hold), a one-sample glitch, a slip that latches, a cold start and a tare; and a chained
batch FK over the same lengths. Any change to the 6-string arithmetic, flags, template or order of operations
changes a byte and fails here. To re-derive them, run this file's ``_scenario``/``_batch`` on those commits.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np

from stringpose.config import designed_geometry, published_calibration
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits, tare_from_pose
from stringpose.core.pacer import Tick
from stringpose.kinematics.fk import poses_from_lengths
from stringpose.kinematics.ik import raw_lengths_from_pose
from tests.support.block import Block

TRUE = published_calibration()
CPM = 60.0
PERIOD_NS = 1_000_000
POSE = np.array([1.5, -2.0, 0.8, math.radians(1.0), math.radians(-0.8), math.radians(0.6)])
N_TICKS = 400

GOLDEN_SAMPLES_SHA256 = "000217186106463ef05b72875489cdcf6e4972548873525d55ec6c09040a456d"
GOLDEN_BATCH_SHA256 = "a39b2c5b8410a13119ecd19241f4536686dfcebc6489cdaa986f260198c38b2d"


def _truth(k: int) -> np.ndarray:
    t = k / 1000.0
    w = 2 * math.pi
    return POSE + np.array([4 * math.sin(w * 1.9 * t), 3 * math.cos(w * 1.3 * t), 2 * math.sin(w * 0.7 * t),
                            math.radians(3) * math.sin(w * t), math.radians(2) * math.cos(w * 0.8 * t),
                            math.radians(1.5) * math.sin(w * 1.1 * t)])  # fmt: skip


def _raw(k: int) -> np.ndarray:
    rng = np.random.default_rng(k)
    return raw_lengths_from_pose(_truth(k), TRUE) + rng.normal(0.0, 0.002, 6)


def _scenario() -> list[bytes]:
    out: list[bytes] = []
    for cal in (ActiveCalibration.from_geometry("cal", TRUE), ActiveCalibration.from_geometry("designed",
                                                                                              designed_geometry(),
                                                                                              True)):  # fmt: skip
        acq = Acquisition(cal, Limits(), offsets_counts=[0] * 6, period_ns=PERIOD_NS)
        acq.board_identified = True
        k = 0
        while k < N_TICKS:
            k += 1
            t = k * PERIOD_NS
            if 60 <= k < 63:  # three failed reads
                block = Block(np.zeros(6, np.int64), t + 100_000, False, "timeout", 0)
            elif 120 <= k < 124:  # a host stall: no read at all
                continue
            else:
                raw = _raw(k)
                if k == 200:
                    raw = raw.copy()
                    raw[2] += 0.8  # a one-sample glitch
                if k >= 300:
                    raw = raw.copy()
                    raw[4] -= 1.5  # a slip that stays
                counts = np.floor(raw * CPM).astype(np.int64)
                block = Block(counts, t + 100_000, True, None, round(t * 49.152e-3))
            if k == 250:
                acq.tare = tare_from_pose(_truth(k))
            if k == 280:
                acq.tare = None
            missed = 1 if k == 150 else 0
            out.append(acq.sample_from_block(Tick(k, t, t + (700_000 if k == 170 else 0), missed), block))
    return out


def _batch() -> bytes:
    lengths = np.array([_raw(k) for k in range(1, N_TICKS)]) + TRUE.dl_mm
    res = poses_from_lengths(lengths, TRUE)
    return res.poses.tobytes() + res.iterations.tobytes() + res.residual_mm.tobytes() + res.status.tobytes()


def _digest(parts: list[bytes]) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(len(p).to_bytes(4, "little"))
        h.update(p)
    return h.hexdigest()


def test_six_string_samples_are_bit_for_bit_those_of_main():
    assert _digest(_scenario()) == GOLDEN_SAMPLES_SHA256


def test_six_string_batch_fk_is_bit_for_bit_that_of_main():
    assert _digest([_batch()]) == GOLDEN_BATCH_SHA256
