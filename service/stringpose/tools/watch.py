"""``stringpose watch``: a live terminal view of a rig's poses, sample rate, loop lateness and flags.

    stringpose watch [--rig rig1] [--zenoh-connect tcp/127.0.0.1:7447] [--plain] [--interval 1] [--duration S]

A full-screen table when the output is a terminal; ``--plain`` (or output to a pipe, a log, docker) prints one
line per ``--interval`` instead. The view is a Zenoh client like any other: it subscribes to
``stringpose/<rig>/pose`` and ``/status`` and watches the core's liveliness token; it changes nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import threading
import time
from collections import deque
from typing import Any

from stringpose_client.messages import DecodeError, Keys, PoseSample, Status, decode_status
from stringpose_client.subscriber import PoseSubscriber

from .common import (
    CliError,
    add_config_arg,
    add_zenoh_args,
    core_alive,
    fmt_flags,
    load_settings,
    open_zenoh,
    percentile,
    rig_of,
    run_main,
    zenoh_endpoints,
)


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Live view of a rig: the latest pose (mm, deg), whether it is valid and why not (flags), the sample rate "
        "this viewer receives, the transport latency, and the core's loop rate, lateness and missed ticks. "
        "Press Ctrl-C to stop."
    )
    add_config_arg(p)
    add_zenoh_args(p)
    p.add_argument("--plain", action="store_true", help="one line per --interval (for logs, pipes, docker)")
    p.add_argument("--interval", type=float, default=1.0, help="seconds between lines in --plain mode (1)")
    p.add_argument("--duration", type=float, help="stop by itself after this many seconds")
    p.add_argument("--wait", type=float, default=10.0, help="give up if no sample arrives within this long (10 s)")
    p.add_argument("--stale-ms", type=float, default=100.0, help="show STALE after this long without a valid sample")


class Watcher:
    """Subscribes to a rig's poses and status on an open session and keeps what the view shows."""

    def __init__(self, session: Any, rig: str, stale_after_ms: float = 100.0) -> None:
        self.rig = rig
        self.keys = Keys(rig)
        self._lat_us: deque[float] = deque(maxlen=4000)
        self._rate_pts: deque[tuple[float, int]] = deque([(time.monotonic(), 0)])
        self.status: Status | None = None
        self.status_rx = 0.0
        self.sub = PoseSubscriber(rig, session=session, stale_after_ms=stale_after_ms, on_sample=self._on_sample)
        self._status_sub = session.declare_subscriber(self.keys.status, self._on_status)
        self.started = time.monotonic()

    def _on_sample(self, s: PoseSample) -> None:
        self._lat_us.append((time.time_ns() - s.t_ns) / 1e3)

    def _on_status(self, zs: Any) -> None:
        try:
            self.status = decode_status(zs.payload.to_bytes())
            self.status_rx = time.monotonic()
        except DecodeError:
            pass

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._status_sub.undeclare()
        self.sub.close()

    def snapshot(self) -> dict[str, Any]:
        """Everything the view shows, as plain values."""
        now = time.monotonic()
        st = self.sub.stats
        pts = self._rate_pts
        pts.append((now, st["received"]))
        while len(pts) > 2 and now - pts[1][0] >= 1.0:
            pts.popleft()
        t0, n0 = pts[0]
        rate = (st["received"] - n0) / (now - t0) if now - t0 > 0.2 else None
        lat = sorted(self._lat_us)
        status = self.status
        return {
            "latest": self.sub.latest(),
            "stale": self.sub.stale,
            "age_ms": self.sub.age_ms(),
            "core_alive": self.sub.core_alive,
            "rate_hz": rate,
            "received": st["received"],
            "missed": st["missed"],
            "seq_gaps": st["seq_gaps"],
            "latency_p50_us": percentile(lat, 0.5),
            "latency_p99_us": percentile(lat, 0.99),
            "status": status,
            "status_age_s": None if status is None else now - self.status_rx,
        }


def _f(v: float | None, fmt: str, none: str = "-") -> str:
    return none if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def state_word(snap: dict[str, Any]) -> str:
    s = snap["latest"]
    if snap["core_alive"] is False:
        return "CORE GONE"
    if s is None:
        return "WAITING"
    if snap["stale"]:
        return "STALE" if s.valid else "INVALID"
    return "VALID"


