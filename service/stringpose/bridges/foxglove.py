"""The Foxglove bridge: the core's pose on Zenoh -> a Foxglove WebSocket server (``foxglove-sdk``) on loopback.

    core --(stringpose/<rig>/pose, /status)--> bridge --(ws://127.0.0.1:8765, foxglove.websocket.v1)--> Foxglove

Runs as its own process (``stringpose foxglove``). Channels under ``/stringpose/<rig>``
(``interop/foxglove_messages.py`` says what each holds): ``pose`` (PoseInFrame), ``tf`` (FrameTransforms ring ->
helmet), ``scene`` (SceneUpdate: ring, helmet, strings), ``sample`` (JSON quality of each forwarded sample, and
``stale`` events), ``status`` (the core's status, JSON). ``docs/foxglove/stringpose-layout.json`` is a layout that
shows them.

A browser does not need 1000 poses a second: samples are forwarded at most ``rate_hz`` times a second (default
100), except that a change of validity or flags is forwarded at once; strings are drawn ``scene_hz`` times a second.
Only valid samples become a pose or a transform, each stamped with the core's own wall clock; the scene's strings
turn red on an invalid sample and a ``stale`` JSON event is sent when no valid sample came for ``stale_after_ms``.
The scene uses the core's active geometry (asked from ``stringpose/<rig>/config`` at start and whenever the
sample's calibration changes), else ``geometry`` (a Geometry), else the designed one.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import foxglove
import numpy as np
from foxglove.channels import FrameTransformsChannel, PoseInFrameChannel, SceneUpdateChannel

from stringpose_client.messages import DecodeError, Keys, PoseSample, decode_map, decode_status
from stringpose_client.session import open_session_retrying
from stringpose_client.subscriber import PoseSubscriber
from stringpose_client.watchdog import StaleEvent

from ..interop import foxglove_messages as fx


class _Listener:
    """Re-sends the rig's fixed scene when a client subscribes to the scene channel (it came before they did)."""

    def __init__(self, wake: threading.Event) -> None:
        self._wake = wake

    def on_subscribe(self, client: Any, channel: Any) -> None:
        if str(getattr(channel, "topic", "")).endswith("/scene"):
            self._wake.set()


