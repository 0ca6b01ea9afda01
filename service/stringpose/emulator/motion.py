"""Motion sources of the emulated helmet: hold, treadmill walking, step motion, replay from a file.

A motion source is a pure function of time ``offset_at(t_s) -> 6-vector`` or ``pose_at(t_s)``. Poses are the
project's 6-vector ``[t_x, t_y, t_z (mm), a_z, a_y, a_x (rad)]``, helmet in ring (base) frame.

* ``HoldMotion``: no head motion; the helmet stays where the (emulated) robot put it.
* ``WalkMotion``: head motion typical of treadmill walking, *added* to the pose where the robot last put the
  helmet (the walking subject's mean head pose). Ring frame axes as the rig is built: z is the ring's axis
  (vertical, the subject stands upright inside the ring), x points forward, y to the subject's left.
  Vertical bob at the step frequency (~1.9 Hz), lateral sway at half of it (the stride), a little fore-aft
  surge at the step frequency; rotations of a degree or two: nodding (a_y) at the step frequency, side tilt
  (a_x) and turning (a_z) at the stride frequency; a slow drift. Amplitudes and frequencies are parameters;
  the trajectory is checked at construction against the helmet/ring clearance (paper: about 15 mm).
* ``StepsMotion``: step motion, *added* to the robot's pose like walking: the head holds a pose for ``hold_s``
  (6 s by default), then moves smoothly (a cosine ramp over ``ramp_s``) to the next of ``count`` poses drawn once
  from a seeded generator within +-``step_mm`` and +-``step_deg`` per axis, the first at zero offset; the cycle
  repeats. What a subject who shifts now and then looks like; checked against the clearance like walking.
* ``ReplayMotion``: absolute poses from a file (CSV or .npy), rows ``t_s, x, y, z, a_z, a_y, a_x``
  (mm, rad), linearly interpolated, looped by default.

Everything here is plain Python floats on the hot path (the emulator evaluates it 1000+ times a second).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from ..kinematics.rotations import matrix_from_euler_zyx

TWO_PI = 2.0 * math.pi
ZERO6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

# Extreme points of the helmet rim (helmet frame, mm): the paper's helmet is 263 mm x 215 mm.
HELMET_RIM_MM = np.array([[131.5, 0.0, 0.0], [-131.5, 0.0, 0.0], [0.0, 107.5, 0.0], [0.0, -107.5, 0.0]])


class HoldMotion:
    """No head motion: offset zero."""

    kind = "hold"

    def offset_at(self, t_s: float) -> tuple[float, ...]:
        return ZERO6

    def describe(self) -> dict:
        return {"kind": self.kind}


@dataclass(frozen=True)
class WalkParams:
    """Treadmill head motion. Amplitudes are peak values (mm, deg); frequencies in Hz.

    step_hz:   step frequency (two steps per stride), typically 1.8-2.0 Hz
    bob_mm:    vertical (z) bob at the step frequency; ``bob_harmonic`` of it again at twice that
    sway_mm:   lateral (y) sway at half the step frequency
    surge_mm:  fore-aft (x) motion at the step frequency
    nod_deg:   a_y (about the lateral axis) at the step frequency
    tilt_deg:  a_x (about the forward axis) at half the step frequency
    turn_deg:  a_z (about the vertical axis) at half the step frequency
    drift_mm:  slow wander in x and y at ``drift_hz``
    clearance_mm: the largest displacement any helmet rim point may see (paper: about 15 mm)
    """

    step_hz: float = 1.9
    bob_mm: float = 3.0
    bob_harmonic: float = 0.2
    sway_mm: float = 4.0
    surge_mm: float = 1.5
    nod_deg: float = 1.5
    tilt_deg: float = 1.5
    turn_deg: float = 1.0
    drift_mm: float = 1.0
    drift_hz: float = 0.05
    clearance_mm: float = 15.0

    @classmethod
    def from_dict(cls, m: dict) -> WalkParams:
        """Build from a (command or config) mapping; unknown keys are an error naming the known ones."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(m) - known)
        if unknown:
            raise ValueError(f"walk motion: unknown parameter(s) {unknown}; known: {sorted(known)}")
        vals = {}
        for k, v in m.items():
            try:
                vals[k] = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"walk motion: {k} must be a number, got {v!r}") from None
            if not math.isfinite(vals[k]) or vals[k] < 0:
                raise ValueError(f"walk motion: {k} must be finite and >= 0, got {v!r}")
        return cls(**vals)


