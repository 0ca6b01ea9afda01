"""Homing on a stock board: each encoder's first index pulse from the live I bit, as a count with its uncertainty.

Stock firmware has no index latch; ENC_DATA bit 30 shows the encoder's I line as it is when the board samples
the counter. The I line is a function of the shaft position like A and B (``EncoderSpec``: high for the counts
within a half-width ``w`` of the index count), so each reading ``(count, level)`` says of that one count whether
it lies inside the pulse. ``FirstIndexWatch`` keeps, per leg, for the pulse at the lowest counts seen (the
first index: homing draws the strings back towards the encoder bodies):

* ``high_lo``, ``high_hi``: the lowest and highest counts read with I high;
* ``low_below``, ``low_above``: the nearest counts read with I low below and above them (within half the
  index spacing);
* ``rise_count``, ``rise_direction``, ``rise_from_count``: the first reading with I high (the edge where I went
  high), the direction of travel into it and the reading before it (the edge lies between the two).

The pulse's low edge lies in ``[low_below + 1, high_lo]`` and its high edge in ``[high_hi, low_above - 1]``,
so its centre -- the index count, what a latching firmware captures, independent of the pulse's width and of
the direction of travel -- is ``index_count = (low_below + 1 + high_lo + high_hi + low_above - 1) / 4`` within
``± uncertainty_counts = ((high_lo - low_below - 1) + (low_above - 1 - high_hi)) / 4``. The estimate is
``complete`` once both edges are bracketed (a reading inside the pulse, readings on both sides of it); every
further reading near the pulse (the way back up, slower motion) can only tighten it. At v counts between
readings each bracket is at most ceil(v) - 1 wide: the uncertainty is at most (ceil(v) - 1) / 2 counts.

Pure (no I/O, no clock, no numpy in the per-reading path): ``update(counts, levels)`` with the six unwrapped leg
counts and I levels of one block read. A count jump larger than ``max_step_counts`` between two readings (a
board reset or a preload: the counts no longer mean what they did) forgets everything.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

N_LEGS = 6


@dataclass(frozen=True, slots=True)
class FirstIndexEstimate:
    """One leg's first index pulse as the live I bit showed it (leg counts, i.e. board count x direction).

    index_count:        centre of the pulse (may end in .25/.5/.75); None until ``complete``
    uncertainty_counts: the pulse's true centre lies within index_count ± this; None until ``complete``
    rise_count:         count of the first reading with I high; rise_from_count: the reading before it (None: the
                        first reading was high already); rise_direction: +1 counting up into the pulse, -1 down,
                        0 unknown; rise_uncertainty_counts: |rise_count - rise_from_count| - 1 (the edge where I
                        went high lies that many counts before rise_count, at most)
    high_lo, high_hi:   lowest / highest count read with I high
    low_below, low_above: nearest counts read with I low below high_lo / above high_hi (None: none yet)
    readings_high:      readings with I high on this pulse
    complete:           both edges bracketed
    """

    leg: int
    index_count: float | None
    uncertainty_counts: float | None
    rise_count: int
    rise_from_count: int | None
    rise_direction: int
    rise_uncertainty_counts: int | None
    high_lo: int
    high_hi: int
    low_below: int | None
    low_above: int | None
    readings_high: int
    complete: bool

    def to_dict(self) -> dict:
        return asdict(self)


class _Leg:
    __slots__ = ("have", "rise", "rise_from", "rise_dir", "lo", "hi", "below", "above", "n_high")

    def __init__(self) -> None:
        self.have = False
        self.rise = 0
        self.rise_from: int | None = None
        self.rise_dir = 0
        self.lo = 0
        self.hi = 0
        self.below: int | None = None
        self.above: int | None = None
        self.n_high = 0


class FirstIndexWatch:
    """Per-leg first-index estimates from successive (counts, I levels) readings (see module docstring).

    spacing_counts: index pulse spacing (counts); readings farther than half of it from the pulse are about
    another pulse. max_step_counts: a larger jump between two readings of a leg forgets that leg.
    """

    def __init__(self, spacing_counts: int = 4000, max_step_counts: int = 2000, n: int = N_LEGS) -> None:
        if spacing_counts < 2:
            raise ValueError(f"index spacing must be at least 2 counts, got {spacing_counts}")
        self.half = int(spacing_counts) // 2
        self.max_step = int(max_step_counts)
        self.n = n
        self.readings = 0
        self.inconsistent = 0  # a low reading inside the high span (not a function of the count: noise/glitch)
        self.resets = 0
        self._legs = [_Leg() for _ in range(n)]
        self._prev: list[tuple[int, bool] | None] = [None] * n

    def reset(self) -> None:
        """Forget everything (entering homing mode; the counts restarted)."""
        self._legs = [_Leg() for _ in range(self.n)]
        self._prev = [None] * self.n
        self.readings = 0
        self.inconsistent = 0
        self.resets += 1

    def update(self, counts, levels) -> None:
        """One reading: ``counts`` (n,) unwrapped leg counts, ``levels`` (n,) I levels (sequences or arrays)."""
        if hasattr(counts, "tolist"):
            counts = counts.tolist()
        if hasattr(levels, "tolist"):
            levels = levels.tolist()
        self.readings += 1
        half = self.half
        for i in range(self.n):
            c = int(counts[i])
            high = bool(levels[i])
            prev = self._prev[i]
            g = self._legs[i]
            if prev is not None and abs(c - prev[0]) > self.max_step:
                g = self._legs[i] = _Leg()  # the counts jumped: what was seen no longer applies
                prev = None
            if high:
                if not g.have or c < g.lo - half:  # the first pulse seen, or one at lower counts: start over
                    g = self._legs[i] = _Leg()
                    g.have = True
                    g.rise = g.lo = g.hi = c
                    g.n_high = 1
                    if prev is not None and not prev[1]:  # the edge where I went high: between prev and c
                        g.rise_from = prev[0]
                        g.rise_dir = (c > prev[0]) - (c < prev[0])
                        if c - half < prev[0] < c:
                            g.below = prev[0]
                        elif c < prev[0] < c + half:
                            g.above = prev[0]
                elif c <= g.hi + half:  # this pulse (a higher one, > half a spacing up, is another index)
                    g.n_high += 1
                    if c < g.lo:
                        g.lo = c
                        if g.below is not None and g.below >= c:
                            g.below = None
                    elif c > g.hi:
                        g.hi = c
                        if g.above is not None and g.above <= c:
                            g.above = None
            elif g.have:
                if g.lo - half < c < g.lo:
                    if g.below is None or c > g.below:
                        g.below = c
                elif g.hi < c < g.hi + half:
                    if g.above is None or c < g.above:
                        g.above = c
                elif g.lo <= c <= g.hi:
                    self.inconsistent += 1
            self._prev[i] = (c, high)

    def estimate(self, leg: int) -> FirstIndexEstimate | None:
        """The leg's first index pulse so far, or None when I was never seen high."""
        g = self._legs[leg]
        if not g.have:
            return None
        complete = g.below is not None and g.above is not None
        centre = unc = None
        if complete:
            centre = (g.below + 1 + g.lo + g.hi + g.above - 1) / 4.0
            unc = ((g.lo - g.below - 1) + (g.above - 1 - g.hi)) / 4.0
        return FirstIndexEstimate(
            leg=leg, index_count=centre, uncertainty_counts=unc, rise_count=g.rise, rise_from_count=g.rise_from,
            rise_direction=g.rise_dir,
            rise_uncertainty_counts=None if g.rise_from is None else max(abs(g.rise - g.rise_from) - 1, 0),
            high_lo=g.lo, high_hi=g.hi, low_below=g.below, low_above=g.above, readings_high=g.n_high,
            complete=complete)

    def estimates(self) -> list[FirstIndexEstimate | None]:
        return [self.estimate(i) for i in range(self.n)]

    def as_dict(self) -> dict:
        """msgpack-able: {readings, inconsistent, resets, legs: [estimate dict or None] * n}."""
        return {
            "readings": self.readings,
            "inconsistent": self.inconsistent,
            "resets": self.resets,
            "legs": [None if e is None else e.to_dict() for e in self.estimates()],
        }
