"""The core's Zenoh side: its declarations, the queryables, and the command worker.

Declared on the core's session (rig ``R``, keys from ``stringpose_client.messages.Keys``): the publishers
``stringpose/R/pose`` (REAL_TIME, express, congestion control DROP: a stalled subscriber never stalls the loop),
``/status`` and ``/counts``; the liveliness token ``/alive``; the queryables ``/pose/latest`` (the last sample's
bytes), ``/pose/history`` (core/history.py, on its own thread), ``/config`` and ``/cmd/<verb>``.

Commands arrive on Zenoh threads and are queued; the command worker (its own thread) decodes and validates them
(including building a new calibration's FK, one step per tick on the loop), then hands a closure to the loop
(``on_loop``: the core applies it between two ticks, core/runtime.py) and replies ``{"ok": true, ...}`` or
``{"ok": false, "error": ...}``: a refused command changes nothing.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
from collections.abc import Callable
from typing import Any

from stringpose_client.messages import ENCODING, Keys, Status, encode_map, encode_status

from ..kinematics.geometry import Geometry
from .acquisition import Acquisition, ActiveCalibration
from .board_link import BoardLink
from .commands import (
    CommandError,
    activate_calibration_steps,
    apply_calibration,
    apply_tare,
    counts_state,
    decode_command,
    homing_state,
    parse_counters,
    parse_homing,
    parse_tare,
)
from .history import HistoryServer
from .homing_state import Homing
from .telemetry import Telemetry

log = logging.getLogger("stringpose.core")

VERBS = ("activate_calibration", "homing", "tare", "counters")


class ZenohSide:
    """Everything the core declares on Zenoh, and the command worker.

    ``on_loop(fn, board=False)``: run ``fn`` on the core's loop between two ticks -> its result (core/runtime.py)."""

    def __init__(self, session: Any, keys: Keys, opt: Any, acq: Acquisition, designed: Geometry, link: BoardLink,
                 homing: Homing, telemetry: Telemetry, history_server: HistoryServer | None,
                 on_loop: Callable[..., Any]) -> None:
        self.session = session
        self.keys = keys
        self.opt = opt
        self.acq = acq
        self.designed = designed
        self.link = link
        self.homing = homing
        self.telemetry = telemetry
        self.history_server = history_server
        self.on_loop = on_loop
        self._cmd_queue: queue.Queue = queue.Queue()
        self._declared: list[Any] = []

    # ------------------------------------------------------------------ declarations
    def declare(self) -> None:
        import zenoh

        s = self.session
        k = self.keys
        self.pose_pub = s.declare_publisher(
            k.pose,
            encoding=ENCODING,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self.status_pub = s.declare_publisher(k.status, encoding=ENCODING)
        self.counts_pub = s.declare_publisher(
            k.counts, encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP, express=True
        )
        self._declared += [self.pose_pub, self.status_pub, self.counts_pub]
        self._declared.append(s.declare_queryable(k.pose_latest, self._on_pose_latest))
        if self.history_server is not None:
            self.history_server.declare(s)
        self._declared.append(s.declare_queryable(k.config, self._on_config))
        for verb in VERBS:
            key = f"{k.cmd}/{verb}"
            self._declared.append(s.declare_queryable(key, self._make_cmd_callback(verb, key)))
        self.token = s.liveliness().declare_token(k.alive)

    def declare_sync_in(self):
        """The sync-in edges' publisher (core/sync_in.py) -> its put. Reliable, never blocking the tick: an edge
        dropped under congestion is a gap in the edges' count."""
        import zenoh

        pub = self.session.declare_publisher(
            self.keys.sync_in, encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP
        )
        self._declared.append(pub)
        return pub.put

    def declare_sync_out(self):
        """The sync-out writes' publisher (core/sync_out.py) -> its put; as declare_sync_in."""
        import zenoh

        pub = self.session.declare_publisher(
            self.keys.sync_out, encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP
        )
        self._declared.append(pub)
        return pub.put

    def undeclare(self) -> None:
        with contextlib.suppress(Exception):
            self.token.undeclare()
        if self.history_server is not None:
            self.history_server.close()
        for d in reversed(self._declared):
            with contextlib.suppress(Exception):
                d.undeclare()
        self._declared.clear()

    def start_worker(self) -> None:
        threading.Thread(target=self._command_worker, name="core-commands", daemon=True).start()

    def stop_worker(self) -> None:
        self._cmd_queue.put(None)

    # ------------------------------------------------------------------ publishing (loop thread, slack time)
    def publish_counts(self) -> None:
        last = self.acq.last
        st = counts_state(self.acq)
        st["flags"] = last.flags
        with contextlib.suppress(Exception):
            self.counts_pub.put(encode_map(st))

    def publish_status(self, status: Status) -> None:
        try:
            self.status_pub.put(encode_status(status))
        except Exception:
            log.exception("status publish failed")

    # ------------------------------------------------------------------ queryables (zenoh threads)
    def _on_pose_latest(self, query: Any) -> None:
        payload = self.acq.last.payload
        try:
            if payload:
                query.reply(self.keys.pose_latest, payload, encoding=ENCODING)
            else:
                query.reply_err(encode_map({"ok": False, "error": "no sample published yet; the core is starting"}))
        except Exception:
            log.exception("pose/latest query failed")

    def config_dict(self) -> dict[str, Any]:
        acq = self.acq
        cal = acq.calibration
        return {
            "ok": True,
            "rig": self.opt.rig,
            "rate_hz": self.opt.rate_hz,
            "calibration": cal.id,
            "uncalibrated": cal.uncalibrated,
            "geometry": cal.geometry.to_dict(),
            "limits": {
                "counts_per_mm": acq.limits.counts_per_mm,
                "min_length_mm": acq.limits.min_length_mm,
                "max_length_mm": acq.limits.max_length_mm,
                "max_length_rate_mm_s": acq.limits.max_length_rate_mm_s,
                "range_mm": self.opt.range_mm,
            },
            **homing_state(acq),
            "tared": acq.tare is not None,
            "tare_pose": None if acq.tare is None else list(acq.tare.pose),
            "board_link": self.link.state,
            "board_info": self.link.info,
            "publish_counts": self.opt.publish_counts,
            "settings": self.opt.config_snapshot,
            "pid": os.getpid(),
        }

    def _on_config(self, query: Any) -> None:
        try:
            query.reply(self.keys.config, encode_map(self.config_dict()), encoding=ENCODING)
        except Exception as exc:  # never let a query take a zenoh thread down
            log.exception("config query failed")
            with contextlib.suppress(Exception):
                query.reply_err(encode_map({"ok": False, "error": f"config: {exc}"}))

    def _make_cmd_callback(self, verb: str, key: str) -> Callable[[Any], None]:
        def cb(query: Any) -> None:
            payload = query.payload
            self._cmd_queue.put((verb, key, query, None if payload is None else payload.to_bytes()))

        return cb

    # ------------------------------------------------------------------ the command worker (its own thread)
    def _command_worker(self) -> None:
        while True:
            item = self._cmd_queue.get()
            if item is None:
                return
            verb, key, query, payload = item
            try:
                reply = self._handle_command(verb, payload)
            except CommandError as exc:
                reply = {"ok": False, "error": str(exc)}
            except Exception as exc:
                log.exception("command %s failed", verb)
                reply = {"ok": False, "error": f"{verb}: internal error {type(exc).__name__}: {exc}"}
            self._count(verb, reply)
            try:
                query.reply(key, encode_map(reply), encoding=ENCODING)
            except Exception:
                log.exception("could not reply to %s", verb)
            finally:
                with contextlib.suppress(Exception):
                    query.drop()  # finalize now: the querier's get() completes without waiting for its timeout
            del query, item

    def _count(self, verb: str, reply: dict[str, Any]) -> None:
        if reply.get("ok"):
            self.telemetry.commands_ok += 1
            if verb == "counters":
                log.debug("command counters: ok")
            else:
                log.info("command %s: ok %s", verb, {k: v for k, v in reply.items() if k != "ok"})
        else:
            self.telemetry.commands_refused += 1
            log.warning("command %s refused: %s", verb, reply.get("error"))

    def _handle_command(self, verb: str, payload: bytes | None) -> dict[str, Any]:
        m = decode_command(payload, verb)
        acq = self.acq
        lim = acq.limits
        if verb == "activate_calibration":
            designed = self.designed

            def steps():  # runs in the loop thread, one step per tick (no GIL contention with the ticks)
                req = yield from activate_calibration_steps(m, designed, lim.min_length_mm, lim.max_length_mm)
                prepared = ActiveCalibration.from_geometry(req.id, req.geometry, req.uncalibrated)
                yield
                return apply_calibration(acq, req, prepared)

            return self.on_loop(steps)
        if verb == "homing":
            req = parse_homing(m, acq.n_strings)
            return self.on_loop(lambda: self.homing.command(req), board=req.action in ("enter", "set_offsets"))
        if verb == "tare":
            action = parse_tare(m)
            return self.on_loop(lambda: apply_tare(acq, action))
        if verb == "counters":
            latches = parse_counters(m)
            return self.on_loop(lambda: self.counters_reply(latches), board=latches)
        raise CommandError(f"unknown command {verb!r}")

    def counters_reply(self, latches: bool) -> Any:
        """The ``counters`` reply (loop thread) -> the reply, or with latches a coroutine function that reads them."""
        acq, link, tel = self.acq, self.link, self.telemetry
        base = {
            "ok": True,
            "counters": acq.counters.as_dict(),
            "loop": tel.loop_counters(),
            "board": tel.board_counters(),
            "board_link": link.state,
            "board_info": link.info,
            "calibration": acq.calibration.id,
            "tared": acq.tare is not None,
            "length_jump_latched": acq.jump_latched,
            "homing_lost_reason": link.homing_lost_reason,
            "reset_sentinel": link.board.reset_sentinel_marker,
            **counts_state(acq),
        }
        base.update(self.homing.index_state())
        if latches and base["index_source"] == "live":
            base["latches_error"] = (
                "the board has no index-latch extension (a stock board): index pulses come from the live I bit, "
                "see index_watch"
            )
            return base
        if not latches:
            return base

        async def with_latches() -> dict[str, Any]:
            return {**base, **(await self.homing.read_latches())}

        return with_latches
