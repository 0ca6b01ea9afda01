"""Homing a STOCK board (no index-latch extension) end to end: emulator --stock-board, core, API.

The core watches the live I bit in homing mode (with extra block reads in the ticks' slack), the API homes from
each first index pulse's centre exactly as from latches; the offsets must match the emulator's truth within the
uncertainty the job reports, and with the true geometry (paper Table 2) active the poses are valid and within
the calibrated bound of the emulator's true pose. No latch can prove the board kept its counters over a core
restart, but the reset sentinel can: the saved stock homing is re-sent, and dropped after a board reset.
"""

from __future__ import annotations

import contextlib
import time

import httpx
import numpy as np
import pytest
import yaml

from stringpose_client.messages import INVALIDATING_FLAGS, Flags, Keys, decode_pose
from tests.support.api_http import api_status, http_ok, wait_job
from tests.support.faultkit import BOUND_DEG, BOUND_MM
from tests.support.processes import emulator_command, free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration

TOKEN = "stock-homing-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
KEYS = Keys("rig1")





class StockRig:
    def __init__(self, tmp) -> None:
        self.tmp = tmp
        self.udp = free_udp_port()
        self.zport = free_tcp_port()
        self.http = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zport}"
        self.emu_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.url = f"http://127.0.0.1:{self.http}"
        self.config = tmp / "rig.yaml"
        self.config.write_text(yaml.safe_dump({
            "rig": {"id": "rig1"},
            "board": {"host": "127.0.0.1", "port": self.udp},
            "emulator": {"host": "127.0.0.1", "port": self.udp, "seed": 9, "index_latch": False},
            "zenoh": {"listen": [self.endpoint]},
            "core": {"calibration_store": str(tmp / "store")},
            "api": {"host": "127.0.0.1", "port": self.http, "state_dir": str(tmp / "state")},
        }))

    def emulator_cmd(self, verb: str, payload: dict | None = None) -> dict:
        return emulator_command("rig1", self.emu_endpoint, verb, payload)

    def start_core(self, stack: contextlib.ExitStack):
        self.core = stack.enter_context(
            spawn(stringpose_cmd("core", "--config", str(self.config)), self.tmp, f"core-{time.monotonic_ns()}"))
        return self.core


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("stock-rig")
    r = StockRig(tmp)
    with contextlib.ExitStack() as stack:
        r.emulator = stack.enter_context(spawn(stringpose_cmd(
            "emulator", "--config", str(r.config), "--zenoh-connect", r.endpoint, "--zenoh-listen", r.emu_endpoint),
            tmp, "emulator"))
        r.start_core(stack)
        r.api = stack.enter_context(spawn(stringpose_cmd("api", "--config", str(r.config)), tmp, "api",
                                          env={"STRINGPOSE_API_TOKEN": TOKEN}))
        wait_until(lambda: http_ok(r.url + "/healthz"), 30, "API /healthz", r.api)
        r.stack = stack
        with httpx.Client(base_url=r.url, timeout=30.0) as c:
            wait_until(lambda: api_status(c).get("board_link") == "ok", 30, "board link through the API", r.api)
        yield r


def _latest_poses(endpoint: str, n: int = 20) -> list:
    from stringpose_client.session import open_session

    s = open_session("client", [endpoint], [])
    try:
        out = []
        for _ in range(n):
            for rep in s.get(KEYS.pose_latest, timeout=5.0):
                if rep.ok is not None:
                    out.append(decode_pose(rep.ok.payload.to_bytes()))
            time.sleep(0.02)
        return out
    finally:
        s.close()


def _angle_deg(q1, q2) -> float:
    return float(np.degrees(2.0 * np.arccos(min(1.0, abs(float(np.dot(q1, q2)))))))


