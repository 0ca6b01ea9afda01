"""The single-string fault campaign for N > 6 strings, on the numerics (no processes): every string, every fault.

A walking helmet (a seeded smooth trajectory about a random pose of the workspace) read at 1 kHz with lengths
quantised at the encoder's counts per mm plus uniform noise inside the consistency bound, through
:class:`redundant.RedundantTracker` -- the per-reading rule of kinematics/redundant.py. Faults on one string:

* ``detach`` -- the string comes off and its spring reels it in at ``reel_mm_s`` (500 mm/s, the emulated spring);
* ``slip`` -- the reading steps by ``slip_mm`` (either sign) and stays off;
* ``glitch`` -- one reading off by ``glitch_mm``;
* ``drift`` -- the string moves on its own at ``drift_mm_s`` (slower than the jump check of the six-string core
  can see: ~320 mm/s), e.g. snagged on the subject.

Each at onset, or with its onset inside a gap of 1-40 readings (lost replies or a stalled host: for this rule they
are the same, no reading at all). Judged against the truth of every reading: the largest position error of a VALID
sample, the readings from the onset (the first reading after it) to the catch (the faulty string excluded, or the
sample invalid), whether a good string was ever excluded, and the position error of the valid samples with the
faulty string excluded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import Geometry
from .ik import lengths_from_pose
from .redundant import ALERT_MM, RedundantTracker

FAULTS = ("detach", "slip", "glitch", "drift")  # run_one also takes "none": the same run without a fault
READING_NOISE_MM = 0.005  # each reading: quantised at the count's centre, plus uniform noise of +- this


def measure(raw_mm: np.ndarray, rng: np.random.Generator, counts_per_mm: float = 60.0) -> np.ndarray:
    """(..., n) true raw lengths -> what the encoders read in the campaign: the count's centre plus uniform noise."""
    raw = np.asarray(raw_mm, dtype=float)
    noise = rng.uniform(-READING_NOISE_MM, READING_NOISE_MM, raw.shape)
    return (np.floor(raw * counts_per_mm) + 0.5) / counts_per_mm + noise


def calibration_readings(geometry: Geometry, poses: np.ndarray, rng: np.random.Generator,
                         counts_per_mm: float = 60.0) -> np.ndarray:  # fmt: skip
    """(m, 6) poses (e.g. a calibration plan's) -> (m, n) geometric lengths read there the campaign's way: what the
    consistency bound is measured from (redundant_bounds.length_error_bounds)."""
    raw = lengths_from_pose(np.asarray(poses, dtype=float), geometry) - geometry.dl_mm
    return measure(raw, rng, counts_per_mm) + geometry.dl_mm


@dataclass
class FaultRun:
    fault: str
    string: int
    gap: int
    worst_valid_error_mm: float
    caught_after: int | None  # readings from the first reading showing the fault to the catch (0: that reading)
    wrong_string: bool
    named: bool
    excluded_errors_mm: list[float] = field(default_factory=list)
    valid_fraction: float = 0.0
    seen: bool = True  # a reading showed the fault (a glitch whose one reading was lost in the gap: never)


def _truth(center: np.ndarray, k: int, rng_phase: np.ndarray) -> np.ndarray:
    t = k / 1000.0
    w = 2 * math.pi
    return center + np.array([2.0 * math.sin(w * 1.9 * t + rng_phase[0]), 1.5 * math.cos(w * 1.3 * t + rng_phase[1]),
                              1.0 * math.sin(w * 0.7 * t + rng_phase[2]),
                              math.radians(1.5) * math.sin(w * t + rng_phase[3]),
                              math.radians(1.0) * math.cos(w * 0.8 * t + rng_phase[4]),
                              math.radians(1.0) * math.sin(w * 1.1 * t + rng_phase[5])])  # fmt: skip


