"""The fitted clock map, stored beside its recording: ``RECORDING.sync.json``.

``scanner_ms = offset_ms + scale * (board_ticks - ref_board_ticks) / 49152`` -- list-mode ms (the scanner's clock,
from the start of its acquisition) of a board time. JSON, written to a temporary file and renamed (a reader never
sees half a mapping). Fields are documented in ``docs/reconstruction.md``.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .code import BOARD_TICKS_PER_MS

FORMAT = "stringpose-sync-mapping"
VERSION = 1
SIDECAR_SUFFIX = ".sync.json"


class MappingError(ValueError):
    """Not a sync mapping, or one for another recording."""


@dataclass(frozen=True)
class SyncMapping:
    wiring: str  # "out" (code on a board output -> scanner gating input) or "in" (scanner TTL -> board input)
    offset_ms: float  # scanner ms at ref_board_ticks
    scale: float  # scanner ms per board ms (1 + drift)
    ref_board_ticks: int
    residual_p50_us: float
    residual_p99_us: float
    residual_max_us: float
    residual_rms_us: float
    n_edges: int
    n_tags: int
    n_matched: int
    n_extra_tags: int
    n_missing_tags: int
    recording: str  # the recording's file name
    recording_created_t_ns: int  # its header's created_t_ns: ties the mapping to that recording
    code: dict[str, Any] = field(default_factory=dict)  # the sync code's parameters (wiring "out")
    tags_file: str = ""
    line: int = 0  # the digital output or input used
    # [first_seq, last_seq, offset_ms] per stretch of unbroken board time (sync/recording_fit.py); when present,
    # a sample's time uses its stretch's offset, and a sample in no stretch has no scanner time
    segments: list[list[float]] = field(default_factory=list)
    # how well each board edge's time is known, +- (sync in: half the interval between the two block reads that
    # bracket the edge, the median; the fit averages it over many edges). 0: not stated (sync out)
    edge_half_width_us: float = 0.0

    @property
    def drift_ppm(self) -> float:
        return (self.scale - 1.0) * 1e6

    def scanner_ms(self, board_ticks, seq=None):
        """List-mode ms of samples' board times (ticks; scalar or array). With stretches, ``seq`` is needed: a
        sample outside every stretch gets NaN (no scanner time)."""
        bt = np.asarray(board_ticks, dtype=np.float64)
        rel = self.scale * (bt - self.ref_board_ticks) / BOARD_TICKS_PER_MS
        if not self.segments:
            return self.offset_ms + rel
        if seq is None:
            raise ValueError("this mapping has one offset per stretch of board time: pass the samples' seq")
        seg = np.asarray(self.segments, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(seq, dtype=np.float64)
        i = np.clip(np.searchsorted(seg[:, 0], q, side="right") - 1, 0, len(seg) - 1)
        inside = (q >= seg[i, 0]) & (q <= seg[i, 1])
        return np.where(inside, seg[i, 2], np.nan) + rel

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["format"], d["version"], d["drift_ppm"] = FORMAT, VERSION, self.drift_ppm
        return d


def sidecar_path(recording: str | Path) -> Path:
    p = Path(recording)
    return p.with_name(p.name + SIDECAR_SUFFIX)


def write_mapping(m: SyncMapping, path: str | Path) -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(m.to_json(), f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def read_mapping(path: str | Path, recording_header: dict[str, Any] | None = None) -> SyncMapping:
    """The mapping in ``path``; with ``recording_header``, MappingError unless it was fitted on that recording."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise MappingError(f"{path}: cannot read a sync mapping ({e})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT or d.get("version") != VERSION:
        raise MappingError(f"{path} is not a {FORMAT} version {VERSION} file")
    names = set(SyncMapping.__dataclass_fields__)
    try:
        m = SyncMapping(**{k: v for k, v in d.items() if k in names})
    except TypeError as e:
        raise MappingError(f"{path}: incomplete sync mapping ({e})") from None
    if not (np.isfinite(m.offset_ms) and np.isfinite(m.scale) and 0.99 < m.scale < 1.01):
        raise MappingError(f"{path}: offset {m.offset_ms!r} / scale {m.scale!r} are not a plausible clock map")
    if recording_header is not None:
        created = recording_header.get("created_t_ns")
        if created is not None and int(created) != int(m.recording_created_t_ns):
            raise MappingError(
                f"{path} was fitted on another recording ({m.recording!r}, created_t_ns "
                f"{m.recording_created_t_ns}), not this one (created_t_ns {created})"
            )
    return m