def plain_line(snap: dict[str, Any], rig: str) -> str:
    """One line for logs: time, seq, state, pose, rates, lateness, flags."""
    s: PoseSample | None = snap["latest"]
    ts = time.strftime("%H:%M:%S", time.localtime())
    word = state_word(snap)
    if s is None:
        return f"{ts} {rig} {word} no pose sample yet on stringpose/{rig}/pose (received {snap['received']})"
    az, ay, ax = (math.degrees(a) for a in s.euler_zyx_rad)
    x, y, z = s.pos_mm
    st: Status | None = snap["status"]
    loop = "" if st is None else (
        f" loop {st.rate_hz:7.1f} Hz late p50 {st.lateness_p50_us:5.0f} p99 {st.lateness_p99_us:5.0f} us"
        f" missed {st.missed_ticks} board {st.board_link}"
    )
    age = "" if word == "VALID" or snap["age_ms"] is None else f" (no valid sample for {snap['age_ms']:.0f} ms)"
    hint = "" if st is None else "".join(f" [{h}]" for h in status_hints(st))
    return (
        f"{ts} {rig} seq {s.seq} {word}{age} x {x:+8.3f} y {y:+8.3f} z {z:+8.3f} mm"
        f" az {az:+7.3f} ay {ay:+7.3f} ax {ax:+7.3f} deg"
        f" rx {_f(snap['rate_hz'], '7.1f')} Hz lat {_f(snap['latency_p50_us'], '.0f')} us{loop}"
        f" flags {fmt_flags(s.flags)} cal {s.calibration}{hint}"
    )


def status_hints(st: Status) -> list[str]:
    """What the operator should know (and do) from the core's status."""
    out = []
    if st.homing_mode:
        out.append("homing mode: the core waits for the index pulses")
    elif not st.homed:
        reason = f" ({st.homing_lost_reason})" if st.homing_lost_reason else ""
        out.append(f"not homed{reason}: run `stringpose home`")
    if st.length_jump_latched:
        out.append("LENGTH_JUMP latched (a reading moved faster than a string can): samples stay invalid until "
                   "re-homed with `stringpose home`")
    if st.board_link != "ok":
        out.append(f"board link {st.board_link}: is the board (or emulator) up and reachable?")
    if not st.realtime and st.realtime_reason:  # (an older core sends neither)
        out.append("core not real-time (normal priority): a loaded host will starve it; see its log or "
                   "docs/realtime.md to grant SCHED_FIFO")
    return out


def rich_view(snap: dict[str, Any], rig: str, endpoint: str):
    """A rich renderable: the table the terminal view shows."""
    from rich import box
    from rich.table import Table
    from rich.text import Text

    s: PoseSample | None = snap["latest"]
    st: Status | None = snap["status"]
    word = state_word(snap)
    colour = {"VALID": "bold green", "WAITING": "yellow"}.get(word, "bold red")
    t = Table(box=box.SIMPLE_HEAVY, show_header=False, pad_edge=False, expand=False)
    t.add_column(style="bold cyan", no_wrap=True)
    t.add_column(no_wrap=True)
    head = Text.assemble((f"{word}", colour), f"   rig {rig} on {endpoint}")
    t.title = "stringpose watch"
    t.add_row("state", head)
    if s is None:
        t.add_row("pose", f"no pose sample yet on stringpose/{rig}/pose")
    else:
        x, y, z = s.pos_mm
        az, ay, ax = (math.degrees(a) for a in s.euler_zyx_rad)
        t.add_row("position", f"x {x:+9.3f}   y {y:+9.3f}   z {z:+9.3f}  mm   (helmet in ring frame)")
        t.add_row("rotation", f"a_z {az:+8.3f}  a_y {ay:+8.3f}  a_x {ax:+8.3f}  deg (ZYX: roll, pitch, yaw)")
        t.add_row("lengths", "  ".join(f"{v:7.2f}" for v in s.lengths_mm) + "  mm")
        flags = fmt_flags(s.flags)
        t.add_row("flags", Text(flags, style="green" if flags in ("-", "TARED") else "yellow"))
        t.add_row("sample", f"seq {s.seq}   FK {s.iterations} it, residual {s.residual_mm:.2e} mm   "
                            f"calibration {s.calibration}")
    age = snap["age_ms"]
    t.add_row("received", f"{_f(snap['rate_hz'], '.1f')} Hz   last valid {_f(age, '.1f')} ms ago   "
                          f"gaps {snap['seq_gaps']} ({snap['missed']} samples)")
    t.add_row("latency", f"p50 {_f(snap['latency_p50_us'], '.0f')} us   p99 {_f(snap['latency_p99_us'], '.0f')} us"
                         "   (board reply -> this viewer, wall clocks)")
    if st is None:
        t.add_row("core", "no status yet" if snap["core_alive"] is not False else Text("gone", style="bold red"))
    else:
        t.add_row("core loop", f"{st.rate_hz:.1f} of {st.target_rate_hz:.0f} Hz   lateness p50 "
                               f"{st.lateness_p50_us:.0f} / p99 {st.lateness_p99_us:.0f} / max "
                               f"{st.lateness_max_us:.0f} us")
        t.add_row("core counts", f"missed ticks {st.missed_ticks}   late {st.late_ticks}   board timeouts "
                                 f"{st.board_timeouts}   FK failures {st.fk_failures}")
        homed = "homing mode" if st.homing_mode else ("homed" if st.homed else "NOT HOMED")
        t.add_row("rig", f"board {st.board_link}   {homed}   calibration {st.calibration}"
                         f"{' (designed geometry)' if st.uncalibrated else ''}   valid {100 * st.valid_fraction:.1f} %")
        for h in status_hints(st):
            t.add_row("note", Text(h, style="yellow"))
    t.caption = "Ctrl-C to stop"
    return t


