"""Recording every pose sample of a rig, with its timestamps, to an append-only file, and reading it back.

    from stringpose_client.recorder import Recorder, Recording

    with Recorder("run1.sprec", "rig1", ["tcp/127.0.0.1:7447"]) as rec:   # subscribes to stringpose/rig1/pose
        time.sleep(10)
    print(rec.stats)                       # received, written, dropped (never silent: also in the file)

    r = Recording("run1.sprec")
    for s in r:                            # RecordedSample(rx_t_ns, rx_mono_ns, sample: PoseSample)
        ...
    cols = r.to_columns()                  # dict of equal-length lists (numpy=True: arrays, if numpy is installed)
    print(r.summary())

Only zenoh and msgpack are needed (numpy only if you ask ``to_columns(numpy=True)``).

File format (version 1), big-endian, append-only so that a crash loses at most the frame being written:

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
    type T  trailer (last frame, on a clean close): {received, written, dropped, queue_size, closed_t_ns, reason,
            recovered, lost, skipped, duplicates}

Drops. The Zenoh callback only puts (payload, rx times) into a bounded queue; a writer thread does the I/O.
When the writer falls behind by ``queue_size`` samples, new samples are dropped and counted -- never silently:
the count is in :attr:`Recorder.stats`, in D frames as it grows and in the trailer.

Samples missing upstream (the core publishes with congestion control DROP, so Zenoh drops samples at the core
when this process or its link stalls) show as gaps in ``seq``. With ``recover`` (the default) each gap is fetched
from the core's pose history (see ``recovery.py``) and written as an R frame, so the file holds every published
seq once (S or R); ticks the core never published are counted as ``skipped``; what could not be recovered is
``lost``, in L frames and the trailer. :meth:`Recording.summary` counts gaps over the seqs of S and R frames.

Reading. A torn last frame (short, or failing its CRC at the very end of the file) is ignored and reported as
``truncated_bytes``; a bad frame anywhere else raises :class:`RecordingError` with its byte offset.
"""

from __future__ import annotations

import contextlib
import csv
import os
import queue
import socket
import struct
import threading
import time
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import msgpack

from .messages import POSE_FIELDS, WIRE_VERSION, DecodeError, Keys, PoseSample, decode_pose
from .recovery import OLD, RESTART, Lost, Recovery, SeqJudge
from .session import DEFAULT_ENDPOINT, open_session_retrying

MAGIC = b"SPREC\x00\x01\n"
FORMAT = "stringpose-recording"
FORMAT_VERSION = 1
_FRAME_HEAD = struct.Struct(">II")  # length of (type + body), crc32 of (type + body)
MAX_FRAME_BYTES = 16 * 1024 * 1024
T_HEADER, T_SAMPLE, T_DROPS, T_TRAILER = b"H", b"S", b"D", b"T"
T_RECOVERED, T_LOST = b"R", b"L"
_STOP = object()


class RecordingError(ValueError):
    """The file is not a stringpose recording, or is damaged beyond a torn last write."""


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
        self._write_raw(_FRAME_HEAD.pack(len(data), zlib.crc32(data)) + data)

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


