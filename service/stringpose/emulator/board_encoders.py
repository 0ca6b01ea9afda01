"""The emulated board's encoder channels: counts, origins, overflow, index pulses and latches, glitches.

Part of ``board.DqlaBoard`` (see its module docstring for the model: counts, the live I level, the latch). The
board keeps the register file, the real-time block and the power state; this object has the six strings' state
and computes the ENC_DATA and PERIOD words the block and the registers carry.
"""

from __future__ import annotations

import math
import random

from ..fpga import registers as R
from ..rig.model import EncoderSpec
from .twin import RigTwin

N_CHANNELS = 8
N_LEGS = 6  # the default rig; seven or eight strings use the DQLA's spare channels
_NOISE_ROWS = 4096
_HALF = R.ENC_MIDRANGE
_MASK24 = R.ENC_COUNT_MASK
_I_BIT = R.ENC_I_BIT
_OVF_BIT = R.ENC_OVERFLOW_BIT
_AB = (0, R.ENC_A_BIT, R.ENC_A_BIT | R.ENC_B_BIT, R.ENC_B_BIT)  # quadrature phase of the count (0..3)
_CLK = R.FPGA_CLOCK_HZ
_PER_MASK = R.PERIOD_TICKS_MASK
_DIR_BIT = R.PERIOD_DIR_BIT
PER_STILL = R.PERIOD_OVERFLOW_BIT | R.PERIOD_TICKS_MASK  # PERIOD of a channel that does not move


