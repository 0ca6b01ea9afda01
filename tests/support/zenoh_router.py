"""A Zenoh router for tests, in Python: ``python tests/support/zenoh_router.py CONFIG.json5 ENDPOINT``.

There is no ``zenohd`` binary on these machines; the eclipse-zenoh Python package carries the same Rust library,
which runs in router mode from the same JSON5 file the compose rig gives zenohd (docker/zenohd.json5), with the
listen endpoint replaced by a loopback one. Multicast scouting stays off. Prints ``ROUTER READY <zid>`` once it
listens; exits on SIGTERM/SIGINT.
"""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh


def main(argv: list[str]) -> int:
    config_file, endpoint = argv[1], argv[2]
    conf = zenoh.Config.from_file(config_file)
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    print(f"ROUTER READY {session.info.zid()} on {endpoint}", flush=True)
    stop.wait()
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