def run_one(geometry: Geometry, fault: str, string: int, gap: int, rng: np.random.Generator, *, counts_per_mm=60.0,
            noise_mm=0.02, readings=80, onset=30, reel_mm_s=500.0, drift_mm_s=50.0, slip_mm=None,
            glitch_mm=None, alert_mm=ALERT_MM) -> FaultRun:  # fmt: skip
    """One run: ``readings`` readings, the fault's onset at reading ``onset``; with ``gap`` > 0 the readings
    ``onset - gap // 2 .. onset - gap // 2 + gap - 1`` are lost (the onset inside the gap)."""
    tr = RedundantTracker(geometry, counts_per_mm, noise_mm, alert_mm=alert_mm)
    d = rng.normal(size=3)
    center = np.r_[d / np.linalg.norm(d) * rng.uniform(0, 10.0), np.radians(rng.uniform(-10.0, 10.0, 3))]
    phase = rng.uniform(0, 2 * math.pi, 6)
    slip = (slip_mm if slip_mm is not None else rng.uniform(0.5, 3.0)) * rng.choice([-1.0, 1.0])
    glitch = (glitch_mm if glitch_mm is not None else rng.uniform(0.5, 5.0)) * rng.choice([-1.0, 1.0])
    lost = set(range(onset - gap // 2, onset - gap // 2 + gap)) if gap > 0 else set()
    worst = 0.0
    caught = None
    first_seen = None
    wrong = False
    named = False
    excl_err: list[float] = []
    n_valid = 0
    n_seen = 0
    skipped = 0
    for k in range(readings):
        x = _truth(center, k, phase)
        raw = lengths_from_pose(x, geometry) - geometry.dl_mm
        if k >= onset:
            dt_s = (k - onset) / 1000.0
            if fault == "detach":
                raw[string] -= reel_mm_s * dt_s + 0.05  # already reeling at the onset reading
            elif fault == "slip":
                raw[string] += slip
            elif fault == "glitch" and k == onset:
                raw[string] += glitch
            elif fault == "drift":
                raw[string] += drift_mm_s * dt_s + 0.01
        if k in lost:
            skipped += 1
            continue
        meas = measure(raw, rng, counts_per_mm)
        s = tr.step(meas + geometry.dl_mm, gap_readings=skipped)
        skipped = 0
        n_seen += 1
        err = float(np.linalg.norm(s.pose[:3] - x[:3]))
        if s.valid:
            n_valid += 1
            worst = max(worst, err)
            if string in s.excluded:
                excl_err.append(err)
        if any(j != string for j in s.excluded):
            wrong = True
        if string in s.excluded:
            named = True
        active = k >= onset and not (fault == "glitch" and k > onset)  # a glitch lost in the gap is never seen
        if active and first_seen is None:
            first_seen = k
        if first_seen is not None and caught is None and (string in s.excluded or not s.valid):
            caught = sum(1 for j in range(first_seen, k) if j not in lost)
    return FaultRun(
        fault, string, gap, worst, caught, wrong, named, excl_err, n_valid / max(1, n_seen), first_seen is not None
    )


def campaign(geometry: Geometry, seed: int = 0, gaps=(0, 1, 3, 10, 40), repeats: int = 1, **kw) -> list[FaultRun]:
    """Every fault on every string, at onset and inside each gap, ``repeats`` times (seeded)."""
    rng = np.random.default_rng(seed)
    out = []
    for fault in FAULTS:
        for string in range(geometry.n_legs):
            for gap in gaps:
                for _ in range(repeats):
                    out.append(run_one(geometry, fault, string, gap, rng, **kw))
    return out


def summary(runs: list[FaultRun]) -> dict:
    """Per fault: runs, the worst VALID error (mm), catches within 2 readings, wrong strings, named fraction, the
    median error with the faulty string excluded (mm)."""
    out = {}
    for fault in FAULTS + ("all",):
        rs = [r for r in runs if fault in ("all", r.fault)]
        if not rs:
            continue
        ex = [e for r in rs for e in r.excluded_errors_mm]
        out[fault] = {
            "runs": len(rs),
            "worst_valid_error_mm": max(r.worst_valid_error_mm for r in rs),
            "unseen": sum(1 for r in rs if not r.seen),
            "caught_within_2": sum(1 for r in rs if r.caught_after is not None and r.caught_after <= 2),
            "caught_later": sum(1 for r in rs if r.caught_after is not None and r.caught_after > 2),
            "never_caught": sum(1 for r in rs if r.seen and r.caught_after is None),
            "wrong_string": sum(1 for r in rs if r.wrong_string),
            "named": sum(1 for r in rs if r.named),
            "excluded_samples": len(ex),
            "excluded_median_error_mm": float(np.median(ex)) if ex else None,
            "valid_fraction": float(np.mean([r.valid_fraction for r in rs])),
        }
    return out
