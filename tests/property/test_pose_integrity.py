"""Property tests (hypothesis, derandomized): a sample the core's kernel marks VALID is the true pose.

The platform has other solutions of the same six lengths inside the workspace for many poses
(kinematics/uniqueness.py). Whatever the seed the kernel starts from -- none trusted (start, after an invalid
stretch) with its last pose anywhere in the workspace or nominal, or the truth's own recent past after a gap of any
length with motion the plausibility bounds allow -- a VALID sample must be within 0.05 mm of the truth
(eps = |dt| + 100 mm x |dtheta|, the paper's combined error). The encoder resolution is raised to 6000 counts/mm so
that quantization (0.008 mm per leg at 60 counts/mm, amplified by 1/sigma) does not blur what "the truth" is.

Over the whole configured workspace, not only the paper's region: the singular region near +14 deg pitch is in it.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stringpose.config import designed_geometry, published_calibration
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits
from stringpose.core.pacer import Tick
from stringpose.kinematics.ik import raw_lengths_from_pose
from stringpose_client.messages import INVALIDATING_FLAGS, Flags, decode_pose
from tests.support.block import Block

CPM = 6000.0
LIMITS = Limits(counts_per_mm=CPM)
MAX_T = LIMITS.max_translation_mm
MAX_R = LIMITS.max_rotation_rad
PERIOD_NS = 1_000_000
GEOMETRIES = {"table1": designed_geometry(), "table2": published_calibration()}
BOUND_MM = 0.05

SETTINGS = settings(
    max_examples=150,
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow],
)

unit = st.floats(-1.0, 1.0, allow_nan=False)
units6 = st.tuples(unit, unit, unit, unit, unit, unit).map(np.array)


def _in_workspace(u: np.ndarray) -> np.ndarray:
    """A point of the unit cube -> a pose inside the workspace (translation scaled into the ball)."""
    t = u[:3] * MAX_T
    n = np.linalg.norm(t)
    if n > MAX_T:
        t = t * (MAX_T / n) * 0.999
    return np.r_[t, u[3:] * MAX_R]


class _Rig:
    def __init__(self, geometry):
        self.geometry = geometry
        self.acq = Acquisition(ActiveCalibration.from_geometry("t", geometry), LIMITS, [0] * 6, PERIOD_NS)
        self.acq.board_identified = True
        self.k = 0

    def tick(self, pose, gap_ticks: int = 0):
        """A good read of ``pose``'s lengths; ``gap_ticks`` failed reads before it."""
        for _ in range(gap_ticks):
            self.k += 1
            t = self.k * PERIOD_NS
            self.acq.sample_from_failure(Tick(self.k, t, t, 0), "timeout", t, t + 100_000)
        self.k += 1
        t = self.k * PERIOD_NS
        counts = np.floor(raw_lengths_from_pose(pose, self.geometry) * CPM).astype(np.int64)
        rx = t + 100_000
        block = Block(counts, rx, board_ticks=round(rx * 49.152e-3), t_ns=rx)
        return decode_pose(self.acq.sample_from_block(Tick(self.k, t, t, 0), block))

    def set_last_pose(self, pose) -> None:
        """Make ``pose`` the kernel's last converged pose (the search's first seed), trusting nothing."""
        from stringpose.core import kernel

        self.acq.wf[kernel.F_SEED : kernel.F_SEED + 6] = pose
        self.acq.wi[kernel.I_RESEED] = 1
        self.acq.wi[kernel.I_HAVE_TRUST] = 0


def _eps_mm(sample, truth) -> float:
    e = np.r_[sample.pos_mm, sample.euler_zyx_rad] - truth
    return float(np.linalg.norm(e[:3]) + 100.0 * np.linalg.norm(e[3:]))


def _check(sample, truth, what):
    # held after a blind gap only (AFTER_GAP: the strings are attached here, so the pose itself must be right)
    if sample.valid or sample.flags & int(INVALIDATING_FLAGS) == Flags.AFTER_GAP:
        err = _eps_mm(sample, truth)
        assert err <= BOUND_MM, f"{what}: VALID sample {err:.3f} mm from the truth {truth.tolist()}"
    else:
        assert sample.flags & int(
            Flags.AMBIGUOUS | Flags.NEAR_SINGULAR | Flags.OUT_OF_WORKSPACE | Flags.FK_NOT_CONVERGED | Flags.LENGTH_JUMP
        ), sample.flags


