"""What the operator's commands share: where the core and the API are, the token, errors a person can act on."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from stringpose_client.messages import flag_names


class CliError(Exception):
    """A failure the user can act on: printed as ``stringpose <command>: <message>``, exit status ``code``."""

    def __init__(self, message: str, code: int = 1) -> None:
        super().__init__(message)
        self.code = code


def run_main(name: str, fn, args: argparse.Namespace) -> int:
    """Call ``fn(args)``; CliError and the client's typed errors become one clear line on stderr."""
    from stringpose_client.rest import ApiError

    try:
        return int(fn(args) or 0)
    except CliError as exc:
        print(f"stringpose {name}: {exc}", file=sys.stderr)
        return exc.code
    except ApiError as exc:
        print(f"stringpose {name}: {describe_api_error(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"stringpose {name}: interrupted", file=sys.stderr)
        return 130


# ---------------------------------------------------------------------------------------------------- settings
def add_config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, help="YAML config file (the one the rig runs with); gives the defaults below")


def add_zenoh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", help="rig id (default: rig.id from the config, rig1)")
    p.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="EP",
        help="Zenoh endpoint of the core or the router, repeatable (default: where the config's core listens, "
        "tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--zenoh-mode",
        choices=("client", "peer"),
        default="client",
        help="client (default) needs the core or a router at the endpoint; peer also finds others through it",
    )


