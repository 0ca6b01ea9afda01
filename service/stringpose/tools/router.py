"""``stringpose router``: a Zenoh router from the eclipse-zenoh package, for where the zenohd image cannot be had.

    stringpose router [-c docker/zenohd.json5] [--listen EP ...] [--connect EP ...]

The same router configuration file the compose rig gives ``zenohd`` (docker/zenohd.json5): its mode is forced to
``router`` and multicast scouting off, whatever the file says (endpoints are always explicit here); ``--listen``
and ``--connect`` replace the file's endpoints. Without a file it listens on tcp/127.0.0.1:7447. It runs until
SIGTERM or Ctrl-C. ``stringpose healthcheck router --zenoh-connect EP`` checks one answers.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run a Zenoh router (the eclipse-zenoh package's router mode) from a zenohd JSON5 configuration, e.g. "
        "docker/zenohd.json5: the compose rig's router without the eclipse/zenoh image. Multicast scouting is "
        "always off."
    )
    p.add_argument(
        "-c", "--config", type=Path, help=f"zenohd JSON5 configuration (default: none; listen on {DEFAULT_LISTEN})"
    )
    p.add_argument(
        "--listen", action="append", metavar="EP", help="endpoint to listen on (replaces the file's), repeatable"
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="EP",
        help="endpoint of another router to connect to (replaces the file's), repeatable",
    )


def router_config(config_file: Path | None, listen: list[str] | None, connect: list[str] | None):
    """The zenoh.Config of the router: the file (if any), mode router, multicast scouting off, endpoints."""
    import zenoh

    if config_file is not None and not config_file.is_file():
        raise ValueError(f"no router configuration file {str(config_file)!r}")
    try:
        conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    except Exception as exc:  # zenoh.ZError: the file's own message says where
        raise ValueError(f"router configuration {config_file}: {exc}") from None
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif config_file is None:
        conf.insert_json5("listen/endpoints", json.dumps([DEFAULT_LISTEN]))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def main(args: argparse.Namespace) -> int:
    import zenoh

    try:
        conf = router_config(args.config, args.listen, args.connect)
        listen = json.loads(conf.get_json("listen/endpoints"))
        session = zenoh.open(conf)
    except Exception as exc:  # a bad file, or an endpoint that cannot be bound
        print(f"stringpose router: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    print(
        f"stringpose router: zenoh router {session.info.zid()} listening on "
        f"{', '.join(listen) or '(nothing)'}; multicast scouting off",
        flush=True,
    )
    try:
        stop.wait()
    finally:
        session.close()
    print("stringpose router: stopped", flush=True)
    return 0
