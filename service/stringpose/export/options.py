"""What every writer takes (:class:`ExportOptions`) and returns (:class:`ExportReport`), and the shared steps:
the samples on the export's clock, in scanner coordinates, cut into motion frames."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..sync.code import BOARD_TICKS_PER_MS
from ..sync.mapping import SyncMapping
from .frames import Frame, Gap, motion_eps_mm, motion_frames
from .samples import ReadReport, Samples, read_samples
from .transforms import check_registration, invert, ring_helmet


class ExportError(ValueError):
    """The export cannot be made as asked (nothing is written)."""


@dataclass
class ExportOptions:
    mapping: SyncMapping | None = None  # None: times on the board's clock from the first sample (allow_board_clock)
    allow_board_clock: bool = False
    scanner_from_ring: np.ndarray = field(default_factory=lambda: np.eye(4))
    max_mm: float = 1.0
    max_deg: float = 1.0
    max_eps_mm: float | None = None  # frames on the paper's combined eps instead of mm / deg (export/frames.py)
    max_gap_ms: float = 5.0
    min_samples: int = 1
    petsird_module_types: int = 1
    overwrite: bool = False


@dataclass
class ExportReport:
    format: str
    outputs: list[str]
    # "scanner" (list-mode ms, via the mapping) or "board" (NOT the scanner's: no mapping); MCAP: "wall" (each
    # sample's own wall-clock t_ns, as the live rig publishes it)
    clock: str
    read: dict[str, Any]
    samples: int
    valid_samples: int
    frames: int = 0
    gaps: list[dict[str, Any]] = field(default_factory=list)
    before_acquisition: int = 0  # frames or samples before the scanner's time 0, left out (formats without them)
    bytes: int = 0
    unsynced_samples: int = 0  # left out: no scanner time for them (see sync/recording_fit.py)
    mapping: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class Prepared:
    samples: Samples
    read: ReadReport
    t_ms: np.ndarray  # every sample's time on the export's clock
    T_scanner_helmet: np.ndarray  # (n, 4, 4)
    clock: str
    unsynced: int = 0  # samples without a scanner time (their stretch had no sync offset): invalid here


def prepare(recording: str | Path, options: ExportOptions) -> Prepared:
    s, rep = read_samples(recording)
    if len(s) == 0:
        raise ExportError(f"{recording}: no intact samples to export ({'; '.join(rep.problems()) or 'empty'})")
    ok = s.board_ticks > 0
    if options.mapping is not None:
        t_ms = options.mapping.scanner_ms(s.board_ticks, s.seq)
        clock = "scanner"
    elif options.allow_board_clock:
        t_ms = (s.board_ticks - s.board_ticks[ok][0] if ok.any() else s.board_ticks) / BOARD_TICKS_PER_MS
        clock = "board"
    else:
        raise ExportError(
            "no sync mapping: times would be on the board's clock, not the scanner's. Run "
            "`stringpose sync` first (or pass --sync MAPPING); --board-clock exports anyway"
        )
    t_ms = np.asarray(t_ms, dtype=np.float64)
    # a sample without a board time (a failed read) has no time on any clock: it is invalid anyway
    # a sample with no scanner time (its stretch of board time has no sync offset) is not exported as valid
    timed = np.isfinite(t_ms)
    unsynced = ok & ~timed
    if not timed.any():
        raise ExportError("the sync mapping gives no sample of this recording a scanner time")
    # untimed samples are invalid; for the gaps' bounds they get times interpolated between their neighbours
    t_ms = np.where(timed, t_ms, np.interp(np.arange(len(t_ms)), np.nonzero(timed)[0], t_ms[timed]))
    valid = s.valid & ok & ~unsynced
    s.valid = valid
    R = check_registration(options.scanner_from_ring)
    T = R[None] @ ring_helmet(s.pos_mm, s.quat_wxyz)
    return Prepared(s, rep, t_ms, T, clock, int(unsynced.sum()))


def frames_of(p: Prepared, options: ExportOptions) -> tuple[list[Frame], list[Gap]]:
    return motion_frames(
        p.t_ms,
        p.samples.seq,
        p.samples.valid,
        p.T_scanner_helmet,
        max_mm=options.max_mm,
        max_deg=options.max_deg,
        max_gap_ms=options.max_gap_ms,
        min_samples=options.min_samples,
        max_eps_mm=options.max_eps_mm,
    )


def motion(frames: list[Frame]) -> np.ndarray:
    """(n, 4, 4) M = T_scanner_helmet(frame) @ inv(T_scanner_helmet(first frame)) -- see transforms.py."""
    if not frames:
        return np.zeros((0, 4, 4))
    T = np.stack([f.T for f in frames])
    return T @ invert(T[0])[None]


def frame_error(f: Frame, options: ExportOptions) -> float:
    """0..1: the frame's spread (largest sample distance from its mean pose) against the thresholds (with
    ``max_eps_mm``: the spread's eps against it)."""
    if options.max_eps_mm is not None:
        return float(min(1.0, motion_eps_mm(f.spread_mm, f.spread_deg) / options.max_eps_mm))
    return float(min(1.0, max(f.spread_mm / options.max_mm, f.spread_deg / options.max_deg)))


def gap_dicts(gaps: list[Gap]) -> list[dict[str, Any]]:
    return [dict(g.__dict__) for g in gaps]


def check_out(path: str | Path, options: ExportOptions) -> Path:
    path = Path(path)
    if path.exists() and not options.overwrite:
        raise ExportError(f"{path} exists; pass --force to overwrite it")
    if not path.parent.exists():
        raise ExportError(f"{path.parent} does not exist")
    return path


def report(fmt: str, outputs: list[Path], p: Prepared, options: ExportOptions, **kw) -> ExportReport:
    return ExportReport(
        format=fmt,
        outputs=[str(o) for o in outputs],
        clock=p.clock,
        read=p.read.as_dict(),
        samples=len(p.samples),
        valid_samples=int(p.samples.valid.sum()),
        unsynced_samples=p.unsynced,
        bytes=sum(Path(o).stat().st_size for o in outputs),
        mapping=None if options.mapping is None else options.mapping.to_json(),
        **kw,
    )


class AtomicFile:
    """Write to ``path`` through a temporary file renamed on success (a failed export leaves nothing)."""

    def __init__(self, path: Path, mode: str = "w") -> None:
        self.path = path
        self.tmp = path.with_name(f".{path.name}.partial")
        self.mode = mode

    def __enter__(self):
        self.f = open(self.tmp, self.mode, newline="" if "b" not in self.mode else None)
        return self.f

    def __exit__(self, exc_type, exc, tb) -> None:
        self.f.close()
        if exc_type is None:
            self.tmp.replace(self.path)
        else:
            self.tmp.unlink(missing_ok=True)
