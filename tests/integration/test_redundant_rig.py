"""Six, seven and eight strings on the emulated rig, end to end: real emulator, core and API processes on loopback.

For each N: the emulator's true geometry and the core's (designed) geometry are the same N-string file (Table 2,
plus strings 7 and 8 of config/geometry-table2-plus-2.yaml), the emulated subject walks; the API homes the N
encoders (the emulated gesture, an index pulse on every string), then the pose stream is judged against the
emulator's ground truth: no VALID sample more than 0.5 mm / 0.2 deg off. Then one string fails (a detach, then a
slip on a fresh homing): eight strings name it within 2 readings of the fault and the pose stays VALID from the
others; seven catch it within 2 readings and make the samples invalid (INCONSISTENT, the string not named).
Six strings are the existing path (LENGTH_JUMP). Bounded: a few seconds of streaming per N and fault.
"""

from __future__ import annotations

import contextlib
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml

from stringpose.config import CONFIG_DIR, PUBLISHED_CALIBRATION_FILE
from stringpose_client.messages import Flags, Keys, PoseSample
from stringpose_client.subscriber import PoseSubscriber
from tests.support.api_http import api_status, wait_job
from tests.support.api_rig import start_api, start_core, start_emulator
from tests.support.faultkit import (
    BOUND_DEG,
    BOUND_MM,
    SampleRecorder,
    TruthRecorder,
    check_against_truth,
    inconsistent_validity,
)
from tests.support.processes import emulator_command, free_tcp_port, free_udp_port, wait_until

pytestmark = pytest.mark.integration

TOKEN = "integration-token-redundant-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
GEOMETRY = {6: PUBLISHED_CALIBRATION_FILE, 7: CONFIG_DIR / "geometry-table2-plus-1.yaml",
            8: CONFIG_DIR / "geometry-table2-plus-2.yaml"}  # fmt: skip
FIRST_INDEX_MM = (12.0, 13.5, 11.25, 14.0, 12.75, 13.0, 12.5, 13.25)
FAULT_LEG = 2  # string 3 (0-based 2)
STREAM_S = 2.0


class Rig:
    def __init__(self, tmp: Path, n: int, core: dict | None = None) -> None:
        self.n, self.tmp = n, tmp
        self.rig_id = f"red{n}"
        udp = free_udp_port()
        self.zport = free_tcp_port()
        self.http = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zport}"
        self.emu_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.url = f"http://127.0.0.1:{self.http}"
        self.config = tmp / "rig.yaml"
        geometry = str(GEOMETRY[n])
        self.config.write_text(yaml.safe_dump({
            "rig": {"id": self.rig_id, "designed_geometry": geometry,
                    "encoder": {"first_index_mm": list(FIRST_INDEX_MM[:n])}},
            "board": {"host": "127.0.0.1", "port": udp, "channels": list(range(1, n + 1)), "directions": [1] * n},
            "emulator": {"host": "127.0.0.1", "port": udp, "true_geometry": geometry, "motion": "walk", "seed": 3},
            "zenoh": {"listen": [self.endpoint]},
            "core": {"calibration_store": str(tmp / "store"), "outage_unhome_ms": 5000.0, **(core or {})},
            "api": {"host": "127.0.0.1", "port": self.http, "state_dir": str(tmp / "state")},
        }))  # fmt: skip
        self.api = None

    def emulator_cmd(self, verb: str, payload: dict | None = None) -> dict:
        return emulator_command(self.rig_id, self.emu_endpoint, verb, payload)

    def home(self) -> None:
        with httpx.Client(base_url=self.url, timeout=30.0) as c:
            for _attempt in range(3):  # a loaded host: the job's reads of the core may time out; homing is repeatable
                r = _post_homing(c)
                assert r.status_code == 202, r.text
                j = wait_job(c, r.json()["id"], 90, self.api)
                if j["state"] == "succeeded" or "timed out" not in str(j["error"]).lower():
                    break
            assert j["state"] == "succeeded", j["error"]
            strings = j["progress"]["detail"]["strings"]
            assert len(strings) == self.n and all(s["latched"] for s in strings), strings
            assert j["result"]["offsets_counts"] == self.emulator_cmd("state")["true_homing_offsets_counts"]
            wait_until(lambda: (api_status(c).get("last_sample") or {}).get("valid") is True, 15, "valid samples",
                       self.api)  # fmt: skip


def _post_homing(c: httpx.Client, wait_s: float = 60.0) -> httpx.Response:
    """POST a homing job; the API answers 503 until the core's first status has reached it (a core still starting
    up), so that answer is retried for up to ``wait_s``."""
    deadline = time.monotonic() + wait_s
    while True:
        r = c.post("/api/v1/homing", json={"timeout_s": 40}, headers=AUTH)
        if r.status_code != 503 or time.monotonic() > deadline:
            return r
        time.sleep(0.5)


@contextlib.contextmanager
def _rig(tmp: Path, n: int, core: dict | None = None):
    r = Rig(tmp, n, core)
    with contextlib.ExitStack() as stack:
        # the emulator real-time where permitted: it stands in for hardware a loaded host does not starve
        emu = start_emulator(stack, r.config, tmp, r.endpoint, r.emu_endpoint, "--realtime-priority", "40")
        core = start_core(stack, r.config, tmp, r.zport)
        r.api = start_api(stack, r.config, tmp, r.url, TOKEN)
        r.procs = (emu, core, r.api)
        yield r


