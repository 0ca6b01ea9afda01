"""The API's homing job on a stock board (no latches; the core's live-I index_watch), against the in-process fake.

The fake core's watch is a real ``FirstIndexWatch`` fed by a sweep of each string through its first index pulse
(the rig model's I line), so the job's count -> offset step is checked against the fake rig's true offsets.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from stringpose.api.app import create_app
from stringpose.api.auth import Token
from stringpose.config import Settings
from stringpose.fpga.index_watch import FirstIndexWatch
from tests.support.fake_rig import FakeLink, FakeRig, LinkEmulatorPositioner, offsets_truth

TOKEN = "unit-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


class StockFakeRig(FakeRig):
    """No latch extension; the gesture sweeps each string through its first pulse, step counts per reading."""

    def __init__(self, step_counts: float = 1.8, **kw) -> None:
        super().__init__(latches=False, **kw)
        self.step_counts = step_counts
        self.watch = FirstIndexWatch(self.model.encoder.index_spacing_counts)

    def gesture(self) -> None:
        self.gestures = getattr(self, "gestures", 0) + 1
        legs = self.gesture_legs
        if self.gestures == 1 and getattr(self, "miss_first", None):
            self.gesture_legs = [i for i in legs if i not in self.miss_first]  # a stalled host missed their pulse
        try:
            self._sweep()
        finally:
            self.gesture_legs = legs

    def _sweep(self) -> None:
        spec = self.model.encoder
        first = spec.index_counts_abs()[:, 0]
        origin = self.model.power_on_abs_counts
        w = spec.index_halfwidth_counts
        top, low = first + 200.0, first - 200.0
        n = int(400 / self.step_counts) + 1
        for leg_path in (np.linspace(top, low, n) + 0.3, np.linspace(low, top, n) + 0.7):  # down, then up
            for x in leg_path:  # (6,) continuous absolute positions of one reading
                abs_c = np.floor(x).astype(np.int64)
                live = [i in self.gesture_legs and abs(int(abs_c[i]) - int(first[i])) <= w for i in range(6)]
                counts = [int(abs_c[i] - origin[i]) if i in self.gesture_legs else 0 for i in range(6)]
                self.watch.update(counts, live)


class StockFakeLink(FakeLink):
    def _core(self, verb: str, m: dict) -> dict:
        out = super()._core(verb, m)
        r = self.rig
        if verb == "homing" and m.get("action") == "enter":
            r.watch.reset()
        if verb == "counters":
            out["index_source"] = "live"
            out["index_watch"] = {**r.watch.as_dict(), "extra_reads": 0, "extra_failed": 0, "active": r.homing_mode}
            out["board_info"] = {**out["board_info"], "has_index_latch": False}
            out["latches_error"] = "stock board"
        return out


def _client(tmp_path, rig):
    link = StockFakeLink(rig)
    app = create_app(
        Settings(), token=Token(TOKEN, "test"), link=link, positioner=LinkEmulatorPositioner(link, poll_s=0.0),
        store_root=tmp_path / "store", state_dir=tmp_path / "state",
    )  # fmt: skip
    app.state.fake_link = link
    return TestClient(app)


def _home(c: TestClient, timeout_s: float = 10.0) -> dict:
    r = c.post("/api/v1/homing", json={"timeout_s": timeout_s}, headers=AUTH)
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        j = c.get(f"/api/v1/jobs/{r.json()['id']}", params={"wait_s": 1.0}).json()
        if j["state"] in ("succeeded", "failed", "cancelled"):
            return j
    raise AssertionError("homing job did not end")


@pytest.mark.parametrize("step_counts", [0.4, 1.8, 4.5])
def test_stock_homing_finds_the_true_offsets_within_its_uncertainty(tmp_path, step_counts):
    rig = StockFakeRig(step_counts=step_counts)
    with _client(tmp_path, rig) as c:
        c.app.state.service.poll_s = 0.001
        j = _home(c)
        assert j["state"] == "succeeded", j
        res = j["result"]
        assert res["index_source"] == "live"
        err = np.abs(np.array(res["offsets_counts"]) - offsets_truth(rig))
        assert np.all(err <= np.array(res["offset_uncertainty_counts"]) + 1e-9), (err, res)
        assert rig.offsets is not None and not rig.homing_mode
        saved = c.get("/api/v1/status").json()["saved_homing"]
        assert saved["offsets_counts"] == res["offsets_counts"]
        assert saved.get("latch_counter") is None  # nothing to prove a later board reset absent


def test_a_pulse_seen_too_coarsely_fails_the_job_and_sets_nothing(tmp_path):
    rig = StockFakeRig(step_counts=4.99)
    with _client(tmp_path, rig) as c:
        c.app.state.service.poll_s = 0.001
        svc = c.app.state.service
        import stringpose.api.service as service_mod

        old = service_mod._LiveIndexObserver.max_uncertainty_counts
        service_mod._LiveIndexObserver.max_uncertainty_counts = 0.25
        try:
            j = _home(c, timeout_s=2.0)
        finally:
            service_mod._LiveIndexObserver.max_uncertainty_counts = old
        assert j["state"] == "failed", j
        assert "too coarsely" in j["error"] and "more slowly" in j["error"]
        assert rig.offsets is None and not rig.homing_mode
        assert svc.homing_file.load() is None


def test_stock_homing_timeout_names_the_strings_never_seen(tmp_path):
    rig = StockFakeRig()
    rig.gesture_legs = [0, 1, 2, 4]
    with _client(tmp_path, rig) as c:
        c.app.state.service.poll_s = 0.001
        j = _home(c, timeout_s=0.3)
        assert j["state"] == "failed" and "[4, 6]" in j["error"] and "never passed" in j["error"]
        assert rig.offsets is None


def test_a_saved_stock_homing_is_dropped_when_the_core_restarts(tmp_path):
    rig = StockFakeRig()
    with _client(tmp_path, rig) as c:
        c.app.state.service.poll_s = 0.001
        assert _home(c)["state"] == "succeeded"
        link = c.app.state.fake_link
        c.portal.call(_restart, link)
        svc = c.app.state.service
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (not svc.resync_log or svc.resync_log[-1]["epoch"] != link.core_epoch
                                               or "homing" not in svc.resync_log[-1]):
            time.sleep(0.05)
        entry = svc.resync_log[-1]
        assert "saved homing dropped" in entry["homing"] and "no index-latch fingerprint" in entry["homing"]
        assert rig.offsets is None and svc.homing_file.load() is None


async def _restart(link):
    link.core_down()
    link.core_up()


def test_a_pulse_missed_in_the_first_gesture_is_found_by_a_repeated_one(tmp_path):
    rig = StockFakeRig()
    rig.miss_first = [1, 4]
    with _client(tmp_path, rig) as c:
        c.app.state.service.poll_s = 0.001
        j = _home(c)
        assert j["state"] == "succeeded", j
        assert j["result"]["gestures"] == 2 and rig.gestures == 2
        assert j["result"]["offsets_counts"] == offsets_truth(rig)


def test_gestures_are_repeated_only_a_few_times(tmp_path):
    rig = StockFakeRig()
    rig.gesture_legs = [0, 1, 2, 3, 4]  # string 6 never reaches its index
    with _client(tmp_path, rig) as c:
        c.app.state.service.poll_s = 0.001
        j = _home(c, timeout_s=3.0)
        assert j["state"] == "failed" and "[6]" in j["error"]
        assert rig.gestures == c.app.state.service.live_gesture_attempts == 3
