"""The recording file format (version 1): frames, CRCs, the header and the trailer; a writer and a frame reader.

The live :class:`~stringpose_client.recorder.Recorder` writes it, :class:`~stringpose_client.recording.Recording`
reads it back. Big-endian, append-only so that a crash loses at most the frame being written:

    magic   8 bytes  b"SPREC\\x00\\x01\\n"
    frames  repeated: u32 n | u32 crc32(type + body) | type (1 byte) | body (n - 1 bytes, msgpack)

    type H  header (first frame): format, version, wire_version, rig, key, created_t_ns, host, pid, meta
    type S  a sample: [rx_t_ns, rx_mono_ns, payload] -- payload is the pose sample exactly as it came off the
            wire (msgpack map, see messages.py), rx_* the receiving host's wall/monotonic clocks at arrival
    type R  a recovered sample, same body as S: one that was lost on the way and fetched afterwards from the
            core's pose history (late: written after newer samples; its rx_* are when it was recovered)
    type D  drops so far: {dropped, received, written, t_ns} -- written whenever the count grows, so a recording
            cut short by a crash still says how many samples it lost
    type L  samples lost upstream that could not be recovered: {first_seq, last_seq, count, reason, t_ns}
    type E  a sync-in edge: [rx_t_ns, rx_mono_ns, payload] -- payload the SyncInEdge as it came off the wire
            (``stringpose/<rig>/sync/in``, messages.py); readers that do not know E skip it
    type W  a sync-out write: [rx_t_ns, rx_mono_ns, payload] -- the SyncOutWrite (``stringpose/<rig>/sync/out``)
    type T  trailer (last frame, on a clean close): {received, written, dropped, queue_size, closed_t_ns, reason,
            recovered, lost, skipped, duplicates, sync_in_edges, sync_out_writes}

A torn last frame (short, or failing its CRC at the very end of the file) is what a crash leaves: the frame reader
ends there and reports its size; a bad frame anywhere else is damage, :class:`RecordingError` with its byte offset.
"""

from __future__ import annotations

import os
import socket
import struct
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import msgpack

from .messages import POSE_FIELDS, WIRE_VERSION

MAGIC = b"SPREC\x00\x01\n"
FORMAT = "stringpose-recording"
FORMAT_VERSION = 1
FRAME_HEAD = struct.Struct(">II")  # length of (type + body), crc32 of (type + body)
MAX_FRAME_BYTES = 16 * 1024 * 1024
T_HEADER, T_SAMPLE, T_DROPS, T_TRAILER = b"H", b"S", b"D", b"T"
T_RECOVERED, T_LOST = b"R", b"L"
T_SYNC_IN = b"E"
T_SYNC_OUT = b"W"


class RecordingError(ValueError):
    """The file is not a stringpose recording, or is damaged beyond a torn last write."""


def header_map(rig: str, key: str, queue_size: int, meta: dict[str, Any] | None = None) -> dict[str, Any]:
    """The H frame of a new recording of ``key`` (rig ``rig``), made now by this process."""
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "wire_version": WIRE_VERSION,
        "rig": rig,
        "key": key,
        "created_t_ns": time.time_ns(),
        "created_mono_ns": time.monotonic_ns(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "queue_size": queue_size,
        "sample_frame": ["rx_t_ns", "rx_mono_ns", "payload"],
        "pose_fields": list(POSE_FIELDS),
        "meta": dict(meta or {}),
    }


def trailer_map(stats: dict[str, Any], queue_size: int, reason: str) -> dict[str, Any]:
    """The T frame of a recording closed now for ``reason``, from the recorder's final ``stats``."""
    return {
        "received": stats["received"],
        "written": stats["written"],
        "dropped": stats["dropped"],
        "write_errors": stats["write_errors"],
        "error": stats["error"],
        "queue_size": queue_size,
        "closed_t_ns": time.time_ns(),
        "reason": reason,
        "recovered": stats["recovered"],
        "lost": stats["lost"],
        "skipped": stats["skipped"],
        "duplicates": stats["duplicates"],
        "sync_in_edges": stats.get("sync_in_edges", 0),
        "sync_out_writes": stats.get("sync_out_writes", 0),
    }


# ---------------------------------------------------------------------------------------------------- writing
class RecordingWriter:
    """Frames to an append-only file (no thread; :class:`Recorder` runs one around it).

    The file must not exist (a recording is never overwritten) unless ``overwrite``."""

    def __init__(self, path: str | Path, header: dict[str, Any], *, overwrite: bool = False) -> None:
        self.path = Path(path)
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        try:
            fd = os.open(self.path, flags, 0o644)
        except FileExistsError:
            raise FileExistsError(
                f"{self.path} already exists; a recording is never overwritten: choose another file name"
            ) from None
        self._f: BinaryIO = os.fdopen(fd, "wb", buffering=1 << 16)
        self.bytes = 0
        self._write_raw(MAGIC)
        self.write_frame(T_HEADER, msgpack.packb(header, use_bin_type=True))
        self.flush(fsync=True)

    def _write_raw(self, b: bytes) -> None:
        self._f.write(b)
        self.bytes += len(b)

    def write_frame(self, kind: bytes, body: bytes) -> None:
        data = kind + body
        self._write_raw(FRAME_HEAD.pack(len(data), zlib.crc32(data)) + data)

    def write_sample(self, rx_t_ns: int, rx_mono_ns: int, payload: bytes, recovered: bool = False) -> None:
        body = msgpack.packb([rx_t_ns, rx_mono_ns, payload], use_bin_type=True)
        self.write_frame(T_RECOVERED if recovered else T_SAMPLE, body)

    def write_map(self, kind: bytes, m: dict[str, Any]) -> None:
        self.write_frame(kind, msgpack.packb(m, use_bin_type=True))

    def flush(self, fsync: bool = False) -> None:
        self._f.flush()
        if fsync:
            os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self.flush(fsync=True)
            self._f.close()


# ---------------------------------------------------------------------------------------------------- reading
class FrameReader:
    """The frames of an open recording from its current position: iterating yields (type, body).

    When the iteration ends at a torn last frame, ``truncated_bytes`` is its size (else 0); a damaged frame
    elsewhere raises :class:`RecordingError` (``name``, the file's, goes into the message)."""

    def __init__(self, f: BinaryIO, name: str | Path) -> None:
        self.f = f
        self.name = name
        self.truncated_bytes = 0

    def __iter__(self) -> Iterator[tuple[bytes, bytes]]:
        f = self.f
        size = os.fstat(f.fileno()).st_size
        head_n = FRAME_HEAD.size
        while True:
            off = f.tell()
            head = f.read(head_n)
            if not head:
                return
            if len(head) < head_n:
                self.truncated_bytes = size - off
                return
            n, crc = FRAME_HEAD.unpack(head)
            if n == 0 or n > MAX_FRAME_BYTES:
                if off + head_n + n > size or not f.read().strip(b"\0"):  # runs past the end, or only zeros follow
                    self.truncated_bytes = size - off
                    return
                raise RecordingError(f"{self.name}: frame at byte {off} claims {n} bytes; the file is damaged")
            data = f.read(n)
            if len(data) < n:
                self.truncated_bytes = size - off
                return
            if zlib.crc32(data) != crc:
                if f.tell() == size:  # a torn last write
                    self.truncated_bytes = size - off
                    return
                raise RecordingError(
                    f"{self.name}: frame at byte {off} fails its CRC and is not the last one; the file is damaged "
                    "(not just cut short by a crash)"
                )
            yield data[:1], data[1:]
