"""The reset sentinel end to end: `stringpose emulator` + `stringpose core` on free loopback ports.

A board power-cycled faster than ``outage_unhome_ms`` used to keep its homing, and valid poses millimetres off
followed. The core now arms a marker in a spare channel at homing and checks it in every block (see
stringpose.core.runtime). Here: the homing command's marker contract, a power cycle without any outage, and the
fallback for a board without a sentinel (a read outage longer than unverified_outage_unhome_ms unhomes).
"""

from __future__ import annotations

import contextlib

import msgpack
import pytest
import yaml

from stringpose.config import PUBLISHED_CALIBRATION_FILE
from stringpose_client.messages import Flags, Keys, encode_map
from stringpose_client.subscriber import PoseSubscriber
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration
RIG = "sentinel"
KEYS = Keys(RIG)


class Rig:
    def __init__(self, tmp, stack: contextlib.ExitStack, reset_sentinel: bool) -> None:
        udp = free_udp_port()
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        cfg = tmp / "core.yaml"
        cfg.write_text(yaml.safe_dump({
            "rig": {"id": RIG}, "board": {"port": udp, "reset_sentinel": reset_sentinel},
            "zenoh": {"listen": [ep]}, "core": {"unverified_outage_unhome_ms": 20.0}}))  # fmt: skip
        self.core = stack.enter_context(spawn(stringpose_cmd(
            "core", "--config", str(cfg), "--calibration", str(PUBLISHED_CALIBRATION_FILE),
            "--calibration-id", "table2"), tmp, "core"))  # fmt: skip
        self.emulator = stack.enter_context(spawn(stringpose_cmd(
            "emulator", "--port", str(udp), "--rig", RIG, "--zenoh-connect", ep, "--motion", "walk",
            "--seed", "5"), tmp, "emulator"))  # fmt: skip
        self.sub = PoseSubscriber(RIG, [ep], stale_after_ms=100, open_timeout_s=30)
        stack.callback(self.sub.close)
        wait_until(lambda: self.sub.latest() is not None, 60, "first pose sample", self.core)
        wait_until(lambda: self.counters()["board_link"] == "ok", 30, "board identified", self.core)
        wait_until(self.emulator_reachable, 30, "the emulator on Zenoh", self.emulator)

    def emulator_reachable(self) -> bool:
        replies = list(self.sub.session.get(f"{KEYS.emulator_cmd}/state", payload=encode_map({}), timeout=1.0))
        return any(r.ok is not None for r in replies)

    def call(self, key: str, payload: dict | None = None) -> dict:
        replies = list(self.sub.session.get(key, payload=encode_map(payload or {}), timeout=5.0))
        oks = [r.ok for r in replies if r.ok is not None]
        assert oks, f"no reply from {key}"
        return msgpack.unpackb(oks[0].payload.to_bytes())

    def counters(self) -> dict:
        return self.call(KEYS.cmd_counters, {"latches": False})

    def emu(self, verb: str, payload: dict | None = None) -> dict:
        r = self.call(f"{KEYS.emulator_cmd}/{verb}", payload)
        assert r.get("ok"), r
        return r

    def true_offsets(self) -> list[int]:
        return self.emu("state")["true_homing_offsets_counts"]

    def valid_now(self) -> bool:
        s = self.sub.latest()
        return s is not None and s.valid


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    with contextlib.ExitStack() as stack:
        yield Rig(tmp_path_factory.mktemp("sentinel"), stack, reset_sentinel=True)


def test_enter_arms_a_marker_and_set_offsets_checks_it(rig):
    r = rig.call(KEYS.cmd_homing, {"action": "enter"})
    assert r["ok"] and isinstance(r["reset_sentinel"], int) and r["reset_sentinel"] != 0, r
    marker = r["reset_sentinel"]
    offsets = rig.true_offsets()
    wrong = rig.call(KEYS.cmd_homing, {"action": "set_offsets", "offsets_counts": offsets,
                                       "reset_sentinel": marker + 1})
    assert not wrong["ok"] and "reset sentinel" in wrong["error"] and "home the encoders again" in wrong["error"]
    assert not rig.counters()["homed"], "a refused set_offsets changed the homing"
    ok = rig.call(KEYS.cmd_homing, {"action": "set_offsets", "offsets_counts": offsets, "reset_sentinel": marker})
    assert ok["ok"] and ok["homed"] and ok["reset_sentinel"] == marker, ok
    assert rig.call(KEYS.cmd_homing, {"action": "leave"})["ok"]
    assert rig.counters()["reset_sentinel"] == marker
    wait_until(rig.valid_now, 10, "valid samples after homing", rig.core)


def test_a_power_cycle_with_no_outage_unhomes_at_once(rig):
    if not rig.counters()["homed"]:
        assert rig.call(KEYS.cmd_homing, {"action": "set_offsets", "offsets_counts": rig.true_offsets()})["ok"]
    wait_until(rig.valid_now, 10, "valid samples before the power cycle", rig.core)
    seen: list = []
    rig.sub.on_sample = seen.append
    try:
        rig.emu("power_cycle", {"down_ms": 0})
        wait_until(lambda: not rig.counters()["homed"], 5, "homing cleared by the sentinel", rig.core)
    finally:
        rig.sub.on_sample = None
    c = rig.counters()
    assert "reset sentinel" in c["homing_lost_reason"] and c["reset_sentinel"] is None, c
    # after the first NOT_HOMED sample, nothing is valid again until homed again
    first = next(i for i, s in enumerate(seen) if s.flags & Flags.NOT_HOMED)
    assert not any(s.valid for s in seen[first:])
    # homing again (set_offsets without a marker) arms a fresh one
    r = rig.call(KEYS.cmd_homing, {"action": "set_offsets", "offsets_counts": rig.true_offsets()})
    assert r["ok"] and isinstance(r["reset_sentinel"], int), r
    wait_until(rig.valid_now, 10, "valid samples after homing again", rig.core)


def test_homing_commands_refuse_a_malformed_marker(rig):
    for bad in ("7", 1 << 23, True, 1.5):
        r = rig.call(KEYS.cmd_homing, {"action": "set_offsets", "offsets_counts": [0] * 6, "reset_sentinel": bad})
        assert not r["ok"] and "reset_sentinel" in r["error"], (bad, r)
    r = rig.call(KEYS.cmd_homing, {"action": "enter", "reset_sentinel": 5})
    assert not r["ok"] and "only for action 'set_offsets'" in r["error"]


def test_without_a_sentinel_a_short_outage_unhomes(tmp_path):
    with contextlib.ExitStack() as stack:
        rig = Rig(tmp_path, stack, reset_sentinel=False)
        r = rig.call(KEYS.cmd_homing, {"action": "set_offsets", "offsets_counts": rig.true_offsets()})
        assert r["ok"] and r["homed"] and r["reset_sentinel"] is None, r
        wait_until(rig.valid_now, 10, "valid samples after homing", rig.core)
        rig.emu("fault", {"kind": "silent"})
        try:
            wait_until(lambda: not rig.counters()["homed"], 5, "homing cleared after the outage", rig.core)
        finally:
            rig.emu("fault", {"kind": "clear"})
        c = rig.counters()
        assert "no armed reset sentinel" in c["homing_lost_reason"], c
        wait_until(lambda: rig.counters()["board_link"] == "ok", 10, "board back", rig.core)
        s = rig.sub.latest()
        assert s is not None and not s.valid and s.flags & Flags.NOT_HOMED
