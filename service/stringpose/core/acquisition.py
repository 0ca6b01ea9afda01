"""The per-tick path: board counts -> absolute readings -> geometric lengths -> FK -> an encoded pose sample.

No I/O here: :class:`Acquisition` turns one block read (or its failure) into the msgpack bytes of one sample
and keeps the state that links ticks (FK seed, length-jump reference, homing, tare, counters).

Chain for a good read (what a consumer sees of it: README.md, "The wire contract"):

1. ``abs_count = board_count + offset``                 (homing offsets, counts)
2. ``reading_mm = (abs_count + 0.5) / counts_per_mm``   (the raw encoder reading: the cell centre)
3. ``length_mm = reading_mm + dL``                      (geometric length, active calibration)
4. FK tracked from the previous *valid* pose; on any other tick (start, outage, failure, any invalid sample, or a
   tracked solve that jumped out of reach) the uniqueness search over the workspace (SEED_RESET), whose pose is
   valid only if it is the one solution inside the workspace or continuity from the last valid pose picks it out
   (else AMBIGUOUS). See kinematics/uniqueness.py for the rule.

What the pose fields hold (the sample's ``valid`` says whether to trust them):

* ``pos_mm``/``quat_wxyz``/``euler_zyx_rad`` hold the FK solution of *this tick's* lengths whenever FK
  converged -- even when the sample is invalid for another reason (out of range, length jump, homing mode,
  late). When no pose was computed this tick (board timeout or error, not homed, FK failed) they hold the
  identity: ``[0, 0, 0]``, ``[1, 0, 0, 0]``, ``[0, 0, 0]`` -- never the previous pose passed off as new, never NaN.
* ``lengths_mm`` holds the six raw encoder readings (mm, absolute, before dL) when homing offsets are set and
  the board answered; zeros otherwise.
* ``residual_mm``/``iterations`` are those of the FK solve; ``-1.0``/``0`` when FK did not run.
* ``t_ns``/``t_mono_ns`` are the board reply's arrival (the kernel's receive stamp where it can be trusted,
  fpga/rx_stamp.py; for a timeout: when the read gave up). ``LATE``: the tick woke late or skipped ticks, or
  its reply, in time, was read after the read's timeout: the sample was published later than its stamps say.

Validity: ``valid`` is true exactly when no flag of ``INVALIDATING_FLAGS`` is set, i.e. the pose is fresh (the
board answered this tick), homed (offsets set, not in homing mode), FK converged and every reading is inside
the encoder's window and moved no faster than a string can (LENGTH_JUMP), the pose is inside the workspace, not next
to a singular configuration (NEAR_SINGULAR) and the one solution of its lengths there (AMBIGUOUS).

The numeric work of a tick is one compiled call (``kernel.tick_kernel``) over workspaces held here.

Length-jump check (a glitch, a slip, a detached string), on the board counts, dated by the board's clock: a
reading is flagged LENGTH_JUMP when no attached string could have produced it -- it moved further from the last
accepted one than ``max_length_rate_mm_s * elapsed + jump_margin_mm``, or it leaves the trajectory extrapolated
from two accepted readings at least ``accel_window_ms`` apart by more than the noise margin plus what
``max_length_accel_m_s2`` allows (a step, or a string that starts reeling in). The detector then *latches*: the
accepted history is frozen and each reading is judged against it as if the flagged ones had never been; the
first that fits releases the latch (a one-sample spike; a step small enough to have been motion). A latch that
is not released within ``jump_window_ms`` (a slip of more than ~0.4 mm, a detached string) stays until the
encoders are homed again (``homing`` set_offsets or clear; status ``length_jump_latched``). A detach slower than
the bounds is caught when a reading leaves the encoder window or the pose leaves the workspace
(OUT_OF_WORKSPACE: ``|t| > max_translation_mm`` or an Euler angle beyond ``max_rotation_rad``).

The hold after a blind gap (AFTER_GAP). A string that comes off reels in smoothly once its spring has it: only the
velocity step at its onset tells it from helmet motion, and the jump check sees that step only when readings
bracket it closely -- across a gap of g without readings the acceleration allowance (``amax g^2 / 2``) takes it in.
Measured (tests/unit/test_core_gap_hold.py, before the hold): an onset inside 3 failed reads or a 3 ms host stall
passed, and every sample until the string left the encoder's window was VALID, up to 15 mm off. So after more than
``blind_gap_ms`` without any reading (on the larger of the board's and the host's clock), and after the board link
is identified again, the samples are held (AFTER_GAP, invalid; the pose fields still hold this tick's solution)
from the first reading on, until a reading at least ``hold_min_ms`` after it at which no leg has shortened from
its largest reading since by more than ``reel_speed_mm_s / 2 * elapsed + 2 jump_noise_mm`` (a string that came
off in the gap, or just after it while the jump check's history was being rebuilt, is reeling in at
``reel_speed_mm_s`` or more), or until every leg would have reached the encoder window's lower edge reeling in
from the hold's first reading (from then on a detached string reads LENGTH_OUT_OF_RANGE). A gap longer than
``hold_carry_ms`` with the strings attached costs ``hold_min_ms`` of samples (3 at 1 kHz; a shorter one: below).
One lost reply is no blind gap: across one, an onset at the emulated spring's 500 mm/s is still caught (the sweep);
a detach slower than ~320 mm/s is not caught by the jump check even without a gap (its velocity step stays within
the allowance), so ``reel_speed_mm_s`` must be the rig's real spring speed and above that.

The reel-in test carries across readings (on a starved host, without real-time priority, the readings come 2-4 ms
apart, every gap is blind, and a hold that restarted at each gap released almost nothing). A gap during a hold does
not restart it: the hold goes on from its start, readings however far apart release it. A gap of at most
``hold_carry_ms`` after a reading that was not held starts the hold at that reading, so the reading after the gap is
judged at once. A reading after a gap is released only if it also lies on the trajectory of the readings before the
gap within ``hold_release_accel_m_s2`` (the helmet's own acceleration, a sixth of the jump check's): a string that
came off just before it has barely shortened yet, and only the kink in its trajectory shows it (measured, the
starved-host sweep in tests/unit/test_core_gap_hold.py: without this test 19 of 200 cases gave a VALID sample up to
0.8 mm off; with it none). The decision is ``kernel._gap_hold`` alone: the tick kernel calls it for every reading
and sets AFTER_GAP when it says so. """

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from stringpose_client.messages import INVALIDATING_FLAGS, Flags

