"""Processes killed (SIGKILL) and restarted, alone and in pairs in both orders: emulator (the board), core, API and
a subscriber process (``stringpose record``). Real processes on free loopback ports; the rig is homed through the
API (a real homing job: gesture, index latches, offsets), the emulator's true geometry (Table 2) is the active
calibration, and an observer in the test (a PoseSubscriber, a Zenoh peer of both the core and the emulator)
judges every sample against the emulator's ground truth (tests/support/faultkit.py).

What must hold in every scenario: no sample is ever valid while its pose is off the truth (0.5 mm / 0.2 deg);
what survives a restart survives it by itself:

* a subscriber or the API dying changes nothing for the core (same pid, valid samples throughout);
* the core dying: its liveliness token disappears; restarted, the API re-sends the saved homing and the active
  calibration (the board stayed powered), so valid samples come back without re-homing;
* the board (emulator) restarting: its counters restart, so the homing is void: the core flags every sample
  (BOARD_TIMEOUT, then NOT_HOMED) and the API drops its saved homing -- in every order of restarting the board
  and the core -- and the rig is valid again only after homing again;
* the API and the core both dying, restarted in either order: homing and calibration are re-sent.

Per scenario the time without samples, the time until valid samples again and how they came back go to a table
printed at the end (``pytest -s``) and to ``STRINGPOSE_RESTART_REPORT`` (JSON) if set.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

import httpx
import msgpack
import pytest
import yaml

from stringpose_client.messages import INVALIDATING_FLAGS, Flags, Keys, encode_map
from stringpose_client.recorder import Recording
from stringpose_client.subscriber import PoseSubscriber
from tests.support.faultkit import SampleRecorder, TruthRecorder, check_against_truth, flags_text, now_ns
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration
BACKGROUND = int(Flags.BOARD_TIMEOUT | Flags.AFTER_GAP)

RIG = "restarts"
KEYS = Keys(RIG)
TOKEN = "restart-test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
OUTAGE_S = 1.0  # core.outage_unhome_ms (default)
INVALIDATING = int(INVALIDATING_FLAGS)


class Rig:
    def __init__(self, tmp: Path, stack: contextlib.ExitStack) -> None:
        self.tmp = tmp
        self.stack = stack
        self.udp = free_udp_port()
        self.http = free_tcp_port()
        self.ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.emu_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.url = f"http://127.0.0.1:{self.http}"
        self.cfg = tmp / "rig.yaml"
        self.cfg.write_text(yaml.safe_dump({
            "rig": {"id": RIG}, "board": {"port": self.udp}, "zenoh": {"listen": [self.ep]},
            "core": {"calibration_store": str(tmp / "store")},
            "emulator": {"port": self.udp, "motion": "walk", "seed": 4, "robot_speed_mm_s": 250.0,
                         "robot_speed_deg_s": 180.0, "robot_settle_s": 0.02},
            "api": {"port": self.http, "state_dir": str(tmp / "api-state"), "zenoh_connect": [self.ep]},
        }))  # fmt: skip
        self.procs: dict[str, object] = {}
        self.n = 0
        self.results: list[dict] = []

    # ---------------------------------------------------------------- processes
    def start(self, name: str) -> None:
        self.n += 1
        if name == "emulator":
            args = stringpose_cmd("emulator", "--config", str(self.cfg), "--zenoh-connect", self.ep,
                                  "--zenoh-listen", self.emu_ep)  # fmt: skip
            env = None
        elif name == "core":
            args, env = stringpose_cmd("core", "--config", str(self.cfg)), None
        elif name == "api":
            args, env = stringpose_cmd("api", "--config", str(self.cfg)), {"STRINGPOSE_API_TOKEN": TOKEN}
        else:  # the subscriber process: a recorder
            self.recording = self.tmp / f"rec-{self.n}.sprec"
            args = stringpose_cmd("record", str(self.recording), "--config", str(self.cfg), "--quiet")
            env = None
        self.procs[name] = self.stack.enter_context(spawn(args, self.tmp, f"{name}-{self.n}", env=env))

    def kill(self, name: str) -> None:
        self.procs[name].kill()

    def wait_api(self) -> None:
        wait_until(lambda: self._http_ok("/healthz"), 60, "API up", self.procs["api"])

    def _http_ok(self, path: str) -> bool:
        try:
            return httpx.get(self.url + path, timeout=1.0).status_code == 200
        except httpx.HTTPError:
            return False

    def status(self) -> dict:
        try:
            return httpx.get(self.url + "/api/v1/status", timeout=2.0).json()
        except (httpx.HTTPError, ValueError):
            return {}

    def call(self, key: str, payload: dict | None = None) -> dict | None:
        for r in self.sub.session.get(key, payload=encode_map(payload or {}), timeout=3.0):
            if r.ok is not None:
                return msgpack.unpackb(r.ok.payload.to_bytes())
        return None

    def home_via_api(self) -> None:
        with httpx.Client(base_url=self.url, timeout=30.0) as c:
            r = c.post("/api/v1/homing", json={"timeout_s": 60}, headers=AUTH)
            assert r.status_code == 202, r.text
            jid = r.json()["id"]
            deadline = time.monotonic() + 90
            while (j := c.get(f"/api/v1/jobs/{jid}", params={"wait_s": 2.0}).json())["state"] not in (
                    "succeeded", "failed", "cancelled"):  # fmt: skip
                assert time.monotonic() < deadline, j
            assert j["state"] == "succeeded", (j.get("error"), j.get("progress"))
        wait_until(lambda: (s := self.sub.latest()) is not None and s.valid, 20, "valid after homing")

    def home_with_true_offsets(self) -> None:
        """Homing again after a board restart, the short way: the emulator's true offsets to the core (the API's
        homing job was exercised by the fixture; here only 'valid again after homing, never before' matters)."""
        state = None
        deadline = time.monotonic() + 30
        while state is None:
            state = self.call(f"{KEYS.emulator_cmd}/state")
            assert state is not None or time.monotonic() < deadline, "the emulator does not answer"
        for _ in range(5):  # a refusal ending "-- retry" is transient (the board did not answer in time): retry
            r = self.call(KEYS.cmd_homing, {"action": "set_offsets",
                                            "offsets_counts": state["true_homing_offsets_counts"]})
            if not (r and not r["ok"] and str(r.get("error", "")).endswith("-- retry")):
                break
            time.sleep(0.2)
        assert r and r["ok"], r
        wait_until(lambda: (s := self.sub.latest()) is not None and s.valid, 20, "valid after homing")

    def valid_now(self) -> bool:
        s = self.sub.latest()
        return s is not None and s.valid and time.monotonic_ns() - s.t_mono_ns < 200_000_000


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("restarts")
    with contextlib.ExitStack() as stack:
        r = Rig(tmp, stack)
        r.start("emulator")
        r.start("core")
        r.samples = SampleRecorder()
        r.sub = PoseSubscriber(RIG, [r.ep, r.emu_ep], mode="peer", on_sample=r.samples, stale_after_ms=50,
                               open_timeout_s=30)  # fmt: skip
        stack.callback(r.sub.close)
        r.truth = TruthRecorder(r.sub.session, KEYS.emulator_truth)
        stack.callback(r.truth.close)
        wait_until(lambda: r.sub.latest() is not None, 60, "first sample", r.procs["core"])
        r.start("api")
        r.wait_api()
        wait_until(lambda: (r.status().get("core") or {}).get("alive"), 60, "API sees the core")
        with httpx.Client(base_url=r.url, timeout=10.0) as c:  # the emulator's truth is Table 2: activate it
            a = c.post("/api/v1/calibrations/paper-table2/activate", headers=AUTH)
            assert a.status_code == 200, a.text
        r.home_via_api()
        r.start("subscriber")
        wait_until(lambda: r.recording.exists() and r.recording.stat().st_size > 2000, 30, "recording",
                   r.procs["subscriber"])  # fmt: skip
        yield r
        report(r)


def report(rig: Rig) -> None:
    if not rig.results:
        return
    out = os.environ.get("STRINGPOSE_RESTART_REPORT")
    (Path(out) if out else rig.tmp / "restart-report.json").write_text(json.dumps(rig.results, indent=1))
    print("\nprocess restarts:")
    print(f"{'scenario':58s} {'no samples s':>12s} {'to valid s':>10s}  how (to valid: from the first kill)")
    for r in rig.results:
        gap = "-" if r["no_samples_s"] is None else f"{r['no_samples_s']:.2f}"
        tv = "-" if r["to_valid_s"] is None else f"{r['to_valid_s']:.2f}"
        print(f"{r['scenario'][:58]:58s} {gap:>12s} {tv:>10s}  {r['recovery']}")


def run_scenario(rig: Rig, name: str, kills: list[str], restarts: list[str], expect_rehome: bool,
                 between_s: float = 0.3) -> dict:
    """Kill ``kills`` in order, restart ``restarts`` in order; valid again by itself, or after homing again."""
    try:
        wait_until(rig.valid_now, 30, f"valid before {name!r}")
    except AssertionError as exc:
        s, c = rig.sub.latest(), rig.call(KEYS.cmd_counters, {"latches": False}) or {}
        st = rig.status()
        raise AssertionError(
            f"{exc}; latest sample flags {None if s is None else Flags(s.flags)!r}; core: homed {c.get('homed')}, "
            f"homing lost {c.get('homing_lost_reason')!r}, jump latched {c.get('length_jump_latched')}, link "
            f"{c.get('board_link')}, sentinel {c.get('reset_sentinel')}; API resync {st.get('resync')!r}"
        ) from None
    core_pid = rig.procs["core"].pid
    rig.samples.take()
    rig.truth.take()
    rig.samples.active = rig.truth.active = True
    time.sleep(0.3)
    t_kill = now_ns()
    killed_at = {}
    for k in kills:
        rig.kill(k)
        killed_at[k] = time.monotonic()
        time.sleep(between_s)
    if "core" in kills:
        wait_until(lambda: rig.sub.core_alive is False, 15, "the core's liveliness token gone")
    for p in restarts:
        if p == "emulator":
            # a power-cycled board is silent for longer than the core's outage_unhome_ms (1 s): a real board takes
            # longer than that to boot. A faster reset is a known bug (tests/integration/test_fault_campaign.py,
            # "board power-cycled, down 300 ms": xfail), not what this scenario is about.
            time.sleep(max(0.0, killed_at[p] + OUTAGE_S + 0.3 - time.monotonic()))
        rig.start(p)
        if p == "api":
            rig.wait_api()
        time.sleep(between_s)
    t_up = now_ns()
    rehomed = False
    if expect_rehome:
        # the board restarted: nothing may be valid until the encoders are homed again
        wait_until(lambda: (s := rig.sub.latest()) is not None and s.flags & Flags.NOT_HOMED, 30,
                   "NOT_HOMED after the board restart")  # fmt: skip
        if "api" in rig.procs:
            rig.wait_api()
            wait_until(lambda: (rig.status().get("core") or {}).get("alive"), 60, "API sees the core")
            time.sleep(1.0)  # the API's resync has run: it must not have re-sent the stale offsets
            assert not rig.valid_now(), "valid samples after a board restart without homing again"
            if "core" in restarts:  # the API checked the board on the core's start: it dropped the saved homing
                assert rig.status().get("saved_homing") is None, rig.status().get("resync")
        rig.home_with_true_offsets()
        rehomed = True
    else:
        wait_until(rig.valid_now, 60, f"valid again by itself after {name!r}")
    t_valid = now_ns()
    time.sleep(0.3)
    rig.samples.active = rig.truth.active = False
    samples = sorted(rig.samples.take(), key=lambda s: (s.t_mono_ns, s.seq))
    truth = rig.truth.take()
    check = check_against_truth(samples, truth)
    gaps = [(b.t_mono_ns - a.t_mono_ns) / 1e9 for a, b in zip(samples, samples[1:], strict=False)]
    # valid again: the first valid sample after the last interruption (an invalid sample, or 100 ms without any)
    after = [s for s in samples if s.t_mono_ns >= t_kill]
    last_bad = None
    for a, b in zip([None, *after[:-1]], after, strict=True):
        if not b.valid or (a is not None and b.t_mono_ns - a.t_mono_ns > 100_000_000):
            last_bad = b
    back = next((s for s in after if last_bad is not None and s.t_mono_ns >= last_bad.t_mono_ns and s.valid), None)
    flags = 0
    for s in samples:
        flags |= s.flags
    result = {
        "scenario": name,
        "killed": kills,
        "restarted": restarts,
        "samples": len(samples),
        "invalid": sum(not s.valid for s in samples),
        # invalid for another reason than a read timeout or the hold after one (a loaded host makes both in the
        # background: a read that times out, a stall without reads)
        "invalid_not_background": sum(bool(s.flags & INVALIDATING & ~BACKGROUND) for s in samples),
        "held_after_gaps": sum(bool(s.flags & Flags.AFTER_GAP) for s in samples),
        "no_samples_s": round(max(gaps), 3) if gaps else None,
        "to_valid_s": 0.0 if last_bad is None else (round((back.t_mono_ns - t_kill) / 1e9, 3) if back else None),
        "recovery": "after homing again (board restarted)" if rehomed else "by itself",
        "flags_seen": flags_text(flags),
        "truth": check.summary(),
        "core_restarted": rig.procs["core"].pid != core_pid,
        "uncalibrated_valid": sum(s.valid and bool(s.flags & Flags.UNCALIBRATED) for s in samples),
    }
    rig.results.append(result)
    if check.violations:  # keep the evidence for analysis
        dump = rig.tmp / f"violations-{len(rig.results):02d}.jsonl"
        with dump.open("w") as f:
            for smp in samples:
                f.write(json.dumps([smp.seq, smp.t_mono_ns, smp.board_ticks, smp.flags, smp.valid, smp.pos_mm,
                                    smp.euler_zyx_rad, smp.lengths_mm, smp.residual_mm, smp.iterations]) + "\n")
            for t, p in zip(truth.t.tolist(), truth.pose.tolist(), strict=True):
                f.write(json.dumps(["truth", t, p]) + "\n")
        result["dump"] = str(dump)
    assert not check.violations, f"{name}: VALID samples off the truth: {check.violations[:5]}"
    assert check.n_matched >= 0.8 * check.n_valid, check.summary()
    assert t_valid > t_up
    return result


# ---------------------------------------------------------------- scenarios, in order
def test_subscriber_killed_and_restarted(rig):
    old = rig.recording
    r = run_scenario(rig, "subscriber (stringpose record) killed, restarted", ["subscriber"], ["subscriber"],
                     expect_rehome=False)  # fmt: skip
    assert not r["core_restarted"] and r["invalid_not_background"] == 0, r  # the core never noticed
    rec = Recording(old)  # the killed recorder's file: complete frames readable, a torn last one ignored
    n_old = sum(1 for _ in rec)
    assert n_old > 100
    wait_until(lambda: rig.recording.exists() and rig.recording.stat().st_size > 2000, 30, "new recording")


def test_api_killed_and_restarted(rig):
    before = {str(p): p.read_bytes() for p in (rig.tmp / "store").rglob("*") if p.is_file()}
    r = run_scenario(rig, "API killed, restarted", ["api"], ["api"], expect_rehome=False)
    assert not r["core_restarted"] and r["invalid_not_background"] == 0, r  # the core never noticed
    wait_until(lambda: rig.status().get("homed") is True, 30, "API status homed")
    st = rig.status()
    assert st["calibration"]["core"] == "paper-table2" and st["saved_homing"] is not None
    after = {str(p): p.read_bytes() for p in (rig.tmp / "store").rglob("*") if p.is_file()}
    assert after == before


def test_core_killed_and_restarted(rig):
    r = run_scenario(rig, "core killed, restarted (API re-sends homing + calibration)", ["core"], ["core"],
                     expect_rehome=False)  # fmt: skip
    assert r["core_restarted"]
    assert "re-sent" in (rig.status().get("resync") or {}).get("homing", "")
    # regression: the API used to re-send the homing before the calibration, so the restarted core (designed
    # geometry) published valid UNCALIBRATED poses 8.5 mm off the truth until the calibration arrived
    assert "UNCALIBRATED" not in r["flags_seen"] or r["uncalibrated_valid"] == 0, r


def test_api_and_core_killed_core_restarted_first(rig):
    run_scenario(rig, "API + core killed; core restarted, then API", ["api", "core"], ["core", "api"],
                 expect_rehome=False)  # fmt: skip


def test_core_and_api_killed_api_restarted_first(rig):
    run_scenario(rig, "core + API killed; API restarted, then core", ["core", "api"], ["api", "core"],
                 expect_rehome=False)  # fmt: skip


def test_emulator_killed_and_restarted(rig):
    r = run_scenario(rig, "board (emulator) killed, restarted", ["emulator"], ["emulator"], expect_rehome=True)
    assert not r["core_restarted"]
    assert "BOARD_TIMEOUT" in r["flags_seen"] and "NOT_HOMED" in r["flags_seen"]


def test_core_and_emulator_killed_emulator_restarted_first(rig):
    run_scenario(rig, "core + board killed; board restarted, then core", ["core", "emulator"],
                 ["emulator", "core"], expect_rehome=True)  # fmt: skip


def test_emulator_and_core_killed_core_restarted_first(rig):
    run_scenario(rig, "board + core killed; core restarted, then board", ["emulator", "core"],
                 ["core", "emulator"], expect_rehome=True)  # fmt: skip


def test_everything_killed_restarted_in_reverse_order(rig):
    run_scenario(rig, "all killed (subscriber, API, core, board); restarted board, core, API, subscriber",
                 ["subscriber", "api", "core", "emulator"], ["emulator", "core", "api", "subscriber"],
                 expect_rehome=True)  # fmt: skip
