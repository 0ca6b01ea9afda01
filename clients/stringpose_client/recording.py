"""A recording file read back: every pose sample with its arrival times, the drops, the losses, a summary.

    from stringpose_client.recording import Recording   # also stringpose_client.recorder.Recording

    r = Recording("run1.sprec")
    for s in r:                            # RecordedSample(rx_t_ns, rx_mono_ns, sample: PoseSample)
        ...
    cols = r.to_columns()                  # dict of equal-length lists (numpy=True: arrays, if numpy is installed)
    print(r.summary())

Only msgpack is needed (numpy only if you ask ``to_columns(numpy=True)``). The file format is in
``recording_format.py``. A torn last frame (short, or failing its CRC at the very end of the file) is ignored and
reported as ``truncated_bytes``; a bad frame anywhere else raises :class:`RecordingError` with its byte offset.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack

from .messages import (
    DecodeError,
    PoseSample,
    SyncInEdge,
    SyncOutWrite,
    decode_pose,
    decode_sync_in_edge,
    decode_sync_out_write,
)
from .recording_format import (
    FORMAT,
    FORMAT_VERSION,
    MAGIC,
    T_DROPS,
    T_HEADER,
    T_LOST,
    T_RECOVERED,
    T_SAMPLE,
    T_SYNC_IN,
    T_SYNC_OUT,
    T_TRAILER,
    FrameReader,
    RecordingError,
)


@dataclass(frozen=True, slots=True)
class RecordedSample:
    rx_t_ns: int  # receiving host's wall clock at arrival, ns
    rx_mono_ns: int  # receiving host's monotonic clock at arrival, ns
    sample: PoseSample
    recovered: bool = False  # lost upstream and fetched later from the core's history (an R frame): late


COLUMNS = (
    "rx_t_ns", "rx_mono_ns", "seq", "t_ns", "t_mono_ns", "board_ticks",
    "x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz", "a_z_rad", "a_y_rad", "a_x_rad",
    "L1_mm", "L2_mm", "L3_mm", "L4_mm", "L5_mm", "L6_mm",
    "residual_mm", "iterations", "valid", "flags", "calibration", "recovered",
)  # fmt: skip


def _row(r: RecordedSample) -> tuple:
    s = r.sample
    return (r.rx_t_ns, r.rx_mono_ns, s.seq, s.t_ns, s.t_mono_ns, s.board_ticks, *s.pos_mm, *s.quat_wxyz,
            *s.euler_zyx_rad, *s.lengths_mm, s.residual_mm, s.iterations, s.valid, s.flags, s.calibration,
            r.recovered)


class Recording:
    """A recording file, read back. Iterating yields :class:`RecordedSample` in file (arrival) order."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.header: dict[str, Any] = {}
        self.trailer: dict[str, Any] | None = None
        self.drops: list[dict[str, Any]] = []  # the D frames
        self.lost: list[dict[str, Any]] = []  # the L frames (samples lost upstream, not recovered)
        self.sync_in_edges: list[SyncInEdge] = []  # the E frames (sync-in edges), in file order
        self.sync_out_writes: list[SyncOutWrite] = []  # the W frames (sync-out writes), in file order
        self.truncated_bytes = 0
        self.decode_errors = 0
        with open(self.path, "rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise RecordingError(f"{self.path} is not a stringpose recording (bad magic bytes)")
            kind, body = next(iter(FrameReader(f, self.path)), (None, b""))
            if kind != T_HEADER:
                raise RecordingError(f"{self.path}: the first frame is not a header (file cut before it?)")
            self.header = msgpack.unpackb(body, raw=False)
        if self.header.get("format") != FORMAT or self.header.get("version") != FORMAT_VERSION:
            raise RecordingError(
                f"{self.path}: format {self.header.get('format')!r} version {self.header.get('version')!r} "
                f"is not {FORMAT!r} version {FORMAT_VERSION}"
            )

    def __iter__(self) -> Iterator[RecordedSample]:
        return self.samples()

    def samples(self, valid_only: bool = False) -> Iterator[RecordedSample]:
        """Every sample (``valid_only``: only those the core marked valid), reading the file once."""
        self.drops = []
        self.lost = []
        self.sync_in_edges = []
        self.sync_out_writes = []
        self.decode_errors = 0
        self.truncated_bytes = 0
        self.trailer = None
        with open(self.path, "rb") as f:
            f.seek(len(MAGIC))
            frames = FrameReader(f, self.path)
            for kind, body in frames:
                if kind in (T_SAMPLE, T_RECOVERED):
                    try:
                        rx_t, rx_mono, payload = msgpack.unpackb(body, raw=False)
                        s = decode_pose(payload)
                    except (DecodeError, ValueError, TypeError, msgpack.ExtraData):
                        self.decode_errors += 1
                        continue
                    if valid_only and not s.valid:
                        continue
                    yield RecordedSample(int(rx_t), int(rx_mono), s, kind == T_RECOVERED)
                elif kind == T_LOST:
                    self.lost.append(msgpack.unpackb(body, raw=False))
                elif kind in (T_SYNC_IN, T_SYNC_OUT):
                    try:
                        payload = msgpack.unpackb(body, raw=False)[2]
                        if kind == T_SYNC_IN:
                            self.sync_in_edges.append(decode_sync_in_edge(payload))
                        else:
                            self.sync_out_writes.append(decode_sync_out_write(payload))
                    except (DecodeError, ValueError, TypeError, IndexError, msgpack.ExtraData):
                        self.decode_errors += 1
                elif kind == T_DROPS:
                    self.drops.append(msgpack.unpackb(body, raw=False))
                elif kind == T_TRAILER:
                    self.trailer = msgpack.unpackb(body, raw=False)
            self.truncated_bytes = frames.truncated_bytes

    @property
    def dropped(self) -> int:
        """Samples the recorder dropped (trailer, else the last D frame; read the file first)."""
        if self.trailer is not None:
            return int(self.trailer.get("dropped", 0))
        return int(self.drops[-1]["dropped"]) if self.drops else 0

    def to_columns(self, valid_only: bool = False, numpy: bool = False) -> dict[str, Any]:
        """Column name (see COLUMNS) -> list of values, one per sample; ``numpy=True``: numpy arrays."""
        rows = [_row(r) for r in self.samples(valid_only)]
        cols: dict[str, Any] = {name: [row[i] for row in rows] for i, name in enumerate(COLUMNS)}
        if numpy:
            import numpy as np  # only when asked

            cols = {k: np.asarray(v) for k, v in cols.items()}
        return cols

    def to_csv(self, path: str | Path, valid_only: bool = False) -> int:
        """Write the columns as CSV (a header line, then one row per sample); returns the number of rows."""
        n = 0
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(COLUMNS)
            for r in self.samples(valid_only):
                w.writerow(_row(r))
                n += 1
        return n

    def summary(self) -> dict[str, Any]:
        """One pass over the file: counts, drops, seq gaps (over the seqs of live and recovered samples, in seq
        order), recovered and lost samples, rate, time span and transport latency (of live samples)."""
        n = valid = recovered = 0
        first = last = None
        lat_ns: list[int] = []
        seqs: list[int] = []
        flags_seen = 0
        for r in self.samples():
            s = r.sample
            n += 1
            valid += s.valid
            flags_seen |= s.flags
            seqs.append(s.seq)
            if r.recovered:
                recovered += 1
                continue
            if first is None:
                first = r
            last = r
            lat_ns.append(r.rx_t_ns - s.t_ns)
        duplicates, gaps, missed = _seq_gaps(seqs)
        span_s = 0.0 if first is None or last is None else (last.sample.t_mono_ns - first.sample.t_mono_ns) / 1e9
        lat_ns.sort()
        return {
            "path": str(self.path),
            "rig": self.header.get("rig"),
            "samples": n,
            "valid": valid,
            "valid_fraction": valid / n if n else 0.0,
            "dropped_by_recorder": self.dropped,
            # samples received but not written (a full or failing disk); from the trailer, None without one
            "write_errors": None if self.trailer is None else int(self.trailer.get("write_errors", 0)),
            "seq_gaps": gaps,  # seqs missing from the file: ticks the core skipped, or lost (see lost_upstream)
            "missed_upstream": missed,
            "recovered": recovered,  # R frames: lost on the way, fetched afterwards from the core's history
            "lost_upstream": (int(self.trailer.get("lost", 0)) if self.trailer is not None
                              else sum(int(e.get("count", 0)) for e in self.lost)),  # fmt: skip
            "duplicate_seqs": duplicates,
            "first_seq": None if first is None else first.sample.seq,
            "last_seq": None if last is None else last.sample.seq,
            "duration_s": span_s,
            "rate_hz": (n - 1) / span_s if span_s > 0 else 0.0,
            # latencies: rx wall clock - t_ns, meaningful when recorded on the core's host
            "latency_p50_us": _percentile_us(lat_ns, 0.5),
            "latency_p99_us": _percentile_us(lat_ns, 0.99),
            "flags_seen": flags_seen,
            "complete": self.trailer is not None,
            "truncated_bytes": self.truncated_bytes,
            "decode_errors": self.decode_errors,
        }


def _seq_gaps(seqs: list[int]) -> tuple[int, int, int]:
    """Seqs (sorted here, in place) -> (duplicates, gaps, seqs missing in the gaps)."""
    seqs.sort()
    duplicates = gaps = missed = 0
    for a, b in zip(seqs, seqs[1:], strict=False):
        if b == a:
            duplicates += 1
        elif b > a + 1:
            gaps += 1
            missed += b - a - 1
    return duplicates, gaps, missed


def _percentile_us(lat_ns: list[int], q: float) -> float | None:
    """The q-quantile (nearest rank) of sorted latencies in ns, in us; None when there are none."""
    return None if not lat_ns else lat_ns[min(len(lat_ns) - 1, int(q * (len(lat_ns) - 1) + 0.5))] / 1e3


def read_recording(path: str | Path) -> Recording:
    return Recording(path)
