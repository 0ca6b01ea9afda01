"""``stringpose healthcheck``: is a stringpose process healthy? Exit 0 yes, 1 no (what Docker's HEALTHCHECK needs).

    stringpose healthcheck emulator --board HOST:PORT          the board (or emulator) answers identify
    stringpose healthcheck core --rig R --zenoh-connect EP     the core's liveliness token stringpose/R/alive is there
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
    e = sub.add_parser("emulator", help="the board or emulator answers identify over UDP",
                       description="Send the board's identify reads (UDP) and wait for the answers.")
    e.add_argument("--board", default="127.0.0.1:1394", help="HOST:PORT of the board (127.0.0.1:1394)")
    e.add_argument("--timeout", type=float, default=3.0, help="seconds (3)")
    c = sub.add_parser("core", help="the core's liveliness token is present on Zenoh",
                       description="Open a Zenoh client session and look for the core's liveliness token "
                       "stringpose/<rig>/alive.")
    c.add_argument("--rig", default="rig1", help="rig id (rig1)")
    c.add_argument("--zenoh-connect", action="append", metavar="EP",
                   help="endpoint of the core or the router (tcp/127.0.0.1:7447), repeatable")
    c.add_argument("--timeout", type=float, default=3.0, help="seconds (3)")
    a = sub.add_parser("api", help="the control plane's /healthz answers 200",
                       description="GET the URL (path /healthz if none given) and expect 200.")
    a.add_argument("--url", default="http://127.0.0.1:8000/healthz", help="URL (http://127.0.0.1:8000/healthz)")
    a.add_argument("--timeout", type=float, default=3.0, help="seconds (3)")
    u = sub.add_parser("auto", help="derive the check from this container's command (Dockerfile HEALTHCHECK)",
                       description="Read PID 1's command line (or --cmdline), find the stringpose command it runs "
                       "and check that process with the matching target: emulator, core or api; other commands "
                       "(watch, record, ...) are healthy while they run.")
    u.add_argument("--cmdline", help="the command line to derive from (default: /proc/1/cmdline)")
    u.add_argument("--timeout", type=float, default=3.0, help="seconds (3)")


# ---------------------------------------------------------------------------------------------------- checks
def check_emulator(board: str, timeout_s: float) -> tuple[bool, str]:
    host, sep, port = board.rpartition(":")
    if not sep or not port.isdigit():
        return False, f"--board must be HOST:PORT, got {board!r}"
    host = host.strip("[]")
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"

    async def probe() -> tuple[bool, str]:
        from ..fpga.client import BoardClient

        attempt_ms = max(50.0, min(500.0, timeout_s * 1000 / 4))
        c = BoardClient(host, int(port), timeout_ms=attempt_ms, retries=2)
        try:
            await c.open()
            info = await asyncio.wait_for(c.identify(), timeout_s)
        except Exception as exc:
            return False, (f"no board answered identify at {host}:{port} within {timeout_s:g} s ({exc}); is "
                           "`stringpose emulator` (or the board) running there?")
        finally:
            await c.close()
        name = info.hardware_name or hex(info.hardware)
        return True, (f"board at {host}:{port} answers: {name} id {info.board_id} firmware {info.firmware}, "
                      f"{info.n_channels} channels, index latch {'yes' if info.has_index_latch else 'no'}")

    return asyncio.run(probe())


def check_core(rig: str, endpoints: list[str], timeout_s: float, config_file=None) -> tuple[bool, str]:
    from stringpose_client.messages import Keys
    from stringpose_client.session import open_session

    key = Keys(rig).alive
    deadline = time.monotonic() + timeout_s
    session = None
    last = ""
    while session is None:
        try:
            session = open_session("client", endpoints, [], config_file)
        except Exception as exc:
            last = str(exc)
            if time.monotonic() >= deadline:
                return False, (f"no core answered on {', '.join(endpoints)} within {timeout_s:g} s ({last}) — is "
                               "`stringpose core` (or the router) running?")
            time.sleep(0.2)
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


def check_api(url: str, timeout_s: float) -> tuple[bool, str]:
    import httpx

    if "://" not in url:
        url = "http://" + url
    scheme, _, rest = url.partition("://")
    if "/" not in rest:
        url = url + "/healthz"
    url = url.replace("://0.0.0.0", "://127.0.0.1")
    try:
        r = httpx.get(url, timeout=timeout_s)
    except httpx.HTTPError as exc:
        return False, f"no API answered at {url} within {timeout_s:g} s ({type(exc).__name__}); is it running?"
    if r.status_code != 200:
        return False, f"{url} answered {r.status_code}: {r.text[:200]}"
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

    if cmd not in ("emulator", "core", "api"):
        if cmd in COMMANDS:
            return True, f"`stringpose {cmd}` has no health probe beyond running; it is running"
        return False, f"unknown stringpose command {cmd!r} in {argv!r}"
    import importlib

    module = importlib.import_module(COMMANDS[cmd][0])
    parser = argparse.ArgumentParser(prog=f"stringpose {cmd}", add_help=False)
    module.configure(parser)
    args, _ = parser.parse_known_args(rest)
    from ..config import load_settings

    settings = load_settings(getattr(args, "config", None))
    if cmd == "emulator":
        host = args.host or settings.emulator.host
        port = args.port or settings.emulator.port
        return check_emulator(f"{host}:{port}", timeout_s)
    if cmd == "core":
        from .common import loopback_endpoint

        rig = args.rig or settings.rig.id
        mode = args.zenoh_mode or settings.zenoh.mode
        listen = settings.zenoh.listen if args.zenoh_listen is None else args.zenoh_listen
        connect = settings.zenoh.connect if args.zenoh_connect is None else args.zenoh_connect
        eps = list(connect) if mode == "client" else (list(listen) or list(connect))
        return check_core(rig, [loopback_endpoint(e) for e in eps], timeout_s, settings.zenoh.config_file)
    host = args.host or settings.api.host
    port = args.port or settings.api.port
    if host in ("0.0.0.0", "::"):
        host = "127.0.0.1"
    return check_api(f"http://{host}:{port}/healthz", timeout_s)


def main(args: argparse.Namespace) -> int:
    try:
        if args.target == "emulator":
            ok, msg = check_emulator(args.board, args.timeout)
        elif args.target == "core":
            ok, msg = check_core(args.rig, args.zenoh_connect or ["tcp/127.0.0.1:7447"], args.timeout)
        elif args.target == "api":
            ok, msg = check_api(args.url, args.timeout)
        else:
            argv = shlex.split(args.cmdline) if args.cmdline else _pid1_cmdline()
            ok, msg = check_from_cmdline(argv, args.timeout)
    except KeyboardInterrupt:
        return 130
    print(f"{'healthy' if ok else 'UNHEALTHY'}: {msg}", file=sys.stdout if ok else sys.stderr, flush=True)
    return 0 if ok else 1
