"""The control plane's Zenoh link to the core: a client session, status/pose subscriptions, liveliness, commands.

Everything the API knows about the rig comes through here, so the API can run on another machine.
Zenoh callbacks run on Zenoh's threads: they only decode and store (under a lock) and hand the rare events
(liveliness changes, status) to the asyncio loop with ``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack

from stringpose_client.messages import (
    WIRE_VERSION,
    DecodeError,
    Flags,
    Keys,
    PoseSample,
    Status,
    decode_pose,
    decode_status,
    encode_map,
)

from .errors import CoreRefused, CoreUnavailable

log = logging.getLogger("stringpose.api.link")

# A core command that timed out is sent again when it is idempotent (the same command twice leaves the core as once),
# at most COMMAND_RETRIES more times, COMMAND_RETRY_PAUSE_S apart: a loaded host (a starved core loop, a slow Zenoh
# thread) makes a command miss its timeout now and then, and a job should ride that out instead of failing. Refusals
# (ok false for a reason) are never retried, nor are commands whose effect depends on when they land (tare set).
COMMAND_RETRIES = 2
COMMAND_RETRY_PAUSE_S = 0.25
# who hears of a retry: the running job sets it (api/jobs.py) and says so in its messages; None outside a job
retry_listener: contextvars.ContextVar[Callable[[str], None] | None] = contextvars.ContextVar(
    "stringpose_command_retry_listener", default=None
)


def idempotent(verb: str, payload: dict[str, Any] | None) -> bool:
    """Whether sending this core command twice leaves the core as sending it once (so a timed-out one may be sent
    again): counters (a read); activate_calibration (the same id and geometry); homing enter / leave / clear /
    set_offsets (a state, not a step: enter again arms a fresh reset marker and returns it, which is the one in
    force; set_offsets again sets the same offsets, with the same marker checked again). Not tare set: the zero is
    the pose at the moment it lands."""
    m = payload or {}
    if verb in ("counters", "activate_calibration"):
        return True
    if verb == "homing":
        return m.get("action") in ("enter", "leave", "clear", "set_offsets")
    if verb == "tare":
        return m.get("action") == "clear"
    return False


def timed_out(exc: Exception) -> bool:
    """A command that got no answer in time, as opposed to one the core refused: no reply within the timeout, Zenoh's
    own timeout reply, or the core's loop that did not get to it in time (a starved loop)."""
    if isinstance(exc, CoreUnavailable):
        return "no answer from" in exc.message
    if isinstance(exc, CoreRefused):
        text = exc.message
        return text.endswith("answered with an error: Timeout") or "did not apply the command within" in text
    return False


def decode_reply(payload: bytes, what: str) -> dict[str, Any]:
    """A command reply (msgpack map, ``v`` optional) -> dict; DecodeError if it is not a map."""
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception as exc:
        raise DecodeError(f"{what}: reply is not msgpack ({exc})") from None
    if not isinstance(m, dict):
        raise DecodeError(f"{what}: reply is a {type(m).__name__}, expected a map")
    if m.get("v", WIRE_VERSION) != WIRE_VERSION:
        raise DecodeError(f"{what}: reply has wire version {m.get('v')!r}, this API reads v{WIRE_VERSION}")
    return m


# Flags that make a sample's raw lengths untrustworthy. FK_NOT_CONVERGED / OUT_OF_WORKSPACE / UNCALIBRATED do
# not: the designed geometry's FK may fail at a pose where the lengths are perfectly good (what calibration
# is for), so measurements for calibration and evaluation reject only these.
LENGTH_REJECT_FLAGS = int(
    Flags.NOT_HOMED | Flags.LENGTH_OUT_OF_RANGE | Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR | Flags.LENGTH_JUMP
)


@dataclass
class _Collector:
    n: int
    reject: int | None  # None: accept only valid samples; else: accept samples with none of these flags
    samples: list[PoseSample] = field(default_factory=list)
    invalid: int = 0
    last_flags: int = 0
    future: asyncio.Future | None = None


