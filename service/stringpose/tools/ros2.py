"""``stringpose ros2``: the rig's pose as ROS 2 topics for nodes running rmw_zenoh (no ROS installed here).

    stringpose ros2 --router tcp/ROS_HOST:7447 [--zenoh-connect CORE_EP] [--rig rig1] [--domain-id 0]

Publishes ``/stringpose/<rig>/pose`` (geometry_msgs/msg/PoseStamped, valid samples only) and
``/stringpose/<rig>/pose_status`` (diagnostic_msgs/msg/DiagnosticArray, every sample) through the ROS
deployment's ``rmw_zenohd`` router, as its client. docs/ros2.md is the walkthrough (``ros2 topic echo``).
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time

from .common import CliError, add_config_arg, add_zenoh_args, load_settings, rig_of, run_main, zenoh_endpoints


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Republish the rig's pose as ROS 2 topics (rmw_zenoh: PoseStamped + DiagnosticArray) through an rmw_zenohd "
        "router, until Ctrl-C or --duration."
    )
    add_config_arg(p)
    add_zenoh_args(p)
    p.add_argument(
        "--router",
        action="append",
        metavar="EP",
        help="the ROS deployment's rmw_zenohd endpoint, repeatable (default: tcp/127.0.0.1:7447)",
    )
    p.add_argument("--domain-id", type=int, default=0, help="ROS_DOMAIN_ID (0)")
    p.add_argument("--distro", choices=("jazzy", "kilted"), default="jazzy", help="message definitions (jazzy)")
    p.add_argument("--frame-id", default="ring", help="header.frame_id of the poses (ring)")
    p.add_argument(
        "--stale-after-ms", type=float, default=100.0, help="no valid sample this long -> a STALE status (100)"
    )
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--open-timeout-s", type=float, default=10.0, help="keep trying to reach the endpoints this long")
    p.add_argument("--stats-every-s", type=float, default=0.0, help="print a JSON stats line this often (0: never)")


def _run(args: argparse.Namespace) -> int:
    from ..bridges.ros2 import Ros2Bridge

    settings = load_settings(args)
    rig = rig_of(args, settings)
    core = zenoh_endpoints(args, settings)
    router = list(args.router or ["tcp/127.0.0.1:7447"])
    try:
        bridge = Ros2Bridge(rig, core, router, domain_id=args.domain_id, distro=args.distro, frame_id=args.frame_id,
                            stale_after_ms=args.stale_after_ms, open_timeout_s=args.open_timeout_s)  # fmt: skip
    except (ValueError, ConnectionError) as exc:
        raise CliError(str(exc), code=2) from None
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    print(f"stringpose ros2: {bridge.pose_topic} and {bridge.status_topic} on domain {args.domain_id} via "
          f"{', '.join(router)}; poses from {', '.join(core)}", flush=True)  # fmt: skip
    print(f"ROS2 BRIDGE READY {bridge.pose_pub.key_expr}", flush=True)
    t_end = None if args.duration is None else time.monotonic() + args.duration
    next_stats = time.monotonic() + args.stats_every_s if args.stats_every_s > 0 else None
    try:
        while not stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            if next_stats is not None and time.monotonic() >= next_stats:
                print(json.dumps(bridge.stats), flush=True)
                next_stats += args.stats_every_s
            stop.wait(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        stats = dict(bridge.stats)
        bridge.close()
    print(f"stringpose ros2: stopped; {json.dumps(stats)}", flush=True)
    return 0


def main(args: argparse.Namespace) -> int:
    return run_main("ros2", _run, args)
