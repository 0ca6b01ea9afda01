"""Homing arithmetic and the board-reset fingerprint (pure functions)."""

from __future__ import annotations

import numpy as np
import pytest

from stringpose.api.homing import (
    HomingState,
    HomingStateFile,
    board_reset_reason,
    first_index_abs_counts,
    offsets_from_latches,
)
from stringpose.config import EncoderConfig
from stringpose.rig.model import EncoderSpec

ENC = EncoderConfig()


def test_first_index_counts_match_the_rig_model():
    assert first_index_abs_counts(ENC).tolist() == EncoderSpec().index_counts_abs()[:, 0].tolist()


def test_offsets_turn_latched_counts_into_absolute_counts():
    power_on_abs = np.array([2500, 2600, 2400, 2300, 2450, 2550])
    latched = first_index_abs_counts(ENC) - power_on_abs  # board count at each first index pulse
    off = offsets_from_latches(latched, ENC)
    assert off.tolist() == power_on_abs.tolist()
    assert off.dtype == np.int64


def _saved(**kw) -> HomingState:
    d = dict(
        offsets_counts=(2500, 2600, 2400, 2300, 2450, 2550),
        homed_ns=1,
        board={"hardware": 0x44514C41, "firmware": 9, "board_id": 0},
        latch_counter=(2, 2, 2, 2, 2, 2),
        latched_counts=tuple((first_index_abs_counts(ENC) - np.array([2500, 2600, 2400, 2300, 2450, 2550])).tolist()),
    )
    d.update(kw)
    return HomingState(**d)


def _reply(saved: HomingState, **kw) -> dict:
    r = {
        "board_info": dict(saved.board),
        "latch_counter": list(saved.latch_counter),
        "latched_counts": list(saved.latched_counts),
    }
    r.update(kw)
    return r


def test_unchanged_board_keeps_homing():
    s = _saved()
    assert board_reset_reason(s, _reply(s), ENC) is None


def test_new_edge_on_an_index_pulse_keeps_homing():
    s = _saved()
    lc = list(s.latch_counter)
    lv = list(s.latched_counts)
    lc[2] += 1
    lv[2] += ENC.index_spacing_counts + 1  # the second pulse, one count off
    assert board_reset_reason(s, _reply(s, latch_counter=lc, latched_counts=lv), ENC) is None


def _zeroed(r):
    r["latch_counter"], r["latched_counts"] = [0] * 6, [0] * 6


def _other_hardware(r):
    r["board_info"] = {**r["board_info"], "hardware": 0x514C4131}


def _moved_latch(r):
    r["latched_counts"] = r["latched_counts"][:5] + [r["latched_counts"][5] + 7]


def _no_latches(r):
    r["latched_counts"] = None


@pytest.mark.parametrize(
    ("change", "needle"),
    [(_zeroed, "went back to 0"), (_other_hardware, "hardware"), (_moved_latch, "changed"), (_no_latches, "no index")],
)
def test_reset_board_drops_homing(change, needle):
    s = _saved()
    reply = _reply(s)
    change(reply)
    reason = board_reset_reason(s, reply, ENC)
    assert reason is not None and needle in reason, reason


def test_new_edge_off_every_pulse_means_counters_restarted():
    s = _saved()
    lc = list(s.latch_counter)
    lv = list(s.latched_counts)
    lc[0] = 1  # the board was reset, then string 1 passed its index once: counter 1, latched in new counts
    lv[0] = lv[0] - 777
    reason = board_reset_reason(s, _reply(s, latch_counter=lc, latched_counts=lv), ENC)
    assert reason is not None and "leg 1" in reason and "no index pulse" in reason


def test_saved_homing_without_fingerprint_is_not_trusted():
    s = _saved(latch_counter=None, latched_counts=None)
    assert "cannot be ruled out" in board_reset_reason(s, _reply(_saved()), ENC)


def test_state_file_round_trip(tmp_path):
    f = HomingStateFile(tmp_path, "rig1")
    assert f.load() is None
    s = _saved(job_id="homi-1")
    f.save(s)
    assert f.load() == s
    f.path.write_text("{garbage")
    assert f.load() is None
    f.drop()
    assert f.load() is None


def test_saved_homing_keeps_its_reset_sentinel_through_the_file(tmp_path):
    f = HomingStateFile(tmp_path, "rig1")
    f.save(_saved(reset_sentinel=-3141592))
    assert f.load().reset_sentinel == -3141592
    f.save(_saved())
    assert f.load().reset_sentinel is None
    old = _saved().to_dict()
    del old["reset_sentinel"]  # a file written before the sentinel existed still loads
    assert HomingState.from_dict(old).reset_sentinel is None
