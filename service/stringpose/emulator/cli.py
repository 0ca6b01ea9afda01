"""``stringpose emulator``: an emulated DQLA board on UDP, backed by the rig twin and an emulated UR3.

    stringpose emulator [--config FILE] [--host 127.0.0.1] [--port 1394] [--rig rig1]
                        [--zenoh-connect EP ...] [--zenoh-listen EP ...] [--motion hold|walk|replay]
                        [--seed N] [--replay-file F] [--no-zenoh] [--loop auto|asyncio|uvloop] [--stock-board]
                        [--realtime-priority N] [--socket-wait auto|on|off]

Zenoh: with ``--zenoh-connect`` it connects to those endpoints; with only ``--zenoh-listen`` it listens
there; with neither it connects where the config says the core listens (default tcp/127.0.0.1:7447), in
peer mode, so it starts whether or not the core is up yet. ``--no-zenoh``: UDP only (no truth, no commands).
``--stock-board``: no index-latch extension (a stock board; the core homes from the live I bit).

A running emulator takes commands from the command line too (a Zenoh client, ``tools/emulator_cmd.py``):
``stringpose emulator move|motion|replay|fault|state ...`` (docs/emulator.md).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys

EPILOG = """commands to a running emulator (Zenoh; each has --help with its payload, docs/emulator.md):
  stringpose emulator move X_MM Y_MM Z_MM A_Z_DEG A_Y_DEG A_X_DEG   move the robot (the mean head pose)
  stringpose emulator motion hold|still|walk|steps [params]         choose the head motion
  stringpose emulator replay FILE [--once]                          replay a recorded trajectory
  stringpose emulator fault KIND [params] | fault clear [KIND]      inject or clear faults
  stringpose emulator state                                         truth, motion, faults, robot, stats"""


def configure(p: argparse.ArgumentParser) -> None:
    p.epilog = EPILOG
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("--config", help="YAML config file (default: built-in defaults)")
    p.add_argument("--host", help="UDP address to bind (default: emulator.host, 127.0.0.1)")
    p.add_argument("--port", type=int, help="UDP port (default: emulator.port, 1394)")
    p.add_argument("--rig", help="rig id for the Zenoh keys (default: rig.id)")
    p.add_argument("--zenoh-connect", nargs="*", metavar="EP", default=None, help="Zenoh endpoints to connect to")
    p.add_argument("--zenoh-listen", nargs="*", metavar="EP", default=None, help="Zenoh endpoints to listen on")
    p.add_argument("--zenoh-mode", choices=("peer", "client"), help="Zenoh mode (default: zenoh.mode)")
    p.add_argument("--no-zenoh", action="store_true", help="UDP only: no truth publishing, no commands")
    p.add_argument("--motion", choices=("hold", "walk", "replay"), help="initial motion (default: emulator.motion)")
    p.add_argument("--replay-file", help="CSV or .npy of t_s, x, y, z (mm), a_z, a_y, a_x (rad) for --motion replay")
    p.add_argument("--seed", type=int, help="random seed (noise, robot error, faults)")
    p.add_argument("--board-id", type=int, help="board id (rotary switch) 0..15")
    p.add_argument("--stock-board", action="store_true",
                   help="a stock board: no index-latch extension, index pulses only as the live I bit "
                        "(emulator.index_latch: false)")
    p.add_argument("--realtime-priority", type=int, default=None,
                   help="SCHED_FIFO priority of the board loop when permitted (default: emulator.realtime_priority, "
                        "40: it stands in for hardware a loaded host does not starve; 0: never)")
    p.add_argument("--socket-wait", choices=("auto", "on", "off"), default="auto",
                   help="after a reply, wait for the next request on the socket itself (auto: while the board loop "
                        "runs real-time; off: hand back to the event loop, as before; docs/performance.md)")
    p.add_argument("--loop", choices=("auto", "asyncio", "uvloop"), default="auto",
                   help="event loop (auto: uvloop when installed)")


def socket_wait(choice: str, realtime: bool) -> bool:
    """``--socket-wait`` -> whether the reader waits for the next request on the socket itself. ``auto``: while the
    board loop runs real-time -- then nothing at normal priority (the client) runs until the loop sleeps, so what
    the loop does between a reply and its sleep is on every round trip (emulator/endpoint.py); refused or off, the
    scheduler lets the client in earlier and the wait measured worse (docs/performance.md)."""
    return choice == "on" or (choice == "auto" and realtime)


def _settings(args: argparse.Namespace):
    from ..config import load_settings

    s = load_settings(args.config)
    emu = {}
    for key, attr in (("host", "host"), ("port", "port"), ("motion", "motion"), ("replay_file", "replay_file"),
                      ("seed", "seed"), ("board_id", "board_id"), ("realtime_priority", "realtime_priority")):
        v = getattr(args, attr, None)
        if v is not None:
            emu[key] = v
    if getattr(args, "stock_board", False):
        emu["index_latch"] = False
    updates = {}
    if emu:
        updates["emulator"] = s.emulator.model_validate({**s.emulator.model_dump(), **emu})
    if args.rig:
        updates["rig"] = s.rig.model_validate({**s.rig.model_dump(), "id": args.rig})
    return s.model_copy(update=updates) if updates else s


def _zenoh_endpoints(args: argparse.Namespace, settings) -> tuple[str, list[str], list[str]]:
    z = settings.zenoh
    mode = args.zenoh_mode or z.mode
    if args.zenoh_connect:
        return mode, list(args.zenoh_connect), list(args.zenoh_listen or [])
    if args.zenoh_listen:
        return mode, [], list(args.zenoh_listen)
    # default: connect where the core listens (or where the config says to connect)
    return mode, list(z.connect or z.listen), []


async def _amain(args: argparse.Namespace) -> int:
    from .app import Emulator

    settings = _settings(args)
    cfg = settings.emulator
    emu = Emulator(settings)
    host, port = await emu.start(cfg.host, cfg.port, cfg.tick_hz)
    link = None
    if not args.no_zenoh:
        from .zenoh_link import ZenohLink

        mode, connect, listen = _zenoh_endpoints(args, settings)
        link = ZenohLink(emu, mode=mode, connect=connect, listen=listen, config_file=settings.zenoh.config_file)
        zdesc = f"zenoh {mode} connect={connect} listen={listen} keys stringpose/{emu.rig_id}/emulator/..."
    else:
        zdesc = "zenoh off"
    # the board loop (this thread) real-time, as the hardware it stands in for is never starved by the host's load;
    # after Zenoh's threads started, so they stay at normal priority (docs/realtime.md)
    from ..realtime import make_normal, make_realtime, outcome_lines

    rt = make_realtime(cfg.realtime_priority)
    for level, line in outcome_lines("stringpose emulator: board loop", rt):
        print(line, file=sys.stderr if level >= logging.WARNING else sys.stdout, flush=True)
    emu.endpoint.wait_next = socket_wait(getattr(args, "socket_wait", "auto"), rt.granted)
    loop_name = type(asyncio.get_running_loop()).__module__.split(".")[0]
    sw = "on" if emu.endpoint.wait_next else "off"
    print(f"stringpose emulator: DQLA board id {cfg.board_id} on udp {host}:{port} ({loop_name} loop, "
          f"tick {emu.ticker.kind} {cfg.tick_hz:g} Hz, socket wait {sw}, motion {emu.twin.motion.kind}); {zdesc}",
          flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        make_normal(rt)
        st = emu.endpoint.stats if emu.endpoint else None
        if link is not None:
            link.close()
        emu.stop()
        if st is not None:
            print(f"stringpose emulator: stopped; datagrams {st.datagrams}, replies {st.replies}, "
                  f"board {emu.board.stats}", flush=True)
    return 0


def main(args: argparse.Namespace) -> int:
    runner = asyncio.run
    if args.loop in ("auto", "uvloop"):
        try:
            import uvloop
        except ImportError:
            if args.loop == "uvloop":
                print("stringpose emulator: --loop uvloop but uvloop is not installed (pip install uvloop)",
                      file=sys.stderr)
                return 2
        else:
            runner = uvloop.run
    try:
        return runner(_amain(args))
    except (ValueError, OSError) as exc:
        print(f"stringpose emulator: {exc}", file=sys.stderr)
        return 2