from ..kinematics import uniqueness
from ..kinematics.fk import FkOptions, ForwardKinematics
from ..kinematics.geometry import N_LEGS, Geometry
from ..kinematics.pose import NOMINAL_POSE
from ..kinematics.redundant import ALERT_MM
from ..kinematics.rotations import matrix_from_euler_zyx_scalar
from . import kernel, redundant_tick
from .board import ReadFailure
from .pacer import Tick

F_UNCALIBRATED = int(Flags.UNCALIBRATED)
F_BOARD_ERROR = int(Flags.BOARD_ERROR)
F_LATE = int(Flags.LATE)
INVALIDATING = int(INVALIDATING_FLAGS)


@dataclass(frozen=True)
class Limits:
    """Physical limits and thresholds of the per-tick checks.

    counts_per_mm:         encoder resolution (60 counts/mm)
    min_length_mm/max_length_mm: usable window of a raw reading; outside it LENGTH_OUT_OF_RANGE
    max_length_rate_mm_s:  fastest a string really moves (the emulated UR3 at full speed: about 500 mm/s)
    max_length_accel_m_s2: largest real string acceleration (robot moves: < 20 m/s^2; a released spring: far more)
    accel_window_ms:       least spacing (board time) of the readings the trajectory check extrapolates from
    jump_margin_mm:        slack added to the rate bound (quantization, noise)
    jump_window_ms:        a latched jump is released only within this time of the event
    jump_noise_mm:         noise margin per reading of the trajectory check (quantization and noise; it enters
                           scaled by 1 + d1/d2, the extrapolation's gain)
    max_translation_mm/max_rotation_rad: the workspace: |t| and every Euler angle. A pose outside is OUT_OF_WORKSPACE,
                           and a pose is valid only when it is the one solution of its lengths inside it (or is
                           picked out by continuity): 15 mm is the helmet's designed clearance in the ring and the
                           positioner's own limit; a wider box holds another solution for most poses
                           (docs/reliability.md, "the platform's other solutions")
    max_speed_mm_s/max_angular_speed_rad_s: the fastest the helmet moves relative to the ring (the positioner's
                           speed caps); with reach_margin_mm/reach_margin_rad they give the reach of the continuity
                           rule after a gap of dt: speed * dt + margin (kinematics/uniqueness.py)
    ambiguity_margin:      continuity picks a solution only when every other one is this many reaches away
    search_margin_mm/search_margin_rad: the uniqueness search counts solutions this far outside the workspace too:
                           quantization and noise move the solution of a pose on the workspace's edge out of it, and
                           a helmet turned past the rotation limit has its other solution inside (measured: at 15.5-20
                           deg pitch the only solution inside a 15 deg box is one at ~13.7 deg, 3-6 mm off). 0.5 mm:
                           translation beyond the box does not put another solution inside (none found up to 22 mm);
                           5 deg costs 3 % of the cold-start valid fraction in the paper's +-10 mm / +-7 deg region
    min_jacobian_sigma:    a converged pose where sigma_min of the inverse Jacobian is below this is NEAR_SINGULAR.
                           0.15 flags 0.05 % of the +-10 mm / +-7 deg region and every seeded solve that landed
                           > 0.055 mm from the truth in a 200,000-pose study over +-15 mm / +-10 deg
    late_threshold_ns:     a tick that woke later than this after its due time is flagged LATE
    blind_gap_ms:          more than this without any reading (failed reads, a stalled host) is a blind gap: the
                           samples after it are held AFTER_GAP (see "The hold after a blind gap" above)
    hold_min_ms:           the least a hold lasts: long enough for the jump check's history to be rebuilt after
                           the gap (two readings accel_window_ms apart) and for a string that came off in the gap
                           to show its reel-in
    reel_speed_mm_s:       the slowest a detached string reels in (the encoder's spring: the emulated one 500 mm/s;
                           measure it on the rig). A hold is released once no leg shortens at half this speed
    hold_carry_ms:         a gap of at most this after a reading that was not held is judged from that reading:
                           the reading after it may be released at once (0: every blind gap holds the reading after
                           it). Above the 2-4 ms between readings of a starved host
    hold_release_accel_m_s2: a reading after a gap is released only on the trajectory of the readings before it
                           within this acceleration (the helmet's own relative to the ring; above it: held)
    string_noise_mm:       seven or eight strings: the calibration and noise bound of each length (on top of half a
                           count) in the consistency test (kinematics/redundant.py; docs/redundant-strings.md),
                           where the active calibration carries no measured per-string bounds
                           (``Geometry.length_error_bound_mm``: those are applied instead)
    alert_mm:              seven or eight strings, all in use: the largest protection level a pose may have
    reinclude_readings:    an excluded string comes back after agreeing with the pose this many readings in a row
    """

    counts_per_mm: float = 60.0
    min_length_mm: float = 2.0
    max_length_mm: float = 198.0
    max_length_rate_mm_s: float = 1000.0
    max_length_accel_m_s2: float = 60.0
    accel_window_ms: float = 0.5
    jump_margin_mm: float = 0.05
    jump_window_ms: float = 5.0
    jump_noise_mm: float = 0.05
    max_translation_mm: float = 15.0
    max_rotation_rad: float = math.radians(15.0)
    min_jacobian_sigma: float = 0.15
    max_speed_mm_s: float = 500.0
    max_angular_speed_rad_s: float = math.radians(180.0)
    reach_margin_mm: float = 0.5
    reach_margin_rad: float = math.radians(0.5)
    ambiguity_margin: float = 2.0
    search_margin_mm: float = uniqueness.SEARCH_MARGIN_MM
    search_margin_rad: float = uniqueness.SEARCH_MARGIN_RAD
    late_threshold_ns: int = 500_000
    blind_gap_ms: float = 2.5
    hold_min_ms: float = 3.0
    reel_speed_mm_s: float = 500.0
    hold_carry_ms: float = 4.5
    hold_release_accel_m_s2: float = 10.0
    string_noise_mm: float = 0.02
    alert_mm: float = ALERT_MM
    reinclude_readings: int = 3


