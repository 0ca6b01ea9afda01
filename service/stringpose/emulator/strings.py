"""String-level events that a helmet pose cannot express: the homing gesture and a detached string.

A pose trajectory inside the ±15 mm clearance never brings a string near its first index pulse (about 12 mm
from the encoder body, while the strings are ~40 mm long at the nominal pose), so the emulator models these at
the level of each string's length:

* Homing gesture (``start_homing``): the operator unhooks each string, lets it be drawn back towards the encoder
  body until it is ``margin_mm`` below its first index pulse, holds ``hold_s`` and lets it out again to its
  attachment point. Once unhooked, the string no longer follows the helmet: its length is the operator's hand,
  an absolute cap ``c(t)`` that ramps from the length at the start down to the low point at ``speed_mm_s``,
  holds, and ramps up again; the length is ``min(pose_length(t), c(t))``, so the string is hooked on again
  where the rising cap meets the (moving) attachment point. Every first index pulse is passed twice (down and
  up) whatever the helmet does meanwhile (a walking subject moves a string's attachment by up to ~15 mm). The
  gesture counts as finished when every cap is ``rehook_mm`` above the string's length at the start (more than
  any head motion moves it); the cap keeps rising to the end of travel and is then dropped. All strings move
  together (each with its own depth), or one after the other with ``sequential``.
  (Until 2026-12 the retraction was relative, ``pose_length(t) - r(t)``: with the walking motion the low point
  moved with the head by up to ~±10 mm, more than the 3 mm margin, and strings 4 and 5 missed their index in
  about one gesture in ten -- the compose test's homing time-outs.)
* A string moving on its own (``drift``): its length moves at ``speed_mm_s`` from the moment it starts, on top of
  what the pose gives (a string caught on something, a slipping spool); ``clear_drift`` ends it.
* Detach (``detach``): the string comes off the helmet and its spring reels it in: the length falls at
  ``speed_mm_s`` (fast) to ``min_len_mm`` (the string stop, ~0) and stays there whatever the pose does.
  ``reattach`` lets it out again at a finite speed until it meets its attachment point, then it follows the
  pose.

``lengths_at(t, pose_lengths)`` applies all of this to the n pose-driven lengths (six strings, or seven or eight).
Plain floats, no numpy.
"""

from __future__ import annotations

import bisect

N = 6


class _Ramp:
    """Piecewise-linear function of time from knots [(t, value), ...]; constant outside."""

    __slots__ = ("t", "v")

    def __init__(self, knots: list[tuple[float, float]]) -> None:
        self.t = [k[0] for k in knots]
        self.v = [k[1] for k in knots]

    def at(self, t: float) -> float:
        ts = self.t
        if t <= ts[0]:
            return self.v[0]
        if t >= ts[-1]:
            return self.v[-1]
        i = bisect.bisect_right(ts, t) - 1
        f = (t - ts[i]) / (ts[i + 1] - ts[i])
        return self.v[i] + f * (self.v[i + 1] - self.v[i])

    @property
    def end(self) -> float:
        return self.t[-1]


