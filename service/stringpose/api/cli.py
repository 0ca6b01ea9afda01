"""``stringpose api``: the control plane under uvicorn (one worker), a Zenoh client of the core."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the config imports the compiled kinematics: not for `stringpose healthcheck auto`'s parser
    from ..config import Settings  # noqa: F401


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="YAML config file (default: built-in defaults)")
    parser.add_argument("--host", help="address to bind (default api.host, 127.0.0.1)")
    parser.add_argument("--port", type=int, help="port to bind (default api.port, 8000)")
    parser.add_argument("--rig", help="rig id (default rig.id)")
    parser.add_argument(
        "--zenoh-connect", action="append", metavar="EP", help="Zenoh endpoint of the core (repeatable)"
    )
    parser.add_argument("--store", type=Path, help="calibration store directory (default core.calibration_store)")
    parser.add_argument("--state-dir", type=Path, help="API state directory (default api.state_dir)")
    parser.add_argument("--positioner", choices=("emulated", "ur", "none"), help="ground-truth positioner")
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))


def settings_from_args(args: argparse.Namespace) -> Settings:
    from ..config import Settings, load_settings

    s = load_settings(args.config)
    api: dict = {}
    if args.host:
        api["host"] = args.host
    if args.port:
        api["port"] = args.port
    if args.zenoh_connect:
        api["zenoh_connect"] = args.zenoh_connect
    if args.state_dir:
        api["state_dir"] = args.state_dir
    if args.positioner:
        api["positioner"] = args.positioner
    data = s.model_dump()
    data["api"].update(api)
    if args.rig:
        data["rig"]["id"] = args.rig
    if args.store:
        data["core"]["calibration_store"] = args.store
    return Settings.model_validate(data)


class _NoQueryStrings(logging.Filter):
    """uvicorn's access log without query strings: a secret a careless client put in a URL stays out of the log
    (the API reads its token from the Authorization header only, which is never logged)."""

    def filter(self, record: logging.LogRecord) -> bool:
        a = record.args
        if isinstance(a, tuple) and len(a) == 5 and isinstance(a[2], str) and "?" in a[2]:
            record.args = (a[0], a[1], a[2].split("?", 1)[0] + "?<query redacted>", a[3], a[4])
        return True


def main(args: argparse.Namespace) -> int:
    import uvicorn

    from .app import create_app
    from .auth import check_bind, load_token

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        settings = settings_from_args(args)
        token = load_token(settings.api.token_env, settings.api.token_file)
        check_bind(settings.api.host, token)
    except ValueError as exc:
        print(f"stringpose api: {exc}", file=sys.stderr)
        return 2
    if token is None:
        print(
            f"stringpose api: no token ({settings.api.token_env} unset, no api.token_file): reads only, every "
            "request that changes the rig will be refused",
            file=sys.stderr,
        )
    app = create_app(settings, token=token)
    config = uvicorn.Config(
        app, host=settings.api.host, port=settings.api.port, workers=1, log_level=args.log_level, lifespan="on"
    )
    logging.getLogger("uvicorn.access").addFilter(_NoQueryStrings())  # after uvicorn.Config set up its logging
    server = uvicorn.Server(config)
    app.state.shutting_down = lambda: server.should_exit  # the console's endless streams end when the server stops
    server.run()
    return 0 if server.started else 1
