"""The core applies a calibration's exit guide (the guide models of calibration/guide_model.py) in its tick: the
pack carries FK's (6, 7) form of B, the store, the geometry files and the activation command carry r_i per leg, and
a geometry without one leaves the pack's guide section unread (the lengths and poses as before)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stringpose.calibration.store import CalibrationStore, geometry_from_dict
from stringpose.config import GeometryFile, designed_geometry, published_calibration
from stringpose.core import kernel
from stringpose.core.acquisition import ActiveCalibration
from stringpose.core.commands import CommandError, check_geometry, parse_activate_calibration
from stringpose.emulator.robot import EmulatedUR3
from stringpose.emulator.twin import RigTwin
from stringpose.kinematics.geometry import Geometry
from stringpose.rig.errors import RigErrorModel
from stringpose.rig.model import RigModel
from tests.unit.test_core_length_scale import _sample as acquired_sample

TRUE = published_calibration()
R_GUIDE_MM = 3.369  # a guide of the size the paper-budget profile has (3.383 mm)
GUIDED = TRUE.with_guide(np.full(6, R_GUIDE_MM))
CPM = 60.0
# poses of the rig's workspace: the guide's error r phi grows with the string's turn from its nominal direction
POSES = [
    np.array([5.0, -4.0, 3.0, math.radians(2.0), math.radians(-2.0), math.radians(3.0)]),
    np.array([-6.0, 3.0, -4.0, math.radians(-3.0), math.radians(1.5), math.radians(-2.0)]),
    np.array([2.0, 6.0, 1.0, math.radians(4.0), math.radians(3.0), math.radians(-1.0)]),
]


def _sample(geometry: Geometry, counts: np.ndarray):
    """The core's third sample of these counts with this calibration (test_core_length_scale's acquisition)."""
    return acquired_sample(geometry, counts)[1]


def _twin_counts(pose: np.ndarray) -> np.ndarray:
    """The emulator's twin with an exit guide (and nothing else) at ``pose`` -> the board's counts."""
    twin = RigTwin(RigModel(TRUE, errors=RigErrorModel(exit_guide_radius_mm=R_GUIDE_MM)), EmulatedUR3(), epoch_ns=0)
    raw = np.array(twin.pose_raw_lengths(tuple(float(v) for v in pose)))
    return np.floor(raw * CPM).astype(np.int64)


def _error_mm(s, pose: np.ndarray) -> float:
    return float(np.linalg.norm(np.array(s.pos_mm) - pose[:3]))


def test_the_core_applies_the_guide_and_the_error_drops():
    errs_guided, errs_plain = [], []
    for pose in POSES:
        counts = _twin_counts(pose)
        g, p = _sample(GUIDED, counts), _sample(TRUE, counts)
        assert g.valid and p.valid
        errs_guided.append(_error_mm(g, pose))
        errs_plain.append(_error_mm(p, pose))
        dth = np.abs(np.array(g.euler_zyx_rad) - pose[3:])
        assert dth.max() < math.radians(0.02)
    # with the guide the core's pose is the quantization's (1/60 mm counts); without it the wrap's r phi shows
    assert max(errs_guided) < 0.03
    assert min(errs_plain) > 0.3 and min(errs_plain) > 10 * max(errs_guided)


def test_the_pack_carries_the_guide_and_without_one_the_section_is_zero():
    pack = ActiveCalibration.from_geometry("c", GUIDED).pack
    assert pack.shape == (kernel.CAL_SIZE,) and pack[kernel.CAL_GUIDED] == 1.0
    fkb = pack[kernel.CAL_FKB : kernel.CAL_SIZE].reshape((6, 7))
    np.testing.assert_array_equal(fkb, GUIDED.fk_base)
    np.testing.assert_array_equal(pack[kernel.CAL_B : kernel.CAL_H].reshape((6, 3)), TRUE.base_mm)
    plain = ActiveCalibration.from_geometry("c", TRUE).pack
    assert plain[kernel.CAL_GUIDED] == 0.0 and (plain[kernel.CAL_FKB :] == 0.0).all()
    np.testing.assert_array_equal(plain[: kernel.CAL_GUIDED], pack[: kernel.CAL_GUIDED])
    with pytest.raises(ValueError, match="guided_base"):
        kernel.calibration_pack(TRUE.base_mm, TRUE.helmet_mm, TRUE.dl_mm, np.zeros(7), None, np.zeros((6, 7)))


def test_radius_zero_is_no_guide():
    zero = TRUE.with_guide(np.zeros(6))
    assert not zero.has_guide and zero.digest() == TRUE.digest() and zero.to_dict() == TRUE.to_dict()
    counts = _twin_counts(POSES[0])
    a, b = _sample(zero, counts), _sample(TRUE, counts)
    assert a.pos_mm == b.pos_mm and a.euler_zyx_rad == b.euler_zyx_rad and a.flags == b.flags


def test_the_guide_survives_the_dict_the_store_the_file_model_and_the_command(tmp_path):
    d = GUIDED.to_dict()
    assert [leg["guide_radius_mm"] for leg in d["legs"]] == [R_GUIDE_MM] * 6
    np.testing.assert_array_equal(geometry_from_dict(d).guide_radius_mm, GUIDED.guide_radius_mm)
    np.testing.assert_array_equal(GeometryFile.model_validate(d).to_geometry().guide_radius_mm, GUIDED.guide_radius_mm)
    assert GUIDED.digest() != TRUE.digest()
    store = CalibrationStore.open(tmp_path, "rig1")
    rec = store.add(GUIDED, {"model": "paper+guide"}, dataset_hash="0" * 64, source="test")
    back = store.get(rec.id).to_geometry()
    np.testing.assert_array_equal(back.guide_radius_mm, GUIDED.guide_radius_mm)
    assert back.digest() == GUIDED.digest()
    check_geometry(GUIDED, 1.0, 199.0)
    req = parse_activate_calibration({"id": "cal-g", "geometry": d}, designed_geometry())
    np.testing.assert_array_equal(req.geometry.guide_radius_mm, GUIDED.guide_radius_mm)


@pytest.mark.parametrize("bad", [-0.5, 25.0, float("nan")])
def test_an_implausible_guide_is_refused_by_the_command(bad):
    d = GUIDED.to_dict()
    d["legs"][2]["guide_radius_mm"] = bad
    with pytest.raises(CommandError, match="guide_radius_mm"):
        parse_activate_calibration({"id": "cal-bad", "geometry": d}, designed_geometry())
