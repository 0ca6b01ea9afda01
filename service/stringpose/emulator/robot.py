"""The emulated UR3 positioner: moves the helmet at finite speed with settling, reports its own pose with
robot-level error in the robot's frame.

Frames (paper section "Transformation between robot and string encoder system"):

* B — the ring (base) frame of the string encoders; H — the helmet frame; R — the robot's base frame.
* The robot's TCP is set at the helmet centre with the TCP frame equal to H, so the robot reports
  ``T_R_H`` (the TCP pose in its base frame; the paper's ^H E_R read from the robot interface).
* The ring and the robot are fixed to each other: ``T_R_B`` is constant (the paper's ^B E_R). In the emulator
  it is ``registration_pose`` (a 6-vector pose of B in R), fixed at start-up.
* Then the helmet-in-ring pose is ``T_B_H = inv(T_R_B) @ T_R_H``. At the nominal pose T_B_H = I, so reading
  T_R_H once there gives T_R_B, as the paper does (``registration_from_nominal_reading``).

Motion: a straight line in the 6-vector pose space with a minimum-jerk profile whose duration respects the
linear and angular speed limits, then a small decaying oscillation along the direction of travel (settling).
``settled`` turns true ``settle_s`` after the nominal end of the move.

Error: at each new target the robot draws a static error (RMS ``error_mm`` in translation, ``error_rad`` in
rotation — about 0.1 mm for the UR3, as the paper verified with a dial indicator), held while it stays there,
plus a small read-to-read jitter. The *true* helmet pose is exactly the commanded one after settling; what the
robot *reports* carries the error. With ``report_errors`` (a rig/errors.py RigErrorModel with systematic robot-side
sources: a TCP offset, the robot's scale errors, a misregistration) the report is that model's noise-free report of
the true pose, plus the error above.
"""

from __future__ import annotations

import math
import random

import numpy as np

from ..kinematics.pose import invert_transform, pose_from_transform, transform_from_pose
from ..rig.errors import RigErrorModel

ZERO6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def min_jerk(tau: float) -> float:
    """Minimum-jerk position profile s(tau), tau in [0, 1] -> [0, 1]; peak speed 1.875 (per unit time)."""
    if tau <= 0.0:
        return 0.0
    if tau >= 1.0:
        return 1.0
    t3 = tau * tau * tau
    return t3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)


def ring_pose_from_robot_pose(pose_robot_frame: np.ndarray, registration_T_R_B: np.ndarray) -> np.ndarray:
    """(..., 6) TCP poses in the robot frame (T_R_H), (4, 4) registration T_R_B -> (..., 6) helmet-in-ring
    poses T_B_H = inv(T_R_B) @ T_R_H."""
    return pose_from_transform(invert_transform(registration_T_R_B) @ transform_from_pose(pose_robot_frame))


def robot_pose_from_ring_pose(pose_ring_frame: np.ndarray, registration_T_R_B: np.ndarray) -> np.ndarray:
    """(..., 6) helmet-in-ring poses T_B_H, (4, 4) T_R_B -> (..., 6) TCP poses in the robot frame T_R_H."""
    return pose_from_transform(np.asarray(registration_T_R_B) @ transform_from_pose(pose_ring_frame))


def registration_from_nominal_reading(pose_robot_frame_at_nominal: np.ndarray) -> np.ndarray:
    """The paper's registration: the robot's reading T_R_H at the nominal pose (where T_B_H = I) is T_R_B.
    (6,) -> (4, 4)."""
    return transform_from_pose(np.asarray(pose_robot_frame_at_nominal, dtype=float))