@SETTINGS
@given(u=units6, seed=units6, nominal=st.booleans(), geometry=st.sampled_from(sorted(GEOMETRIES)))
def test_a_cold_valid_pose_is_the_truth(u, seed, nominal, geometry):
    """No trusted pose; the kernel's last pose is nominal or anywhere in the workspace."""
    truth = _in_workspace(u)
    rig = _Rig(GEOMETRIES[geometry])
    if not nominal:
        rig.set_last_pose(_in_workspace(seed))
    s = rig.tick(truth)
    _check(s, truth, f"cold start ({geometry})")


@SETTINGS
@given(
    u=units6,
    d=units6,
    gap=st.sampled_from([0, 1, 3, 10, 30, 80, 300]),
    geometry=st.sampled_from(sorted(GEOMETRIES)),
)
def test_a_valid_pose_after_a_gap_is_the_truth(u, d, gap, geometry):
    """The truth moved within the plausibility bounds during a gap of ``gap`` failed reads after a valid pose."""
    before = _in_workspace(u)
    rig = _Rig(GEOMETRIES[geometry])
    first = rig.tick(before)
    _check(first, before, f"first ({geometry})")
    dt = (gap + 1) * PERIOD_NS * 1e-9
    # at most 80 % of the reach, never further than 5 mm / 3 deg (the lengths must stay in the encoder window)
    step_t = min(0.8 * LIMITS.max_speed_mm_s * dt, 5.0)
    step_r = min(0.8 * LIMITS.max_angular_speed_rad_s * dt, math.radians(3.0))
    after = before + np.r_[d[:3] * step_t / math.sqrt(3), d[3:] * step_r]
    if np.linalg.norm(after[:3]) > MAX_T or np.any(np.abs(after[3:]) > MAX_R):
        return
    s = rig.tick(after, gap_ticks=gap)
    _check(s, after, f"after a gap of {gap} ticks ({geometry})")


@SETTINGS
@given(u=units6, seed=units6, nominal=st.booleans(), geometry=st.sampled_from(sorted(GEOMETRIES)))
def test_a_helmet_just_outside_the_workspace_is_never_valid(u, seed, nominal, geometry):
    """A true pose outside the workspace but within the search's margins (0.5 mm, 5 deg) -- a head turned a little
    past the limit -- is never published as a VALID pose inside it (its other solution)."""
    from stringpose.kinematics import uniqueness as uq

    r_t = MAX_T + uq.SEARCH_MARGIN_MM
    r_r = MAX_R + uq.SEARCH_MARGIN_RAD
    t = u[:3] * r_t
    if np.linalg.norm(t) > r_t:
        t = t * (r_t / np.linalg.norm(t)) * 0.999
    truth = np.r_[t, u[3:] * r_r]
    # push one angle into the band beyond the limit (the translation band is thin)
    k = 3 + int(np.argmax(np.abs(u[3:])))
    band = MAX_R + (0.05 + 0.9 * abs(u[k])) * uq.SEARCH_MARGIN_RAD
    truth[k] = math.copysign(band, u[k] if u[k] != 0 else 1.0)
    rig = _Rig(GEOMETRIES[geometry])
    if not nominal:
        rig.set_last_pose(_in_workspace(seed))
    s = rig.tick(truth)
    assert not s.valid, (truth.tolist(), s.flags, _eps_mm(s, truth))


def test_the_properties_are_not_vacuous():
    """The rule gives valid samples at all: a cold start at 200 seeded poses of the workspace is valid for most of them
    (measured 48 % over the whole 15 mm / 15 deg box, 98 % within 5 mm / 5 deg) -- a kernel that refused everything
    would pass the properties above."""
    rng = np.random.default_rng(2026)
    for name, geometry in GEOMETRIES.items():
        valid = 0
        for _ in range(100):
            truth = _in_workspace(rng.uniform(-1.0, 1.0, 6))
            s = _Rig(geometry).tick(truth)
            _check(s, truth, f"cold start ({name})")
            valid += s.valid
        near = [_Rig(geometry).tick(p).valid for p in (_in_workspace(rng.uniform(-1, 1, 6)) / 3.0 for _ in range(20))]
        assert valid >= 30 and sum(near) >= 18, (name, valid, sum(near))
