"""A recording read for export: every intact sample, in seq order, as arrays -- and what was not intact.

The recording's own reader (``stringpose_client.recording.Recording``) stops at the first damaged frame. Export
reads on past it: a frame whose length or CRC is wrong is skipped up to the next frame that checks out (its
length, type byte and CRC), and the skipped byte range is reported. A torn end (a crash mid-write) is reported
as ``truncated_bytes``. Samples that do not decode are counted; a seq seen twice is kept once (counted).
"""

from __future__ import annotations

import mmap
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from stringpose_client.messages import WIRE_VERSION, DecodeError, decode_sync_in_edge, decode_sync_out_write
from stringpose_client.recording_format import (
    FORMAT,
    MAGIC,
    MAX_FRAME_BYTES,
    T_DROPS,
    T_HEADER,
    T_LOST,
    T_RECOVERED,
    T_SAMPLE,
    T_SYNC_IN,
    T_SYNC_OUT,
    T_TRAILER,
    RecordingError,
)

_HEAD = struct.Struct(">II")
_KINDS = {T_HEADER[0], T_SAMPLE[0], T_RECOVERED[0], T_DROPS[0], T_LOST[0], T_TRAILER[0], T_SYNC_IN[0], T_SYNC_OUT[0]}
SYNC_IN_COLUMNS = ("n", "seq", "board_ticks", "prev_board_ticks", "level", "line")
SYNC_OUT_COLUMNS = ("n", "seq", "board_ticks", "delay_ns", "level", "line")
_RESYNC_MAX_FRAME = 1 << 16  # a frame found by resync must be smaller than this (samples are ~300 bytes)


@dataclass
class ReadReport:
    """What reading the recording found besides the samples."""

    path: str
    frames: int = 0
    samples: int = 0
    valid: int = 0
    recovered: int = 0
    decode_errors: int = 0
    duplicate_seqs: int = 0
    damaged: list[tuple[int, int]] = field(default_factory=list)  # [start, end) byte ranges skipped
    truncated_bytes: int = 0
    complete: bool = False  # a trailer was read
    lost_upstream: int = 0
    dropped_by_recorder: int = 0
    sync_in_edges: int = 0  # E frames read (sync-in edges)
    sync_in_decode_errors: int = 0  # E and W frames that did not decode
    sync_out_writes: int = 0  # W frames read (sync-out writes)

    @property
    def intact(self) -> bool:
        return not self.damaged and not self.truncated_bytes and not self.decode_errors

    def problems(self) -> list[str]:
        out = [f"bytes {a}..{b} damaged: skipped (samples in them are missing)" for a, b in self.damaged]
        if self.truncated_bytes:
            out.append(f"the last {self.truncated_bytes} bytes are a torn frame (the recorder was cut off)")
        if self.decode_errors:
            out.append(f"{self.decode_errors} sample frames did not decode: left out")
        if self.sync_in_decode_errors:
            out.append(f"{self.sync_in_decode_errors} sync edge/write frames did not decode: left out")
        if not self.complete:
            out.append("no trailer: the recording was not closed cleanly")
        return out

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["damaged"] = [list(r) for r in self.damaged]
        d["problems"] = self.problems()
        return d


@dataclass
class Samples:
    """Columns, one row per sample, sorted by seq."""

    header: dict[str, Any]
    seq: np.ndarray
    t_ns: np.ndarray
    t_mono_ns: np.ndarray
    board_ticks: np.ndarray
    rx_t_ns: np.ndarray
    rx_mono_ns: np.ndarray
    pos_mm: np.ndarray  # (n, 3), helmet in ring
    quat_wxyz: np.ndarray  # (n, 4)
    euler_zyx_rad: np.ndarray  # (n, 3)
    residual_mm: np.ndarray
    valid: np.ndarray
    flags: np.ndarray
    recovered: np.ndarray
    calibration: list[str]
    # the sync-in edges (E frames), one array per SyncInEdge field (SYNC_IN_COLUMNS), in file order
    sync_in: dict[str, np.ndarray] = field(default_factory=dict)
    # the sync-out writes (W frames), one array per SyncOutWrite field (SYNC_OUT_COLUMNS), in file order
    sync_out: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.seq)


