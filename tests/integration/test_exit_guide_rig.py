"""The exit guide end to end: a `stringpose emulator` with the paper-budget error profile (its twin's strings wrap
round a 3.369 mm guide, and its encoders have scale errors) moved off the nominal pose, where the strings turn from
their guides' axes, and a `stringpose core` activated over Zenoh with Table 2 and the scales k_i = 1 / (1 + s_i):
the poses are about a millimetre off the twin's true pose; activated with the guide's radius added to each leg
they are back within quantization. Processes on free loopback ports, cleaned up."""

from __future__ import annotations

import contextlib
import math
import time

import numpy as np
import pytest

from stringpose.config import published_calibration
from stringpose.kinematics.geometry import Geometry
from stringpose.rig.errors import PAPER_BUDGET
from stringpose_client.messages import Keys
from stringpose_client.subscriber import PoseSubscriber
from tests.integration.test_length_scale_rig import _call, _errors_mm, started_rig

pytestmark = pytest.mark.integration
RIG = "guidetest"
KEYS = Keys(RIG)
POSE = [5.0, -4.0, 3.0, math.radians(2.0), math.radians(-2.0), math.radians(3.0)]


def _activate(sub: PoseSubscriber, cal_id: str, geometry: Geometry) -> None:
    """Activation, resent (at most twice) when the core says its loop did not apply it in time and to retry -- the
    first guided FK in a fresh clone compiles its kernel; the API's CoreLink retries the same way."""
    for _ in range(3):
        r = _call(sub, KEYS.cmd_activate_calibration, {"id": cal_id, "geometry": geometry.to_dict()})
        if r["ok"] or "retry" not in str(r.get("error", "")):
            break
    assert r["ok"], r


def test_the_core_applies_the_exit_guide(tmp_path):
    with contextlib.ExitStack() as stack:
        sub, _, _ = started_rig(stack, tmp_path, RIG)
        moved = _call(sub, f"{KEYS.emulator_cmd}/move", {"pose": POSE, "speed_mm_s": 100.0, "speed_deg_s": 60.0})
        time.sleep(float(moved["duration_s"]) + 0.5)
        truth = np.array(_call(sub, f"{KEYS.emulator_cmd}/state")["truth"]["pose"])
        assert np.linalg.norm(truth[:3] - POSE[:3]) < 0.5  # the UR3 got there (its per-target error aside)

        t2 = published_calibration()
        k = 1.0 / (1.0 + np.array(PAPER_BUDGET.encoder_scale_error))
        scaled = Geometry(t2.base_mm, t2.helmet_mm, t2.dl_mm, name="table2-scaled", length_scale=k)
        _activate(sub, "table2-scaled", scaled)
        err_plain, n_plain = _errors_mm(sub, "table2-scaled", truth_mm=truth[:3])
        _activate(sub, "table2-guided", scaled.with_guide(np.full(6, PAPER_BUDGET.exit_guide_radius_mm)))
        err_guided, n_guided = _errors_mm(sub, "table2-guided", truth_mm=truth[:3])
        assert n_guided >= 150, n_guided
        # quantization (1/60 mm) and the FK's amplification of it are all that is left
        assert np.median(err_guided) < 0.05 and err_guided.max() < 0.15, err_guided.max()
        # without the guide the same counts are the wrap's r phi off (or not even a valid pose)
        assert n_plain == 0 or np.median(err_plain) > 0.3, (n_plain, np.median(err_plain))
        print(f"\nexit guide: median error {np.median(err_guided):.4f} mm with the guide, "
              f"{np.median(err_plain) if n_plain else float('nan'):.3f} mm ({n_plain} valid) without")  # fmt: skip
