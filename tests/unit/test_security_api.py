"""Security of the control plane, found from the app itself so that a new endpoint cannot slip through.

* Every mutating route (POST/PUT/PATCH/DELETE) -- taken from the app's OpenAPI document AND from its router (a
  route hidden from the schema must not escape) -- refuses without the token, with a wrong one, with another
  scheme, with the token's prefix, and changes nothing (store files, commands to the core).
* Reads change nothing either: every GET of the document, called, sends no command and writes no file.
* The token is compared in constant time (hmac.compare_digest; no ``==`` on a token anywhere in the API package)
  and never appears in any log record at any level, nor in a response, right or wrong.
* A non-loopback bind without a token is refused, whatever the spelling of the address.
"""

from __future__ import annotations

import ast
import inspect
import logging
import re
from pathlib import Path

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

import stringpose.api as api_pkg
from stringpose.api import auth
from stringpose.api.app import create_app
from stringpose.api.auth import Token, check_bind, is_loopback
from stringpose.config import Settings
from tests.support.fake_rig import FakeLink, FakeRig, LinkEmulatorPositioner

TOKEN = "security-test-token-0123456789abcdef"
MUTATING = {"post", "put", "patch", "delete"}
READ_ONLY_COMMANDS = ("/counters",)  # the core's counters query changes nothing (the API reads status with it)


THE_TOKEN = Token(TOKEN, "test")


def make_client(tmp_path: Path, token: Token | None = THE_TOKEN) -> TestClient:
    link = FakeLink(FakeRig())
    app = create_app(Settings(), token=token, link=link, positioner=LinkEmulatorPositioner(link, poll_s=0.0),
                     store_root=tmp_path / "store", state_dir=tmp_path / "state")  # fmt: skip
    app.state.fake_link = link
    return TestClient(app)


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def walk_routes(routes) -> list[APIRoute]:
    """Every APIRoute of an app, through included routers (also those hidden from the schema)."""
    out = []
    for r in routes:
        if isinstance(r, APIRoute):
            out.append(r)
        elif hasattr(r, "include_context"):  # FastAPI >= 0.16x keeps included routers as objects
            out += walk_routes(r.include_context.included_router.routes)
        elif hasattr(r, "routes"):
            out += walk_routes(r.routes)
    return out


def mutating_from_openapi(app) -> set[tuple[str, str]]:
    return {(m, p) for p, ops in app.openapi()["paths"].items() for m in ops if m in MUTATING}


def fill(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "paper-table2", path)


@pytest.fixture
def client(tmp_path):
    with make_client(tmp_path) as c:
        yield c


def test_the_schema_and_the_router_list_the_same_mutating_routes(client):
    from_router = {(m.lower(), r.path) for r in walk_routes(client.app.routes) for m in r.methods
                   if m.lower() in MUTATING}  # fmt: skip
    from_schema = mutating_from_openapi(client.app)
    assert from_schema, "the OpenAPI document lists no mutating endpoint: the walk below would prove nothing"
    assert from_router == from_schema, f"hidden from the schema: {from_router - from_schema}"
    # every one says in the document that it needs the bearer token
    for p, ops in client.app.openapi()["paths"].items():
        for m, op in ops.items():
            if m in MUTATING:
                assert {"HTTPBearer": []} in op.get("security", []), (m, p)


@pytest.mark.parametrize(
    "headers",
    [
        {},
        {"Authorization": "Bearer wrong-token-wrong-token-wrong"},
        {"Authorization": f"Bearer {TOKEN[:-1]}"},  # a prefix
        {"Authorization": f"Bearer {TOKEN}x"},  # a suffix
        {"Authorization": f"Basic {TOKEN}"},
        {"Authorization": TOKEN},
        {"Authorization": "Bearer "},
        {"X-Api-Token": TOKEN},
    ],
    ids=["none", "wrong", "prefix", "suffix", "basic", "no-scheme", "empty", "other-header"],
)
def test_every_mutating_endpoint_refuses_without_the_right_token(client, tmp_path, headers):
    before = files(tmp_path)
    routes = sorted(mutating_from_openapi(client.app))
    for method, path in routes:
        for body in (None, {}):
            r = client.request(method, fill(path), json=body, headers=headers)
            assert r.status_code == 401, (method, path, headers, r.status_code, r.text[:300])
            assert r.headers.get("www-authenticate") == "Bearer"
            assert TOKEN not in r.text
    assert files(tmp_path) == before
    assert [k for k, _ in client.app.state.fake_link.log if not k.endswith(READ_ONLY_COMMANDS)] == []