class WalkMotion:
    """Head motion of a subject walking on a treadmill (see module docstring). ``offset_at`` is periodic-ish
    and starts at zero offset at t = 0 (sines), so switching to it from hold does not jump."""

    kind = "walk"

    def __init__(self, params: WalkParams | None = None) -> None:
        self.params = p = params or WalkParams()
        if not 0.2 <= p.step_hz <= 5.0:
            raise ValueError(f"walk motion: step_hz {p.step_hz} Hz is not a walking cadence (0.2..5 Hz)")
        if p.drift_hz > 1.0:
            raise ValueError(f"walk motion: drift_hz {p.drift_hz} Hz is not slow (at most 1 Hz)")
        self._ws = TWO_PI * p.step_hz
        self._wh = 0.5 * self._ws
        self._wd = TWO_PI * p.drift_hz
        d2r = math.pi / 180.0
        self._nod = p.nod_deg * d2r
        self._tilt = p.tilt_deg * d2r
        self._turn = p.turn_deg * d2r
        worst = max_rim_displacement_mm(self)
        if worst > p.clearance_mm:
            raise ValueError(
                f"walk motion: with these amplitudes a helmet rim point moves up to {worst:.1f} mm, more than the "
                f"{p.clearance_mm:g} mm clearance; lower the amplitudes (bob/sway/surge/drift mm, nod/tilt/turn deg)"
            )

    def offset_at(self, t_s: float) -> tuple[float, ...]:
        """t (s since the walk started) -> 6-vector offset [dx, dy, dz (mm), da_z, da_y, da_x (rad)]."""
        p = self.params
        s1 = math.sin(self._ws * t_s)
        c1 = math.sin(self._ws * t_s + 1.2)
        h1 = math.sin(self._wh * t_s)
        h2 = math.sin(self._wh * t_s + 0.7)
        s2 = math.sin(2.0 * self._ws * t_s)
        dr = math.sin(self._wd * t_s)
        dr2 = math.sin(self._wd * 1.37 * t_s + 0.4) - math.sin(0.4)
        return (
            p.surge_mm * c1 - p.surge_mm * math.sin(1.2) + p.drift_mm * dr,
            p.sway_mm * h1 + p.drift_mm * dr2,
            p.bob_mm * (s1 + p.bob_harmonic * s2) / (1.0 + p.bob_harmonic),
            self._turn * h2 - self._turn * math.sin(0.7),
            self._nod * s1,
            self._tilt * h1,
        )

    def describe(self) -> dict:
        return {"kind": self.kind, **asdict(self.params)}