class EmulatedUR3:
    """The UR3 that holds the helmet during calibration and evaluation (see module docstring)."""

    def __init__(
        self,
        registration_pose: tuple[float, ...] | list[float] = (-300.0, 250.0, 150.0, math.pi / 2, 0.0, 0.0),
        *,
        error_mm: float = 0.1,
        error_rad: float = math.radians(0.02),
        jitter_mm: float = 0.005,
        speed_mm_s: float = 50.0,
        speed_deg_s: float = 30.0,
        max_translation_mm: float = 20.0,
        max_rotation_deg: float = 20.0,
        settle_s: float = 0.2,
        seed: int = 0,
        t_s: float = 0.0,
        report_errors: RigErrorModel | None = None,
    ) -> None:
        reg = np.asarray(registration_pose, dtype=float)
        if reg.shape != (6,) or not np.all(np.isfinite(reg)):
            raise ValueError(f"robot registration pose must be 6 finite numbers [t_mm, euler_zyx_rad], got {reg}")
        self.registration_pose = tuple(reg.tolist())
        self.report_errors = report_errors if report_errors is not None and report_errors.has_robot_errors else None
        self._sys_cache: dict[tuple[float, ...], tuple[float, ...]] = {}
        self.T_R_B = transform_from_pose(reg)
        self.error_mm = error_mm
        self.error_rad = error_rad
        self.jitter_mm = jitter_mm
        self.default_speed_mm_s = speed_mm_s
        self.default_speed_deg_s = speed_deg_s
        self.max_translation_mm = max_translation_mm
        self.max_rotation_rad = math.radians(max_rotation_deg)
        self.settle_s = settle_s
        self.rng = np.random.default_rng(seed)
        jr = random.Random(seed + 7)
        sj = jitter_mm / math.sqrt(3.0)
        self._jitter = [jr.gauss(0.0, sj) for _ in range(3 * 1024)]  # read-to-read jitter, cycled
        self._jk = 0
        self._start = ZERO6
        self._target = ZERO6
        self._t0 = t_s
        self._duration = 0.0
        self._amp_mm = 0.0
        self._dir = (0.0, 0.0, 0.0)
        self.moves = 0
        self._error = self._draw_error()

    # ---------------------------------------------------------------- motion
    def _draw_error(self) -> tuple[float, ...]:
        st = self.error_mm / math.sqrt(3.0)
        sr = self.error_rad / math.sqrt(3.0)
        e = np.concatenate([self.rng.normal(0.0, st, 3), self.rng.normal(0.0, sr, 3)])
        return tuple(e.tolist())

    def validate_target(self, pose: list[float] | tuple[float, ...]) -> tuple[float, ...]:
        try:
            x = tuple(float(v) for v in pose)
        except (TypeError, ValueError):
            raise ValueError(f"move: pose must be 6 numbers [x, y, z mm, a_z, a_y, a_x rad], got {pose!r}") from None
        if len(x) != 6 or not all(math.isfinite(v) for v in x):
            raise ValueError(f"move: pose must be 6 finite numbers [x, y, z mm, a_z, a_y, a_x rad], got {pose!r}")
        t = math.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2)
        if t > self.max_translation_mm:
            raise ValueError(f"move: target translation {t:.2f} mm from nominal exceeds the emulated workspace "
                             f"({self.max_translation_mm:g} mm); the helmet would hit the ring")
        worst = max(abs(v) for v in x[3:])
        if worst > self.max_rotation_rad:
            raise ValueError(f"move: target angle {math.degrees(worst):.2f} deg exceeds the emulated workspace "
                             f"({math.degrees(self.max_rotation_rad):g} deg)")
        return x

    def move_to(self, pose_ring_frame, t_s: float, speed_mm_s: float | None = None,
                speed_deg_s: float | None = None) -> float:
        """Start a move to ``pose_ring_frame`` (T_B_H) at time ``t_s``; returns the time until settled (s)."""
        target = self.validate_target(pose_ring_frame)
        v = self.default_speed_mm_s if speed_mm_s is None else float(speed_mm_s)
        w = self.default_speed_deg_s if speed_deg_s is None else float(speed_deg_s)
        if not (0.0 < v <= 500.0 and math.isfinite(v)):
            raise ValueError(f"move: speed_mm_s must be in (0, 500], got {speed_mm_s!r}")
        if not (0.0 < w <= 180.0 and math.isfinite(w)):
            raise ValueError(f"move: speed_deg_s must be in (0, 180], got {speed_deg_s!r}")
        start = self.actual_pose_at(t_s)
        d = [target[k] - start[k] for k in range(6)]
        dist = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        ang = math.sqrt(d[3] ** 2 + d[4] ** 2 + d[5] ** 2)
        duration = max(1.875 * dist / v, 1.875 * math.degrees(ang) / w)
        if duration > 0.0:
            duration = max(duration, 0.05)
        self._start, self._target, self._t0, self._duration = start, target, t_s, duration
        self._amp_mm = min(0.02 * dist, 0.05)
        self._dir = (d[0] / dist, d[1] / dist, d[2] / dist) if dist > 0 else (0.0, 0.0, 0.0)
        self._error = self._draw_error()
        self.moves += 1
        return duration + self.settle_s

    def actual_pose_at(self, t_s: float) -> tuple[float, ...]:
        """The TCP's (= helmet's, when it holds it) true pose in the ring frame at ``t_s``.

        A time before the current move was commanded gives that move's start pose: the robot keeps no history
        of earlier moves. (A zero-length move has duration 0; a time before it used to divide by that.)"""
        dt = t_s - self._t0
        if dt < 0.0:
            return self._start
        if dt >= self._duration:
            tgt = self._target
            if self._amp_mm == 0.0 or dt >= self._duration + self.settle_s:
                return tgt
            u = dt - self._duration
            a = self._amp_mm * math.exp(-u / 0.04) * math.sin(2.0 * math.pi * 12.0 * u)
            dx, dy, dz = self._dir
            return (tgt[0] + a * dx, tgt[1] + a * dy, tgt[2] + a * dz, tgt[3], tgt[4], tgt[5])
        s = min_jerk(dt / self._duration)
        a0, b0 = self._start, self._target
        return tuple(a0[k] + s * (b0[k] - a0[k]) for k in range(6))

    def settled_at(self, t_s: float) -> bool:
        return t_s - self._t0 >= self._duration + self.settle_s

    @property
    def target(self) -> tuple[float, ...]:
        return self._target

    # ---------------------------------------------------------------- what the robot reports
    def reported_pose_ring_frame(self, t_s: float, jitter: bool = True) -> tuple[float, ...]:
        """The robot's reading expressed in the ring frame (what the calibration uses as X^r): the true pose
        plus the static per-target error (and read-to-read jitter)."""
        p = self.actual_pose_at(t_s)
        if self.report_errors is not None:
            p = self._systematic(p)
        e = self._error
        if jitter and self.jitter_mm > 0:
            k = self._jk = (self._jk + 3) % len(self._jitter)
            j = self._jitter[k:k + 3]
            return (p[0] + e[0] + j[0], p[1] + e[1] + j[1], p[2] + e[2] + j[2], p[3] + e[3], p[4] + e[4], p[5] + e[5])
        return tuple(p[k] + e[k] for k in range(6))

    def _systematic_offset(self, pose: tuple[float, ...]) -> tuple[float, ...]:
        """The report_errors' noise-free report minus the pose (6-vector), cached per pose (a numpy evaluation
        costs ~0.3 ms: too much for every 1 kHz truth message)."""
        hit = self._sys_cache.get(pose)
        if hit is None:
            assert self.report_errors is not None
            r = self.report_errors.systematic_reported_poses(np.asarray(pose, dtype=float)).tolist()
            hit = tuple(a - b for a, b in zip(r, pose, strict=True))
            if len(self._sys_cache) > 64:
                self._sys_cache.clear()
            self._sys_cache[pose] = hit
        return hit

    def _systematic(self, p: tuple[float, ...]) -> tuple[float, ...]:
        """The report of the true pose p with report_errors' systematic sources: exact at the move's start and
        target (where the robot settles and is read); in between, the offset interpolated along the move (the
        sources are smooth: the difference is micrometres, and a moving robot is never read for ground truth)."""
        a, b = tuple(self._start), tuple(self._target)
        if p in (b, a):
            off = self._systematic_offset(p)
        else:
            oa, ob = self._systematic_offset(a), self._systematic_offset(b)
            d = [y - x for x, y in zip(a, b, strict=True)]
            dd = sum(v * v for v in d)
            f = sum((pi - x) * v for pi, x, v in zip(p, a, d, strict=True)) / dd if dd > 0 else 1.0
            f = 0.0 if f < 0.0 else (1.0 if f > 1.0 else f)
            off = tuple(x + f * (y - x) for x, y in zip(oa, ob, strict=True))
        return tuple(pi + o for pi, o in zip(p, off, strict=True))

    def reported_pose_robot_frame(self, t_s: float) -> tuple[float, ...]:
        """What the robot interface returns: the TCP pose T_R_H in the robot's base frame (6-vector, mm/rad)."""
        ring = np.asarray(self.reported_pose_ring_frame(t_s), dtype=float)
        return tuple(robot_pose_from_ring_pose(ring, self.T_R_B).tolist())

    def describe(self, t_s: float) -> dict:
        return {
            "target": list(self._target),
            "settled": self.settled_at(t_s),
            "moves": self.moves,
            "registration_pose": list(self.registration_pose),
            "error": list(self._error),
        }