@dataclass(frozen=True)
class ActiveCalibration:
    """A geometry ready for the hot path: its id, FK bound to it, its dL (n,) and whether it is the designed one.

    Six strings: the six-string FK and ``kernel``'s pack; seven or eight: no six-string FK (``fk`` None) and
    ``redundant_tick``'s pack (the least squares takes the same FK options)."""

    id: str
    geometry: Geometry
    fk: ForwardKinematics | None
    dl_mm: np.ndarray
    uncalibrated: bool
    pack: np.ndarray  # the kernel's calibration pack (B, H, dL, FK options, length scale; six strings: exit guide)
    suffix: bytes  # the msgpack encoding of the id (the sample's last value)

    @classmethod
    def from_geometry(cls, cal_id: str, geometry: Geometry, uncalibrated: bool = False) -> ActiveCalibration:
        dl = np.ascontiguousarray(geometry.dl_mm, dtype=np.float64)
        if geometry.n_legs > N_LEGS:
            opts = FkOptions().as_array()
            guided_n = geometry.fk_base if geometry.has_guide else None
            pack = redundant_tick.calibration_pack_n(geometry.base_mm, geometry.helmet_mm, dl, opts,
                                                     geometry.length_scale, guided_n)  # fmt: skip
            return cls(cal_id, geometry, None, dl, uncalibrated, pack, kernel.calibration_suffix(cal_id))
        fk = ForwardKinematics(geometry)
        guided = geometry.fk_base if geometry.has_guide else None
        pack = kernel.calibration_pack(
            geometry.base_mm, geometry.helmet_mm, dl, fk.options.as_array(), geometry.length_scale, guided
        )
        return cls(cal_id, geometry, fk, dl, uncalibrated, pack, kernel.calibration_suffix(cal_id))


