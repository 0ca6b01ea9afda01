"""A rig of eight strings calibrated through the control plane on the emulated rig (real emulator, core and API
processes): the plan checked on every string, every string measured, each string's length-error bound measured
from the plan's readings and stored with the calibration, and the calibration activated on the core, whose samples
are then VALID and on the truth.

Timing-sensitive like its sibling test_redundant_rig.py (whose rig it runs): on a loaded host the emulated robot's
command queryable can miss its 5 s (the plan job then fails on ``robot_pose``), which is load, not the rule."""

from __future__ import annotations

import time
from collections import Counter

import httpx
import numpy as np
import pytest

from stringpose_client.messages import Flags
from tests.integration.test_redundant_rig import AUTH, _judge, _rig, _stream
from tests.support.api_http import api_status, wait_job
from tests.support.processes import wait_until

pytestmark = pytest.mark.integration

# a small plan: the lattice of a 10 mm ball at 5 mm (33 points), twice more with rotations drawn per pose (99 poses:
# the bound needs at least 10 readings per string)
PLAN = {
    "kind": "paper",
    "radius_mm": 10.0,
    "spacing_mm": 5.0,
    "rotation_sets": 2,
    "rotation_per": "pose",
    "rotation_sigma_deg": 5.0,
    "seed": 2,
    "acquisition": {"samples": 5, "settle_s": 0.0, "speed_mm_s": 250.0},
}


# Eight strings leave the DQLA no spare channel for the reset sentinel, so a read outage over
# core.unverified_outage_unhome_ms (20 ms) voids the homing (docs/redundant-strings.md): on a loaded host one stall in
# the plan's minutes fails this job on NOT_HOMED (seen on a freshly booted host). That rule has tests of its own
# (tests/integration/test_reset_sentinel.py); this emulator is never power-cycled, so here the outage may last a second.
OUTAGE = {"unverified_outage_unhome_ms": 1000.0}


@pytest.mark.timeout(600)
def test_an_eight_string_calibration_stores_and_applies_each_strings_bound(tmp_path):
    with _rig(tmp_path, 8, OUTAGE) as r:
        assert r.emulator_cmd("motion", {"kind": "hold"}).get("motion") is not None
        r.home()
        with httpx.Client(base_url=r.url, timeout=30.0) as c:
            deadline = time.monotonic() + 15.0  # the API may still see the homing's mode for a status or two
            while True:
                resp = c.post("/api/v1/calibrations", json={"plan": PLAN, "activate": True}, headers=AUTH)
                if resp.status_code != 409 or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            assert resp.status_code == 202, resp.text
            j = wait_job(c, resp.json()["id"], 480, r.api)
            assert j["state"] == "succeeded", j["error"]
            res = j["result"]
            sb = res["string_bounds"]
            assert sb["stored"], sb
            rec = c.get(f"/api/v1/calibrations/{res['calibration_id']}").json()
            bounds = [leg["length_error_bound_mm"] for leg in rec["geometry"]["legs"]]
            assert len(bounds) == 8 and bounds == sb["c_mm"] and max(bounds) <= 0.5
            assert "error" not in res["activation"], res["activation"]
            # the plan was checked on every string before the job: each one inside its window, exercised
            check = j["params"]["plan_check"]
            assert check["poses_kept"] == res["n_poses"] and [s["string"] for s in check["strings"]] == list(
                range(1, 9)
            )
            r.emulator_cmd("motion", {"kind": "walk"})
            wait_until(lambda: (api_status(c).get("last_sample") or {}).get("valid") is True, 30, "valid samples",
                       r.api)  # fmt: skip
        with _stream(r) as out:
            time.sleep(1.0)
        samples = out["samples"]
        _judge(samples, out["truth"])
        assert all(s.n_strings == 8 for s in samples)
        assert {s.calibration for s in samples} == {res["calibration_id"]}
        valid = np.mean([s.valid for s in samples])
        flags = Counter(str(Flags(s.flags)) for s in samples).most_common(4)
        print(f"\nbounds {np.round(bounds, 4).tolist()} mm; valid fraction {valid:.3f} of {len(samples)}; {flags}")
        assert valid > 0.5, (valid, flags, sb)
