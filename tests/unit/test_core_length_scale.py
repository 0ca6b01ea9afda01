"""The core applies a calibration's per-leg length scale (the paper+scale model) in its kernel, and a calibration
without one behaves exactly as before: the same lengths bit for bit, the same dict, the same digest."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stringpose.calibration.store import CalibrationStore, geometry_from_dict
from stringpose.config import GeometryFile, published_calibration
from stringpose.core import kernel
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits
from stringpose.core.commands import CommandError, check_geometry
from stringpose.core.pacer import Tick
from stringpose.kinematics.geometry import Geometry
from stringpose.kinematics.ik import lengths_from_pose
from stringpose_client.messages import decode_pose
from tests.support.block import Block

TRUE = published_calibration()
K = np.array([0.97, 1.02, 0.99, 0.96, 1.03, 0.98])
SCALED = Geometry(TRUE.base_mm, TRUE.helmet_mm, TRUE.dl_mm, name="scaled", length_scale=K)
POSE = np.array([2.0, -1.5, 3.0, math.radians(1.5), math.radians(-1.0), math.radians(2.0)])
CPM = 60.0


def _sample(geometry: Geometry, counts: np.ndarray):
    acq = Acquisition(ActiveCalibration.from_geometry("cal", geometry), Limits(), [0] * 6, period_ns=1_000_000)
    acq.board_identified = True
    out = None
    for k in range(1, 4):
        t = k * 1_000_000
        out = decode_pose(acq.sample_from_block(Tick(k, t, t, 0), Block(counts, t + 100_000, True, None, 0)))
    return acq, out


def test_kernel_lengths_are_scale_times_reading_plus_dl_and_the_pose_is_right():
    # an encoder that reads (1 / k) times the string: the counts the scaled rig gives at POSE
    raw = (lengths_from_pose(POSE, TRUE) - TRUE.dl_mm) / K
    counts = np.floor(raw * CPM).astype(np.int64)
    acq, s = _sample(SCALED, counts)
    readings = (counts + 0.5) / CPM
    lengths = acq.wf[kernel.F_LENGTHS : kernel.F_LENGTHS + 6]
    np.testing.assert_allclose(lengths, readings * K + TRUE.dl_mm, atol=1e-12)
    assert s.valid
    np.testing.assert_allclose(np.array(s.pos_mm + s.euler_zyx_rad)[:3], POSE[:3], atol=0.05)
    # the same counts read without the scale give a pose far off: the scale matters
    _, s1 = _sample(TRUE, counts)
    assert np.linalg.norm(np.array(s1.pos_mm) - POSE[:3]) > 0.3


def test_without_a_scale_everything_is_as_before():
    g = Geometry(TRUE.base_mm, TRUE.helmet_mm, TRUE.dl_mm, name=TRUE.name)
    assert not g.has_length_scale and (g.length_scale == 1.0).all()
    assert "length_scale" not in str(g.to_dict()) and g.digest() == TRUE.digest()
    raw = lengths_from_pose(POSE, TRUE) - TRUE.dl_mm
    counts = np.floor(raw * CPM).astype(np.int64)
    acq, _ = _sample(g, counts)
    lengths = acq.wf[kernel.F_LENGTHS : kernel.F_LENGTHS + 6]
    assert (lengths == (counts + 0.5) * (1.0 / CPM) + TRUE.dl_mm).all()  # bit for bit
    pack = ActiveCalibration.from_geometry("c", g).pack
    assert pack.shape == (kernel.CAL_SIZE,) and (pack[kernel.CAL_SCALE : kernel.CAL_GUIDED] == 1.0).all()
    assert pack[kernel.CAL_GUIDED] == 0.0  # no exit guide: the kernel reads B from CAL_B as before


def test_scale_survives_the_dict_the_store_and_the_command_parser(tmp_path):
    d = SCALED.to_dict()
    assert [leg["length_scale"] for leg in d["legs"]] == K.tolist()
    np.testing.assert_array_equal(geometry_from_dict(d).length_scale, K)
    np.testing.assert_array_equal(GeometryFile.model_validate(d).to_geometry().length_scale, K)
    assert SCALED.digest() != TRUE.digest()
    store = CalibrationStore.open(tmp_path, "rig1")
    rec = store.add(SCALED, {"model": "paper+scale"}, dataset_hash="0" * 64, source="test")
    np.testing.assert_array_equal(store.get(rec.id).to_geometry().length_scale, K)
    check_geometry(SCALED, 1.0, 199.0)  # plausible: accepted


@pytest.mark.parametrize("bad", [[1.5] + [1.0] * 5, [float("nan")] + [1.0] * 5, [1.0] * 5])
def test_implausible_scales_are_refused(bad):
    with pytest.raises(ValueError):
        Geometry(TRUE.base_mm, TRUE.helmet_mm, TRUE.dl_mm, length_scale=bad)


def test_activation_carries_the_scale_and_refuses_an_implausible_one():
    from stringpose.config import designed_geometry
    from stringpose.core.commands import parse_activate_calibration

    req = parse_activate_calibration({"id": "cal-s", "geometry": SCALED.to_dict()}, designed_geometry())
    np.testing.assert_array_equal(req.geometry.length_scale, K)
    d = TRUE.to_dict()
    d["legs"][0]["length_scale"] = 1.5
    with pytest.raises(CommandError, match="length_scale"):
        parse_activate_calibration({"id": "cal-bad", "geometry": d}, designed_geometry())