@dataclass(frozen=True)
class Tare:
    """The untared pose at tare time, as a rotation matrix (3, 3) and translation (3,) (ring frame, mm)."""

    R: tuple[tuple[float, float, float], ...]
    t: tuple[float, float, float]
    pose: tuple[float, ...]  # (6,) the pose vector at tare time


def tare_from_pose(pose: np.ndarray | list[float]) -> Tare:
    p = [float(v) for v in pose]
    return Tare(matrix_from_euler_zyx_scalar(p[3], p[4], p[5]), (p[0], p[1], p[2]), tuple(p))


def tared_pose(pose: np.ndarray | list[float], tare: Tare) -> list[float]:
    """(6,) pose T_cur -> (6,) the displacement D = T_cur @ inv(T_tare), in the ring frame.

    D maps a point fixed to the helmet at tare time to where that point is now (ring coordinates, mm);
    it is the identity right after the tare.
    """
    Rc = matrix_from_euler_zyx_scalar(float(pose[3]), float(pose[4]), float(pose[5]))
    Rt = tare.R
    # Rd = Rc @ Rt^T
    Rd = [[Rc[i][0] * Rt[j][0] + Rc[i][1] * Rt[j][1] + Rc[i][2] * Rt[j][2] for j in range(3)] for i in range(3)]
    tt = tare.t
    td = [float(pose[i]) - (Rd[i][0] * tt[0] + Rd[i][1] * tt[1] + Rd[i][2] * tt[2]) for i in range(3)]
    sy = max(-1.0, min(1.0, -Rd[2][0]))
    ay = math.asin(sy)
    if math.hypot(Rd[0][0], Rd[1][0]) > 1e-9:
        az = math.atan2(Rd[1][0], Rd[0][0])
        ax = math.atan2(Rd[2][1], Rd[2][2])
    else:
        az = math.atan2(-Rd[0][1], Rd[1][1])
        ax = 0.0
    return [td[0], td[1], td[2], az, ay, ax]


# The read failures that flag a sample BOARD_TIMEOUT (the board did not answer in time, or no read was made while
# the link connects); every other one is BOARD_ERROR. None: a failure without a reason, taken as a timeout.
_TIMEOUT_FAILURES = frozenset({None, ReadFailure.TIMEOUT, ReadFailure.STALE, ReadFailure.NOT_CONNECTED})


def failure_mode(failure: ReadFailure | str | None) -> int:
    """Why a tick's read gave no counts -> the kernel's mode bits for its sample: ``kernel.M_TIMEOUT`` (the kernel
    flags BOARD_TIMEOUT and counts ``board_timeouts``) for TIMEOUT, STALE and NOT_CONNECTED; 0 (BOARD_ERROR,
    ``board_errors``) for DROPPED, MALFORMED and UNUSABLE. The one place that decides which flag a failure gets."""
    return kernel.M_TIMEOUT if failure in _TIMEOUT_FAILURES else 0


def flags_valid(flags: int) -> bool:
    """The validity rule: no invalidating flag set."""
    return (flags & INVALIDATING) == 0


class Counters:
    """Cumulative event counts (a view of the kernel's counters): samples, valid, board_timeouts, ..."""

    def __init__(self, arr: np.ndarray, extra=None) -> None:
        self._a = arr
        self._extra = extra  # () -> dict of the seven- or eight-string tick's own counters, or None

    def __getattr__(self, name: str) -> int:
        try:
            return int(self._a[kernel.COUNTER_NAMES.index(name)])
        except ValueError:
            raise AttributeError(name) from None

    def as_dict(self) -> dict[str, int]:
        d = {k: int(self._a[i]) for i, k in enumerate(kernel.COUNTER_NAMES)}
        if self._extra is not None:
            d.update(self._extra())
        return d