class CoreLink:
    """One Zenoh client session to the core of rig ``rig_id``.

    State (read from the loop thread): ``core_alive``, ``core_epoch`` (incremented every time the core's
    liveliness token appears), ``status`` / ``status_rx_mono``, ``pose`` / ``pose_rx_mono``.
    ``on_core_up`` callbacks (coroutines functions taking the epoch) run on the loop when the core appears;
    ``on_core_down`` callbacks (plain functions) when its token disappears.
    """

    def __init__(
        self,
        rig_id: str,
        connect: Sequence[str],
        *,
        mode: str = "client",
        config_file: str | None = None,
        command_timeout_s: float = 3.0,
    ) -> None:
        self.keys = Keys(rig_id)
        self.rig_id = rig_id
        self.connect = list(connect)
        self.mode = mode
        self.config_file = config_file
        self.command_timeout_s = command_timeout_s
        self.session = None
        self._subs: list[Any] = []
        self._lock = threading.Lock()
        self._collectors: list[_Collector] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self.core_alive = False
        self.core_epoch = 0
        self.core_changed = asyncio.Event()  # set (and replaced) on every liveliness change
        self.status: Status | None = None
        self.status_rx_mono: float | None = None
        self.status_count = 0
        self.pose: PoseSample | None = None
        self.pose_rx_mono: float | None = None
        self.pose_count = 0
        self.decode_errors = 0
        self.on_core_up: list[Callable[[int], Any]] = []
        self.on_core_down: list[Callable[[int], None]] = []
        self.commands_sent = 0
        self.command_failures = 0
        self.command_retries = 0  # idempotent core commands sent again after a timeout (core_command)
        self.open_error: str | None = None
        self.on_session: list[Callable[[Any], None]] = []  # called with the session once it is open
        self._retry_task: asyncio.Task | None = None
        self.connected = asyncio.Event()

    # ------------------------------------------------------------ lifecycle
    async def open(self) -> None:
        """Open the session; if the core's endpoint does not answer yet (a client needs a peer to connect to),
        keep retrying in the background, so the API starts whether or not the core is up."""
        self._loop = asyncio.get_running_loop()
        self.core_changed = asyncio.Event()
        self.connected = asyncio.Event()
        if not await self._try_open():
            self._retry_task = asyncio.get_running_loop().create_task(self._retry_open())

    async def _try_open(self) -> bool:
        from stringpose_client.session import open_session

        try:
            session = await asyncio.to_thread(open_session, self.mode, self.connect, (), self.config_file)
        except Exception as exc:  # zenoh.ZError: nothing listens there yet
            self.open_error = f"{type(exc).__name__}: {exc}"
            return False
        self.session, self.open_error = session, None
        self._subs.append(session.declare_subscriber(self.keys.status, self._on_status))
        self._subs.append(session.declare_subscriber(self.keys.pose, self._on_pose))
        self._subs.append(session.liveliness().declare_subscriber(self.keys.alive, self._on_alive, history=True))
        self.connected.set()
        for cb in list(self.on_session):
            cb(session)
        return True

    async def _retry_open(self) -> None:
        delay = 0.2
        while self.session is None:
            await asyncio.sleep(delay)
            if await self._try_open():
                log.info("connected to Zenoh at %s", ", ".join(self.connect))
                return
            delay = min(2.0, delay * 1.5)

    async def close(self) -> None:
        if self._retry_task is not None:
            self._retry_task.cancel()
            await asyncio.gather(self._retry_task, return_exceptions=True)
        with self._lock:
            for c in self._collectors:
                if c.future is not None and not c.future.done():
                    self._loop.call_soon_threadsafe(_cancel_future, c.future)
            self._collectors.clear()
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs.clear()
        if self.session is not None:
            s, self.session = self.session, None
            await asyncio.to_thread(s.close)

    # ------------------------------------------------------------ zenoh callbacks (zenoh threads)
    def _on_status(self, sample: Any) -> None:
        try:
            st = decode_status(sample.payload.to_bytes())
        except DecodeError:
            self.decode_errors += 1
            return
        now = time.monotonic()
        with self._lock:
            self.status, self.status_rx_mono = st, now
            self.status_count += 1

    def _on_pose(self, sample: Any) -> None:
        try:
            p = decode_pose(sample.payload.to_bytes())
        except DecodeError:
            self.decode_errors += 1
            return
        now = time.monotonic()
        done: list[_Collector] = []
        with self._lock:
            self.pose, self.pose_rx_mono = p, now
            self.pose_count += 1
            for c in self._collectors:
                if (not p.valid) if c.reject is None else (p.flags & c.reject):
                    c.invalid += 1
                    c.last_flags = p.flags
                    continue
                c.samples.append(p)
                if len(c.samples) >= c.n:
                    done.append(c)
            for c in done:
                self._collectors.remove(c)
        for c in done:
            if c.future is not None and self._loop is not None:
                self._loop.call_soon_threadsafe(_resolve_future, c.future, c.samples)

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        alive = sample.kind == zenoh.SampleKind.PUT
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._alive_changed, alive)

    # ------------------------------------------------------------ loop thread
    def _alive_changed(self, alive: bool) -> None:
        if alive == self.core_alive:
            return
        self.core_alive = alive
        if alive:
            self.core_epoch += 1
            log.info("core of rig %s is up (epoch %d)", self.rig_id, self.core_epoch)
            for cb in list(self.on_core_up):
                r = cb(self.core_epoch)
                if asyncio.iscoroutine(r):
                    asyncio.get_running_loop().create_task(r)
        else:
            log.warning("core of rig %s went away (liveliness token deleted)", self.rig_id)
            with self._lock:
                self.status = None
            for cb in list(self.on_core_down):
                with contextlib.suppress(Exception):
                    cb(self.core_epoch)
        ev, self.core_changed = self.core_changed, asyncio.Event()
        ev.set()

    # ------------------------------------------------------------ queries
    def _get_blocking(self, key: str, payload: bytes, timeout_s: float) -> list[tuple[bool, bytes]]:
        if self.session is None:
            raise CoreUnavailable(
                f"the API is not connected to Zenoh at {', '.join(self.connect)} ({self.open_error or 'starting'}); "
                "is the core running there?"
            )
        out = []
        for reply in self.session.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                out.append((True, reply.ok.payload.to_bytes()))
            else:
                out.append((False, reply.err.payload.to_bytes()))
        return out

    async def query(self, key: str, payload: dict[str, Any] | None = None, timeout_s: float | None = None) -> dict:
        """Send a command (msgpack map) to a queryable and return its reply map.

        Raises CoreUnavailable when nobody answers in time, CoreRefused when the reply says ok = false
        (or is an error reply / not a map).
        """
        timeout_s = self.command_timeout_s if timeout_s is None else timeout_s
        self.commands_sent += 1
        replies = await asyncio.to_thread(self._get_blocking, key, encode_map(payload or {}), timeout_s)
        if not replies:
            self.command_failures += 1
            raise CoreUnavailable(
                f"no answer from {key} within {timeout_s:g} s; is the process that serves it running and "
                f"connected to Zenoh at {', '.join(self.connect)}?",
                key=key,
            )
        ok, data = replies[0]
        if not ok:
            self.command_failures += 1
            raise CoreRefused(f"{key} answered with an error: {data[:300].decode(errors='replace')}", key=key)
        try:
            m = decode_reply(data, key)
        except DecodeError as exc:
            self.command_failures += 1
            raise CoreRefused(str(exc), key=key) from None
        if not m.get("ok", False):
            self.command_failures += 1
            raise CoreRefused(f"{key} refused: {m.get('error') or 'no reason given'}", key=key, reply=_jsonable(m))
        return m

    async def core_command(self, verb: str, payload: dict[str, Any] | None = None, timeout_s: float | None = None):
        """A core command (``query`` on ``cmd/<verb>``); an idempotent one that timed out is sent again, at most
        ``COMMAND_RETRIES`` times (the running job hears of each retry: ``retry_listener``); the last failure raises,
        its message saying how many attempts were made."""
        key = f"{self.keys.cmd}/{verb}"
        attempts = 1 + (COMMAND_RETRIES if idempotent(verb, payload) else 0)
        for attempt in range(1, attempts + 1):
            try:
                return await self.query(key, payload, timeout_s)
            except (CoreUnavailable, CoreRefused) as exc:
                if attempt >= attempts or not timed_out(exc):
                    if attempt > 1:
                        exc.message = f"{exc.message} (after {attempt} attempts: the core timed out each time)"
                        exc.args = (exc.message,)
                    raise
                self.command_retries += 1
                note = (f"core command {verb} timed out ({exc.message}); sending it again "
                        f"(attempt {attempt + 1} of {attempts}; it is idempotent)")  # fmt: skip
                log.warning("%s", note)
                listener = retry_listener.get()
                if listener is not None:
                    with contextlib.suppress(Exception):
                        listener(note)
                await asyncio.sleep(COMMAND_RETRY_PAUSE_S)
        raise AssertionError("unreachable")  # the loop returns or raises

    # ------------------------------------------------------------ samples
    async def collect(self, n: int, timeout_s: float, reject_flags: int | None = None) -> list[PoseSample]:
        """The next ``n`` pose samples that arrive from now on: valid ones, or (``reject_flags`` given) those
        with none of those flags (e.g. LENGTH_REJECT_FLAGS for raw lengths).

        Raises TimeoutError (message says how many came, how many were rejected and their flags).
        """
        c = _Collector(n=n, reject=reject_flags, future=asyncio.get_running_loop().create_future())
        with self._lock:
            self._collectors.append(c)
        try:
            return await asyncio.wait_for(c.future, timeout_s)
        except TimeoutError:
            what = "valid pose samples" if reject_flags is None else "samples with trustworthy lengths"
            raise TimeoutError(
                f"got {len(c.samples)} of {n} {what} in {timeout_s:g} s ({c.invalid} rejected, "
                f"last flags {Flags(c.last_flags)!r})"
            ) from None
        finally:
            with self._lock:
                if c in self._collectors:
                    self._collectors.remove(c)

    def snapshot(self) -> dict[str, Any]:
        now = time.monotonic()
        with self._lock:
            return {
                "core_alive": self.core_alive,
                "core_epoch": self.core_epoch,
                "status": self.status,
                "status_age_s": None if self.status_rx_mono is None else now - self.status_rx_mono,
                "pose": self.pose,
                "pose_age_s": None if self.pose_rx_mono is None else now - self.pose_rx_mono,
                "pose_count": self.pose_count,
                "status_count": self.status_count,
                "zenoh_connected": self.session is not None,
                "zenoh_error": self.open_error,
            }


def _resolve_future(fut: asyncio.Future, value: Any) -> None:
    if not fut.done():
        fut.set_result(value)


def _cancel_future(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.cancel()


def _jsonable(m: Any) -> Any:
    if isinstance(m, dict):
        return {str(k): _jsonable(v) for k, v in m.items()}
    if isinstance(m, (list, tuple)):
        return [_jsonable(v) for v in m]
    if isinstance(m, bytes):
        return m.hex()
    return m