def test_without_a_configured_token_every_mutating_endpoint_refuses(tmp_path):
    with make_client(tmp_path, token=None) as c:
        for method, path in sorted(mutating_from_openapi(c.app)):
            r = c.request(method, fill(path), headers={"Authorization": f"Bearer {TOKEN}"})
            assert r.status_code == 401 and "no token configured" in r.json()["error"], (method, path)


def test_reads_change_nothing(client, tmp_path):
    before = files(tmp_path)
    n = 0
    for p, ops in client.app.openapi()["paths"].items():
        if "get" in ops:
            r = client.get(fill(p))
            assert r.status_code < 500, (p, r.status_code, r.text[:300])
            n += 1
    assert n >= 10
    assert files(tmp_path) == before
    assert [k for k, _ in client.app.state.fake_link.log if not k.endswith(READ_ONLY_COMMANDS)] == []


def test_the_right_token_is_accepted(client):
    r = client.post("/api/v1/calibrations/paper-table2/activate", headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 200, r.text  # so the 401s above are about the token, not a broken route


# ---------------------------------------------------------------- constant time, never logged
def test_token_comparison_is_constant_time():
    src = inspect.getsource(Token.matches)
    assert "hmac.compare_digest" in src or "secrets.compare_digest" in src
    t = Token(TOKEN, "test")
    assert t.matches(TOKEN) and not t.matches(TOKEN[:-1]) and not t.matches("") and not t.matches(TOKEN + " ")


def test_no_token_is_compared_with_eq_anywhere_in_the_api():
    """An ``==``/``!=``/``in`` on anything named like a token or credential would be a timing leak."""
    offenders = []
    for path in Path(api_pkg.__file__).parent.rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Compare) and any(
                isinstance(op, ast.Eq | ast.NotEq | ast.In | ast.NotIn) for op in node.ops
            ):
                names = [ast.unparse(x) for x in (node.left, *node.comparators)]
                if any(re.search(r"token|credential|secret|password", n, re.I) and "is None" not in n
                       for n in names):  # fmt: skip
                    offenders.append(f"{path.name}:{node.lineno}: {ast.unparse(node)}")
    # comparing the scheme name is fine; comparing a secret is not
    offenders = [o for o in offenders if "scheme" not in o]
    assert offenders == [], offenders


def test_the_token_never_appears_in_logs_or_responses(tmp_path, caplog):
    wrong = "a-wrong-token-that-may-be-someone-elses-0123"
    caplog.set_level(logging.DEBUG)
    with make_client(tmp_path) as c:
        for headers in ({"Authorization": f"Bearer {TOKEN}"}, {"Authorization": f"Bearer {wrong}"}):
            for method, path in sorted(mutating_from_openapi(c.app)):
                r = c.request(method, fill(path), json={}, headers=headers)
                assert TOKEN not in r.text and wrong not in r.text
            c.get("/api/v1/status", headers=headers)
            c.get("/metrics", headers=headers)
    text = "\n".join(f"{r.name} {r.levelname} {r.getMessage()} {r.args!r} {r.exc_text or ''}" for r in caplog.records)
    assert caplog.records, "nothing was logged at all: the check would prove nothing"
    assert TOKEN not in text and wrong not in text
    assert TOKEN not in repr(Token(TOKEN, "x")) and TOKEN not in str(Token(TOKEN, "x"))


# ---------------------------------------------------------------- bind rules
@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.10", "10.0.0.1", "example.org", "127.1", "localhost.",
                                  "::ffff:127.0.0.1", "0", ""])  # fmt: skip
def test_non_loopback_bind_without_token_is_refused(host):
    with pytest.raises(ValueError, match="non-loopback"):
        check_bind(host, None)
    check_bind(host, Token(TOKEN, "test"))  # with a token it may


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "localhost"])
def test_loopback_bind_without_token_is_allowed(host):
    assert is_loopback(host)
    check_bind(host, None)


def test_auth_module_documents_the_rules():
    doc = auth.__doc__ or ""
    assert "compare_digest" in doc and "non-loopback" in doc