@dataclass(frozen=True)
class StepsParams:
    """Step motion (see the module docstring): poses held ``hold_s``, a cosine ramp of ``ramp_s`` between them.

    hold_s:   how long each pose holds (s), the ramp included
    ramp_s:   the move from one pose to the next (s), at the end of each hold
    step_mm:  each translation axis of a pose is drawn uniformly in +-step_mm
    step_deg: each rotation (a_z, a_y, a_x) is drawn uniformly in +-step_deg
    count:    poses in the cycle (the first is zero offset)
    seed:     the generator's seed (the same seed, the same poses)
    clearance_mm: the largest displacement any helmet rim point may see (paper: about 15 mm)
    """

    hold_s: float = 6.0
    ramp_s: float = 0.4
    step_mm: float = 4.0
    step_deg: float = 2.0
    count: int = 8
    seed: int = 0
    clearance_mm: float = 15.0

    @classmethod
    def from_dict(cls, m: dict) -> StepsParams:
        """Build from a (command) mapping; unknown keys and out-of-range values are errors."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(m) - known)
        if unknown:
            raise ValueError(f"steps motion: unknown parameter(s) {unknown}; known: {sorted(known)}")
        vals: dict = {}
        for k, v in m.items():
            if k in ("count", "seed"):
                if isinstance(v, bool) or not isinstance(v, int):
                    raise ValueError(f"steps motion: {k} must be an integer, got {v!r}")
                vals[k] = v
                continue
            try:
                vals[k] = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"steps motion: {k} must be a number, got {v!r}") from None
            if not math.isfinite(vals[k]) or vals[k] < 0:
                raise ValueError(f"steps motion: {k} must be finite and >= 0, got {v!r}")
        return cls(**vals)


class StepsMotion:
    """Poses held, then a smooth move to the next (see ``StepsParams``). ``offset_at(0)`` is zero, so switching
    to it from hold does not jump."""

    kind = "steps"

    def __init__(self, params: StepsParams | None = None) -> None:
        self.params = p = params or StepsParams()
        if not 0.5 <= p.hold_s <= 3600.0:
            raise ValueError(f"steps motion: hold_s must be in [0.5, 3600] s, got {p.hold_s}")
        if not 0.05 <= p.ramp_s < p.hold_s:
            raise ValueError(f"steps motion: ramp_s must be in [0.05 s, hold_s), got {p.ramp_s}")
        if not 2 <= p.count <= 1000:
            raise ValueError(f"steps motion: count must be in [2, 1000], got {p.count}")
        if p.step_mm > 20.0 or p.step_deg > 10.0:
            raise ValueError(f"steps motion: step_mm <= 20 and step_deg <= 10, got {p.step_mm}, {p.step_deg}")
        rng = np.random.default_rng(p.seed)
        lim = np.array([p.step_mm] * 3 + [math.radians(p.step_deg)] * 3)
        poses = rng.uniform(-1.0, 1.0, size=(p.count, 6)) * lim
        poses[0] = 0.0
        self._poses = [tuple(float(v) for v in row) for row in poses]
        self.period_s = p.count * p.hold_s
        worst = float(rim_displacements_mm(poses).max())
        if worst > p.clearance_mm:
            raise ValueError(
                f"steps motion: with these amplitudes a helmet rim point moves up to {worst:.1f} mm, more than the "
                f"{p.clearance_mm:g} mm clearance; lower step_mm / step_deg or change the seed"
            )

    def offset_at(self, t_s: float) -> tuple[float, ...]:
        p = self.params
        if t_s <= 0.0:
            return self._poses[0]
        t = t_s % self.period_s
        i = int(t // p.hold_s) % p.count
        into = t - i * p.hold_s
        a = self._poses[i]
        start_ramp = p.hold_s - p.ramp_s
        if into <= start_ramp:
            return a
        b = self._poses[(i + 1) % p.count]
        f = 0.5 - 0.5 * math.cos(math.pi * (into - start_ramp) / p.ramp_s)
        return tuple(a[k] + f * (b[k] - a[k]) for k in range(6))

    def poses(self) -> list[tuple[float, ...]]:
        """The cycle's held offsets (mm, rad), in order."""
        return list(self._poses)

    def describe(self) -> dict:
        return {"kind": self.kind, **asdict(self.params), "period_s": self.period_s}


def offsets_from_times(motion, t_s: np.ndarray) -> np.ndarray:
    """(N,) times (s) -> (N, 6) offsets of a motion source (for checks, plots, tests)."""
    return np.array([motion.offset_at(float(t)) for t in np.asarray(t_s, dtype=float)])


def rim_displacements_mm(offsets: np.ndarray, points_mm: np.ndarray = HELMET_RIM_MM) -> np.ndarray:
    """(N, 6) pose offsets about the nominal pose, (P, 3) helmet points (helmet frame, mm) ->
    (N, P) how far each point moves (mm) from where it is at zero offset."""
    x = np.asarray(offsets, dtype=float)
    R = matrix_from_euler_zyx(x[:, 3:6])
    moved = np.einsum("nij,pj->npi", R, points_mm) + x[:, None, 0:3]
    return np.linalg.norm(moved - points_mm[None], axis=-1)


