"""``stringpose healthcheck``: is a stringpose process healthy? Exit 0 yes, 1 no (what Docker's HEALTHCHECK needs).

    stringpose healthcheck emulator --board HOST:PORT          the board (or emulator) answers identify
    stringpose healthcheck core --rig R --zenoh-connect EP     the core's liveliness token stringpose/R/alive is there
    stringpose healthcheck router --zenoh-connect EP           a Zenoh router answers there
    stringpose healthcheck api --url URL                       GET URL (default path /healthz) answers 200
    stringpose healthcheck auto [--cmdline "stringpose core ..."]
                                                               derive the check from this container's command
                                                               (PID 1's command line), for the Dockerfile

One line on stdout says what was checked and what was found.
"""

from __future__ import annotations

import argparse
import asyncio
import shlex
import sys
import time
from pathlib import Path


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Check one stringpose process and exit 0 when it is healthy, 1 when it is not (for Docker's HEALTHCHECK, "
        "compose, scripts)."
    )
    sub = p.add_subparsers(dest="target", required=True, metavar="TARGET")
    for name, help_, description, options in _TARGETS:
        t = sub.add_parser(name, help=help_, description=description)
        for flag, kwargs in options:
            t.add_argument(flag, **kwargs)
        t.add_argument("--timeout", type=float, default=3.0, help="seconds (3)")


# target -> (its help, its description, its own options); each has --timeout as well
_TARGETS = (
    ("emulator", "the board or emulator answers identify over UDP",
     "Send the board's identify reads (UDP) and wait for the answers.",
     (("--board", {"default": "127.0.0.1:1394", "help": "HOST:PORT of the board (127.0.0.1:1394)"}),)),
    ("core", "the core's liveliness token is present on Zenoh",
     "Open a Zenoh client session and look for the core's liveliness token stringpose/<rig>/alive.",
     (("--rig", {"default": "rig1", "help": "rig id (rig1)"}),
      ("--zenoh-connect", {"action": "append", "metavar": "EP",
                           "help": "endpoint of the core or the router (tcp/127.0.0.1:7447), repeatable"}))),
    ("router", "a Zenoh router answers at the endpoint",
     "Open a Zenoh client session to the endpoint (a client session opens only when a router or peer answers there) "
     "and ask for the router's id.",
     (("--zenoh-connect", {"action": "append", "metavar": "EP",
                           "help": "endpoint of the router (tcp/127.0.0.1:7447), repeatable"}),)),
    ("api", "the control plane's /healthz answers 200", "GET the URL (path /healthz if none given) and expect 200.",
     (("--url", {"default": "http://127.0.0.1:8000/healthz", "help": "URL (http://127.0.0.1:8000/healthz)"}),)),
    ("auto", "derive the check from this container's command (Dockerfile HEALTHCHECK)",
     "Read PID 1's command line (or --cmdline), find the stringpose command it runs and check that process with the "
     "matching target: emulator, core or api; other commands (watch, record, ...) are healthy while they run.",
     (("--cmdline", {"help": "the command line to derive from (default: /proc/1/cmdline)"}),)),
)  # fmt: skip


# ---------------------------------------------------------------------------------------------------- checks
def check_emulator(board: str, timeout_s: float) -> tuple[bool, str]:
    host, sep, port = board.rpartition(":")
    if not sep or not port.isdigit():
        return False, f"--board must be HOST:PORT, got {board!r}"
    host = host.strip("[]")
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"

    async def probe() -> tuple[bool, str]:
        # The identify reads through the board client's transport and decoder alone: BoardClient would import the
        # compiled block kernels (numba), seconds of a healthcheck's few on a loaded host, for reads it never makes.
        from collections import defaultdict

        from ..fpga.decode import IDENTIFY_REGISTERS, board_info
        from ..fpga.transport import Transport, resolve_ipv4

        attempt_s = max(0.05, min(0.5, timeout_s / 4))
        transport = Transport(defaultdict(int))
        try:
            addr = (await resolve_ipv4(asyncio.get_running_loop(), host), int(port))
            await transport.open({addr})

            async def identify() -> list[int | None]:
                regs: list[int | None] = []
                for address, required in IDENTIFY_REGISTERS:
                    v = await transport.read_quadlet(0, address, addr, attempt_s, 2, True)
                    if v is None and required:
                        raise TimeoutError(f"no reply reading {required} (0x{address:X})")
                    regs.append(v)
                return regs

            regs = await asyncio.wait_for(identify(), timeout_s)
            info = board_info(0, f"{host}:{port}", *regs, "auto")
        except Exception as exc:
            return False, (f"no board answered identify at {host}:{port} within {timeout_s:g} s ({exc}); is "
                           "`stringpose emulator` (or the board) running there?")
        finally:
            transport.close()
        name = info.hardware_name or hex(info.hardware)
        return True, (f"board at {host}:{port} answers: {name} id {info.board_id} firmware {info.firmware}, "
                      f"{info.n_channels} channels, index latch {'yes' if info.has_index_latch else 'no'}")

    return asyncio.run(probe())


