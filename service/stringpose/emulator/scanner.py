"""An emulated PET scanner with its own clock: the far end of both sync wirings.

* Its clock: ``scanner_s = offset_s + (1 + drift_ppm 1e-6) * board_s`` (list-mode time, 0 at the start of its
  acquisition; the emulator's board clock is the reference). Before 0 and after ``duration_s`` it is not
  acquiring and records nothing.
* Sync out: :meth:`EmulatedScanner.gate_edge` is called for every edge of the board output wired to its gating
  input; a rising edge becomes a gating tag (scanner time + jitter), unless lost (``tag_loss``). ``extra_tag_hz``
  adds spurious tags (noise on the gating line).
* Sync in: the scanner drives its own pseudo-random TTL (a :class:`~stringpose.sync.code.SyncCode` on its clock)
  into a board digital input; :meth:`EmulatedScanner.ttl_level` is the level at a board time, and
  :meth:`ttl_rising_scanner_ms` the scanner's own record of the edges it drove.

:func:`simulate_sync_out` runs the sync-out chain with a simulated clock (no processes): 1 kHz block reads with
pacer jitter, the core's schedule rule, the write latency, the scanner -- what a 10-minute recording would hold,
in a second.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..sync.code import BOARD_TICKS_PER_S, SyncCode
from ..sync.edges import SyncOutSchedule


@dataclass
class ScannerModel:
    offset_s: float = -7.25  # scanner time at board time 0 (negative: its list mode started after the board)
    drift_ppm: float = 100.0
    tag_loss: float = 0.02
    tag_jitter_us: float = 20.0  # the scanner's time stamping of a gating tag (list-mode resolution)
    extra_tag_hz: float = 0.0
    duration_s: float = 1e9  # the acquisition's length on its clock
    seed: int = 1
    ttl_code: SyncCode = field(default_factory=lambda: SyncCode(seed=4242))

    def scanner_s(self, board_s):
        return self.offset_s + (1.0 + self.drift_ppm * 1e-6) * np.asarray(board_s, dtype=np.float64)

    def board_s(self, scanner_s):
        return (np.asarray(scanner_s, dtype=np.float64) - self.offset_s) / (1.0 + self.drift_ppm * 1e-6)


class EmulatedScanner:
    """``on_tag(t_s)``: called with each tag as it is recorded (the emulator appends it to a file); ``on_ttl(t_s)``
    with each rising edge of its TTL once its time has passed (the scanner's own log of the edges it drove)."""

    def __init__(self, model: ScannerModel | None = None, on_tag=None, on_ttl=None) -> None:
        self.model = model or ScannerModel()
        self.on_tag = on_tag
        self.on_ttl = on_ttl
        self._ttl_logged = 0  # rises passed to on_ttl (or passed over: before the acquisition)
        self._last_edge_s: float | None = None
        self._rng = np.random.default_rng(self.model.seed)
        self.tags_s: list[float] = []
        self.edges_seen = 0
        self.lost = 0
        self._ttl_rises: np.ndarray | None = None

    def acquiring(self, scanner_s: float) -> bool:
        return 0.0 <= scanner_s <= self.model.duration_s

    def gate_edge(self, board_s: float, level: bool) -> None:
        """An edge on the gating input at board time ``board_s``."""
        if not level:
            return
        t = float(self.model.scanner_s(board_s))
        if not self.acquiring(t):
            return
        self.edges_seen += 1
        if self.model.extra_tag_hz > 0 and self._last_edge_s is not None:  # spurious tags since the last edge
            lo = self._last_edge_s
            for x in np.sort(self._rng.uniform(lo, t, self._rng.poisson(self.model.extra_tag_hz * (t - lo)))):
                self._record(float(x))
        self._last_edge_s = t
        if self._rng.random() < self.model.tag_loss:
            self.lost += 1
            return
        self._record(t + self._rng.normal(0.0, self.model.tag_jitter_us * 1e-6))

    def _record(self, t_s: float) -> None:
        self.tags_s.append(t_s)
        if self.on_tag is not None:
            self.on_tag(t_s)

    def tags_ms(self, until_scanner_s: float | None = None) -> np.ndarray:
        """The gating tags in list-mode ms (sorted; spurious ones included), up to ``until_scanner_s``."""
        tags = np.sort(np.asarray(self.tags_s, dtype=np.float64))
        if until_scanner_s is not None:
            tags = tags[tags <= until_scanner_s]
        return tags * 1e3

    # -- sync in: the TTL the scanner drives
    def _rises(self, until_scanner_s: float) -> np.ndarray:
        if self._ttl_rises is None or (len(self._ttl_rises) and self._ttl_rises[-1] < until_scanner_s):
            ticks = self.model.ttl_code.rising_ticks(int((until_scanner_s + 10.0) * BOARD_TICKS_PER_S))
            self._ttl_rises = ticks / BOARD_TICKS_PER_S  # the code's "ticks" counted on the scanner's clock
        return self._ttl_rises

    def ttl_level(self, board_s: float) -> bool:
        t = float(self.model.scanner_s(board_s))
        if not self.acquiring(t):
            return False
        r = self._rises(t)
        i = int(np.searchsorted(r, t, side="right")) - 1
        if self.on_ttl is not None and i >= self._ttl_logged:
            for x in r[self._ttl_logged : i + 1].tolist():
                if self.acquiring(x):
                    self.on_ttl(x)
            self._ttl_logged = i + 1
        return i >= 0 and t < r[i] + self.model.ttl_code.pulse_ms * 1e-3

    def ttl_rising_scanner_ms(self, until_scanner_s: float) -> np.ndarray:
        r = self._rises(until_scanner_s)
        return r[(r >= 0) & (r <= min(until_scanner_s, self.model.duration_s))] * 1e3


def write_tags_csv(path: str | Path, tags_ms) -> Path:
    """The scanner's tags as stringpose sync reads them: a ``t_ms`` header, one list-mode ms per line."""
    path = Path(path)
    with open(path, "w") as f:
        f.write("t_ms\n")
        for t in np.asarray(tags_ms, dtype=np.float64):
            f.write(f"{t:.4f}\n")
    return path


@dataclass
class SimulatedRun:
    seq: np.ndarray
    board_ticks: np.ndarray
    ok: np.ndarray
    tags_ms: np.ndarray
    scanner: EmulatedScanner
    edges_written: int
    true_board_ticks: np.ndarray  # the board's clock at each read (board_ticks lose the failed reads' intervals)
    t_mono_ns: np.ndarray  # the core host's clock at each reply (the board's, plus the way back and jitter)
    writes: dict = field(default_factory=dict)  # the SyncOutWrite records the core would publish (arrays)


def _read_timeline(rng, duration_s: float, rate_hz: float, jitter_us: float, read_failure: float):
    """The core's reads on a simulated clock: ``n`` reads at ``rate_hz``, each late by |N(0, jitter_us)|, a fraction
    ``read_failure`` of them failed (the first never) -> (n, period in board ticks, the board's own clock at each
    read, ok, the ``board_ticks`` the core sums: a failed read's interval is missing from every later one, and its
    sample keeps the last value)."""
    n = int(duration_s * rate_hz)
    period = BOARD_TICKS_PER_S / rate_hz
    late = np.abs(rng.normal(0.0, jitter_us, n)) * 1e-6 * BOARD_TICKS_PER_S
    true_bt = np.maximum.accumulate((np.arange(1, n + 1) * period + late).astype(np.int64))
    ok = rng.random(n) >= read_failure
    ok[0] = True
    interval = np.diff(true_bt, prepend=0)
    return n, period, true_bt, ok, true_bt - np.cumsum(np.where(ok, 0, interval))


def simulate_sync_out(
    duration_s: float,
    model: ScannerModel,
    code: SyncCode,
    *,
    rate_hz: float = 1000.0,
    jitter_us: float = 30.0,
    write_latency_us: tuple[float, float] = (60.0, 20.0),
    read_failure: float = 0.0,
    late_writes: float = 0.0,
    late_ms: tuple[float, float] = (1.0, 5.0),
    seed: int = 0,
) -> SimulatedRun:
    """The sync-out chain on a simulated clock: block reads at ``rate_hz`` (each ``jitter_us`` late at random),
    the core's schedule (:class:`SyncOutSchedule`) after each read, the write reaching the board a normal
    ``write_latency_us`` (mean, sd) later, the scanner seeing the edges. Returns the samples' seq / board_ticks /
    ok (what a recording holds) and the scanner's tags. A failed read (``read_failure``: its reply lost) had
    reset the board's timestamp counter all the same: its interval is missing from every later ``board_ticks``,
    as on the real board (``true_board_ticks`` keeps the board's own clock). ``late_writes`` of the writes are
    held up a uniform ``late_ms`` more (the core descheduled between its read and its write, a loaded host);
    ``writes`` holds the records the core publishes, each with its measured delay."""
    rng = np.random.default_rng(seed)
    n, period, true_bt, ok, bt = _read_timeline(rng, duration_s, rate_hz, jitter_us, read_failure)
    scanner = EmulatedScanner(model)
    sched = SyncOutSchedule(code)
    written = 0
    lat_mean, lat_sd = write_latency_us
    rec: list[tuple[int, int, int, int, bool]] = []
    for k in np.nonzero(ok)[0]:
        level = sched.on_block(int(bt[k]))
        if level is None:
            continue
        written += 1
        lat_s = max(5.0, rng.normal(lat_mean, lat_sd)) * 1e-6
        if late_writes > 0 and rng.random() < late_writes:
            lat_s += rng.uniform(*late_ms) * 1e-3
        scanner.gate_edge(true_bt[k] / BOARD_TICKS_PER_S + lat_s, level)
        # the record's delay: from the read's request to the write's send (the two ways to the board cancel)
        rec.append((written, int(k + 1), int(bt[k]), int(round(lat_s * 1e9)), bool(level)))
    until = float(model.scanner_s(true_bt[-1] / BOARD_TICKS_PER_S))
    mono = (true_bt / BOARD_TICKS_PER_S * 1e9 + 1e9 + np.abs(rng.normal(40e3, 15e3, n))).astype(np.int64)
    arr = np.array(rec, dtype=np.int64).reshape(-1, 5)
    writes = {"n": arr[:, 0], "seq": arr[:, 1], "board_ticks": arr[:, 2], "delay_ns": arr[:, 3],
              "level": arr[:, 4].astype(bool), "line": np.zeros(len(arr), np.int64)}  # fmt: skip
    return SimulatedRun(np.arange(1, n + 1), bt, ok, scanner.tags_ms(until), scanner, written, true_bt, mono, writes)


@dataclass
class SimulatedSyncIn:
    seq: np.ndarray
    board_ticks: np.ndarray
    ok: np.ndarray
    t_mono_ns: np.ndarray
    true_board_ticks: np.ndarray
    edges: dict[str, np.ndarray]  # the SyncInEdge fields of the edges that reached the recording
    scanner_edges_ms: np.ndarray  # the scanner's log of the rising edges it drove (list-mode ms)
    scanner: EmulatedScanner
    edges_seen: int  # edges the detector saw (before any was lost on the way)
    edges_lost: int
    glitches: int


class _Block:
    __slots__ = ("ok", "digital_word", "board_ticks")

    def __init__(self) -> None:
        self.ok = False
        self.digital_word = 0
        self.board_ticks = 0


def simulate_sync_in(
    duration_s: float,
    model: ScannerModel,
    *,
    line: int = 0,
    rate_hz: float = 1000.0,
    jitter_us: float = 30.0,
    read_failure: float = 0.0,
    edge_loss: float = 0.0,
    glitch_hz: float = 0.0,
    seed: int = 0,
) -> SimulatedSyncIn:
    """The sync-in chain on a simulated clock: the scanner drives its TTL code (on its own clock) into home input
    ``line``; block reads at ``rate_hz`` (each ``jitter_us`` late at random) sample it; the core's edge detector
    (:class:`~stringpose.sync.sync_in.EdgeDetector`) runs after every read; a failed read (``read_failure``) loses
    its interval from ``board_ticks`` as on the real board; ``edge_loss`` of the edges are lost on their way to
    the recording; ``glitch_hz`` one-read pulses of noise on the line (extra edges the scanner never drove)."""
    rng = np.random.default_rng(seed)
    n, period, true_bt, ok, bt = _read_timeline(rng, duration_s, rate_hz, jitter_us, read_failure)
    scanner = EmulatedScanner(model)
    level, until = _ttl_level(scanner, model, true_bt)
    glitch = np.zeros(n, bool)
    if glitch_hz > 0:
        at = rng.integers(0, n, rng.poisson(glitch_hz * duration_s))
        glitch[at] = ~level[at]
    rows = _detected_edges(np.where(level ^ glitch, 1 << line, 0), ok, bt, line)
    kept = rng.random(len(rows)) >= edge_loss
    edges = _edge_columns(np.array(rows, dtype=np.int64).reshape(-1, 5)[kept], line)
    mono = (true_bt / BOARD_TICKS_PER_S * 1e9 + 1e9 + np.abs(rng.normal(40e3, 15e3, n))).astype(np.int64)
    return SimulatedSyncIn(
        np.arange(1, n + 1),
        bt,
        ok,
        mono,
        true_bt,
        edges,
        scanner.ttl_rising_scanner_ms(until),
        scanner,
        len(rows),
        int((~kept).sum()),
        int(glitch.sum()),
    )


def _ttl_level(scanner: EmulatedScanner, model: ScannerModel, true_bt: np.ndarray) -> tuple[np.ndarray, float]:
    """The scanner's TTL level at each read's true board time (high for a pulse after each rising edge, low
    outside the acquisition) and the last read's scanner time (s)."""
    t_sc = model.scanner_s(true_bt / BOARD_TICKS_PER_S)
    until = float(t_sc[-1])
    rises = scanner._rises(until)
    k = np.searchsorted(rises, t_sc, side="right") - 1
    level = (k >= 0) & (t_sc < rises[np.maximum(k, 0)] + model.ttl_code.pulse_ms * 1e-3)
    level &= (t_sc >= 0) & (t_sc <= model.duration_s)
    return level, until


def _detected_edges(words: np.ndarray, ok: np.ndarray, bt: np.ndarray, line: int) -> list[tuple]:
    """The core's edge detector run after every read (its DIGIN word, ok or failed, board ticks) -> its edges."""
    from ..sync.sync_in import EdgeDetector

    rows: list[tuple[int, int, int, int, bool]] = []
    det = EdgeDetector(line, lambda *e: rows.append(e))
    blk = _Block()
    for i in range(len(words)):
        blk.ok = bool(ok[i])
        blk.digital_word = int(words[i])
        blk.board_ticks = int(bt[i])
        det.after_block(blk, i + 1)
    return rows


def _edge_columns(arr: np.ndarray, line: int) -> dict[str, np.ndarray]:
    """(k, 5) detected edges -> the recording's E-frame columns."""
    return {
        "n": arr[:, 0],
        "seq": arr[:, 1],
        "board_ticks": arr[:, 2],
        "prev_board_ticks": arr[:, 3],
        "level": arr[:, 4].astype(bool),
        "line": np.full(len(arr), line, np.int64),
    }
