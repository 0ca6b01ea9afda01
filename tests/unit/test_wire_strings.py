"""The wire contract for seven or eight strings: fields only added, a six-string sample unchanged to the byte."""

from __future__ import annotations

import msgpack
import pytest

from stringpose_client.messages import (
    INVALIDATING_FLAGS,
    POSE_FIELDS,
    REDUNDANT_FIELDS,
    DecodeError,
    Flags,
    PoseSample,
    decode_pose,
    encode_pose,
    flag_names,
    pose_fields,
)


def _six() -> PoseSample:
    return PoseSample(seq=5, t_ns=10, t_mono_ns=11, board_ticks=12, pos_mm=[1.0, 2.0, 3.0],
                      quat_wxyz=[1.0, 0.0, 0.0, 0.0], euler_zyx_rad=[0.0, 0.0, 0.0],
                      lengths_mm=[50.0, 51.0, 52.0, 53.0, 54.0, 55.0], residual_mm=1e-9, iterations=2, valid=True,
                      flags=0, calibration="cal")  # fmt: skip


def _eight() -> PoseSample:
    s = _six()
    s.n_strings = 8
    s.string_lengths_mm = s.lengths_mm + [56.0, 57.0]
    s.string_residual_mm = [0.001] * 7 + [2.5]
    s.string_excluded = [False] * 7 + [True]
    s.string_inconsistent = [False] * 7 + [True]
    s.flags = int(Flags.STRING_EXCLUDED)
    return s


def test_six_string_sample_bytes_unchanged():
    """The six-string encoding is the map of the original fields, in their order, nothing added."""
    s = _six()
    expected = msgpack.packb({k: getattr(s, k) for k in POSE_FIELDS}, use_bin_type=True)
    assert encode_pose(s) == expected
    assert pose_fields(6) == POSE_FIELDS
    d = decode_pose(expected)
    assert d.n_strings == 6 and d.string_lengths_mm == [] and d.all_lengths_mm == s.lengths_mm


def test_eight_string_roundtrip_and_old_fields_kept():
    s = _eight()
    payload = encode_pose(s)
    m = msgpack.unpackb(payload)
    assert list(m) == list(POSE_FIELDS[:-1] + REDUNDANT_FIELDS + POSE_FIELDS[-1:])
    assert len(m["lengths_mm"]) == 6  # a six-string decoder's check still holds
    d = decode_pose(payload)
    assert d == s
    assert d.all_lengths_mm == s.string_lengths_mm
    assert d.valid  # STRING_EXCLUDED does not invalidate


def test_new_flags():
    assert Flags.INCONSISTENT & INVALIDATING_FLAGS and Flags.UNPROTECTED & INVALIDATING_FLAGS
    assert not Flags.STRING_EXCLUDED & INVALIDATING_FLAGS
    assert flag_names(int(Flags.INCONSISTENT | Flags.STRING_EXCLUDED)) == ["INCONSISTENT", "STRING_EXCLUDED"]
    # the bits are new: no old flag shares them
    old = 0
    for f in Flags:
        if f.value < int(Flags.INCONSISTENT):
            old |= f.value
    assert not old & int(Flags.INCONSISTENT | Flags.STRING_EXCLUDED | Flags.UNPROTECTED)


@pytest.mark.parametrize(
    "change",
    [
        {"n_strings": 9},
        {"n_strings": 6},
        {"string_excluded": [False] * 7},
        {"string_lengths_mm": [0.0] * 8},  # its first six are not lengths_mm
        {"string_residual_mm": "x"},
    ],
)
def test_malformed_string_fields_refused(change):
    m = msgpack.unpackb(encode_pose(_eight()))
    m.update(change)
    with pytest.raises(DecodeError):
        decode_pose(msgpack.packb(m, use_bin_type=True))
