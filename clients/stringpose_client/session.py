"""Opening a Zenoh session the stringpose way: explicit endpoints, multicast scouting always off."""

from __future__ import annotations

import json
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