def add_api_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", help="control plane URL (default: http://<api.host>:<api.port>, http://127.0.0.1:8000)")
    p.add_argument(
        "--token-file",
        type=Path,
        help="file whose first line is the API token (default: $STRINGPOSE_API_TOKEN, api.token_file, or the "
        "token `stringpose run` generated in <api.state_dir>/api-token)",
    )


def load_settings(args: argparse.Namespace):
    from ..config import load_settings as _load

    try:
        return _load(getattr(args, "config", None))
    except ValueError as exc:
        raise CliError(str(exc), code=2) from None


def rig_of(args: argparse.Namespace, settings) -> str:
    return getattr(args, "rig", None) or settings.rig.id


def zenoh_endpoints(args: argparse.Namespace, settings) -> list[str]:
    """--zenoh-connect, else the config's zenoh.connect, else where the config's core listens (0.0.0.0 -> loopback)."""
    eps = list(getattr(args, "zenoh_connect", None) or [])
    eps = eps or list(settings.zenoh.connect) or list(settings.zenoh.listen)
    return [loopback_endpoint(e) for e in eps] or ["tcp/127.0.0.1:7447"]


def loopback_endpoint(ep: str) -> str:
    """A listen endpoint on every interface (0.0.0.0, [::]) is reached on loopback."""
    for any_addr in ("0.0.0.0:", "[::]:"):
        if any_addr in ep:
            return ep.replace(any_addr, "127.0.0.1:" if any_addr == "0.0.0.0:" else "[::1]:")
    return ep


def api_url(args: argparse.Namespace, settings) -> str:
    if getattr(args, "url", None):
        return args.url.rstrip("/")
    host = settings.api.host
    if host in ("0.0.0.0", "::", ""):
        host = "127.0.0.1"
    return f"http://{host}:{settings.api.port}"


def api_token(args: argparse.Namespace, settings) -> tuple[str | None, str]:
    """(token, where it came from): --token-file, $<api.token_env>, api.token_file, <api.state_dir>/api-token."""
    from stringpose_client.rest import load_token

    tf = getattr(args, "token_file", None)
    if tf:
        try:
            return load_token(token_file=tf), str(tf)
        except ValueError as exc:
            raise CliError(str(exc), code=2) from None
    env = settings.api.token_env
    if os.environ.get(env, "").strip():
        return os.environ[env].strip(), f"${env}"
    candidates = [settings.api.token_file] if settings.api.token_file else []
    candidates.append(Path(settings.api.state_dir) / "api-token")
    for p in candidates:
        p = Path(p)
        if p.is_file():
            try:
                return load_token(token_file=p), str(p)
            except ValueError:
                continue
    return None, ""


def api_client(args: argparse.Namespace, settings, need_token: bool = False):
    from stringpose_client.rest import ApiClient

    url = api_url(args, settings)
    token, where = api_token(args, settings)
    if need_token and token is None:
        raise CliError(
            "this changes the rig, so it needs the API token: set STRINGPOSE_API_TOKEN, or pass --token-file FILE "
            f"(`stringpose run` writes one to {Path(settings.api.state_dir) / 'api-token'}; with another config, "
            "give it with --config)",
            code=2,
        )
    return ApiClient(url, token=token, timeout_s=10.0)


def check_api(api, timeout_s: float = 3.0) -> None:
    """Fail with an actionable message unless /healthz answers within ``timeout_s``."""
    from stringpose_client.rest import ApiError

    deadline = time.monotonic() + timeout_s
    last = ""
    while True:
        try:
            api.request("GET", "/healthz", timeout_s=max(0.2, min(1.0, deadline - time.monotonic())))
            return
        except ApiError as exc:
            last = str(exc)
        if time.monotonic() >= deadline:
            raise CliError(
                f"no API answered at {api.url} within {timeout_s:g} s — is `stringpose api` (or `stringpose run`, "
                f"or ./scripts/demo) running? Give another address with --url. ({last})"
            )
        time.sleep(0.2)


def describe_api_error(exc) -> str:
    from stringpose_client.rest import Conflict, Unauthorized, Unavailable

    where = f" ({exc.method} {exc.url})" if getattr(exc, "method", "") else ""
    hint = ""
    if isinstance(exc, Unauthorized):
        hint = " — check the token (STRINGPOSE_API_TOKEN or --token-file) matches the API's"
    elif isinstance(exc, Unavailable):
        hint = " — is `stringpose core` running and reachable from the API? (`stringpose healthcheck core`)"
    elif isinstance(exc, Conflict) and "not homed" in str(exc):
        hint = " — run `stringpose home` first"
    status = f"HTTP {exc.status}: " if exc.status else ""
    return f"{status}{exc}{hint}{where}"


# ---------------------------------------------------------------------------------------------------- zenoh
def open_zenoh(endpoints: Sequence[str], mode: str = "client", timeout_s: float = 3.0, what: str = "core",
               config_file=None):
    """A Zenoh session to ``endpoints`` (multicast scouting off), retried until ``timeout_s``; CliError if none.

    ``config_file``: the zenoh JSON5 file of ``zenoh.config_file`` (TLS, access control), if any."""
    from stringpose_client.session import open_session

    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_session(mode, list(endpoints), [], config_file)
        except Exception as exc:  # zenoh.ZError: nothing listens there
            if time.monotonic() >= deadline:
                hint = (
                    "is `stringpose core` running? (`stringpose run` or ./scripts/demo starts one; with a router, "
                    "is the router up?)"
                    if what == "core"
                    else f"is the {what} running?"
                )
                raise CliError(
                    f"no {what} answered on {', '.join(endpoints)} within {timeout_s:g} s — {hint} "
                    f"Give another endpoint with --zenoh-connect. ({exc})"
                ) from None
            time.sleep(0.2)


def core_alive(session, rig: str, timeout_s: float = 2.0) -> bool:
    """Whether the core's liveliness token ``stringpose/<rig>/alive`` is present."""
    from stringpose_client.messages import Keys

    key = Keys(rig).alive
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        try:
            for r in session.liveliness().get(key, timeout=max(0.2, min(1.0, left))):
                if r.ok is not None:
                    return True
        except Exception:
            pass
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.1)


# ---------------------------------------------------------------------------------------------------- formatting
def fmt_flags(flags: int) -> str:
    return ",".join(flag_names(flags)) or "-"


def degrees(rad: Sequence[float]) -> list[float]:
    import math

    return [math.degrees(a) for a in rad]


def percentile(sorted_values: Sequence[float], q: float) -> float | None:
    if not sorted_values:
        return None
    i = min(len(sorted_values) - 1, max(0, int(round(q * (len(sorted_values) - 1)))))
    return sorted_values[i]


def parse_int_list(text: str, what: str) -> list[int]:
    try:
        return [int(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise CliError(f"{what} must be comma-separated integers, got {text!r}", code=2) from None