class StringEvents:
    """Per-string overrides of the pose-driven lengths (see module docstring)."""

    def __init__(self, min_len_mm: float = 0.5, max_len_mm: float = 200.0, n: int = N) -> None:
        self.min_len_mm = min_len_mm
        self.max_len_mm = max_len_mm
        self.n = n
        self._retract: list[_Ramp | None] = [None] * n
        self._detached: list[_Ramp | None] = [None] * n  # absolute length while detached
        self._reattach: list[_Ramp | None] = [None] * n  # absolute length cap while being let out again
        self._drift: list[tuple[float, float] | None] = [None] * n  # (start s, mm/s): the string moving on its own
        self.gesture_end_s = -1.0
        self.gestures = 0
        self._n_overrides = 0

    # ---------------------------------------------------------------- evaluation
    def lengths_at(self, t_s: float, pose_lengths: list[float]) -> list[float]:
        """t (s), the n pose-driven string lengths (mm) -> the n actual string lengths (mm)."""
        out = list(pose_lengths)
        lo, hi = self.min_len_mm, self.max_len_mm
        for i in range(self.n):
            L = out[i]
            dr = self._drift[i]
            if dr is not None and t_s > dr[0]:
                L += dr[1] * (t_s - dr[0])
            r = self._retract[i]
            if r is not None:
                cap = r.at(t_s)
                if cap < L:
                    L = cap
            d = self._detached[i]
            if d is not None:
                L = d.at(t_s)
            else:
                c = self._reattach[i]
                if c is not None:
                    cap = c.at(t_s)
                    if cap < L:
                        L = cap
            out[i] = lo if lo > L else (hi if hi < L else L)
        return out

    def active(self, t_s: float) -> bool:
        return t_s < self.gesture_end_s or any(d is not None for d in self._detached) or any(
            c is not None and t_s < c.end for c in self._reattach)

    def any_override(self) -> bool:
        """True while any string does not simply follow the pose (O(1): kept up to date by every change)."""
        return self._n_overrides > 0

    def _recount(self) -> None:
        self._n_overrides = sum(x is not None for x in (*self._retract, *self._detached, *self._reattach,
                                                         *self._drift))  # fmt: skip

    def gesture_active(self, t_s: float) -> bool:
        return t_s < self.gesture_end_s

    def detached(self) -> list[int]:
        return [i for i in range(self.n) if self._detached[i] is not None]

    def drifting(self) -> list[int]:
        return [i for i in range(self.n) if self._drift[i] is not None]

    def prune(self, t_s: float) -> None:
        """Forget ramps that have ended and returned to 'follow the pose'."""
        for i in range(self.n):
            r = self._retract[i]
            if r is not None and t_s >= r.end:  # the gesture's cap has risen to the end of travel
                self._retract[i] = None
            c = self._reattach[i]
            if c is not None and t_s >= c.end:
                self._reattach[i] = None
        self._recount()

    # ---------------------------------------------------------------- commands
    def start_homing(self, t_s: float, current_lengths: list[float], low_mm: list[float], *,
                     speed_mm_s: float = 30.0, hold_s: float = 0.2, sequential: bool = False,
                     legs: list[int] | None = None, rehook_mm: float = 25.0) -> float:
        """Start the homing gesture now; returns its duration (s). ``current_lengths`` are the pose-driven
        lengths now; each string's cap goes down from there to ``low_mm[i]`` (absolute), holds and rises again;
        the gesture ends when every cap is ``rehook_mm`` above its start (see the module docstring)."""
        if not 0.0 < speed_mm_s <= 1000.0:
            raise ValueError(f"homing gesture: speed_mm_s must be in (0, 1000], got {speed_mm_s}")
        if not 0.0 <= hold_s <= 10.0:
            raise ValueError(f"homing gesture: hold_s must be in [0, 10], got {hold_s}")
        if self.gesture_active(t_s):
            raise ValueError(f"homing gesture: one is already running (ends in {self.gesture_end_s - t_s:.2f} s)")
        legs = list(range(self.n)) if legs is None else legs
        busy = [i for i in legs if self._detached[i] is not None]
        if busy:
            raise ValueError(f"homing gesture: string(s) {busy} are detached; clear the detach fault first")
        t = t_s
        end = t_s
        top = self.max_len_mm
        for i in legs:
            start = current_lengths[i]
            low = min(low_mm[i], start)
            down_s = (start - low) / speed_mm_s
            rehook_s = (start + rehook_mm - low) / speed_mm_s
            up_s = max(top - low, start + rehook_mm - low) / speed_mm_s
            t_up = t + down_s + hold_s
            knots = [(t, start), (t + down_s, low), (t_up, low), (t_up + up_s, max(top, start + rehook_mm))]
            # strictly increasing knot times (a zero-depth string still gets a valid ramp)
            knots = [(k[0] + 1e-9 * n, k[1]) for n, k in enumerate(knots)]
            self._retract[i] = _Ramp(knots)
            leg_end = t_up + rehook_s + 3e-9
            end = max(end, leg_end)
            if sequential:
                t = leg_end
        self.gesture_end_s = end
        self.gestures += 1
        self._recount()
        return end - t_s

    def detach(self, t_s: float, leg: int, current_length: float, speed_mm_s: float = 500.0) -> None:
        if self._detached[leg] is not None:
            return
        fall_s = max(current_length - self.min_len_mm, 0.0) / speed_mm_s
        self._retract[leg] = None
        self._reattach[leg] = None
        self._detached[leg] = _Ramp([(t_s, current_length), (t_s + fall_s + 1e-9, self.min_len_mm)])
        self._recount()

    def reattach(self, t_s: float, leg: int, speed_mm_s: float = 100.0) -> None:
        d = self._detached[leg]
        if d is None:
            return
        now = d.at(t_s)
        self._detached[leg] = None
        rise_s = (self.max_len_mm - now) / speed_mm_s
        self._reattach[leg] = _Ramp([(t_s, now), (t_s + rise_s, self.max_len_mm)])
        self._recount()

    def drift(self, t_s: float, leg: int, speed_mm_s: float) -> None:
        """String ``leg`` starts moving on its own at ``speed_mm_s`` (either sign) from now, on top of the pose."""
        self._drift[leg] = (t_s, float(speed_mm_s))
        self._recount()

    def clear_drift(self, leg: int) -> None:
        """The string stops moving on its own and follows the pose again (its length jumps back)."""
        self._drift[leg] = None
        self._recount()

    def clear_all(self, t_s: float) -> None:
        for i in range(self.n):
            self.reattach(t_s, i)
            self.clear_drift(i)