class Recorder:
    """Subscribes to ``stringpose/<rig>/pose`` and writes every sample to ``path`` from a writer thread.

    rig, connect, mode, listen, config_file, session: as for PoseSubscriber (``session``: an open zenoh.Session,
        not closed here); ``subscribe=False``: no Zenoh at all, feed samples with :meth:`feed` yourself
    queue_size:        samples the writer may fall behind before new ones are dropped (and counted)
    flush_interval_s:  buffered data goes to the OS at least this often; fsync_interval_s: to the disk
    meta:              your own map, stored in the header (subject id, scan id, ...)
    recover:           fetch samples lost upstream from the core's pose history (R frames; see the module doc)
    """

    def __init__(
        self,
        path: str | Path,
        rig: str = "rig1",
        connect: Sequence[str] = (DEFAULT_ENDPOINT,),
        *,
        mode: str = "client",
        listen: Sequence[str] = (),
        config_file: str | None = None,
        session: Any = None,
        subscribe: bool = True,
        queue_size: int = 65536,
        flush_interval_s: float = 0.2,
        fsync_interval_s: float = 2.0,
        meta: dict[str, Any] | None = None,
        overwrite: bool = False,
        open_timeout_s: float = 10.0,
        recover: bool = True,
        recovery_timeout_s: float = 3.0,
    ) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size!r}")
        self.keys = Keys(rig)
        self.path = Path(path)
        self.queue_size = int(queue_size)
        self.flush_interval_s = float(flush_interval_s)
        self.fsync_interval_s = float(fsync_interval_s)
        self._q: queue.Queue = queue.Queue(maxsize=self.queue_size)
        self._lock = threading.Lock()
        self._received = 0
        self._dropped = 0
        self._written = 0
        self._write_errors = 0
        self._error: str | None = None
        self._closing = False
        self._closed = False
        self._summary: dict[str, Any] | None = None
        self._judge = SeqJudge()
        self._judge_lock = threading.Lock()
        self._recovery: Recovery | None = None
        self._lost_events: list[Lost] = []
        self._duplicates = 0
        header = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "wire_version": WIRE_VERSION,
            "rig": rig,
            "key": self.keys.pose,
            "created_t_ns": time.time_ns(),
            "created_mono_ns": time.monotonic_ns(),
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "queue_size": self.queue_size,
            "sample_frame": ["rx_t_ns", "rx_mono_ns", "payload"],
            "pose_fields": list(POSE_FIELDS),
            "meta": dict(meta or {}),
        }
        self._writer = RecordingWriter(self.path, header, overwrite=overwrite)
        self._thread = threading.Thread(target=self._run, name="pose-recorder", daemon=True)
        self._thread.start()
        self.session = None
        self._own_session = False
        self._sub = None
        if subscribe:
            try:
                if session is None:
                    session = open_session_retrying(mode, connect, listen, config_file, open_timeout_s)
                    self._own_session = True
                self.session = session
                if recover:
                    self._recovery = Recovery(session, self.keys.pose_history, self._on_recovered, self._on_lost,
                                              timeout_s=recovery_timeout_s)  # fmt: skip
                self._sub = session.declare_subscriber(self.keys.pose, self._on_zenoh)
            except Exception:
                self.close(reason="could not subscribe")
                raise

    # ------------------------------------------------------------------ producer side (Zenoh thread)
    def _on_zenoh(self, zsample: Any) -> None:
        payload = zsample.payload.to_bytes()
        rec = self._recovery
        if rec is None:
            self.feed(payload)
            return
        try:
            s = decode_pose(payload)
        except DecodeError:
            self.feed(payload)  # written as received; the reader counts it as a decode error
            return
        with self._judge_lock:
            last = self._judge.last_seq
            verdict = self._judge.judge(s.seq, s.t_ns, s.t_mono_ns)
        if verdict == OLD:  # older than what is written already: a sample recovery waits for, or a duplicate
            if not rec.late(payload, s):
                with self._lock:
                    self._duplicates += 1
            return
        if verdict == RESTART:
            rec.reset("core restarted")
        elif last is not None and s.seq > last + 1:
            rec.missing(last + 1, s.seq - 1)
        self.feed(payload)

    def _on_recovered(self, payload: bytes, sample: PoseSample) -> None:  # recovery thread
        self.feed(payload, recovered=True)

    def _on_lost(self, ev: Lost) -> None:  # recovery thread
        with self._lock:
            self._lost_events.append(ev)

    def wait_recovered(self, timeout_s: float = 5.0) -> bool:
        """Block until every gap seen so far is resolved (recovered, skipped or lost); False on timeout/no recovery."""
        return self._recovery.wait_idle(timeout_s) if self._recovery is not None else False

    def feed(
        self, payload: bytes, rx_t_ns: int | None = None, rx_mono_ns: int | None = None, recovered: bool = False
    ) -> bool:
        """Queue one sample payload (as received; ``recovered``: fetched after it was lost upstream, an R frame);
        never blocks. False when it was dropped (queue full/closed)."""
        if rx_t_ns is None:
            rx_t_ns = time.time_ns()
        if rx_mono_ns is None:
            rx_mono_ns = time.monotonic_ns()
        with self._lock:
            if self._closing:
                return False
            self._received += 1
            try:
                self._q.put_nowait((rx_t_ns, rx_mono_ns, bytes(payload), recovered))
            except queue.Full:
                self._dropped += 1
                return False
        return True

    # ------------------------------------------------------------------ writer thread
    def _write_sample(self, item: tuple[int, int, bytes]) -> None:
        """Write one sample (a subclass may override it, e.g. to test a slow disk)."""
        self._writer.write_sample(*item)

    def _run(self) -> None:
        w = self._writer
        last_flush = last_fsync = time.monotonic()
        reported_drops = 0
        reported_lost = 0
        stop = False
        while not stop:
            try:
                item = self._q.get(timeout=self.flush_interval_s)
            except queue.Empty:
                item = None
            batch = 0
            while item is not None:
                if item is _STOP:
                    stop = True
                    break
                try:
                    self._write_sample(item)
                    self._written += 1
                except Exception as exc:  # a full disk: count, remember, keep draining (never block the producer)
                    self._write_errors += 1
                    self._error = f"{type(exc).__name__}: {exc}"
                batch += 1
                if batch >= 1024:
                    break
                try:
                    item = self._q.get_nowait()
                except queue.Empty:
                    item = None
            dropped = self._dropped
            try:
                if dropped != reported_drops:
                    w.write_map(T_DROPS, {"dropped": dropped, "received": self._received, "written": self._written,
                                          "t_ns": time.time_ns()})
                    reported_drops = dropped
                while reported_lost < len(self._lost_events):
                    ev = self._lost_events[reported_lost]
                    w.write_map(T_LOST, {"first_seq": ev.first_seq, "last_seq": ev.last_seq, "count": ev.count,
                                         "reason": ev.reason, "t_ns": time.time_ns()})  # fmt: skip
                    reported_lost += 1
                now = time.monotonic()
                if now - last_flush >= self.flush_interval_s:
                    do_sync = now - last_fsync >= self.fsync_interval_s
                    w.flush(fsync=do_sync)
                    last_flush = now
                    if do_sync:
                        last_fsync = now
            except Exception as exc:
                self._write_errors += 1
                self._error = f"{type(exc).__name__}: {exc}"

    # ------------------------------------------------------------------ API
    @property
    def stats(self) -> dict[str, Any]:
        """received (by the callback, recovered ones included), written, dropped (queue full), queued, write_errors,
        error, bytes; recovered, skipped (ticks the core never published), lost (upstream, not recovered),
        duplicates."""
        r = self._recovery.stats if self._recovery is not None else {}
        with self._lock:
            return {
                "recovered": r.get("recovered", 0),
                "skipped": r.get("skipped", 0),
                "lost": r.get("lost", 0),
                "duplicates": self._duplicates + r.get("duplicates", 0),
                "received": self._received,
                "written": self._written,
                "dropped": self._dropped,
                "queued": self._q.qsize(),
                "write_errors": self._write_errors,
                "error": self._error,
                "bytes": self._writer.bytes,
                "path": str(self.path),
            }

    def close(self, reason: str = "closed") -> dict[str, Any]:
        """Stop subscribing, write what is queued, the trailer, fsync; returns the final stats (idempotent)."""
        if self._closed:
            return dict(self._summary or self.stats)
        if self._sub is not None:
            with contextlib.suppress(Exception):
                self._sub.undeclare()
        if self._recovery is not None:
            self._recovery.wait_idle(self._recovery.timeout_s + 1.0)  # gaps seen so far: recovered or counted lost
            self._recovery.close()
        with self._lock:
            self._closing = True
        self._q.put(_STOP)  # blocks only while the writer drains a full queue
        self._thread.join()
        st = self.stats
        trailer = {
            "received": st["received"],
            "written": st["written"],
            "dropped": st["dropped"],
            "write_errors": st["write_errors"],
            "error": st["error"],
            "queue_size": self.queue_size,
            "closed_t_ns": time.time_ns(),
            "reason": reason,
            "recovered": st["recovered"],
            "lost": st["lost"],
            "skipped": st["skipped"],
            "duplicates": st["duplicates"],
        }
        try:
            self._writer.write_map(T_TRAILER, trailer)
            self._writer.close()
        except Exception as exc:
            st["error"] = f"{type(exc).__name__}: {exc}"
        if self._own_session and self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
        self._closed = True
        st["bytes"] = self._writer.bytes
        self._summary = st
        return dict(st)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------------- reading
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
        self.truncated_bytes = 0
        self.decode_errors = 0
        with open(self.path, "rb") as f:
            if f.read(len(MAGIC)) != MAGIC:
                raise RecordingError(f"{self.path} is not a stringpose recording (bad magic bytes)")
            kind, body = next(self._frames(f), (None, b""))
            if kind != T_HEADER:
                raise RecordingError(f"{self.path}: the first frame is not a header (file cut before it?)")
            self.header = msgpack.unpackb(body, raw=False)
        if self.header.get("format") != FORMAT or self.header.get("version") != FORMAT_VERSION:
            raise RecordingError(
                f"{self.path}: format {self.header.get('format')!r} version {self.header.get('version')!r} "
                f"is not {FORMAT!r} version {FORMAT_VERSION}"
            )

    def _frames(self, f: BinaryIO) -> Iterator[tuple[bytes, bytes]]:
        size = os.fstat(f.fileno()).st_size
        head_n = _FRAME_HEAD.size
        while True:
            off = f.tell()
            head = f.read(head_n)
            if not head:
                return
            if len(head) < head_n:
                self.truncated_bytes = size - off
                return
            n, crc = _FRAME_HEAD.unpack(head)
            if n == 0 or n > MAX_FRAME_BYTES:
                if off + head_n + n > size or not f.read().strip(b"\0"):  # runs past the end, or only zeros follow
                    self.truncated_bytes = size - off
                    return
                raise RecordingError(f"{self.path}: frame at byte {off} claims {n} bytes; the file is damaged")
            data = f.read(n)
            if len(data) < n:
                self.truncated_bytes = size - off
                return
            if zlib.crc32(data) != crc:
                if f.tell() == size:  # a torn last write
                    self.truncated_bytes = size - off
                    return
                raise RecordingError(
                    f"{self.path}: frame at byte {off} fails its CRC and is not the last one; the file is damaged "
                    "(not just cut short by a crash)"
                )
            yield data[:1], data[1:]

    def __iter__(self) -> Iterator[RecordedSample]:
        return self.samples()

    def samples(self, valid_only: bool = False) -> Iterator[RecordedSample]:
        """Every sample (``valid_only``: only those the core marked valid), reading the file once."""
        self.drops = []
        self.lost = []
        self.decode_errors = 0
        self.truncated_bytes = 0
        self.trailer = None
        with open(self.path, "rb") as f:
            f.seek(len(MAGIC))
            for kind, body in self._frames(f):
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
                elif kind == T_DROPS:
                    self.drops.append(msgpack.unpackb(body, raw=False))
                elif kind == T_TRAILER:
                    self.trailer = msgpack.unpackb(body, raw=False)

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
        n = valid = gaps = missed = recovered = 0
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
        seqs.sort()
        duplicates = 0
        for a, b in zip(seqs, seqs[1:], strict=False):
            if b == a:
                duplicates += 1
            elif b > a + 1:
                gaps += 1
                missed += b - a - 1
        span_s = 0.0 if first is None or last is None else (last.sample.t_mono_ns - first.sample.t_mono_ns) / 1e9
        lat_ns.sort()

        def pct(q: float) -> float | None:
            return None if not lat_ns else lat_ns[min(len(lat_ns) - 1, int(q * (len(lat_ns) - 1) + 0.5))] / 1e3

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
            "latency_p50_us": pct(0.5),  # rx wall clock - t_ns: meaningful when recorded on the core's host
            "latency_p99_us": pct(0.99),
            "flags_seen": flags_seen,
            "complete": self.trailer is not None,
            "truncated_bytes": self.truncated_bytes,
            "decode_errors": self.decode_errors,
        }


def read_recording(path: str | Path) -> Recording:
    return Recording(path)
