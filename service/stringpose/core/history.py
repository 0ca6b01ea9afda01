"""The core's pose history: a bounded ring of the last N encoded samples, served by seq range on Zenoh.

Why. The core publishes every sample with congestion control DROP (a slow subscriber must never stall the 1 kHz
loop). When a link cannot take them -- the subscriber's process stalled, its socket full -- Zenoh drops them at
the core's transmit queue. A subscriber sees that as a gap in ``seq`` and asks for the missing range here
(``stringpose/<rig>/pose/history``); ``stringpose_client.recovery`` does that for PoseSubscriber and Recorder.

Hot path. ``record(seq, payload)`` is three list stores (no allocation): the payload is the ``bytes`` object the
tick already built for its put. Queries are answered on this module's own thread (the Zenoh callback only
enqueues), so a recovery never runs on a Zenoh thread nor in the loop's tick.

Query: payload msgpack map ``{"from": first_seq, "to": last_seq}`` (inclusive; at most ``MAX_RANGE`` seqs).
Replies: one per chunk of at most ``CHUNK`` seqs of the range, in order, each a msgpack map
``{"v": 1, "ok": True, "from": a, "to": b, "samples": [payload, ...], "skipped": [seq, ...], "first_retained": s0,
"last": sL, "capacity": N}`` -- ``samples``: the stored pose payloads of seqs a..b, in seq order, exactly as they
were published; ``skipped``: the seqs of a..b the core never published (ticks it skipped). A seq of a..b in
neither list is no longer kept (``seq < first_retained``) or not published yet (``seq > last``). Replies are sent
with congestion control BLOCK (this thread waits for room on a busy link; the loop never does). All chunks carry
the same key: ask with ``consolidation=zenoh.ConsolidationMode.NONE`` or Zenoh keeps only one. A malformed
request gets ``reply_err`` with ``{"ok": False, "error": ...}``.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from typing import Any

import msgpack
import zenoh

from stringpose_client.messages import ENCODING, decode_map, encode_map

log = logging.getLogger("stringpose.core.history")

CHUNK = 100  # seqs per reply (~35 kB: one Zenoh batch)
MAX_RANGE = 100_000  # seqs per query


class PoseHistory:
    """A ring of the last ``capacity`` published payloads by seq (loop thread writes, the server thread reads).

    Reads are lock-free: the window moves first, then a slot's seq is cleared, its payload replaced and its seq
    set; a reader takes a payload only when the slot's seq is the wanted one before and after reading it."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"pose history capacity must be >= 1 sample, got {capacity!r}")
        self.capacity = int(capacity)
        self._seq: list[int] = [-1] * self.capacity
        self._payload: list[bytes | None] = [None] * self.capacity
        self.last_seq = -1
        self.recorded = 0

    def record(self, seq: int, payload: bytes) -> None:
        """Keep ``payload`` (the bytes just published) as sample ``seq``. Loop thread; never raises."""
        i = seq % self.capacity
        self.last_seq = seq  # first: a reader sees the slot's old seq as out of the window from now on
        self._seq[i] = -1
        self._payload[i] = payload
        self._seq[i] = seq
        self.recorded += 1

    def first_retained(self) -> int:
        """The oldest seq that may still be in the ring (older ones were overwritten)."""
        return max(0, self.last_seq - self.capacity + 1)

    def lookup(self, first: int, last: int) -> tuple[list[bytes], list[int], int, int]:
        """For seqs ``first..last``: (payloads kept, in seq order; seqs never published -- ticks the core skipped;
        first_retained; last seq). A seq in neither list is no longer kept or not published yet.

        A slot holding an older seq (or none) than the wanted one means the wanted one was never recorded; the
        window bounds are read after the ring (``record`` moves them before it writes), so a seq overwritten
        meanwhile falls below first_retained and is not taken for a skipped tick."""
        out: list[bytes] = []
        maybe_skipped: list[int] = []
        cap = self.capacity
        seqs, pays = self._seq, self._payload
        for s in range(max(first, 0), last + 1):
            i = s % cap
            v = seqs[i]
            if v == s:
                p = pays[i]
                if p is not None and seqs[i] == s:
                    out.append(p)
                    continue
            elif v < s:
                maybe_skipped.append(s)
        last_seq = self.last_seq
        fr = max(0, last_seq - cap + 1)
        return out, [s for s in maybe_skipped if fr <= s <= last_seq], fr, last_seq