class FoxgloveBridge:
    def __init__(
        self,
        rig: str,
        core_connect: Sequence[str],
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        rate_hz: float = 100.0,
        scene_hz: float = 30.0,
        stale_after_ms: float = 100.0,
        geometry: Any = None,
        open_timeout_s: float = 10.0,
    ) -> None:
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"the Foxglove server listens on loopback only, not {host!r} (use an SSH tunnel)")
        if not rate_hz > 0 or not scene_hz > 0:
            raise ValueError("rate_hz and scene_hz must be > 0")
        self.rig = rig
        self.keys = Keys(rig)
        self.prefix = f"/stringpose/{rig}"
        self.min_gap_ns = int(1e9 / rate_hz)
        self.scene_gap_ns = int(1e9 / scene_hz)
        self.stats = {"received": 0, "forwarded": 0, "poses": 0, "scenes": 0, "statuses": 0, "stale": 0, "errors": 0}
        self.last_error = ""
        self._fallback = geometry
        self._geom = geometry
        self._geom_cal: str | None = None
        self._want_cal: str | None = None
        self._lock = threading.Lock()
        self._last_fwd_ns = 0
        self._last_scene_ns = 0
        self._last_kind: tuple[bool, int] | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._declared: list[Any] = []
        self._sub: PoseSubscriber | None = None
        self.server: Any = None
        self.session: Any = None
        self.ctx = foxglove.Context()
        self.pose_ch = PoseInFrameChannel(f"{self.prefix}/pose", context=self.ctx)
        self.tf_ch = FrameTransformsChannel(f"{self.prefix}/tf", context=self.ctx)
        self.scene_ch = SceneUpdateChannel(f"{self.prefix}/scene", context=self.ctx)
        self.sample_ch = foxglove.Channel(f"{self.prefix}/sample", schema=fx.SAMPLE_SCHEMA, context=self.ctx)
        self.status_ch = foxglove.Channel(f"{self.prefix}/status", schema=fx.STATUS_SCHEMA, context=self.ctx)
        try:
            self.session = open_session_retrying("client", core_connect, (), None, open_timeout_s)
            self.server = foxglove.start_server(name=f"stringpose {rig}", host=host, port=port, context=self.ctx,
                                                server_listener=_Listener(self._wake))  # fmt: skip
            self.port = self.server.port
            self._refresh_geometry(None)
            self._worker = threading.Thread(target=self._run, name="foxglove-scene", daemon=True)
            self._worker.start()
            self._declared.append(self.session.declare_subscriber(self.keys.status, self._on_status))
            self._sub = PoseSubscriber(rig, session=self.session, on_sample=self._on_sample,
                                       stale_after_ms=stale_after_ms, on_stale=self._on_stale)  # fmt: skip
        except Exception:
            self.close()
            raise

    # ------------------------------------------------------------------ geometry of the scene
    def _refresh_geometry(self, calibration: str | None) -> None:
        """Ask the core for its active geometry; keep the last one (or the fallback) if it does not answer."""
        from ..kinematics.geometry import Geometry

        try:
            for reply in self.session.get(self.keys.config, timeout=2.0):
                if reply.ok is None:
                    continue
                m = decode_map(reply.ok.payload.to_bytes(), "config")
                legs = m["geometry"]["legs"]
                g = Geometry(
                    np.array([leg["B_mm"] for leg in legs]),
                    np.array([leg["H_mm"] for leg in legs]),
                    np.array([leg["dL_mm"] for leg in legs]),
                    name=str(m["geometry"].get("name", "")),
                )
                with self._lock:
                    self._geom, self._geom_cal = g, str(m.get("calibration", calibration))
                return
        except Exception as exc:  # no answer, or not a config: the scene keeps the geometry it has
            self.last_error = f"geometry from the core: {exc!r}"
        with self._lock:
            if self._geom is None:
                if self._fallback is None:
                    from ..config import designed_geometry

                    self._fallback = designed_geometry()
                self._geom = self._fallback
            self._geom_cal = calibration

    def geometry(self) -> Any:
        with self._lock:
            return self._geom

    def _log_rig_scene(self) -> None:
        g = self.geometry()
        self.scene_ch.log(fx.rig_scene(g.base_mm, g.helmet_mm, time.time_ns()))
        self.stats["scenes"] += 1

    def _run(self) -> None:  # the scene thread: fixed scene on subscribe, every second, and on a new geometry
        next_ns = 0
        while not self._stop.is_set():
            self._wake.wait(0.2)
            woke = self._wake.is_set()
            self._wake.clear()
            try:
                want = self._want_cal
                if want is not None and want != self._geom_cal:
                    self._refresh_geometry(want)
                    woke = True
                now = time.monotonic_ns()
                if woke or now >= next_ns:
                    self._log_rig_scene()
                    next_ns = now + 1_000_000_000
            except Exception as exc:
                self.stats["errors"] += 1
                self.last_error = repr(exc)

    # ------------------------------------------------------------------ zenoh threads
    def _on_sample(self, s: PoseSample) -> None:
        st = self.stats
        st["received"] += 1
        self._want_cal = s.calibration
        kind = (s.valid, s.flags)
        now = time.monotonic_ns()
        if kind == self._last_kind and now - self._last_fwd_ns < self.min_gap_ns:
            return
        self._last_kind, self._last_fwd_ns = kind, now
        try:
            t = s.t_ns
            if s.valid:
                self.pose_ch.log(fx.pose_in_frame(s), log_time=t)
                self.tf_ch.log(fx.frame_transforms(s), log_time=t)
                st["poses"] += 1
            self.sample_ch.log(fx.sample_json(s), log_time=t)
            if now - self._last_scene_ns >= self.scene_gap_ns or not s.valid:
                self._last_scene_ns = now
                g = self.geometry()
                self.scene_ch.log(fx.strings_scene(g.base_mm, g.helmet_mm, s), log_time=t)
            st["forwarded"] += 1
        except Exception as exc:
            st["errors"] += 1
            self.last_error = repr(exc)

    def _on_stale(self, ev: StaleEvent) -> None:
        if ev.reason == "closed":
            return
        self.stats["stale"] += 1
        with contextlib.suppress(Exception):
            self.sample_ch.log({"stale": True, "reason": ev.reason, "age_ms": ev.age_ms, "valid": False})
        self._last_kind = None  # the next sample is forwarded at once

    def _on_status(self, zsample: Any) -> None:
        try:
            status = decode_status(zsample.payload.to_bytes())
        except DecodeError:
            self.stats["errors"] += 1
            return
        self.status_ch.log(asdict(status), log_time=int(status.t_ns))
        self.stats["statuses"] += 1

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        for d in self._declared:
            with contextlib.suppress(Exception):
                d.undeclare()
        self._declared = []
        if self.server is not None:
            with contextlib.suppress(Exception):
                self.server.stop()
            self.server = None
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None

    def __enter__(self) -> FoxgloveBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