@dataclass
class LastSample:
    """The most recent sample (for /pose/latest, tare and the counters command).

    pose_untared: (6,) the FK pose of that tick when FK converged, else []; counts/index_live: the board's.
    """

    seq: int = -1
    payload: bytes = b""
    valid: bool = False
    flags: int = 0
    pose_untared: list[float] = field(default_factory=list)
    counts: list[int] = field(default_factory=list)  # of the last good read (seq counts_seq)
    index_live: list[bool] = field(default_factory=list)
    counts_seq: int = -1
    board_ticks: int = 0
    t_ns: int = 0
    t_mono_ns: int = 0
    fk_ns: int = 0


def _fill_parameter_blocks(wf: np.ndarray, lim: Limits, size: int, period_ns: int) -> None:
    """Write the limits, in the kernel's units (counts, ns), into the float workspace's parameter blocks
    (F_PARAMS, F_LIMITS, F_NOMINAL, F_REACH and the search region's F_SEARCH_*); size: the history rows."""
    cpm = lim.counts_per_mm
    accel_counts_ns2 = lim.max_length_accel_m_s2 * 1e3 * cpm * 1e-18
    wf[kernel.F_PARAMS : kernel.F_PARAMS + 9] = [
        lim.max_length_rate_mm_s * cpm * 1e-9,
        lim.jump_margin_mm * cpm,
        lim.jump_window_ms * 1e6,
        lim.accel_window_ms * 1e6,
        lim.jump_noise_mm * cpm,
        size,
        accel_counts_ns2,
        0.0,
        period_ns,
    ]
    wf[kernel.F_LIMITS : kernel.F_LIMITS + 6] = [
        1.0 / cpm,
        lim.min_length_mm,
        lim.max_length_mm,
        lim.max_translation_mm**2,
        lim.max_rotation_rad,
        lim.min_jacobian_sigma,
    ]
    wf[kernel.F_NOMINAL : kernel.F_NOMINAL + 6] = NOMINAL_POSE
    wf[kernel.F_REACH : kernel.F_REACH + 5] = [
        lim.max_speed_mm_s * 1e-9,
        lim.max_angular_speed_rad_s * 1e-9,
        lim.reach_margin_mm,
        lim.reach_margin_rad,
        lim.ambiguity_margin,
    ]
    scale, opts, box_t2, box_rot = uniqueness.search_region(
        lim.max_translation_mm, lim.max_rotation_rad, lim.search_margin_mm, lim.search_margin_rad
    )
    wf[kernel.F_SEARCH_OPTS : kernel.F_SEARCH_OPTS + 7] = opts
    wf[kernel.F_SEARCH_SCALE : kernel.F_SEARCH_SCALE + 6] = scale
    wf[kernel.F_SEARCH_BOX : kernel.F_SEARCH_BOX + 2] = [box_t2, box_rot]
    reel_counts_ns = lim.reel_speed_mm_s * cpm * 1e-9
    wf[kernel.F_H_PARAMS : kernel.F_H_PARAMS + 8] = [
        lim.blind_gap_ms * 1e6,
        lim.hold_min_ms * 1e6,
        0.5 * reel_counts_ns,
        2.0 * lim.jump_noise_mm * cpm,
        reel_counts_ns,
        2.0 * period_ns,
        lim.hold_carry_ms * 1e6,
        lim.hold_release_accel_m_s2 * 1e3 * cpm * 1e-18,
    ]


