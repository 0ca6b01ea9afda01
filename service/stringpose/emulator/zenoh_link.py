"""The emulator's Zenoh side: command queryables and the ground-truth publisher.

* ``stringpose/<rig>/emulator/cmd/<verb>`` — one queryable on ``cmd/*``; the payload is a msgpack map (empty
  or absent = ``{}``), the reply a msgpack map ``{"v": 1, "ok": bool, "error"?: str, ...}``. Queries arrive
  on Zenoh's threads; each is handed to the emulator's asyncio loop (all state lives there) and the reply is
  sent when the loop has run it.
* ``stringpose/<rig>/emulator/truth`` — every tick, msgpack map (see ``Emulator.truth``), congestion
  control DROP so a slow subscriber can never hold up the emulator.

The session is opened with ``stringpose_client.session.open_session`` (multicast scouting off).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
from collections.abc import Sequence

import msgpack
import zenoh

from stringpose_client.messages import ENCODING, Keys
from stringpose_client.session import open_session

from .app import Emulator

COMMAND_TIMEOUT_S = 5.0


class ZenohLink:
    def __init__(self, emu: Emulator, *, mode: str, connect: Sequence[str], listen: Sequence[str],
                 config_file=None) -> None:
        self.emu = emu
        self.keys = Keys(emu.rig_id)
        self.session = open_session(mode, connect, listen, config_file)
        self._loop = emu.loop
        self.queries = 0
        self._pub = self.session.declare_publisher(
            self.keys.emulator_truth, encoding=zenoh.Encoding(ENCODING),
            congestion_control=zenoh.CongestionControl.DROP)
        self._qbl = self.session.declare_queryable(f"{self.keys.emulator_cmd}/*", self._on_query)
        emu.publish = self._pub.put

    def _on_query(self, query: zenoh.Query) -> None:
        self.queries += 1
        key = str(query.key_expr)
        verb = key.rsplit("/", 1)[-1]
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b""
            payload = msgpack.unpackb(raw, raw=False, strict_map_key=True) if raw else {}
        except Exception as exc:  # msgpack raises several types
            reply = {"ok": False, "error": f"{verb}: payload is not valid msgpack ({exc}); send a msgpack map"}
        else:
            if payload is None:
                payload = {}
            fut: concurrent.futures.Future = concurrent.futures.Future()

            def run() -> None:
                try:
                    fut.set_result(self.emu.handle_command(verb, payload))
                except Exception as exc:  # handle_command does not raise; belt and braces
                    fut.set_result({"ok": False, "error": f"{verb}: {type(exc).__name__}: {exc}"})

            try:
                self._loop.call_soon_threadsafe(run)  # type: ignore[union-attr]
                reply = fut.result(timeout=COMMAND_TIMEOUT_S)
            except (RuntimeError, concurrent.futures.TimeoutError) as exc:
                reply = {"ok": False, "error": f"{verb}: the emulator did not answer ({type(exc).__name__})"}
        with contextlib.suppress(Exception):  # the querier went away
            query.reply(key, msgpack.packb({"v": 1, **reply}, use_bin_type=True), encoding=zenoh.Encoding(ENCODING))

    def close(self) -> None:
        self.emu.publish = None
        for ent in (self._qbl, self._pub):
            with contextlib.suppress(Exception):  # already closed
                ent.undeclare()
        self.session.close()
