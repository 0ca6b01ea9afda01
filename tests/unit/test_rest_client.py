"""The REST client: typed errors carrying the server's message, jobs followed to the end, against the real app
(on the API's in-process fake rig) and against canned answers."""

from __future__ import annotations

import json

import httpx
import pytest

from stringpose_client.rest import (
    ApiClient,
    ApiUnreachable,
    BadRequest,
    Conflict,
    CoreRefused,
    JobCancelled,
    JobFailed,
    NotFound,
    PayloadTooLarge,
    ServerError,
    Unauthorized,
    Unavailable,
    load_token,
)
from tests.support.processes import free_tcp_port

from .test_api_http import make_client, synthetic_dataset
from .test_api_jobs import TOKEN


@pytest.fixture
def api(tmp_path):
    with make_client(tmp_path) as tc, ApiClient("http://testserver", token=TOKEN, transport=tc._transport) as c:
        yield c


def test_reads_and_typed_errors_against_the_real_app(api, tmp_path):
    assert api.healthz()["ok"] is True
    st = api.status()
    assert st["rig_id"] == "rig1" and "core" in st
    ids = [c["id"] for c in api.calibrations()["calibrations"]]
    assert "paper-table2" in ids and "designed" in ids
    assert api.calibration("paper-table2")["id"] == "paper-table2"
    assert "stringpose_core_alive" in api.metrics()

    with pytest.raises(NotFound) as e:
        api.calibration("no-such-calibration")
    assert e.value.status == 404 and "no-such-calibration" in str(e.value) and e.value.code == "not_found"
    with pytest.raises(NotFound):
        api.job("job-that-never-was")

    anon = ApiClient("http://testserver", transport=api._http._transport)
    anon.token = None
    with pytest.raises(Unauthorized) as e:
        anon.activate("paper-table2")
    assert e.value.status == 401 and "token" in str(e.value).lower()

    with pytest.raises(BadRequest) as e:
        api.calibrate_dataset({"raw_lengths_mm": [[40.0] * 6] * 3, "poses": [[0.0] * 6] * 3})
    assert e.value.status == 422 and "at least" in str(e.value)
    body = json.dumps({"raw_lengths_mm": [[float("nan")] * 6] * 30, "poses": [[0.0] * 6] * 30})  # NaN literals
    with pytest.raises(BadRequest, match="NaN|finite|nan"):
        api.upload_dataset(body, content_type="application/json")


def test_a_dataset_job_followed_to_its_result(api):
    seen = []
    job = api.calibrate_dataset(synthetic_dataset(), note="from the client test")
    assert job.kind == "calibration" and job.id
    done = api.wait(job.id, timeout_s=60, poll_s=0.2, on_progress=seen.append)
    assert done.state == "succeeded" and seen and seen[-1].state == "succeeded"
    cal_id = done.result["calibration_id"]
    assert any(c["id"] == cal_id for c in api.calibrations()["calibrations"])
    assert api.activate(cal_id)["id"] == cal_id
    assert api.active_calibration()["pointer"]["id"] == cal_id
    csv_text = api.calibration_dataset(cal_id, "csv")
    job2 = api.upload_dataset(csv_text, content_type="text/csv")
    assert api.wait(job2.id, timeout_s=60, poll_s=0.2).state == "succeeded"
    with pytest.raises(Conflict, match="already ended"):
        api.cancel(job2.id)


# ---------------------------------------------------------------- canned answers (no server)
def canned(status: int, body: dict | str):
    def handler(request: httpx.Request) -> httpx.Response:
        if isinstance(body, str):
            return httpx.Response(status, text=body)
        return httpx.Response(status, json=body)

    return ApiClient("http://x", token="t" * 20, transport=httpx.MockTransport(handler))


@pytest.mark.parametrize(
    ("status", "cls"),
    [(400, BadRequest), (401, Unauthorized), (404, NotFound), (409, Conflict), (413, PayloadTooLarge),
     (422, BadRequest), (500, ServerError), (502, CoreRefused), (503, Unavailable)],
)  # fmt: skip
def test_status_codes_map_to_typed_errors_with_the_message(status, cls):
    c = canned(status, {"error": f"what was wrong ({status}) and what to do", "code": "c", "detail": {"k": 1}})
    with pytest.raises(cls) as e:
        c.status()
    assert str(e.value) == f"what was wrong ({status}) and what to do"
    assert e.value.status == status and e.value.detail == {"k": 1} and e.value.method == "GET"


def test_fastapi_default_and_plain_text_bodies():
    with pytest.raises(NotFound, match="Not Found"):
        canned(404, {"detail": "Not Found"}).status()
    with pytest.raises(ServerError, match="boom"):
        canned(500, "boom").status()


def test_wait_raises_with_the_jobs_error():
    states = iter(["running", "failed"])

    def handler(request: httpx.Request) -> httpx.Response:
        st = next(states)
        return httpx.Response(200, json={"id": "j1", "kind": "homing", "state": st,
                                         "error": "string(s) [3] never passed their first index pulse" if st ==
                                         "failed" else None, "progress": {"step": 5, "total": 6, "message": "m"}})

    c = ApiClient("http://x", transport=httpx.MockTransport(handler))
    with pytest.raises(JobFailed, match=r"homing job j1 failed: string\(s\) \[3\] never passed") as e:
        c.wait("j1", poll_s=0.01)
    assert e.value.job.progress.step == 5
    c2 = ApiClient("http://x", transport=httpx.MockTransport(
        lambda r: httpx.Response(200, json={"id": "j2", "kind": "evaluation", "state": "cancelled", "error": "by you"})
    ))
    with pytest.raises(JobCancelled, match="by you"):
        c2.wait("j2", poll_s=0.01)


def test_no_server_is_api_unreachable_with_a_hint():
    port = free_tcp_port()
    with pytest.raises(ApiUnreachable, match=f"no API answered at http://127.0.0.1:{port}.*stringpose api"):
        ApiClient(f"http://127.0.0.1:{port}", timeout_s=2).status()


def test_token_sources(tmp_path, monkeypatch):
    monkeypatch.setenv("STRINGPOSE_API_TOKEN", "from-env-0123456789")
    assert load_token() == "from-env-0123456789"
    f = tmp_path / "tok"
    f.write_text("from-file-0123456789\nsecond line ignored\n")
    assert load_token(token_file=f) == "from-file-0123456789"
    assert load_token("explicit") == "explicit"
    f.write_text("\n")
    with pytest.raises(ValueError, match="empty"):
        load_token(token_file=f)
    with pytest.raises(ValueError, match="cannot read"):
        load_token(token_file=tmp_path / "missing")


def test_authorization_header_only_on_changes():
    seen = []

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append((request.method, request.url.raw_path.decode(), request.headers.get("authorization")))
        return httpx.Response(200, json={"id": "paper-table2", "previous": None, "activated_at": "t"})

    c = ApiClient("http://x", token="secret-token-0123456789", transport=httpx.MockTransport(handler))
    c.calibrations()
    c.activate("paper-table2")
    c.activate("a/../b")  # an id never changes the path
    assert seen[0][2] is None and seen[1][2] == "Bearer secret-token-0123456789"
    assert seen[2][1] == "/api/v1/calibrations/a%2F..%2Fb/activate"
    assert json.dumps(seen)