def test_stock_board_homes_from_the_live_index_bit_and_poses_match_the_truth(rig):
    state = rig.emulator_cmd("state")
    assert state["board"]["has_index_latch"] is False
    truth = np.array(state["true_homing_offsets_counts"])
    with httpx.Client(base_url=rig.url, timeout=30.0) as c:
        r = c.post("/api/v1/homing", json={"timeout_s": 40}, headers=AUTH)
        assert r.status_code == 202, r.text
        j = wait_job(c, r.json()["id"], 70)
        assert j["state"] == "succeeded", j["error"]
        res = j["result"]
        assert res["index_source"] == "live" and res["gesture"] is True
        err = np.abs(np.array(res["offsets_counts"]) - truth)
        bound = np.array(res["offset_uncertainty_counts"])
        assert np.all(err <= bound + 1e-9), (err.tolist(), bound.tolist())
        assert np.all(bound <= 2.5), bound  # the API refuses a pulse centre coarser than ±2 counts (+0.5 rounding)
        assert res["index_watch"]["extra_reads"] > 0  # the I bit was sampled faster than the ticks
        assert all(s["latched"] for s in j["progress"]["detail"]["strings"])
        # the saved homing has no latch fingerprint: nothing can prove a board reset absent later
        saved = (rig.tmp / "state" / "rig1" / "homing.json").read_text()
        assert '"latch_counter": null' in saved
        wait_until(lambda: api_status(c).get("homed") is True, 10, "homed in status")
        assert c.post("/api/v1/calibrations/paper-table2/activate", headers=AUTH).status_code == 200
        wait_until(lambda: (api_status(c).get("last_sample") or {}).get("calibration") == "paper-table2", 10, "table2")
        wait_until(lambda: (api_status(c).get("last_sample") or {}).get("valid") is True, 10, "valid samples")
    poses = _latest_poses(rig.endpoint)
    # a loaded host can time a read out now and then (BOARD_TIMEOUT) or stall the core, and the samples after a gap
    # are held (AFTER_GAP); nothing else may make a sample invalid
    background = int(Flags.BOARD_TIMEOUT | Flags.AFTER_GAP)
    assert poses and all(p.valid or p.flags & INVALIDATING_FLAGS & ~background == 0 for p in poses), [
        (p.seq, p.flags) for p in poses if not p.valid]
    assert sum(p.valid for p in poses) >= len(poses) // 2
    true_pose = np.array(rig.emulator_cmd("state")["truth"]["pose"])  # hold motion: the helmet stays put
    from stringpose.kinematics.rotations import quat_wxyz_from_euler_zyx

    q_true = quat_wxyz_from_euler_zyx(true_pose[3:])
    for p in (p for p in poses if p.valid):
        assert np.linalg.norm(np.array(p.pos_mm) - true_pose[:3]) < BOUND_MM
        assert _angle_deg(np.array(p.quat_wxyz), q_true) < BOUND_DEG


def test_a_restarted_core_keeps_a_stock_homing_its_reset_sentinel_proves(rig):
    """No latch can fingerprint a stock board, but the reset sentinel (a marker in spare channel 8) can."""
    saved = (rig.tmp / "state" / "rig1" / "homing.json").read_text()
    assert '"reset_sentinel": null' not in saved, saved
    rig.core.stop()
    rig.start_core(rig.stack)
    with httpx.Client(base_url=rig.url, timeout=30.0) as c:
        def resynced(what: str) -> bool:
            return what in str((api_status(c).get("resync") or {}).get("homing", ""))

        wait_until(lambda: resynced("re-sent"), 40, "the API's resync after the core restart", rig.api)
        assert "reset sentinel" in str(api_status(c).get("resync"))
        wait_until(lambda: api_status(c).get("homed") is True, 10, "homed again without homing")


def test_a_stock_board_reset_while_the_core_is_down_drops_the_saved_homing(rig):
    rig.core.stop()
    rig.emulator_cmd("power_cycle", {"down_ms": 0})
    rig.start_core(rig.stack)
    with httpx.Client(base_url=rig.url, timeout=30.0) as c:
        def dropped() -> bool:
            return "saved homing dropped" in str((api_status(c).get("resync") or {}).get("homing", ""))

        wait_until(dropped, 40, "the API's resync after the core restart", rig.api)
        st = api_status(c)
        assert st.get("homed") is False, st
        assert "reset sentinel" in str(st.get("resync")) and "restarted" in str(st.get("resync"))
        assert not (rig.tmp / "state" / "rig1" / "homing.json").exists()
