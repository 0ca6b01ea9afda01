"""Opening a Zenoh session the stringpose way: explicit endpoints, multicast scouting always off."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_config(
    mode: str = "client",
    connect: Sequence[str] = (DEFAULT_ENDPOINT,),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """Build a zenoh.Config. ``mode`` is "peer" or "client"; multicast scouting is disabled whatever the file says.

    A peer that only connects listens nowhere (no ports opened by accident); the core listens on its endpoint.
    """
    if mode not in ("peer", "client"):
        raise ValueError(f"zenoh mode must be 'peer' or 'client', got {mode!r}")
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def open_session(
    mode: str = "client",
    connect: Sequence[str] = (DEFAULT_ENDPOINT,),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
) -> zenoh.Session:
    """Open a session (see zenoh_config)."""
    return zenoh.open(zenoh_config(mode, connect, listen, config_file))


def open_session_retrying(
    mode: str,
    connect: Sequence[str],
    listen: Sequence[str],
    config_file: str | Path | None,
    timeout_s: float,
) -> zenoh.Session:
    """open_session, retried until ``timeout_s`` (a Zenoh client fails at once while its endpoint is not up yet).

    Raises ConnectionError with a message that names the endpoints and says what to check.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_session(mode, connect, listen, config_file)
        except Exception as exc:  # zenoh.ZError
            if time.monotonic() >= deadline:
                raise ConnectionError(
                    f"no core answered on {', '.join(connect) or '(no endpoint)'} within {timeout_s:g} s ({exc}); "
                    "is `stringpose core` (or the Zenoh router) running and listening there?"
                ) from None
            time.sleep(0.2)
