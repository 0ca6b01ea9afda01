"""The per-leg length scale end to end: a `stringpose emulator` with the paper-budget error profile (encoder scale
errors of up to 5.6 %) held at the nominal pose, a `stringpose core` given Table 2: the poses are millimetres off;
activated over Zenoh with the scales k_i = 1 / (1 + s_i) added to each leg, they are back within quantization (at
the nominal pose the profile's exit guide adds nothing, phi = 0). Processes on free loopback ports, cleaned up."""

from __future__ import annotations

import contextlib
from collections import Counter

import msgpack
import numpy as np
import pytest

from stringpose.config import PUBLISHED_CALIBRATION_FILE, published_calibration
from stringpose.kinematics.geometry import Geometry
from stringpose.rig.errors import PAPER_BUDGET
from stringpose_client.messages import Keys, encode_map, flag_names
from stringpose_client.subscriber import PoseSubscriber
from tests.support.processes import free_tcp_port, free_udp_port, spawn, stringpose_cmd, wait_until

pytestmark = pytest.mark.integration
RIG = "scaletest"
KEYS = Keys(RIG)


def _call(sub: PoseSubscriber, key: str, payload: dict | None = None) -> dict:
    replies = list(sub.session.get(key, payload=encode_map(payload or {}), timeout=5.0))
    oks = [r.ok for r in replies if r.ok is not None]
    assert oks, f"no reply from {key}"
    return msgpack.unpackb(oks[0].payload.to_bytes())


def _errors_mm(sub: PoseSubscriber, cal_id: str, n: int = 150, truth_mm=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, int]:
    """Translation errors (mm) of the valid samples of calibration cal_id (truth: ``truth_mm``, the nominal pose by
    default) until n of them are valid or 3000 samples came (a loaded host's BOARD_TIMEOUT samples are invalid, not
    wrong), and how many; with none valid the flags seen are printed (for the assertion's message)."""
    got: list = []
    sub.on_sample = lambda s: got.append(s) if s.calibration == cal_id else None
    try:
        wait_until(lambda: sum(s.valid for s in got) >= n or len(got) >= 3000, 30, f"samples of {cal_id}")
    finally:
        sub.on_sample = None
    valid = [s for s in got if s.valid]
    if not valid:
        print(f"\n{cal_id}: no valid sample of {len(got)}; flags {Counter(tuple(flag_names(s.flags)) for s in got)}")
    return np.array([np.linalg.norm(np.array(s.pos_mm) - truth_mm) for s in valid]), len(valid)


def started_rig(stack: contextlib.ExitStack, tmp_path, rig: str):
    """A core (Table 2, id ``table2``) and a paper-budget emulator (hold, no length noise) on free loopback ports,
    homed with the emulator's true offsets -> (subscriber, core process, emulator process); ``stack`` cleans up."""
    keys = Keys(rig)
    cfg = tmp_path / "emulator.yaml"
    cfg.write_text("emulator:\n  error_profile: paper-budget\n  noise_mm: 0.0\n")
    udp, ep = free_udp_port(), f"tcp/127.0.0.1:{free_tcp_port()}"
    core = stack.enter_context(
        spawn(
            stringpose_cmd(
                "core", "--rig", rig, "--board-port", str(udp), "--zenoh-listen", ep,
                "--calibration", str(PUBLISHED_CALIBRATION_FILE), "--calibration-id", "table2",
            ),
            tmp_path,
            "core",
        )
    )  # fmt: skip
    emu = stack.enter_context(
        spawn(
            stringpose_cmd(
                "emulator", "--config", str(cfg), "--port", str(udp), "--rig", rig, "--zenoh-connect", ep,
                "--motion", "hold", "--seed", "3",
            ),
            tmp_path,
            "emulator",
        )
    )  # fmt: skip
    sub = PoseSubscriber(rig, [ep], stale_after_ms=100, open_timeout_s=30)
    stack.callback(sub.close)
    wait_until(lambda: sub.latest() is not None, 60, "first pose sample", core)

    def emulator_up() -> bool:
        replies = list(sub.session.get(f"{keys.emulator_cmd}/state", payload=encode_map({}), timeout=1.0))
        return any(r.ok is not None for r in replies)

    wait_until(emulator_up, 30, "the emulator on Zenoh", emu)
    offsets = _call(sub, f"{keys.emulator_cmd}/state")["true_homing_offsets_counts"]
    # refused while the board link is (re)connecting on a loaded host: asked again until the core takes them
    homing = {"action": "set_offsets", "offsets_counts": offsets}

    def homed() -> bool:
        try:
            return bool(_call(sub, keys.cmd_homing, homing).get("homed", False))
        except AssertionError:  # no reply this time
            return False

    wait_until(homed, 20, "the homing offsets set", core)
    return sub, core, emu


def test_the_core_applies_the_length_scale(tmp_path):
    with contextlib.ExitStack() as stack:
        sub, _, _ = started_rig(stack, tmp_path, RIG)
        err_plain, n_plain = _errors_mm(sub, "table2")
        t2 = published_calibration()
        k = 1.0 / (1.0 + np.array(PAPER_BUDGET.encoder_scale_error))
        scaled = Geometry(t2.base_mm, t2.helmet_mm, t2.dl_mm, name="table2-scaled", length_scale=k).to_dict()
        r = _call(sub, KEYS.cmd_activate_calibration, {"id": "table2-scaled", "geometry": scaled})
        assert r["ok"], r
        err_scaled, n_scaled = _errors_mm(sub, "table2-scaled")
        assert n_scaled >= 150, n_scaled
        # quantization (1/60 mm) and the FK's amplification of it are all that is left
        assert np.median(err_scaled) < 0.05 and err_scaled.max() < 0.15, err_scaled.max()
        # without the scales the same counts are millimetres off (or not even a valid pose)
        assert n_plain == 0 or np.median(err_plain) > 1.0, (n_plain, np.median(err_plain))
        print(f"\nlength scale: median error {np.median(err_scaled):.4f} mm with the scales, "
              f"{np.median(err_plain) if n_plain else float('nan'):.3f} mm ({n_plain} valid) without")  # fmt: skip
