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

The file format (frames with CRCs after a header, append-only: a crash loses at most the frame being written) is in
``recording_format.py``; the reader, :class:`Recording`, in ``recording.py`` (both names are importable from here).

Drops. The Zenoh callback only puts (payload, rx times) into a bounded queue; a writer thread does the I/O.
When the writer falls behind by ``queue_size`` samples, new samples are dropped and counted -- never silently:
the count is in :attr:`Recorder.stats`, in D frames as it grows and in the trailer.

Samples missing upstream (the core publishes with congestion control DROP, so Zenoh drops samples at the core
when this process or its link stalls) show as gaps in ``seq``. With ``recover`` (the default) each gap is fetched
from the core's pose history (see ``recovery.py``) and written as an R frame, so the file holds every published
seq once (S or R); ticks the core never published are counted as ``skipped``; what could not be recovered is
``lost``, in L frames and the trailer. :meth:`Recording.summary` counts gaps over the seqs of S and R frames.

Sync. The recorder also subscribes to ``stringpose/<rig>/sync/in`` (the edges of the scanner's TTL on a board
input, when the core watches one) and ``stringpose/<rig>/sync/out`` (the core's writes of the sync code), and
writes each as an E or W frame; a few dozen a second, kept in their own list so the pose queue never holds them
up.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgpack

from .messages import DecodeError, Keys, PoseSample, decode_pose
from .recording import COLUMNS, RecordedSample, Recording, read_recording
from .recording_format import (
    FORMAT,
    FORMAT_VERSION,
    MAGIC,
    MAX_FRAME_BYTES,
    T_DROPS,
    T_LOST,
    T_SYNC_IN,
    T_SYNC_OUT,
    T_TRAILER,
    RecordingError,
    RecordingWriter,
    header_map,
    trailer_map,
)
from .recovery import OLD, RESTART, Lost, Recovery, SeqJudge
from .session import DEFAULT_ENDPOINT, open_session_retrying

__all__ = [  # the live Recorder; the reader and the format's main names too, as before the split
    "COLUMNS", "FORMAT", "FORMAT_VERSION", "MAGIC", "MAX_FRAME_BYTES", "RecordedSample", "Recorder", "Recording",
    "RecordingError", "RecordingWriter", "read_recording",
]  # fmt: skip

_STOP = object()


class _Bookkeeping:
    """What the writer thread has put in the file besides samples: D frames as the drops grow, an L frame for each
    loss upstream; and when it last flushed (every ``flush_interval_s``) and fsynced (every ``fsync_interval_s``)."""

    def __init__(self, flush_interval_s: float, fsync_interval_s: float) -> None:
        self.flush_interval_s, self.fsync_interval_s = flush_interval_s, fsync_interval_s
        self.reported_drops = 0
        self.reported_lost = 0
        self.last_flush = self.last_fsync = time.monotonic()

    def after_pass(self, w: RecordingWriter, dropped: int, received: int, written: int, lost: list[Lost]) -> None:
        """After one pass of the writer: the drops and losses not yet in the file, then the flush when due."""
        if dropped != self.reported_drops:
            w.write_map(T_DROPS, {"dropped": dropped, "received": received, "written": written, "t_ns": time.time_ns()})
            self.reported_drops = dropped
        while self.reported_lost < len(lost):
            ev = lost[self.reported_lost]
            w.write_map(T_LOST, {"first_seq": ev.first_seq, "last_seq": ev.last_seq, "count": ev.count,
                                 "reason": ev.reason, "t_ns": time.time_ns()})  # fmt: skip
            self.reported_lost += 1
        now = time.monotonic()
        if now - self.last_flush >= self.flush_interval_s:
            do_sync = now - self.last_fsync >= self.fsync_interval_s
            w.flush(fsync=do_sync)
            self.last_flush = now
            if do_sync:
                self.last_fsync = now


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
        self._init_state()
        header = header_map(rig, self.keys.pose, self.queue_size, meta)
        self._writer = RecordingWriter(self.path, header, overwrite=overwrite)
        self._thread = threading.Thread(target=self._run, name="pose-recorder", daemon=True)
        self._thread.start()
        self.session = None
        self._own_session = False
        self._sub = None
        self._edge_sub = None
        self._write_sub = None
        if subscribe:
            self._subscribe(session, mode, connect, listen, config_file, open_timeout_s, recover, recovery_timeout_s)

    def _init_state(self) -> None:
        """The queue, the counters and the sequence judge, before the writer thread starts."""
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
        self._edges: list[tuple[bytes, int, int, bytes]] = []  # sync frames waiting for the writer (under _lock)
        self._edges_written = {T_SYNC_IN: 0, T_SYNC_OUT: 0}

    def _subscribe(
        self,
        session: Any,
        mode: str,
        connect: Sequence[str],
        listen: Sequence[str],
        config_file: str | None,
        open_timeout_s: float,
        recover: bool,
        recovery_timeout_s: float,
    ) -> None:
        """Open (or take) the session, start the recovery and subscribe; on failure close the recorder and raise."""
        try:
            if session is None:
                session = open_session_retrying(mode, connect, listen, config_file, open_timeout_s)
                self._own_session = True
            self.session = session
            if recover:
                self._recovery = Recovery(session, self.keys.pose_history, self._on_recovered, self._on_lost,
                                          timeout_s=recovery_timeout_s)  # fmt: skip
            self._sub = session.declare_subscriber(self.keys.pose, self._on_zenoh)
            self._edge_sub = session.declare_subscriber(self.keys.sync_in, self._on_sync_in)
            self._write_sub = session.declare_subscriber(self.keys.sync_out, self._on_sync_out)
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

    def _on_sync_in(self, zsample: Any) -> None:
        self.feed_sync_in(zsample.payload.to_bytes())

    def _on_sync_out(self, zsample: Any) -> None:
        self.feed_sync_in(zsample.payload.to_bytes(), kind=T_SYNC_OUT)

    def feed_sync_in(
        self, payload: bytes, rx_t_ns: int | None = None, rx_mono_ns: int | None = None, kind: bytes = T_SYNC_IN
    ) -> bool:
        """Queue one sync payload (as received: a sync-in edge, or with ``kind`` T_SYNC_OUT a sync-out write) for
        its frame; False once the recorder is closing."""
        item = (kind, time.time_ns() if rx_t_ns is None else rx_t_ns,
                time.monotonic_ns() if rx_mono_ns is None else rx_mono_ns, bytes(payload))  # fmt: skip
        with self._lock:
            if self._closing:
                return False
            self._edges.append(item)
        return True

    def _write_edges(self) -> None:
        with self._lock:
            edges, self._edges = self._edges, []
        for kind, *body in edges:
            self._writer.write_frame(kind, msgpack.packb(body, use_bin_type=True))
            self._edges_written[kind] += 1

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
        book = _Bookkeeping(self.flush_interval_s, self.fsync_interval_s)
        stop = False
        while not stop:
            stop = self._drain()
            dropped = self._dropped
            try:
                self._write_edges()
                book.after_pass(self._writer, dropped, self._received, self._written, self._lost_events)
            except Exception as exc:
                self._note_error(exc)

    def _drain(self) -> bool:
        """Write what is queued, up to 1024 samples (waiting up to ``flush_interval_s`` for the first); True at the
        stop mark. A write that fails (a full disk) is counted and remembered, and draining goes on: the producer
        never blocks."""
        try:
            item = self._q.get(timeout=self.flush_interval_s)
        except queue.Empty:
            return False
        batch = 0
        while item is not _STOP:
            try:
                self._write_sample(item)
                self._written += 1
            except Exception as exc:
                self._note_error(exc)
            batch += 1
            if batch >= 1024:
                return False
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                return False
        return True

    def _note_error(self, exc: BaseException) -> None:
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
                "sync_in_edges": self._edges_written[T_SYNC_IN],
                "sync_out_writes": self._edges_written[T_SYNC_OUT],
            }

    def close(self, reason: str = "closed") -> dict[str, Any]:
        """Stop subscribing, write what is queued, the trailer, fsync; returns the final stats (idempotent)."""
        if self._closed:
            return dict(self._summary or self.stats)
        for sub in (self._sub, self._edge_sub, self._write_sub):
            if sub is not None:
                with contextlib.suppress(Exception):
                    sub.undeclare()
        if self._recovery is not None:
            self._recovery.wait_idle(self._recovery.timeout_s + 1.0)  # gaps seen so far: recovered or counted lost
            self._recovery.close()
        with self._lock:
            self._closing = True
        self._q.put(_STOP)  # blocks only while the writer drains a full queue
        self._thread.join()
        try:
            self._write_edges()  # any that came after the writer's last pass
        except Exception as exc:
            self._note_error(exc)
        st = self.stats
        trailer = trailer_map(st, self.queue_size, reason)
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