def watch_loop(watcher: Watcher, *, endpoint: str, plain: bool, interval_s: float, duration_s: float | None,
               console=None, stop: threading.Event | None = None) -> None:
    """Show the view until ``duration_s`` passes, ``stop`` is set or Ctrl-C (KeyboardInterrupt propagates)."""
    stop = stop or threading.Event()
    t_end = None if duration_s is None else time.monotonic() + duration_s

    def done() -> bool:
        return stop.is_set() or (t_end is not None and time.monotonic() >= t_end)

    if plain:
        while not done():
            wait = interval_s if t_end is None else max(0.0, min(interval_s, t_end - time.monotonic()))
            if stop.wait(wait) or wait <= 0:
                break
            print(plain_line(watcher.snapshot(), watcher.rig), flush=True)
        return
    from rich.live import Live

    with Live(rich_view(watcher.snapshot(), watcher.rig, endpoint), console=console, refresh_per_second=8,
              transient=False) as live:
        while not done():
            stop.wait(0.125)
            live.update(rich_view(watcher.snapshot(), watcher.rig, endpoint))


def wait_first_sample(watcher: Watcher, session: Any, endpoints: list[str], timeout_s: float) -> None:
    """CliError saying what is wrong when no sample arrives within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if watcher.sub.latest() is not None:
            return
        time.sleep(0.05)
    alive = core_alive(session, watcher.rig, 1.0)
    if alive:
        why = (f"the core of rig {watcher.rig!r} is alive (its token is there) but published no pose within "
               f"{timeout_s:g} s; look at its log")
    else:
        why = (f"no core of rig {watcher.rig!r} is alive behind {', '.join(endpoints)} (no liveliness token "
               f"{watcher.keys.alive}); is the rig id right (--rig)? is `stringpose core` running?")
    raise CliError(why)


def _main(args: argparse.Namespace) -> int:
    settings = load_settings(args)
    rig = rig_of(args, settings)
    endpoints = zenoh_endpoints(args, settings)
    session = open_zenoh(endpoints, args.zenoh_mode, timeout_s=3.0, config_file=settings.zenoh.config_file)
    watcher = None
    try:
        watcher = Watcher(session, rig, args.stale_ms)
        wait_first_sample(watcher, session, endpoints, args.wait)
        from rich.console import Console

        console = Console()
        plain = args.plain or not console.is_terminal
        with contextlib.suppress(KeyboardInterrupt):
            watch_loop(watcher, endpoint=", ".join(endpoints), plain=plain, interval_s=args.interval,
                       duration_s=args.duration, console=console)
        st = watcher.sub.stats
        print(f"stringpose watch: {st['received']} samples ({st['valid']} valid), {st['seq_gaps']} gaps, "
              f"{st['stale_events']} stale events", flush=True)
        return 0
    finally:
        if watcher is not None:
            watcher.close()
        session.close()


def _stop_on_sigterm() -> None:
    """SIGTERM ends the view as Ctrl-C does (summary line, exit 0): `docker compose down` runs it as PID 1, where
    an unhandled SIGTERM is ignored and the container would wait to be killed."""

    def on_term(*_: object) -> None:
        raise KeyboardInterrupt

    with contextlib.suppress(ValueError):  # not the main thread (embedded): leave the signal alone
        signal.signal(signal.SIGTERM, on_term)


def main(args: argparse.Namespace) -> int:
    _stop_on_sigterm()
    return run_main("watch", _main, args)