def _open_client(endpoints: list[str], deadline: float, config_file=None) -> tuple[object | None, str]:
    """A Zenoh client session to ``endpoints``, tried until ``deadline`` (it opens only when a router or a peer
    answers there) -> (session, "") or (None, the last error)."""
    from stringpose_client.session import open_session

    while True:
        try:
            return open_session("client", endpoints, [], config_file), ""
        except Exception as exc:
            if time.monotonic() >= deadline:
                return None, str(exc)
            time.sleep(0.2)


def check_core(rig: str, endpoints: list[str], timeout_s: float, config_file=None) -> tuple[bool, str]:
    from stringpose_client.messages import Keys

    key = Keys(rig).alive
    deadline = time.monotonic() + timeout_s
    session, last = _open_client(endpoints, deadline, config_file)
    if session is None:
        return False, (f"no core answered on {', '.join(endpoints)} within {timeout_s:g} s ({last}) — is "
                       "`stringpose core` (or the router) running?")
    try:
        while True:
            left = deadline - time.monotonic()
            try:
                for r in session.liveliness().get(key, timeout=max(0.2, min(1.0, left))):
                    if r.ok is not None:
                        return True, f"core of rig {rig!r} is alive (token {key} on {', '.join(endpoints)})"
            except Exception as exc:
                last = str(exc)
            if time.monotonic() >= deadline:
                return False, (f"connected to {', '.join(endpoints)}, but no liveliness token {key} within "
                               f"{timeout_s:g} s: no core of rig {rig!r} is up there (wrong --rig? core still "
                               "starting or stopped?)")
            time.sleep(0.1)
    finally:
        session.close()


def check_router(endpoints: list[str], timeout_s: float, config_file=None) -> tuple[bool, str]:
    session, last = _open_client(endpoints, time.monotonic() + timeout_s, config_file)
    if session is None:
        return False, (f"no Zenoh router answered on {', '.join(endpoints)} within {timeout_s:g} s ({last}); "
                       "is `stringpose router` (or zenohd) running there?")
    try:
        routers = [str(z) for z in session.info.routers_zid()]
    finally:
        session.close()
    if not routers:
        return False, f"something answered on {', '.join(endpoints)}, but it is not a Zenoh router (a peer?)"
    return True, f"Zenoh router {routers[0]} answers on {', '.join(endpoints)}"


def check_api(url: str, timeout_s: float) -> tuple[bool, str]:
    # the standard library's client: httpx would import rich and asyncio, seconds of a healthcheck on a loaded host
    import urllib.error
    import urllib.request

    if "://" not in url:
        url = "http://" + url
    scheme, _, rest = url.partition("://")
    if "/" not in rest:
        url = url + "/healthz"
    url = url.replace("://0.0.0.0", "://127.0.0.1")
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:
            status, body = r.status, r.read(200)
    except urllib.error.HTTPError as exc:
        status, body = exc.code, exc.read(200)
    except (OSError, ValueError) as exc:
        return False, f"no API answered at {url} within {timeout_s:g} s ({type(exc).__name__}); is it running?"
    if status != 200:
        return False, f"{url} answered {status}: {body.decode(errors='replace')}"
    return True, f"API at {url} answers 200"


# ---------------------------------------------------------------------------------------------------- auto
def _pid1_cmdline() -> list[str]:
    try:
        raw = Path("/proc/1/cmdline").read_bytes()
    except OSError:
        return []
    return [a.decode(errors="replace") for a in raw.split(b"\0") if a]