def _valid_frame_at(buf, off: int, size: int, max_n: int) -> int:
    """The frame's total length if a frame that checks out starts at ``off``, else 0."""
    if off + 9 > size:
        return 0
    n, crc = _HEAD.unpack_from(buf, off)
    if n == 0 or n > max_n or off + 8 + n > size or buf[off + 8] not in _KINDS:
        return 0
    return 8 + n if zlib.crc32(buf[off + 8 : off + 8 + n]) == crc else 0


def _frames(buf, size: int, rep: ReadReport):
    off = len(MAGIC)
    while off < size:
        n = _valid_frame_at(buf, off, size, MAX_FRAME_BYTES)
        if n:
            yield buf[off + 8 : off + 9], buf[off + 9 : off + n]
            off += n
            continue
        nxt = off + 1
        while nxt < size and not _valid_frame_at(buf, nxt, size, _RESYNC_MAX_FRAME):
            nxt += 1
        if nxt >= size:
            rep.truncated_bytes = size - off
            return
        rep.damaged.append((off, nxt))
        off = nxt


def _pose_row(payload: bytes) -> tuple:
    """A pose sample's payload -> (seq, t_ns, t_mono_ns, board_ticks, pos, quat, euler, residual, valid, flags,
    calibration): the fields ``messages.decode_pose`` checks, without building a PoseSample (600 000 of them)."""
    m = msgpack.unpackb(payload, raw=False)
    if not isinstance(m, dict) or m.get("v") != WIRE_VERSION:
        raise DecodeError("not a v1 pose sample")
    pos, quat, eul = m["pos_mm"], m["quat_wxyz"], m["euler_zyx_rad"]
    if len(pos) != 3 or len(quat) != 4 or len(eul) != 3:
        raise DecodeError("pose sample with wrong vector sizes")
    return (
        int(m["seq"]),
        int(m["t_ns"]),
        int(m["t_mono_ns"]),
        int(m["board_ticks"]),
        pos,
        quat,
        eul,
        float(m["residual_mm"]),
        bool(m["valid"]),
        int(m["flags"]),
        str(m["calibration"]),
    )


def read_samples(path: str | Path) -> tuple[Samples, ReadReport]:
    """Every intact sample of the recording at ``path``; RecordingError if it is no recording at all."""
    path = Path(path)
    rep = ReadReport(str(path))
    got = _Frames()
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        if size < len(MAGIC):
            raise RecordingError(f"{path} is not a stringpose recording (shorter than its magic bytes)")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            if buf[: len(MAGIC)] != MAGIC:
                raise RecordingError(f"{path} is not a stringpose recording (bad magic bytes)")
            for kind, body in _frames(buf, size, rep):
                rep.frames += 1
                got.take(kind, body, rep)
    if got.header.get("format") != FORMAT:
        raise RecordingError(f"{path}: no intact header frame (format {got.header.get('format')!r})")
    out = got.samples()
    rep.sync_in_edges = len(got.edges)
    rep.sync_out_writes = len(got.writes)
    rep.samples = len(out.seq)
    rep.valid = int(out.valid.sum())
    rep.recovered = int(out.recovered.sum())
    return out, rep


_UNDECODABLE = (DecodeError, ValueError, TypeError, KeyError, msgpack.ExtraData, msgpack.FormatError,
                msgpack.StackError)  # fmt: skip


