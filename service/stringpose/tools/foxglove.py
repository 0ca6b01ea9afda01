"""``stringpose foxglove``: a Foxglove WebSocket server with the rig's live pose, transforms, 3D scene and status.

    stringpose foxglove [--port 8765] [--zenoh-connect CORE_EP] [--rig rig1]

Open Foxglove, "Open connection" -> Foxglove WebSocket -> ``ws://127.0.0.1:8765``, and import the layout
``docs/foxglove/stringpose-layout.json``. The server listens on loopback only (docs/foxglove.md: from another
machine, an SSH tunnel).
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time
from pathlib import Path

from .common import CliError, add_config_arg, add_zenoh_args, load_settings, rig_of, run_main, zenoh_endpoints


def configure(p: argparse.ArgumentParser) -> None:
    p.description = "Serve the rig's live pose, transforms, 3D scene and status to Foxglove over a loopback WebSocket."
    add_config_arg(p)
    add_zenoh_args(p)
    p.add_argument("--port", type=int, default=8765, help="WebSocket port on 127.0.0.1 (8765; 0: any free port)")
    p.add_argument("--rate-hz", type=float, default=100.0, help="samples forwarded per second at most (100)")
    p.add_argument("--scene-hz", type=float, default=30.0, help="string drawings per second (30)")
    p.add_argument("--stale-after-ms", type=float, default=100.0, help="no valid sample this long -> a stale event")
    p.add_argument("--geometry", type=Path, help="geometry YAML for the scene when the core does not say (designed)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--open-timeout-s", type=float, default=10.0, help="keep trying to reach the endpoints this long")


def _run(args: argparse.Namespace) -> int:
    from ..bridges.foxglove import FoxgloveBridge
    from ..config import load_geometry

    settings = load_settings(args)
    rig = rig_of(args, settings)
    core = zenoh_endpoints(args, settings)
    try:
        geometry = load_geometry(args.geometry) if args.geometry else None
        bridge = FoxgloveBridge(rig, core, port=args.port, rate_hz=args.rate_hz, scene_hz=args.scene_hz,
                                stale_after_ms=args.stale_after_ms, geometry=geometry,
                                open_timeout_s=args.open_timeout_s)  # fmt: skip
    except (ValueError, ConnectionError, OSError) as exc:
        raise CliError(str(exc), code=2) from None
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print(f"stringpose foxglove: ws://127.0.0.1:{bridge.port} serving {bridge.prefix}/{{pose,tf,scene,sample,status}}"
          f"; poses from {', '.join(core)}", flush=True)  # fmt: skip
    print(f"FOXGLOVE READY {bridge.port}", flush=True)
    t_end = None if args.duration is None else time.monotonic() + args.duration
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            stop.wait(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        stats = dict(bridge.stats)
        bridge.close()
    print(f"stringpose foxglove: stopped; {json.dumps(stats)}", flush=True)
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("foxglove", _run, args)
