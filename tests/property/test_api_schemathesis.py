"""The REST API fuzzed from its own OpenAPI document (schemathesis), in process, on the fake rig.

For every operation of the document, schema-conforming (positive) and schema-violating (negative) requests,
with the right token (so validation and the handlers run) and with schemathesis' own random bearer values:

* no 5xx, ever; no request takes long (each test is bounded by a timeout);
* a refused request (4xx) changes nothing: the calibration store and the API's state directory are byte for
  byte what they were, no job was started, and no command reached the core other than read-only ones;
* without the right token every mutating operation is a 401.

Bounded and reproducible: ``max_examples`` per operation and mode, ``derandomize=True``.
Uploaded datasets with malformed content (NaN, wrong shapes, too few poses, huge, broken CSV) are covered by hand
in tests/integration/test_data_durability.py.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

schemathesis = pytest.importorskip("schemathesis")
from fastapi.testclient import TestClient  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis.errors import Unsatisfiable  # noqa: E402

from stringpose.api.app import create_app  # noqa: E402
from stringpose.api.auth import Token  # noqa: E402
from stringpose.config import Settings  # noqa: E402
from tests.support.fake_rig import FakeLink, FakeRig, LinkEmulatorPositioner  # noqa: E402

TOKEN = "schemathesis-token-0123456789abcdef"
MUTATING = {"POST", "PUT", "PATCH", "DELETE"}
READ_ONLY_COMMANDS = ("/counters",)
MAX_EXAMPLES = 15


def _app(root: Path):
    link = FakeLink(FakeRig())
    app = create_app(Settings(), token=Token(TOKEN, "test"), link=link,
                     positioner=LinkEmulatorPositioner(link, poll_s=0.0), store_root=root / "store",
                     state_dir=root / "state")  # fmt: skip
    app.state.fake_link = link
    return app


SCHEMA = schemathesis.openapi.from_dict(_app(Path("/nonexistent")).openapi())
OPERATIONS = [r.ok() for r in SCHEMA.get_all_operations()]


class Api:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.app = _app(root)
        self.client = TestClient(self.app, raise_server_exceptions=False)
        self.client.__enter__()

    def files(self) -> dict[str, bytes]:
        return {str(p.relative_to(self.root)): p.read_bytes() for p in sorted(self.root.rglob("*")) if p.is_file()}

    def jobs(self) -> list[dict]:
        return self.client.get("/api/v1/jobs").json()["jobs"]

    def settle(self, timeout_s: float = 10.0) -> None:
        """No job running (a job an accepted request started is cancelled and waited for)."""
        deadline = time.monotonic() + timeout_s
        while True:
            running = [j for j in self.jobs() if j["state"] in ("pending", "running")]
            if not running:
                return
            for j in running:
                self.client.post(f"/api/v1/jobs/{j['id']}/cancel", headers={"Authorization": f"Bearer {TOKEN}"})
            assert time.monotonic() < deadline, f"jobs do not finish: {running}"
            time.sleep(0.02)

    def commands(self) -> list[str]:
        return [k for k, _ in self.app.state.fake_link.log if not k.endswith(READ_ONLY_COMMANDS)]

    def send(self, case, token: str | None):
        kw = case.as_transport_kwargs(base_url="http://testserver")
        headers = dict(kw.get("headers") or {})
        if token is not None:
            headers["Authorization"] = f"Bearer {token}"
        req = {"method": kw["method"], "url": kw["url"], "headers": headers, "params": kw.get("params")}
        if kw.get("cookies"):
            req["cookies"] = kw["cookies"]
        if "json" in kw:
            req["json"] = kw["json"]
        elif isinstance(kw.get("data"), bytes | str):
            req["content"] = kw["data"]
        elif kw.get("data") is not None:
            req["data"] = kw["data"]
        if kw.get("files"):
            req["files"] = kw["files"]
        t0 = time.monotonic()
        r = self.client.request(**req)
        return r, time.monotonic() - t0

    def close(self) -> None:
        self.client.__exit__(None, None, None)


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    a = Api(tmp_path_factory.mktemp("schemathesis"))
    yield a
    a.close()


def _check(api: Api, case, token: str | None) -> None:
    api.settle()
    before_files, before_jobs, before_cmds = api.files(), len(api.jobs()), len(api.commands())
    r, dt = api.send(case, token)
    label = f"{case.method} {case.formatted_path}"
    assert r.status_code < 500, f"{label} -> {r.status_code}: {r.text[:500]}\n{case.as_curl_command()}"
    assert dt < 10.0, f"{label} took {dt:.1f} s"
    if case.method.upper() in MUTATING and token != TOKEN:
        assert r.status_code == 401, (label, r.status_code, r.text[:300])
    if r.status_code >= 400:
        assert len(api.jobs()) == before_jobs, f"{label} was refused ({r.status_code}) but started a job"
        assert api.commands()[before_cmds:] == [], f"{label} was refused but commanded the core"
        api.settle()
        after = api.files()
        changed = sorted(k for k in set(after) | set(before_files) if after.get(k) != before_files.get(k))
        assert not changed, f"{label} was refused ({r.status_code}: {r.text[:200]}) but changed {changed}"
        assert TOKEN not in r.text


def _settings():
    return settings(max_examples=MAX_EXAMPLES, derandomize=True, deadline=None, database=None,
                    suppress_health_check=list(HealthCheck))  # fmt: skip


@pytest.mark.timeout(120)
@pytest.mark.parametrize("op", OPERATIONS, ids=[o.label for o in OPERATIONS])
@pytest.mark.parametrize("mode", ["positive", "negative"])
def test_fuzz_with_the_token(api, op, mode):
    strategy = op.as_strategy(generation_mode=schemathesis.GenerationMode(mode))

    @_settings()
    @given(strategy)
    def run(case):
        _check(api, case, TOKEN)

    try:
        run()
    except Unsatisfiable:
        assert mode == "negative"
        pytest.skip(f"{op.label} has no parameter or body a request could violate")


@pytest.mark.timeout(120)
@pytest.mark.parametrize("op", [o for o in OPERATIONS if o.method.upper() in MUTATING],
                         ids=[o.label for o in OPERATIONS if o.method.upper() in MUTATING])  # fmt: skip
def test_fuzz_without_the_token(api, op):
    @settings(max_examples=10, derandomize=True, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(op.as_strategy())
    def run(case):
        _check(api, case, None)  # schemathesis' own random bearer value, or none

    run()


def test_the_document_has_the_operations_we_expect():
    labels = {o.label for o in OPERATIONS}
    assert "POST /api/v1/calibrations/upload" in labels and "DELETE /api/v1/jobs/{job_id}" in labels
    assert len(labels) >= 20