def check_from_cmdline(argv: list[str], timeout_s: float) -> tuple[bool, str]:
    """Find ``stringpose <command> ...`` (or ``-m stringpose.cli``) in argv and check that process."""
    i = next((k for k, a in enumerate(argv) if a.endswith("stringpose") or a == "stringpose.cli"), None)
    if i is None or i + 1 >= len(argv):
        return False, f"cannot tell which stringpose process to check from the command line {argv!r}"
    cmd, rest = argv[i + 1], argv[i + 2:]
    from ..cli import COMMANDS

    if cmd == "router":
        return _check_router_command(rest, timeout_s)
    if cmd not in ("emulator", "core", "api"):
        if cmd in COMMANDS:
            return True, f"`stringpose {cmd}` has no health probe beyond running; it is running"
        return False, f"unknown stringpose command {cmd!r} in {argv!r}"
    import importlib

    module = importlib.import_module(COMMANDS[cmd][0])
    parser = argparse.ArgumentParser(prog=f"stringpose {cmd}", add_help=False)
    module.configure(parser)
    args, _ = parser.parse_known_args(rest)
    setting = _Setting(getattr(args, "config", None))
    if cmd == "emulator":
        return check_emulator(f"{setting(args.host, 'emulator', 'host')}:{setting(args.port, 'emulator', 'port')}",
                              timeout_s)  # fmt: skip
    if cmd == "core":
        return _check_core_command(args, setting, timeout_s)
    host = setting(args.host, "api", "host")
    port = setting(args.port, "api", "port")
    if host in ("0.0.0.0", "::"):
        host = "127.0.0.1"
    return check_api(f"http://{host}:{port}/healthz", timeout_s)


class _Setting:
    """A command's setting: the command line's value, else the config's (loaded only then, once: the config
    imports numba's kernels, seconds of a healthcheck on a loaded host)."""

    def __init__(self, config) -> None:
        self.config = config
        self._loaded = None

    def __call__(self, given, section: str, name: str):
        if given is not None and self.config is None:
            return given
        if self._loaded is None:
            from ..config import load_settings

            self._loaded = load_settings(self.config)
        return given if given is not None else getattr(getattr(self._loaded, section), name)


def _check_router_command(rest: list[str], timeout_s: float) -> tuple[bool, str]:
    """``stringpose router ...``: its listen endpoints (from its options and config file), checked on loopback."""
    import json

    from .common import loopback_endpoint
    from .router import DEFAULT_LISTEN, configure, router_config

    parser = argparse.ArgumentParser(prog="stringpose router", add_help=False)
    configure(parser)
    args, _ = parser.parse_known_args(rest)
    conf = router_config(args.config, args.listen, args.connect)
    eps = json.loads(conf.get_json("listen/endpoints")) or [DEFAULT_LISTEN]
    return check_router([loopback_endpoint(e) for e in eps], timeout_s)


def _check_core_command(args: argparse.Namespace, setting: _Setting, timeout_s: float) -> tuple[bool, str]:
    """``stringpose core ...``: its liveliness token, looked for where the core connects (a client) or listens."""
    from .common import loopback_endpoint

    rig = setting(args.rig, "rig", "id")
    mode = setting(args.zenoh_mode, "zenoh", "mode")
    connect = setting(args.zenoh_connect, "zenoh", "connect")
    listen = [] if mode == "client" else setting(args.zenoh_listen, "zenoh", "listen")
    config_file = setting(None, "zenoh", "config_file") if setting.config is not None else None
    eps = list(connect) if mode == "client" else (list(listen) or list(connect))
    return check_core(rig, [loopback_endpoint(e) for e in eps], timeout_s, config_file)


def main(args: argparse.Namespace) -> int:
    try:
        if args.target == "emulator":
            ok, msg = check_emulator(args.board, args.timeout)
        elif args.target == "core":
            ok, msg = check_core(args.rig, args.zenoh_connect or ["tcp/127.0.0.1:7447"], args.timeout)
        elif args.target == "router":
            ok, msg = check_router(args.zenoh_connect or ["tcp/127.0.0.1:7447"], args.timeout)
        elif args.target == "api":
            ok, msg = check_api(args.url, args.timeout)
        else:
            argv = shlex.split(args.cmdline) if args.cmdline else _pid1_cmdline()
            ok, msg = check_from_cmdline(argv, args.timeout)
    except KeyboardInterrupt:
        return 130
    print(f"{'healthy' if ok else 'UNHEALTHY'}: {msg}", file=sys.stdout if ok else sys.stderr, flush=True)
    return 0 if ok else 1