class HistoryServer:
    """The ``stringpose/<rig>/pose/history`` queryable, answered on its own thread from a PoseHistory."""

    def __init__(self, history: PoseHistory, key: str) -> None:
        self.history = history
        self.key = key
        self.queries = 0
        self.samples_sent = 0
        self.errors = 0
        self._q: queue.Queue = queue.Queue(maxsize=256)
        self._thread: threading.Thread | None = None
        self._queryable = None

    def declare(self, session: Any) -> Any:
        """Declare the queryable on ``session`` and start the thread; returns the queryable (to undeclare)."""
        self._thread = threading.Thread(target=self._run, name="core-pose-history", daemon=True)
        self._thread.start()
        self._queryable = session.declare_queryable(self.key, self._on_query)
        return self._queryable

    def _on_query(self, query: Any) -> None:  # Zenoh thread: enqueue only
        payload = query.payload
        try:
            self._q.put_nowait((query, None if payload is None else payload.to_bytes()))
        except queue.Full:
            self.errors += 1
            with contextlib.suppress(Exception):
                query.reply_err(encode_map({"ok": False, "error": "history server busy (256 queries queued); retry"}))

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            query, payload = item
            try:
                self._answer(query, payload)
            except Exception:
                self.errors += 1
                log.exception("pose history query failed")
            finally:
                with contextlib.suppress(Exception):
                    query.drop()  # finalize now: the querier's get() completes without waiting for its timeout
            del query, item

    def _answer(self, query: Any, payload: bytes | None) -> None:
        try:
            m = decode_map(payload or b"", "pose history query")
            first, last = int(m["from"]), int(m["to"])
        except Exception as exc:
            query.reply_err(encode_map({"ok": False, "error": f"pose history query needs {{'from': seq, 'to': seq}} "
                                        f"(msgpack map, v 1): {exc}"}))  # fmt: skip
            return
        if last < first or last - first + 1 > MAX_RANGE:
            query.reply_err(encode_map({"ok": False, "error": f"pose history range {first}..{last} is empty or "
                                        f"longer than {MAX_RANGE} seqs; ask for smaller ranges"}))  # fmt: skip
            return
        self.queries += 1
        h = self.history
        for a in range(first, last + 1, CHUNK):
            b = min(last, a + CHUNK - 1)
            samples, skipped, first_retained, last_seq = h.lookup(a, b)
            body = msgpack.packb({"v": 1, "ok": True, "from": a, "to": b, "samples": samples, "skipped": skipped,
                                  "first_retained": first_retained, "last": last_seq, "capacity": h.capacity},
                                 use_bin_type=True)  # fmt: skip
            # BLOCK: a reply waits for room on the link (this thread may wait; the loop never does)
            query.reply(self.key, body, encoding=ENCODING, congestion_control=zenoh.CongestionControl.BLOCK)
            self.samples_sent += len(samples)
            time.sleep(0)  # let the loop thread take the GIL between chunks

    def close(self) -> None:
        if self._queryable is not None:
            with contextlib.suppress(Exception):
                self._queryable.undeclare()
            self._queryable = None
        if self._thread is not None:
            with contextlib.suppress(queue.Full):
                self._q.put(None, timeout=1.0)
            self._thread.join(2.0)
            self._thread = None

    def counters(self) -> dict[str, int]:
        return {"history_queries": self.queries, "history_samples_sent": self.samples_sent,
                "history_errors": self.errors, "history_capacity": self.history.capacity}  # fmt: skip