class EncoderBank:
    """The counters of channels 1..8, six to eight of them wired to the strings (``channels``, ``directions``)."""

    def __init__(self, twin: RigTwin, encoder: EncoderSpec, channels: tuple[int, ...], directions: tuple[int, ...],
                 *, noise_mm: float, index_halfwidth_counts: int | None, seed: int, stats: dict[str, int]) -> None:
        self.twin = twin
        self.cpm = float(encoder.counts_per_mm)
        self.channels = tuple(channels)
        self.directions = tuple(directions)
        self.stats = stats  # the board's (shared)
        self.leg_of_channel: list[int | None] = [None] * (N_CHANNELS + 1)
        for leg, ch in enumerate(channels):
            self.leg_of_channel[ch] = leg
        self.n = len(channels)
        self.index_abs = [list(map(int, row)) for row in encoder.index_counts_abs(self.n)]
        self.index_halfwidth = int(encoder.index_halfwidth_counts if index_halfwidth_counts is None
                                   else index_halfwidth_counts)
        sp = int(encoder.index_spacing_counts)
        # per leg: (counts per mm x direction, counts/s per mm/ns x direction, channel-1, first index count in
        # board direction, direction, index spacing (counts), number of index pulses)
        self.leg_consts = tuple(
            (self.cpm * d, self.cpm * 1e9 * d, ch - 1, idx[0] if d > 0 else -idx[0] - 1, d, sp, len(idx))
            for d, ch, idx in zip(directions, channels, self.index_abs, strict=True))
        self._rng = random.Random(seed)
        sigma = noise_mm * self.cpm
        nrng = random.Random(seed + 1)
        self._noise_len = _NOISE_ROWS * self.n
        self._noise = [nrng.gauss(0.0, sigma) if sigma > 0 else 0.0 for _ in range(self._noise_len)]
        self._noise_i = 0
        self.spike_probability = 0.0
        self.spike_jump = 0
        self.spike_legs: tuple[int, ...] = ()

    def power_on(self, t_ns: int) -> None:
        """Counters reset: every string's position reads 0 at its current length; latches and preloads cleared."""
        exact = self.exact_counts(t_ns)
        self.origin = [math.floor(e) for e in exact]
        self.overflow = [False] * self.n
        self.latch_n = [0] * self.n
        self.latch_pos = [0] * self.n
        self._last_exact = exact
        self.enc_load = [R.ENC_MIDRANGE] * (N_CHANNELS + 1)
        self._enc_idle = [R.ENC_MIDRANGE] * N_CHANNELS  # channels without a string: their preload value

    def exact_counts(self, t_ns: int) -> list[float]:
        """Noiseless absolute counts (float) of the strings at ``t_ns``, in counting direction."""
        L = self.twin.lengths_now(t_ns)
        c = self.cpm
        d = self.directions
        return [L[i] * c * d[i] for i in range(self.n)]

    def update_latches(self, t_ns: int, exact: list[float] | None = None) -> None:
        """Latch every index crossing of the noiseless positions since the previous update."""
        if exact is None:
            exact = self.exact_counts(t_ns)
        last = self._last_exact
        for i in range(self.n):
            a, b = last[i], exact[i]
            if a == b:
                continue
            lo, hi = (a, b) if a < b else (b, a)
            crossed = []
            up = self.directions[i] > 0
            for idx in self.index_abs[i]:
                c = idx + 0.5 if up else -idx - 0.5  # the centre of the index count's cell
                if lo < c <= hi:
                    crossed.append(idx if up else -idx - 1)  # the count there
            if crossed:
                crossed.sort(reverse=b < a)  # order of travel: the last one crossed is latched
                self.latch_n[i] += len(crossed)
                self.latch_pos[i] = crossed[-1] - self.origin[i]
        self._last_exact = exact

    def positions_exact(self, t_ns: int, exact: list[float] | None = None) -> list[int]:
        """Noiseless board positions (counts, unwrapped) of the six strings — ground truth for tests."""
        if exact is None:
            exact = self.exact_counts(t_ns)
        return [math.floor(e) - o for e, o in zip(exact, self.origin, strict=True)]

    def enc_words(self, t_ns: int) -> list[int]:
        """ENC_DATA of the board's channels 1..8 now (the hot path: plain Python, inlined; about a third of a block
        reply's cost)."""
        L = self.twin.lengths_now(t_ns)
        j = self._noise_i
        self._noise_i = (j + self.n) % self._noise_len
        nz = self._noise
        enc = self._enc_idle[:]
        origin = self.origin
        overflow = self.overflow
        w = self.index_halfwidth
        floor = math.floor
        spike = self.spike_probability
        i = 0
        for k_cpm, _, ch0, first, sgn, sp, n_idx in self.leg_consts:
            f = floor(L[i] * k_cpm + nz[j + i])  # the shaft position this reading reports (absolute, board sign)
            o = origin[i]
            p = f - o
            if spike and i in self.spike_legs and self._rng.random() < spike:
                p += self.spike_jump if self._rng.random() < 0.5 else -self.spike_jump
                self.stats["glitch_spikes"] = self.stats.get("glitch_spikes", 0) + 1
            q = ((p + _HALF) & _MASK24) | _AB[(p + o) & 3]
            if p < -_HALF or p >= _HALF:
                overflow[i] = True
            if overflow[i]:
                q |= _OVF_BIT
            # live I: the count read (before any glitch: that is on the wire, not the shaft) within w of an index
            # (the nearest of the n_idx pulses sp apart from ``first``)
            u = (f - first) * sgn
            k = (u + (sp >> 1)) // sp
            d = u - (0 if k < 0 else (n_idx - 1 if k >= n_idx else k)) * sp
            if -w <= d <= w:
                q |= _I_BIT
            enc[ch0] = q
            i += 1  # noqa: SIM113 -- cheaper than enumerate and its tuple per leg on this path
        return enc

    def period_words(self, slope_mm_per_ns: list[float]) -> list[int]:
        """PERIOD of channels 1..8 for the strings' velocities (mm/ns)."""
        per = [PER_STILL] * N_CHANNELS
        for i, (_, k_vel, ch0, *_rest) in enumerate(self.leg_consts):
            v = slope_mm_per_ns[i] * k_vel  # counts/s, board sign
            if v >= 1.0:
                t = int(_CLK / v)
                per[ch0] = (t if t < _PER_MASK else _PER_MASK) | _DIR_BIT
            elif v <= -1.0:
                t = int(_CLK / -v)
                per[ch0] = t if t < _PER_MASK else _PER_MASK
        return per

    def preload(self, channel: int, value: int, t_ns: int) -> None:
        """ENC_LOAD write: the channel's counter reads ``value & 0xFFFFFF`` from now on (position value - 0x800000)."""
        self.enc_load[channel] = value & 0xFFFFFFFF
        leg = self.leg_of_channel[channel]
        if leg is None:
            self._enc_idle[channel - 1] = value & R.ENC_COUNT_MASK
            return
        exact = self.exact_counts(t_ns)
        self.update_latches(t_ns, exact)  # crossings before the preload belong to the old origin
        self.origin[leg] = math.floor(exact[leg]) - ((value & R.ENC_COUNT_MASK) - R.ENC_MIDRANGE)
        self.overflow[leg] = False

    def slip(self, legs: tuple[int, ...], jump_counts: int) -> None:
        """A persistent count jump (lost/extra counts) on the given strings."""
        for i in legs:
            self.origin[i] -= jump_counts
