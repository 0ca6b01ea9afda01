"""Bearer-token authentication for every endpoint that changes anything.

The token comes from an environment variable (``api.token_env``, default ``STRINGPOSE_API_TOKEN``) or a file
(``api.token_file``; first line, surrounding whitespace stripped). It is compared with ``hmac.compare_digest``
and never logged or echoed. Without a configured token the mutating endpoints refuse every request, and the
server refuses to bind a non-loopback address (see ``check_bind``).
"""

from __future__ import annotations

import hmac
import ipaddress
import os
from pathlib import Path
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .errors import Unauthorized

MIN_TOKEN_LENGTH = 16

bearer_scheme = HTTPBearer(auto_error=False, description="API token (STRINGPOSE_API_TOKEN or api.token_file)")


class Token:
    """A secret that does not print itself."""

    __slots__ = ("_value", "source")

    def __init__(self, value: str, source: str) -> None:
        self._value = value.encode()
        self.source = source

    def matches(self, given: str) -> bool:
        return hmac.compare_digest(self._value, given.encode())

    def __repr__(self) -> str:
        return f"Token(<hidden>, source={self.source!r})"

    __str__ = __repr__


def load_token(token_env: str, token_file: Path | None, environ: dict[str, str] | None = None) -> Token | None:
    """The configured token, or None. Raises ValueError for a token that is too short or an unreadable file."""
    env = os.environ if environ is None else environ
    value, source = env.get(token_env, ""), f"environment variable {token_env}"
    if not value and token_file is not None:
        try:
            value = Path(token_file).read_text().strip().splitlines()[0].strip() if Path(token_file).exists() else ""
        except (OSError, IndexError) as exc:
            raise ValueError(
                f"API token file {token_file} cannot be read ({exc}); fix it or unset api.token_file"
            ) from None
        source = f"file {token_file}"
    if not value:
        return None
    if len(value) < MIN_TOKEN_LENGTH:
        raise ValueError(
            f"the API token from {source} has {len(value)} characters; use at least {MIN_TOKEN_LENGTH} "
            "(e.g. `python -c 'import secrets; print(secrets.token_urlsafe(32))'`)"
        )
    return Token(value, source)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind(host: str, token: Token | None) -> None:
    """Refuse (ValueError) to serve a non-loopback address without a token."""
    if not is_loopback(host) and token is None:
        raise ValueError(
            f"refusing to bind {host}: a non-loopback address needs an API token; set STRINGPOSE_API_TOKEN "
            "(or api.token_file) or bind 127.0.0.1"
        )


async def require_token(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]
) -> None:
    """FastAPI dependency: 401 unless the request carries ``Authorization: Bearer <the token>``."""
    token: Token | None = request.app.state.token
    if token is None:
        raise Unauthorized(
            "this API has no token configured, so nothing may be changed through it; set STRINGPOSE_API_TOKEN "
            "(or api.token_file) and restart the API"
        )
    if credentials is None or credentials.scheme.lower() != "bearer":
        raise Unauthorized("this endpoint changes the rig and needs 'Authorization: Bearer <token>'")
    if not token.matches(credentials.credentials):
        raise Unauthorized("the bearer token is not the configured API token")