@contextlib.contextmanager
def _stream(r: Rig):
    """Samples and truth recorded while the block runs (a PoseSubscriber and the emulator's truth)."""
    rec = SampleRecorder()
    sub = PoseSubscriber(r.rig_id, [r.endpoint], on_sample=rec, stale_after_ms=50, open_timeout_s=30)
    truth = TruthRecorder(sub.session, Keys(r.rig_id).emulator_truth)
    try:
        time.sleep(0.3)
        rec.active = truth.active = True
        out: dict = {"sub": sub}
        yield out
        time.sleep(0.2)
        rec.active = truth.active = False
        out["samples"] = sorted(rec.take(), key=lambda s: s.seq)
        out["truth"] = truth.take()
    finally:
        truth.close()
        sub.close()


def _judge(samples: list[PoseSample], truth) -> None:
    assert samples, "no samples"
    assert not inconsistent_validity(samples)
    chk = check_against_truth(samples, truth, BOUND_MM, BOUND_DEG)
    assert not chk.violations, chk.violations[:5]


def _fault_case(r: Rig, fault: dict) -> list[PoseSample]:
    with _stream(r) as out:
        time.sleep(0.5)
        t_fault = time.monotonic_ns()  # the core's samples are dated on this host's monotonic clock too
        reply = r.emulator_cmd("fault", fault)
        assert reply.get("ok"), reply
        # a second of samples after the fault has arrived (on a loaded host the stream may lag behind)
        sub = out["sub"]
        wait_until(lambda: (s := sub.latest()) is not None and s.t_mono_ns > t_fault + 1_000_000_000, 30,
                   "samples after the fault")  # fmt: skip
    r.emulator_cmd("fault", {"kind": "clear"})
    time.sleep(1.5)  # a detached string is let out again to its attachment (100 mm/s)
    samples = out["samples"]
    _judge(samples, out["truth"])
    return [s for s in samples if s.t_mono_ns >= t_fault]


def _onset(samples: list[PoseSample], leg: int, n: int) -> int:
    """Index of the first reading whose length of ``leg`` shows the fault (0.2 mm off the others' pose), or of the
    first sample the core flagged for it."""
    for k, s in enumerate(samples):
        if not s.valid and not s.flags & (Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR):
            return k
        if n > 6 and (s.string_excluded[leg] or abs(s.string_residual_mm[leg]) > 0.2):
            return k
    raise AssertionError(f"the fault never showed: {_show(samples[::100])}")


@pytest.mark.timeout(480)  # three processes, three homings, 2 s of walk and two faults: 1-3 minutes per N
@pytest.mark.parametrize("n", [6, 7, 8])
def test_n_strings_on_the_emulated_rig(tmp_path, n):
    with _rig(tmp_path, n) as r:
        r.home()
        # the walk, every VALID sample within the bounds of the truth
        with _stream(r) as out:
            time.sleep(STREAM_S)
        samples = out["samples"]
        _judge(samples, out["truth"])
        # availability on a shared host is load: some valid samples, each right (judged above); the figures are
        # bench/redundant_rig.py's
        from collections import Counter

        assert sum(s.valid for s in samples) >= 100, Counter(str(Flags(s.flags)) for s in samples).most_common(6)
        assert all(s.n_strings == n for s in samples)
        if n > 6:
            assert all(len(s.string_lengths_mm) == n and not any(s.string_excluded) for s in samples)
        for fault in ({"kind": "detach", "leg": FAULT_LEG}, {"kind": "glitch", "leg": FAULT_LEG, "persistent": True,
                                                              "jump_counts": 90}):  # fmt: skip
            samples = _fault_case(r, fault)
            _check_caught(samples, n)
            r.home()  # a detach or a slip latches (six, seven) or stays excluded (eight) until re-homing


def _show(samples: list[PoseSample]) -> list:
    return [(s.seq, str(Flags(s.flags)), s.valid, [round(v, 3) for v in s.string_residual_mm], s.string_excluded)
            for s in samples]  # fmt: skip


def _check_caught(samples: list[PoseSample], n: int) -> None:
    k0 = _onset(samples, FAULT_LEG, n)
    after = [s for s in samples[k0:] if not s.flags & (Flags.BOARD_TIMEOUT | Flags.BOARD_ERROR)]
    if n == 8:
        caught = next(j for j, s in enumerate(after) if s.string_excluded[FAULT_LEG] or not s.valid)
        assert caught <= 1, _show(samples[max(0, k0 - 2) : k0 + 4])
        late = after[3:]
        # safety, whatever the naming: no VALID sample uses the faulty string, no good string is ever excluded
        bad = [s for s in late if s.valid and not s.string_excluded[FAULT_LEG]]
        assert not bad, _show(bad[:6])
        assert not any(s.string_excluded[j] for s in late for j in range(n) if j != FAULT_LEG)
        # named, on every run: the string excluded and the pose VALID from the other seven (most readings: the
        # rest are a loaded host's searches after failed reads, never a wrong pose -- judged against the truth
        # above)
        named = [s for s in late if s.string_excluded[FAULT_LEG]]
        assert named, f"caught but not named: {Counter(str(Flags(s.flags)) for s in late)}"
        assert np.mean([s.valid for s in named]) >= 0.5, [Flags(s.flags) for s in named if not s.valid][:5]
    else:
        caught = next(j for j, s in enumerate(after) if not s.valid)
        assert caught <= 1, [Flags(s.flags) for s in after[:4]]
        assert not any(s.valid for s in after[3:]), [Flags(s.flags) for s in after[3:] if s.valid][:3]
        if n == 7:
            assert all(not any(s.string_excluded) for s in after)