class Acquisition:
    """Per-tick state and the sample builder. Not thread-safe: the core's loop thread owns it.

    Commands change ``calibration``, the homing offsets, ``homing_mode`` and ``tare`` between two ticks;
    ``sample_from_block`` reads each once per tick.
    """

    def __init__(
        self,
        calibration: ActiveCalibration,
        limits: Limits | None = None,
        offsets_counts=None,
        period_ns: int = 1_000_000,
    ) -> None:
        lim = self.limits = limits or Limits()
        if lim.blind_gap_ms * 1e6 < 1.5 * period_ns:
            raise ValueError(
                f"blind_gap_ms {lim.blind_gap_ms:g} is under 1.5 tick periods ({1.5e-6 * period_ns:g} ms): "
                "every tick would be a blind gap"
            )
        # jump-detector constants (see the module docstring)
        self.jump_w = max(1, int(math.ceil(lim.accel_window_ms * 1e6 / period_ns)))  # ticks in one span
        size = 2 * self.jump_w + 4  # history rows: two spans plus slack for irregular read times
        self.wi = np.zeros(kernel.int_workspace_size(size), dtype=np.int64)
        self.wf = np.zeros(kernel.float_workspace_size(size), dtype=np.float64)
        _fill_parameter_blocks(self.wf, lim, size, period_ns)
        self.seeds = np.ascontiguousarray(uniqueness.SEEDS_UNIT, dtype=np.float64)
        self.solutions = np.zeros((self.seeds.shape[0] + 3, 6))
        self._solution_residuals = np.zeros(self.seeds.shape[0] + 3)
        self.wi[kernel.I_RESEED] = 1
        self.wi[kernel.I_J_IDX : kernel.I_J_IDX + size] = -1
        self.n_strings = calibration.geometry.n_legs
        self._red: redundant_tick.RedundantState | None = None
        if self.n_strings > N_LEGS:
            self._red = redundant_tick.RedundantState(
                self.n_strings, lim.counts_per_mm, lim.string_noise_mm, lim.alert_mm, lim.reinclude_readings,
                self.wf[kernel.F_SEARCH_OPTS : kernel.F_SEARCH_OPTS + 7],
            )  # fmt: skip
            template = self._red.template
            self._zero_counts = self._red.zero_counts
        else:
            template, slots = kernel.build_template()
            self.wi[kernel.I_SLOTS : kernel.I_SLOTS + kernel.N_SLOTS] = slots
        self._template_len = len(template)
        self.buf = np.zeros(len(template) + 4 + 3 * 512, dtype=np.uint8)
        self.buf[: len(template)] = np.frombuffer(template, dtype=np.uint8)
        self._scratch = np.zeros(1)
        self._n = 0
        self._cal_in_buf: ActiveCalibration | None = None
        extra = self._red.counters if self._red is not None else None
        self.counters = Counters(self.wi[kernel.I_COUNTERS : kernel.I_COUNTERS + kernel.N_COUNTERS], extra)
        self.last = LastSample()
        self.board_identified = False
        self._late_ns = lim.late_threshold_ns
        self.calibration = calibration
        self.offsets_counts: np.ndarray | None = None
        self.homing_mode = False
        self._tare: Tare | None = None
        self._mode = 0
        if offsets_counts is not None:
            self.set_offsets(offsets_counts)

    # ------------------------------------------------------------------ state changes (between ticks)
    @property
    def calibration(self) -> ActiveCalibration:
        return self._calibration

    @calibration.setter
    def calibration(self, cal: ActiveCalibration) -> None:
        if cal.geometry.n_legs != self.n_strings:
            raise ValueError(f"calibration {cal.id!r} has {cal.geometry.n_legs} strings; this core reads "
                             f"{self.n_strings}")  # fmt: skip
        self._calibration = cal

    @property
    def excluded_strings(self) -> list[int]:
        """The strings (0-based) left out of the pose now (seven or eight strings; always [] for six)."""
        return self._red.excluded if self._red is not None else []

    @property
    def homed(self) -> bool:
        return self.offsets_counts is not None

    @property
    def tare(self) -> Tare | None:
        return self._tare

    @tare.setter
    def tare(self, t: Tare | None) -> None:
        if t is not None:
            self.wf[kernel.F_TARE : kernel.F_TARE + 9] = np.asarray(t.R, dtype=float).ravel()
            self.wf[kernel.F_TARE + 9 : kernel.F_TARE + 12] = t.t
        self._tare = t
        self._update_mode()

    @property
    def homing_mode(self) -> bool:
        return self._homing_mode

    @homing_mode.setter
    def homing_mode(self, on: bool) -> None:
        self._homing_mode = bool(on)
        self._update_mode()

    def _update_mode(self) -> None:
        m = 0
        if self.offsets_counts is not None:
            m |= kernel.M_HOMED
        if getattr(self, "_homing_mode", False):
            m |= kernel.M_HOMING_MODE
        if getattr(self, "_tare", None) is not None:
            m |= kernel.M_TARED
        self._mode = m

    def set_offsets(self, offsets_counts) -> None:
        off = np.asarray(offsets_counts, dtype=np.int64).reshape(self.n_strings).copy()
        off.setflags(write=False)
        self.wi[kernel.I_OFFSETS : kernel.I_OFFSETS + N_LEGS] = off[:N_LEGS]
        if self._red is not None:
            self._red.set_offsets(off)
        self.offsets_counts = off
        self.reset_references()
        self._update_mode()

    def clear_offsets(self) -> None:
        self.offsets_counts = None
        if self._red is not None:
            self._red.reset_exclusions()
        self.tare = None
        self.reset_references()
        self._update_mode()

    @property
    def jump_latched(self) -> bool:
        return bool(self.wi[kernel.I_J_LATCHED])

    @property
    def jump_events(self) -> int:
        return int(self.wi[kernel.I_J_EVENTS])

    @property
    def search_solutions(self) -> int:
        """Solutions inside the workspace the last tick's uniqueness search found (0: it tracked, no search)."""
        return int(self.wi[kernel.I_SEARCH_N])

    def reset_references(self, keep_latch: bool = False, keep_trust: bool = False) -> None:
        """Forget the FK seed and the length-jump history; the latch too unless ``keep_latch`` (re-homing clears
        it; a re-identified link keeps it: a slip stays a slip); the trusted pose too unless ``keep_trust`` (a
        re-identified link with its homing kept: the helmet was there, and the continuity rule's reach grows with
        the time since)."""
        wi = self.wi
        wi[kernel.I_RESEED] = 1
        if not keep_trust:
            wi[kernel.I_HAVE_TRUST] = 0
        if not keep_latch:
            wi[kernel.I_J_LATCHED] = 0
        wi[kernel.I_J_HAVE_LAST] = 0
        # a re-identified link (keep_latch): the board was out of sight, its first readings are held like those
        # after any blind gap; a new homing starts afresh (the operator homes with every string attached)
        wi[kernel.I_H_STATE] = 2 if keep_latch else 0
        wi[kernel.I_H_HAVE_READ] = 0
        size = self.jump_w * 2 + 4
        wi[kernel.I_J_IDX : kernel.I_J_IDX + size] = -1

    def _load_calibration(self, cal: ActiveCalibration) -> None:
        t = self._template_len
        n = len(cal.suffix)
        self.buf[t : t + n] = np.frombuffer(cal.suffix, dtype=np.uint8)
        self._n = t + n
        if self._red is not None:  # the calibration's measured per-string bounds, else Limits.string_noise_mm
            self._red.set_string_bounds(cal.geometry.length_error_bound_mm)
        if self._cal_in_buf is not None:
            # another geometry: the trusted pose was solved with the old one; the next tick searches afresh
            self.wi[kernel.I_RESEED] = 1
            self.wi[kernel.I_HAVE_TRUST] = 0
        self._cal_in_buf = cal

    # ------------------------------------------------------------------ the hot path
    def sample_from_failure(
        self, tick: Tick, error: ReadFailure | str | None, t_ns: int, t_mono_ns: int, board_ticks: int = 0
    ) -> bytes:
        """A sample for a tick whose board read failed (``error``: why; its flag: ``failure_mode``)."""
        mode = self._mode | failure_mode(error)
        return self._run(tick, None, t_ns, t_mono_ns, board_ticks, mode, (), ())

    def sample_from_block(self, tick: Tick, block, read_late: bool = False) -> bytes:
        """One board read (see board.BlockReadLike) -> the encoded sample of this tick. ``read_late``: the reply
        arrived in time but was read after the read's timeout (a stalled thread): the sample is LATE."""
        if not block.ok:
            return self.sample_from_failure(tick, block.error, block.t_ns, block.t_mono_ns, block.board_ticks)
        return self._run(
            tick, block.counts, block.t_ns, block.t_mono_ns, block.board_ticks, self._mode | kernel.M_OK,
            block.counts, block.index_live, F_LATE if read_late else 0,
        )  # fmt: skip

    def _run(self, tick: Tick, counts, t_ns: int, t_mono_ns: int, board_ticks: int, mode: int, c, il,
             flags: int = 0) -> bytes:  # fmt: skip
        cal = self.calibration
        flags = self._flags_before(tick, mode, flags)
        t0 = time.perf_counter_ns()
        if self._red is not None:
            flags = redundant_tick.tick_kernel_n(
                self._zero_counts if counts is None else counts, tick.index, tick.missed, t_ns, t_mono_ns,
                int(board_ticks), flags, mode, self.wi, self.wf, cal.pack, self.buf, self._scratch,
                self.seeds, self.solutions, self._solution_residuals, self._red.wn, self._red.fn,
            )  # fmt: skip
        else:
            flags = kernel.tick_kernel(
                self._zero_counts if counts is None else counts, tick.index, tick.missed, t_ns, t_mono_ns,
                int(board_ticks), flags, mode, self.wi, self.wf, cal.pack, self.buf, self._scratch,
                self.seeds, self.solutions, self._solution_residuals,
            )  # fmt: skip
        return self._after_kernel(tick, flags, time.perf_counter_ns() - t0, counts is not None, c, il, t_ns,
                                  t_mono_ns, board_ticks)  # fmt: skip

    def _flags_before(self, tick: Tick, mode: int, flags: int) -> int:
        """The flags a tick's sample has before the kernel runs (the calibration loaded into the buffer first)."""
        cal = self.calibration
        if cal is not self._cal_in_buf:
            self._load_calibration(cal)
        if cal.uncalibrated:
            flags |= F_UNCALIBRATED
        if tick.missed or tick.woke_ns - tick.scheduled_ns > self._late_ns:
            flags |= F_LATE
        if not self.board_identified and mode & kernel.M_OK:
            flags |= F_BOARD_ERROR
            self.wi[kernel.I_COUNTERS + kernel.C_ERRORS] += 1
        return flags

    def _after_kernel(self, tick: Tick, flags: int, kernel_ns: int, read: bool, c, il, t_ns: int, t_mono_ns: int,
                      board_ticks: int) -> bytes:  # fmt: skip
        """The kernel built this tick's sample (``flags``) -> its bytes; ``last`` updated."""
        payload = self.buf[: self._n].tobytes()
        last = self.last
        last.seq = tick.index
        last.payload = payload
        last.flags = flags
        last.valid = (flags & INVALIDATING) == 0
        if read:  # the last good read's counts stay until the next good read
            last.counts = c
            last.index_live = il
            last.counts_seq = tick.index
        last.board_ticks = int(board_ticks)
        last.t_ns = t_ns
        last.t_mono_ns = t_mono_ns
        has_pose = self.wi[kernel.I_HAS_POSE]
        last.fk_ns = kernel_ns if has_pose else 0
        return payload

    # ------------------------------------------------------------------ the one call (core/reply_tick.py)
    @property
    def one_call(self) -> bool:
        """A good read's sample can come from the one compiled call from the reply's bytes (six strings, a board
        identified); else the reading and the sample are two calls."""
        return self._red is None and self.board_identified

    def one_call_before(self, tick: Tick, read_late: bool) -> tuple[int, int]:
        """(flags, mode) of a good read's tick, for the one call (what ``sample_from_block`` passes the kernel)."""
        mode = self._mode | kernel.M_OK
        return self._flags_before(tick, mode, F_LATE if read_late else 0), mode

    def one_call_args(self) -> tuple:
        """The tick kernel's arguments that are this object's (after ``one_call_before``)."""
        return (self.wi, self.wf, self.calibration.pack, self.buf, self._scratch, self.seeds, self.solutions,
                self._solution_residuals)

    def one_call_after(self, tick: Tick, flags: int, kernel_ns: int, block) -> bytes:
        """The one call built the sample of ``block`` (a good read; ``flags``) -> its bytes, as ``sample_from_block``
        returns them."""
        return self._after_kernel(tick, flags, kernel_ns, True, block.counts, block.index_live, block.t_ns,
                                  block.t_mono_ns, block.board_ticks)

    _zero_counts = np.zeros(N_LEGS, dtype=np.int64)

    @property
    def pose_untared(self) -> list[float]:
        """(6,) this tick's FK pose (before any tare) when FK converged in the last sample, else []."""
        if self.wi[kernel.I_HAS_POSE]:
            return self.wf[kernel.F_X : kernel.F_X + 6].tolist()
        return []


def warm_up(geometry: Geometry | None = None) -> None:
    """Compile (or load from the cache) the tick kernel before the loop starts: run one failed and one homed tick
    (on ``geometry``'s strings when given: seven or eight compile the redundant tick)."""
    from ..config import designed_geometry
    from ..fpga.types import BlockRead

    g = geometry or designed_geometry()
    n = g.n_legs
    acq = Acquisition(ActiveCalibration.from_geometry("warm-up", g), Limits(), [2400] * n)
    acq.board_identified = True
    acq.sample_from_failure(Tick(0, 0, 0, 0), "timeout", 1, 1)
    zero = np.zeros(n, np.int64)
    block = BlockRead(ok=True, board_ticks=1, t_ns=1, t_mono_ns=2, counts=zero, index_live=np.zeros(n, bool))
    acq.sample_from_block(Tick(1, 1, 1, 0), block)
