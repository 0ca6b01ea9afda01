"""The per-tick path: board counts -> absolute readings -> geometric lengths -> FK -> an encoded pose sample.

No I/O here: :class:`Acquisition` turns one block read (or its failure) into the msgpack bytes of one sample
and keeps the state that links ticks (FK seed, length-jump reference, homing, tare, counters).

Chain for a good read (DESIGN.md; contracts):

1. ``abs_count = board_count + offset``                 (homing offsets, counts)
2. ``reading_mm = (abs_count + 0.5) / counts_per_mm``   (the raw encoder reading: the cell centre)
3. ``length_mm = reading_mm + dL``                      (geometric length, active calibration)
4. FK seeded with the previous converged pose; from the nominal pose after a reset or a failure (SEED_RESET),
   and once more from nominal within the same tick when the seeded solve fails.

What the pose fields hold (the sample's ``valid`` says whether to trust them):

* ``pos_mm``/``quat_wxyz``/``euler_zyx_rad`` hold the FK solution of *this tick's* lengths whenever FK
  converged -- even when the sample is invalid for another reason (out of range, length jump, homing mode,
  late). When no pose was computed this tick (board timeout or error, not homed, FK failed) they hold the
  identity: ``[0, 0, 0]``, ``[1, 0, 0, 0]``, ``[0, 0, 0]`` -- never the previous pose passed off as new, never NaN.
* ``lengths_mm`` holds the six raw encoder readings (mm, absolute, before dL) when homing offsets are set and
  the board answered; zeros otherwise.
* ``residual_mm``/``iterations`` are those of the FK solve; ``-1.0``/``0`` when FK did not run.
* ``t_ns``/``t_mono_ns`` are the board reply's arrival (for a timeout: when the read gave up).

Validity: ``valid`` is true exactly when no flag of ``INVALIDATING_FLAGS`` is set, i.e. the pose is fresh (the
board answered this tick), homed (offsets set, not in homing mode), FK converged and every reading is inside
the encoder's window and moved no faster than a string can (LENGTH_JUMP).

Length-jump check (a glitch, a slip, a detached string), on the board counts, see :class:`JumpDetector`:
a reading that moved further from the previous one than ``max_length_rate_mm_s * dt + jump_margin_mm``, or
whose second difference over ``accel_window_ms`` exceeds ``max_length_accel_m_s2`` (a string that starts
reeling in at once), is flagged LENGTH_JUMP. The detector then *latches*: every sample stays flagged until the
readings come back within the rate bound of the last reading accepted before the event (a spike), or the
encoders are homed again (a slip or a detached string leaves the latch set; status ``length_jump_latched``).
A detach slower than these bounds is caught only when a reading leaves the encoder window or the pose leaves the
workspace (OUT_OF_WORKSPACE: ``|t| > max_translation_mm`` or an Euler angle beyond ``max_rotation_rad``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from stringpose_client.messages import INVALIDATING_FLAGS, Flags, encode_pose_fields

from ..kinematics.fk import CONVERGED, ForwardKinematics
from ..kinematics.geometry import N_LEGS, Geometry
from ..kinematics.pose import NOMINAL_POSE
from .pacer import Tick

F_NOT_HOMED = int(Flags.NOT_HOMED)
F_UNCALIBRATED = int(Flags.UNCALIBRATED)
F_FK_NOT_CONVERGED = int(Flags.FK_NOT_CONVERGED)
F_LENGTH_OUT_OF_RANGE = int(Flags.LENGTH_OUT_OF_RANGE)
F_BOARD_TIMEOUT = int(Flags.BOARD_TIMEOUT)
F_BOARD_ERROR = int(Flags.BOARD_ERROR)
F_LATE = int(Flags.LATE)
F_SEED_RESET = int(Flags.SEED_RESET)
F_LENGTH_JUMP = int(Flags.LENGTH_JUMP)
F_TARED = int(Flags.TARED)
F_OUT_OF_WORKSPACE = int(Flags.OUT_OF_WORKSPACE)
INVALIDATING = int(INVALIDATING_FLAGS)

ZERO3 = [0.0, 0.0, 0.0]
IDENTITY_QUAT = [1.0, 0.0, 0.0, 0.0]
ZERO6 = [0.0] * N_LEGS


@dataclass(frozen=True)
class Limits:
    """Physical limits and thresholds of the per-tick checks.

    counts_per_mm:         encoder resolution (60 counts/mm)
    min_length_mm/max_length_mm: usable window of a raw reading; outside it LENGTH_OUT_OF_RANGE
    max_length_rate_mm_s:  fastest a string really moves (the emulated UR3 at full speed: about 500 mm/s)
    max_length_accel_m_s2: largest real string acceleration (robot moves: < 20 m/s^2; a released spring: far more)
    accel_window_ms:       spacing of the second difference that estimates the acceleration
    jump_margin_mm:        slack added to the rate bound (quantization, noise)
    jump_window_ms:        cap on the time the rate bound may grow over since the last accepted reading
    max_translation_mm/max_rotation_rad: the workspace (ring clearance ~15 mm); a pose outside is OUT_OF_WORKSPACE
    late_threshold_ns:     a tick that woke later than this after its due time is flagged LATE
    """

    counts_per_mm: float = 60.0
    min_length_mm: float = 2.0
    max_length_mm: float = 198.0
    max_length_rate_mm_s: float = 1000.0
    max_length_accel_m_s2: float = 150.0
    accel_window_ms: float = 1.0
    jump_margin_mm: float = 0.05
    jump_window_ms: float = 10.0
    max_translation_mm: float = 30.0
    max_rotation_rad: float = math.radians(25.0)
    late_threshold_ns: int = 500_000


class JumpDetector:
    """Flags readings no attached string can produce, and latches until they come back (see module docstring).

    ``check(index, counts, t_ns)`` -> True when the reading is flagged. ``index`` is the tick index: the
    acceleration test needs the readings exactly W and 2W ticks back (W = accel_window / period).
    """

    def __init__(self, limits: Limits, period_ns: int) -> None:
        cpm = limits.counts_per_mm
        self.w = max(1, int(round(limits.accel_window_ms * 1e6 / period_ns)))
        span_s = self.w * period_ns * 1e-9
        self.accel_counts = limits.max_length_accel_m_s2 * 1e3 * span_s * span_s * cpm
        self.rate_counts_per_ns = limits.max_length_rate_mm_s * cpm * 1e-9
        self.margin_counts = limits.jump_margin_mm * cpm
        self.window_ns = int(limits.jump_window_ms * 1e6)
        self.size = 2 * self.w + 1
        self._idx = np.full(self.size, -1, dtype=np.int64)
        self._hist = np.zeros((self.size, N_LEGS), dtype=np.int64)
        self.latched = False
        self.events = 0
        self._ref: np.ndarray | None = None
        self._ref_t = 0
        self._last: np.ndarray | None = None
        self._last_t = 0

    def reset(self) -> None:
        """Forget everything, the latch too (after homing: the counts are re-referenced)."""
        self.latched = False
        self._ref = None
        self.forget_history()

    def forget_history(self) -> None:
        """Forget the recent readings (after a gap in the reads) but keep a latch: a slip stays a slip."""
        self._idx[:] = -1
        self._last = None

    def _accept(self, index: int, counts: np.ndarray, t_ns: int) -> None:
        k = index % self.size
        self._idx[k] = index
        self._hist[k] = counts
        self._last = self._hist[k]
        self._last_t = t_ns

    def check(self, index: int, counts: np.ndarray, t_ns: int) -> bool:
        if self.latched:
            dt = min(max(t_ns - self._ref_t, 0), self.window_ns)
            if int(np.max(np.abs(counts - self._ref))) <= self.rate_counts_per_ns * dt + self.margin_counts:
                self.latched = False
                self.forget_history()
                self._accept(index, counts, t_ns)
                return False
            return True
        last = self._last
        if last is None:
            self._accept(index, counts, t_ns)
            return False
        dt = min(max(t_ns - self._last_t, 0), self.window_ns)
        jumped = int(np.max(np.abs(counts - last))) > self.rate_counts_per_ns * dt + self.margin_counts
        if not jumped:
            w = self.w
            k1, k2 = (index - w) % self.size, (index - 2 * w) % self.size
            if self._idx[k1] == index - w and self._idx[k2] == index - 2 * w:
                acc = counts - 2 * self._hist[k1] + self._hist[k2]
                jumped = int(np.max(np.abs(acc))) > self.accel_counts
        if jumped:
            self.latched = True
            self.events += 1
            self._ref = last.copy()
            self._ref_t = self._last_t
            return True
        self._accept(index, counts, t_ns)
        return False


@dataclass(frozen=True)
class ActiveCalibration:
    """A geometry ready for the hot path: its id, FK bound to it, its dL (6,) and whether it is the designed one."""

    id: str
    geometry: Geometry
    fk: ForwardKinematics
    dl_mm: np.ndarray
    uncalibrated: bool

    @classmethod
    def from_geometry(cls, cal_id: str, geometry: Geometry, uncalibrated: bool = False) -> ActiveCalibration:
        dl = np.ascontiguousarray(geometry.dl_mm, dtype=np.float64)
        return cls(cal_id, geometry, ForwardKinematics(geometry), dl, uncalibrated)


@dataclass(frozen=True)
class Tare:
    """The untared pose at tare time, as a rotation matrix (3, 3) and translation (3,) (ring frame, mm)."""

    R: tuple[tuple[float, float, float], ...]
    t: tuple[float, float, float]
    pose: tuple[float, ...]  # (6,) the pose vector at tare time


def quat_wxyz_from_euler_zyx_scalar(az: float, ay: float, ax: float) -> list[float]:
    """Intrinsic ZYX angles (rad) -> [w, x, y, z], w >= 0 (scalar form of kinematics.rotations)."""
    cz, sz = math.cos(0.5 * az), math.sin(0.5 * az)
    cy, sy = math.cos(0.5 * ay), math.sin(0.5 * ay)
    cx, sx = math.cos(0.5 * ax), math.sin(0.5 * ax)
    w = cz * cy * cx + sz * sy * sx
    x = cz * cy * sx - sz * sy * cx
    y = cz * sy * cx + sz * cy * sx
    z = sz * cy * cx - cz * sy * sx
    if w < 0.0:
        return [-w, -x, -y, -z]
    return [w, x, y, z]


def _matrix_from_euler(az: float, ay: float, ax: float) -> tuple[tuple[float, float, float], ...]:
    cz, sz = math.cos(az), math.sin(az)
    cy, sy = math.cos(ay), math.sin(ay)
    cx, sx = math.cos(ax), math.sin(ax)
    return (
        (cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx),
        (sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx),
        (-sy, cy * sx, cy * cx),
    )


def tare_from_pose(pose: np.ndarray | list[float]) -> Tare:
    p = [float(v) for v in pose]
    return Tare(_matrix_from_euler(p[3], p[4], p[5]), (p[0], p[1], p[2]), tuple(p))


def tared_pose(pose: np.ndarray | list[float], tare: Tare) -> list[float]:
    """(6,) pose T_cur -> (6,) the displacement D = T_cur @ inv(T_tare), in the ring frame.

    D maps a point fixed to the helmet at tare time to where that point is now (ring coordinates, mm);
    it is the identity right after the tare.
    """
    Rc = _matrix_from_euler(float(pose[3]), float(pose[4]), float(pose[5]))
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


def flags_valid(flags: int) -> bool:
    """The validity rule: no invalidating flag set."""
    return (flags & INVALIDATING) == 0


@dataclass
class Counters:
    """Cumulative event counts of the acquisition (reported in status and by the counters command)."""

    samples: int = 0
    valid: int = 0
    board_timeouts: int = 0
    board_errors: int = 0
    fk_failures: int = 0
    seed_resets: int = 0
    out_of_range: int = 0
    length_jumps: int = 0
    out_of_workspace: int = 0
    not_homed: int = 0
    late: int = 0
    missed_ticks: int = 0

    def as_dict(self) -> dict[str, int]:
        return {k: int(getattr(self, k)) for k in self.__dataclass_fields__}


@dataclass
class LastSample:
    """The fields of the most recent sample (for /pose/latest, tare and the counters command)."""

    seq: int = -1
    payload: bytes = b""
    valid: bool = False
    flags: int = 0
    pose_untared: list[float] = field(default_factory=list)  # (6,) when FK converged this tick, else []
    counts: list[int] = field(default_factory=list)
    index_live: list[bool] = field(default_factory=list)
    board_ticks: int = 0
    t_ns: int = 0
    t_mono_ns: int = 0
    fk_ns: int = 0


class Acquisition:
    """Per-tick state and the sample builder. Not thread-safe: the core's loop thread owns it.

    Commands swap ``calibration``, ``offsets_counts``, ``homing_mode`` and ``tare`` between two ticks (each is
    one attribute assignment; ``sample_from_block`` reads each once per tick).
    """

    def __init__(
        self,
        calibration: ActiveCalibration,
        limits: Limits | None = None,
        offsets_counts: np.ndarray | None = None,
        period_ns: int = 1_000_000,
    ) -> None:
        self.limits = limits or Limits()
        self.calibration = calibration
        self.jumps = JumpDetector(self.limits, period_ns)
        self.offsets_counts: np.ndarray | None = None
        if offsets_counts is not None:
            self.set_offsets(offsets_counts)
        self.homing_mode = False
        self.tare: Tare | None = None
        self.counters = Counters()
        self.last = LastSample()
        self.board_identified = False
        self._inv_cpm = 1.0 / self.limits.counts_per_mm
        self._seed = np.array(NOMINAL_POSE, dtype=np.float64)
        self._reseed = True
        self._x = np.empty(6)
        self._min_mm = self.limits.min_length_mm
        self._max_mm = self.limits.max_length_mm
        self._max_t2 = self.limits.max_translation_mm**2
        self._max_rot = self.limits.max_rotation_rad

    # ------------------------------------------------------------------ state changes (between ticks)
    @property
    def homed(self) -> bool:
        return self.offsets_counts is not None

    def set_offsets(self, offsets_counts) -> None:
        off = np.asarray(offsets_counts, dtype=np.int64).reshape(N_LEGS).copy()
        off.setflags(write=False)
        self.offsets_counts = off
        self.reset_references()

    def clear_offsets(self) -> None:
        self.offsets_counts = None
        self.tare = None
        self.reset_references()

    @property
    def jump_latched(self) -> bool:
        return self.jumps.latched

    def reset_references(self) -> None:
        """Forget the FK seed and the length-jump state (after a board reset, homing, identification)."""
        self._reseed = True
        self.jumps.reset()

    # ------------------------------------------------------------------ the hot path
    def sample_from_failure(
        self, tick: Tick, error: str | None, t_ns: int, t_mono_ns: int, board_ticks: int = 0
    ) -> bytes:
        """A sample for a tick whose board read failed (timeout, malformed, dropped, not connected)."""
        flags = F_BOARD_TIMEOUT if error in (None, "timeout") else F_BOARD_ERROR
        c = self.counters
        if flags == F_BOARD_TIMEOUT:
            c.board_timeouts += 1
        else:
            c.board_errors += 1
        self._reseed = True
        self.last.fk_ns = 0
        self.jumps.forget_history()  # the helmet may have moved meanwhile; a latch stays
        return self._finish(tick, flags, t_ns, t_mono_ns, board_ticks, None, ZERO6, -1.0, 0, [], [])

    def sample_from_block(self, tick: Tick, block) -> bytes:
        """One board read (see board.BlockReadLike) -> the encoded sample of this tick."""
        if not block.ok:
            return self.sample_from_failure(tick, block.error, block.t_ns, block.t_mono_ns, block.board_ticks)
        cal = self.calibration
        offsets = self.offsets_counts
        c = self.counters
        self.last.fk_ns = 0
        counts = block.counts
        t_mono = block.t_mono_ns
        flags = 0
        if not self.board_identified:
            flags |= F_BOARD_ERROR
            c.board_errors += 1

        # length-jump check on the board counts (independent of homing)
        if self.jumps.check(tick.index, counts, t_mono):
            flags |= F_LENGTH_JUMP
            c.length_jumps += 1

        if offsets is None:
            flags |= F_NOT_HOMED
            return self._finish(
                tick, flags, block.t_ns, t_mono, block.board_ticks, None, ZERO6, -1.0, 0, counts, block.index_live
            )
        reading = (counts + offsets + 0.5) * self._inv_cpm
        readings = reading.tolist()
        if min(readings) < self._min_mm or max(readings) > self._max_mm:
            flags |= F_LENGTH_OUT_OF_RANGE
            c.out_of_range += 1
        if self.homing_mode:
            flags |= F_NOT_HOMED
            return self._finish(
                tick, flags, block.t_ns, t_mono, block.board_ticks, None, readings, -1.0, 0, counts, block.index_live
            )

        lengths = reading + cal.dl_mm
        x = self._x
        t0 = time.perf_counter_ns()
        if self._reseed:
            flags |= F_SEED_RESET
            st, it, res = cal.fk.solve_into(lengths, NOMINAL_POSE, x)
        else:
            st, it, res = cal.fk.solve_into(lengths, self._seed, x)
            if st != CONVERGED:
                flags |= F_SEED_RESET
                st, it2, res = cal.fk.solve_into(lengths, NOMINAL_POSE, x)
                it += it2
        self.last.fk_ns = time.perf_counter_ns() - t0
        if flags & F_SEED_RESET:
            c.seed_resets += 1
        if st == CONVERGED:
            pose = x.tolist()
            if (
                pose[0] * pose[0] + pose[1] * pose[1] + pose[2] * pose[2] > self._max_t2
                or max(abs(pose[3]), abs(pose[4]), abs(pose[5])) > self._max_rot
            ):
                flags |= F_OUT_OF_WORKSPACE
                c.out_of_workspace += 1
            elif not flags & F_LENGTH_JUMP:
                self._seed[:] = x
                self._reseed = False
        else:
            flags |= F_FK_NOT_CONVERGED
            c.fk_failures += 1
            self._reseed = True
            pose = None
        return self._finish(
            tick,
            flags,
            block.t_ns,
            t_mono,
            block.board_ticks,
            pose,
            readings,
            float(res),
            int(it),
            counts,
            block.index_live,
        )

    def _finish(
        self,
        tick: Tick,
        flags: int,
        t_ns: int,
        t_mono_ns: int,
        board_ticks: int,
        pose: list[float] | None,
        readings: list[float],
        residual_mm: float,
        iterations: int,
        counts,
        index_live,
    ) -> bytes:
        c = self.counters
        cal = self.calibration
        if cal.uncalibrated:
            flags |= F_UNCALIBRATED
        if tick.missed or tick.woke_ns - tick.scheduled_ns > self.limits.late_threshold_ns:
            flags |= F_LATE
            c.late += 1
        c.missed_ticks += tick.missed
        if flags & F_NOT_HOMED:
            c.not_homed += 1
        if pose is None:
            pos, quat, euler = ZERO3, IDENTITY_QUAT, ZERO3
        else:
            p = pose
            tare = self.tare
            if tare is not None:
                flags |= F_TARED
                p = tared_pose(pose, tare)
            pos = p[0:3]
            euler = p[3:6]
            quat = quat_wxyz_from_euler_zyx_scalar(p[3], p[4], p[5])
        valid = (flags & INVALIDATING) == 0
        c.samples += 1
        if valid:
            c.valid += 1
        payload = encode_pose_fields(
            tick.index,
            t_ns,
            t_mono_ns,
            int(board_ticks),
            pos,
            quat,
            euler,
            readings,
            residual_mm,
            iterations,
            valid,
            flags,
            cal.id,
        )
        last = self.last
        last.seq = tick.index
        last.payload = payload
        last.valid = valid
        last.flags = flags
        last.pose_untared = pose if pose is not None else []
        last.counts = counts
        last.index_live = index_live
        last.board_ticks = int(board_ticks)
        last.t_ns = t_ns
        last.t_mono_ns = t_mono_ns
        return payload