class _Frames:
    """What the frames of one recording hold, as they are read: samples by seq (the first of a duplicate kept),
    sync-in edges, sync-out writes, the header; the counts of what could not be used go into the ReadReport."""

    def __init__(self) -> None:
        self.rows: dict[int, tuple] = {}
        self.edges: list[tuple] = []
        self.writes: list[tuple] = []
        self.header: dict[str, Any] = {}

    def take(self, kind: int, body: bytes, rep: ReadReport) -> None:
        if kind in (T_SAMPLE, T_RECOVERED):
            self._sample(kind, body, rep)
        elif kind in (T_SYNC_IN, T_SYNC_OUT):
            self._sync(kind, body, rep)
        elif kind == T_HEADER and not self.header:
            self.header = msgpack.unpackb(body, raw=False)
        elif kind == T_TRAILER:
            tr = msgpack.unpackb(body, raw=False)
            rep.complete = True
            rep.lost_upstream = int(tr.get("lost", 0))
            rep.dropped_by_recorder = int(tr.get("dropped", 0))
        elif kind == T_LOST and not rep.complete:
            rep.lost_upstream += int(msgpack.unpackb(body, raw=False).get("count", 0))
        elif kind == T_DROPS and not rep.complete:
            rep.dropped_by_recorder = int(msgpack.unpackb(body, raw=False).get("dropped", 0))

    def _sample(self, kind: int, body: bytes, rep: ReadReport) -> None:
        try:
            rx_t, rx_mono, payload = msgpack.unpackb(body, raw=False)
            row = _pose_row(payload)
        except _UNDECODABLE:
            rep.decode_errors += 1
            return
        if row[0] in self.rows:
            rep.duplicate_seqs += 1
            return
        self.rows[row[0]] = (row, int(rx_t), int(rx_mono), kind == T_RECOVERED)

    def _sync(self, kind: int, body: bytes, rep: ReadReport) -> None:
        try:
            payload = msgpack.unpackb(body, raw=False)[2]
            e = decode_sync_in_edge(payload) if kind == T_SYNC_IN else decode_sync_out_write(payload)
        except (*_UNDECODABLE, IndexError):
            rep.sync_in_decode_errors += 1
            return
        if kind == T_SYNC_IN:
            self.edges.append(tuple(getattr(e, k) for k in SYNC_IN_COLUMNS))
        else:
            self.writes.append(tuple(getattr(e, k) for k in SYNC_OUT_COLUMNS))

    def samples(self) -> Samples:
        """The samples in seq order as columns."""
        seqs = sorted(self.rows)
        n = len(seqs)
        ss = [self.rows[k] for k in seqs]
        arr = np.asarray
        return Samples(
            header=self.header,
            seq=arr(seqs, dtype=np.int64),
            t_ns=arr([r[0][1] for r in ss], dtype=np.int64),
            t_mono_ns=arr([r[0][2] for r in ss], dtype=np.int64),
            board_ticks=arr([r[0][3] for r in ss], dtype=np.int64),
            rx_t_ns=arr([r[1] for r in ss], dtype=np.int64),
            rx_mono_ns=arr([r[2] for r in ss], dtype=np.int64),
            pos_mm=arr([r[0][4] for r in ss], dtype=np.float64).reshape(n, 3),
            quat_wxyz=arr([r[0][5] for r in ss], dtype=np.float64).reshape(n, 4),
            euler_zyx_rad=arr([r[0][6] for r in ss], dtype=np.float64).reshape(n, 3),
            residual_mm=arr([r[0][7] for r in ss], dtype=np.float64),
            valid=arr([r[0][8] for r in ss], dtype=bool),
            flags=arr([r[0][9] for r in ss], dtype=np.int64),
            recovered=arr([r[3] for r in ss], dtype=bool),
            calibration=[r[0][10] for r in ss],
            sync_in=_columns(self.edges, SYNC_IN_COLUMNS),
            sync_out=_columns(self.writes, SYNC_OUT_COLUMNS),
        )


def _columns(rows: list[tuple], names: tuple[str, ...]) -> dict[str, np.ndarray]:
    return {k: np.asarray([e[i] for e in rows], dtype=bool if k == "level" else np.int64) for i, k in enumerate(names)}
