"""The rig's digital twin: true helmet pose over time -> true string lengths, sampled at any instant.

Time base: the emulator's clock (``Emulator.clock_ns``: ``time.monotonic_ns`` in the process, a fake clock in
tests -- the board, its UDP endpoint and the tick all take their times from that one clock); model time ``t_s`` is
seconds since the twin started (``epoch_ns``). What sets the helmet pose:

* ``hold`` / ``walk``: the emulated UR3's actual TCP pose (it holds the helmet where it was last moved) plus
  the walking head-motion offset (zero for hold);
* ``replay``: the file's absolute poses.

The string lengths are the rig model's true raw lengths (geometric length minus dL, true geometry, with the error
model's length sources -- encoder scale, string exit guide, rig/errors.py -- when its profile has any) of that
pose, then the string-level events (homing gesture, detached string), clamped to the encoder's travel.

Sampling (documented choice): the model is evaluated exactly at *knots* — by the emulator's 1 kHz tick, one
knot 1 ms ahead of each tick — and every board read interpolates linearly between the knots at the instant
its request arrives. So counts change continuously with the read time (a 1 kHz reader sees smooth motion,
never a staircase of repeated samples), and a read costs a few multiplications instead of a pose evaluation.
The interpolation error is below 1e-4 mm for walking motion (a 1/60 mm count is 0.0167 mm). A read more than
``stale_ns`` past the last knot (the tick stalled) evaluates the model on the spot. Any command that changes
the motion calls ``invalidate`` so the next read re-evaluates.

Before the start (documented choice): a time before ``epoch_ns`` is answered with the rig's state at its start
-- model time 0, the lengths and pose at ``epoch_ns`` -- and counted in ``before_start``. The twin has no history
before it, and a caller must get an answer, not an exception: a board read must never fail. With one clock it
does not happen; it did when a test's fake clock started at 1000 s and the UDP endpoint stamped datagrams with
the real monotonic clock of a machine up for less than that (the robot then divided by a zero move duration).
"""

from __future__ import annotations

import math

from ..kinematics.rotations import matrix_from_euler_zyx_scalar
from ..rig.model import RigModel
from .motion import HoldMotion, ReplayMotion, WalkMotion
from .robot import EmulatedUR3
from .strings import StringEvents

KNOT_NS = 1_000_000


