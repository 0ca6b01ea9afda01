"""Emulator, core and API from one config file on loopback: the start-up the rig tests driven through the API share.

Each helper starts one process in ``stack`` (a ``contextlib.ExitStack``: stopped when it closes), from the
repository's root, its log ``<tmp>/<name>.log``, and waits until it is up; the test keeps its own config file
(ports, rig id, geometry) and what it does with the processes.

    emulator = start_emulator(stack, config, tmp, core_endpoint, emulator_endpoint)
    core = start_core(stack, config, tmp, core_port)
    api = start_api(stack, config, tmp, url, token)
"""

from __future__ import annotations

import contextlib
from pathlib import Path

from tests.support.api_http import http_ok
from tests.support.processes import Proc, spawn, stringpose_cmd, tcp_open, wait_until


def start_emulator(stack: contextlib.ExitStack, config: Path, tmp: Path, core_endpoint: str, emulator_endpoint: str,
                   *extra: str, name: str = "emulator") -> Proc:  # fmt: skip
    """``stringpose emulator --config`` connecting to the core's endpoint and listening on its own (so a test
    reaches it while the core is down); ``extra`` arguments added."""
    return stack.enter_context(spawn(stringpose_cmd(
        "emulator", "--config", str(config), "--zenoh-connect", core_endpoint, "--zenoh-listen", emulator_endpoint,
        *extra), tmp, name))  # fmt: skip


def start_core(stack: contextlib.ExitStack, config: Path, tmp: Path, port: int, name: str = "core",
               timeout_s: float = 120.0) -> Proc:  # fmt: skip
    """``stringpose core --config``, once its Zenoh endpoint (127.0.0.1:``port``) accepts connections."""
    core = stack.enter_context(spawn(stringpose_cmd("core", "--config", str(config)), tmp, name))
    wait_until(lambda: tcp_open(port), timeout_s, "core's Zenoh endpoint", core)
    return core


def start_api(stack: contextlib.ExitStack, config: Path, tmp: Path, url: str, token: str, name: str = "api",
              timeout_s: float = 120.0) -> Proc:  # fmt: skip
    """``stringpose api --config`` with ``token``, once ``url``/healthz answers."""
    api = stack.enter_context(spawn(stringpose_cmd("api", "--config", str(config)), tmp, name,
                                    env={"STRINGPOSE_API_TOKEN": token}))  # fmt: skip
    wait_until(lambda: http_ok(url + "/healthz"), timeout_s, "API /healthz", api)
    return api