def max_rim_displacement_mm(motion, duration_s: float | None = None, rate_hz: float = 200.0) -> float:
    """Largest displacement of a helmet rim point over ``duration_s`` of the motion (default: one drift period,
    at least 20 s)."""
    p = getattr(motion, "params", None)
    if duration_s is None:
        duration_s = max(20.0, 1.0 / p.drift_hz) if p is not None and p.drift_hz > 0 else 20.0
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    return float(rim_displacements_mm(offsets_from_times(motion, t)).max())


class ReplayMotion:
    """Absolute helmet poses from a table ``(N, 7)``: ``t_s, x, y, z (mm), a_z, a_y, a_x (rad)``.

    Linear interpolation between rows; with ``loop`` the table repeats (period = last t - first t), otherwise
    the last pose holds. ``pose_at(t)`` takes t in seconds since the replay started.
    """

    kind = "replay"

    def __init__(self, table: np.ndarray, *, loop: bool = True, source: str = "") -> None:
        a = np.asarray(table, dtype=float)
        if a.ndim != 2 or a.shape[1] != 7 or a.shape[0] < 2:
            raise ValueError(f"replay: need a table of at least 2 rows of 7 columns (t_s, x, y, z mm, a_z, a_y, a_x "
                             f"rad), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            bad = int(np.argwhere(~np.isfinite(a))[0, 0])
            raise ValueError(f"replay: row {bad} holds a non-finite value: {a[bad].tolist()}")
        dt = np.diff(a[:, 0])
        if np.any(dt <= 0):
            bad = int(np.argmax(dt <= 0)) + 1
            raise ValueError(f"replay: times must increase strictly; row {bad} has t = {a[bad, 0]} s after "
                             f"{a[bad - 1, 0]} s")
        if np.abs(a[:, 4:7]).max() > math.pi:
            raise ValueError("replay: an angle exceeds pi; angles must be radians (a_z, a_y, a_x)")
        self.loop = loop
        self.source = source
        self._t = (a[:, 0] - a[0, 0]).tolist()
        self._x = [tuple(r) for r in a[:, 1:7].tolist()]
        self.duration_s = self._t[-1]

    def pose_at(self, t_s: float) -> tuple[float, ...]:
        if self.loop:
            t_s = t_s % self.duration_s
        elif t_s >= self.duration_s:
            return self._x[-1]
        if t_s <= 0.0:
            return self._x[0]
        i = bisect.bisect_right(self._t, t_s) - 1
        t0, t1 = self._t[i], self._t[i + 1]
        f = (t_s - t0) / (t1 - t0)
        a, b = self._x[i], self._x[i + 1]
        return tuple(a[k] + f * (b[k] - a[k]) for k in range(6))

    def describe(self) -> dict:
        return {"kind": self.kind, "source": self.source, "loop": self.loop, "duration_s": self.duration_s,
                "rows": len(self._t)}


def table_from_file(path: str | Path) -> np.ndarray:
    """Read a replay file -> (N, 7) table. ``.npy``: an (N, 7) array. Anything else: CSV (comma or whitespace
    separated), lines starting with ``#`` and a non-numeric header line are skipped."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"replay file {p} does not exist (give a CSV or .npy of t_s, x, y, z, a_z, a_y, a_x)")
    if p.suffix == ".npy":
        try:
            return np.load(p, allow_pickle=False)
        except Exception as exc:  # numpy raises several types for a bad file
            raise ValueError(f"replay file {p} is not a readable .npy array ({exc})") from None
    text = p.read_text(errors="replace").splitlines()
    rows = []
    for n, line in enumerate(text, 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = [q for q in s.replace(",", " ").split() if q]
        try:
            rows.append([float(q) for q in parts])
        except ValueError:
            if not rows:  # a header line
                continue
            raise ValueError(f"replay file {p} line {n} is not numeric: {line!r}") from None
    if not rows or any(len(r) != 7 for r in rows):
        widths = sorted({len(r) for r in rows})
        raise ValueError(f"replay file {p}: every row needs 7 values (t_s, x, y, z, a_z, a_y, a_x), got widths "
                         f"{widths}")
    return np.array(rows)


def replay_from_file(path: str | Path, *, loop: bool = True) -> ReplayMotion:
    return ReplayMotion(table_from_file(path), loop=loop, source=str(path))