class RigTwin:
    """Helmet pose and string lengths of the emulated rig as functions of the emulator's clock (ns)."""

    def __init__(self, rig: RigModel, robot: EmulatedUR3, *, epoch_ns: int, stale_ns: int = 3_000_000) -> None:
        self.rig = rig
        self.robot = robot
        self.epoch_ns = epoch_ns
        self.stale_ns = stale_ns
        g = rig.true_geometry
        self._B = [tuple(map(float, b)) for b in g.base_mm]
        self._H = [tuple(map(float, h)) for h in g.helmet_mm]
        self._dl = [float(d) for d in g.dl_mm]
        errors = rig.errors
        self._length_errors = errors is not None and errors.has_length_errors
        if self._length_errors:
            assert errors is not None
            self._scale = [1.0 + float(s) for s in errors.encoder_scale_error]
            self._guide_r = float(errors.exit_guide_radius_mm)
            u0 = g.helmet_mm - g.base_mm
            self._u0 = [tuple(map(float, u / math.sqrt(float(u @ u)))) for u in u0]
        self.n = g.n_legs  # six strings, or seven or eight
        self.strings = StringEvents(min_len_mm=0.5, max_len_mm=float(rig.encoder.range_mm), n=self.n)
        self.motion: HoldMotion | WalkMotion | ReplayMotion = HoldMotion()
        self.motion_start_s = 0.0
        # knots: lengths at tA and the slope to tB
        self._tA = 0
        self._LA = [0.0] * self.n
        self._slope = [0.0] * self.n  # mm per ns
        self._tB = -1
        self._LB = [0.0] * self.n
        self._poseA = self._poseB = (0.0,) * 6
        self._valid = False
        self.knot_version = 0
        self.evaluations = 0
        self.before_start = 0  # times asked for before epoch_ns, answered with the start state

    # ---------------------------------------------------------------- the model, exactly
    def t_s(self, t_mono_ns: int) -> float:
        """Model time (s since the start) of ``t_mono_ns``; 0 for a time before the start (module docstring)."""
        dt = t_mono_ns - self.epoch_ns
        return dt * 1e-9 if dt > 0 else 0.0

    def pose_at(self, t_s: float) -> tuple[float, ...]:
        """True helmet pose (T_B_H 6-vector) at model time ``t_s``."""
        m = self.motion
        if m.kind == "replay":
            return m.pose_at(t_s - self.motion_start_s)
        p = self.robot.actual_pose_at(t_s)
        if m.kind == "hold":
            return p
        o = m.offset_at(t_s - self.motion_start_s)
        return (p[0] + o[0], p[1] + o[1], p[2] + o[2], p[3] + o[3], p[4] + o[4], p[5] + o[5])

    def pose_raw_lengths(self, pose: tuple[float, ...]) -> list[float]:
        """Pose -> six true raw encoder lengths (mm): ||R H_i + t - B_i|| - dL_i (pure Python IK)."""
        tx, ty, tz, az, ay, ax = pose
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = matrix_from_euler_zyx_scalar(az, ay, ax)
        if self._length_errors:
            return self._raw_lengths_with_errors(tx, ty, tz, (r00, r01, r02, r10, r11, r12, r20, r21, r22))
        out = []
        for (bx, by, bz), (hx, hy, hz), dl in zip(self._B, self._H, self._dl, strict=True):
            px = r00 * hx + r01 * hy + r02 * hz + tx - bx
            py = r10 * hx + r11 * hy + r12 * hz + ty - by
            pz = r20 * hx + r21 * hy + r22 * hz + tz - bz
            out.append(math.sqrt(px * px + py * py + pz * pz) - dl)
        return out

    def _raw_lengths_with_errors(self, tx: float, ty: float, tz: float, r: tuple[float, ...]) -> list[float]:
        """As pose_raw_lengths, with the error model's length sources: (||P|| + r_guide * phi - dL) * (1 + s_i),
        phi the string's turn from its nominal direction (rig/errors.py, the same formula as RigModel)."""
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
        out = []
        for (bx, by, bz), (hx, hy, hz), dl, k, (ux, uy, uz) in zip(
            self._B, self._H, self._dl, self._scale, self._u0, strict=True
        ):
            px = r00 * hx + r01 * hy + r02 * hz + tx - bx
            py = r10 * hx + r11 * hy + r12 * hz + ty - by
            pz = r20 * hx + r21 * hy + r22 * hz + tz - bz
            n = math.sqrt(px * px + py * py + pz * pz)
            if self._guide_r > 0.0:
                c = (px * ux + py * uy + pz * uz) / n
                n += self._guide_r * math.acos(-1.0 if c < -1.0 else (1.0 if c > 1.0 else c))
            out.append((n - dl) * k)
        return out

    def raw_lengths_at(self, t_s: float) -> list[float]:
        """True raw lengths (mm) at ``t_s``, with the string-level events applied."""
        return self._lengths_of_pose(t_s, self.pose_at(t_s))

    def _lengths_of_pose(self, t_s: float, pose: tuple[float, ...]) -> list[float]:
        self.evaluations += 1
        L = self.pose_raw_lengths(pose)
        s = self.strings
        if s._n_overrides:
            return s.lengths_at(t_s, L)
        lo, hi = s.min_len_mm, s.max_len_mm
        if min(L) < lo or max(L) > hi:
            return [lo if v < lo else (hi if v > hi else v) for v in L]
        return L

    # ---------------------------------------------------------------- knots and interpolation
    def invalidate(self) -> None:
        self._valid = False

    def _set_knots(self, tA: int, LA: list[float], tB: int, LB: list[float]) -> None:
        self._tA, self._LA, self._tB, self._LB = tA, LA, tB, LB
        inv = 1.0 / (tB - tA)
        self._slope = [(b - a) * inv for a, b in zip(LA, LB, strict=True)]
        self._valid = True
        self.knot_version += 1

    def _eval(self, t_mono_ns: int) -> tuple[tuple[float, ...], list[float]]:
        """(pose, raw lengths) exactly at ``t_mono_ns``."""
        t_s = self.t_s(t_mono_ns)
        pose = self.pose_at(t_s)
        return pose, self._lengths_of_pose(t_s, pose)

    def tick(self, t_mono_ns: int) -> tuple[int, tuple[float, ...], list[float]]:
        """Advance the knots: keep the previous look-ahead knot if it is still current, evaluate one 1 ms ahead.

        Returns the current knot ``(t_mono_ns, pose, raw lengths)``: an exact sample of the model at a time
        within half a millisecond of ``t_mono_ns`` (the truth publisher uses it); for a time before the start,
        the knot at the start."""
        if t_mono_ns < self.epoch_ns:
            self.before_start += 1
            t_mono_ns = self.epoch_ns
        tB = t_mono_ns + KNOT_NS
        if self._valid and abs(t_mono_ns - self._tB) < KNOT_NS // 2:
            tA, poseA, LA = self._tB, self._poseB, self._LB
        else:
            tA = t_mono_ns
            poseA, LA = self._eval(tA)
        poseB, LB = self._eval(tB)
        self._set_knots(tA, LA, tB, LB)
        self._poseA, self._poseB = poseA, poseB
        if self.strings._n_overrides:
            self.strings.prune(self.t_s(t_mono_ns))
        return tA, poseA, LA

    def lengths_now(self, t_mono_ns: int) -> list[float]:
        """True raw lengths (mm) at ``t_mono_ns`` by interpolation between knots (see module docstring); for a
        time before the start, the lengths at the start."""
        if t_mono_ns < self.epoch_ns:
            self.before_start += 1
            t_mono_ns = self.epoch_ns
        if not self._valid or t_mono_ns - self._tB > self.stale_ns or t_mono_ns < self._tA - self.stale_ns:
            self.tick(t_mono_ns)
        dt = t_mono_ns - self._tA
        s = self._slope
        a = self._LA
        if self.n != 6:
            return [a[i] + s[i] * dt for i in range(self.n)]
        return [a[0] + s[0] * dt, a[1] + s[1] * dt, a[2] + s[2] * dt, a[3] + s[3] * dt, a[4] + s[4] * dt,
                a[5] + s[5] * dt]

    def slope_mm_per_ns(self) -> list[float]:
        return self._slope

    # ---------------------------------------------------------------- commands
    def set_motion(self, motion, t_mono_ns: int) -> None:
        self.motion = motion
        self.motion_start_s = self.t_s(t_mono_ns)
        self.invalidate()
