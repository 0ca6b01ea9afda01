"""Seven or eight strings: each string's measured length-error bound stored with its calibration and applied by the
core's tick, and the exit guide in the N-string least squares (core/redundant_tick.py's calibration pack).

The bound travels in the geometry's legs (``length_error_bound_mm``: the dict, the store's records, the geometry
files, the activation command); an old record without it loads unchanged. The core's consistency test takes it per
string (``RedundantState.set_string_bounds``), or the one configured ``Limits.string_noise_mm`` without it."""

from __future__ import annotations

import numpy as np
import pytest

from stringpose.calibration.store import CalibrationStore, geometry_from_dict
from stringpose.config import CONFIG_DIR, GeometryFile, load_geometry
from stringpose.core import redundant_tick
from stringpose.core.acquisition import Acquisition, ActiveCalibration, Limits
from stringpose.core.commands import CommandError, parse_activate_calibration
from stringpose.core.pacer import Tick
from stringpose.kinematics.ik import raw_lengths_from_pose
from stringpose.rig.errors import RigErrorModel
from stringpose_client.messages import Flags, decode_pose
from tests.support.block import Block
from tests.unit.test_core_redundant_tick import _truth  # the walking helmet of the N-string tick's tests

CPM = 60.0
PERIOD_NS = 1_000_000
EIGHT = load_geometry(CONFIG_DIR / "geometry-table2-plus-2.yaml")
BOUNDS = np.array([0.02] * 7 + [0.15])
R_GUIDE_MM = 3.369  # the paper-budget profile's exit guide


def _acquisition(geometry) -> Acquisition:
    acq = Acquisition(ActiveCalibration.from_geometry("cal", geometry), Limits(), offsets_counts=[0] * 8,
                      period_ns=PERIOD_NS)  # fmt: skip
    acq.board_identified = True
    return acq


def _run(acq: Acquisition, raw_of, n: int = 30) -> list:
    """n readings 1 ms apart, raw_of(k) the readings (mm) -> the decoded samples."""
    out = []
    for k in range(1, n + 1):
        t = k * PERIOD_NS
        block = Block(np.floor(raw_of(k) * CPM).astype(np.int64), t + 100_000, True, None, round(t * 49.152e-3))
        block.index_live = np.zeros(8, bool)
        out.append(decode_pose(acq.sample_from_block(Tick(k, t, t, 0), block)))
    return out


def _offset_raw(offset_mm: float):
    """A walking helmet's readings with string 8 off by a constant ``offset_mm`` (a calibration error of its own)."""
    rng = np.random.default_rng(7)

    def raw(k: int) -> np.ndarray:
        r = raw_lengths_from_pose(_truth(k), EIGHT) + rng.uniform(-0.005, 0.005, 8)
        r[7] += offset_mm
        return r

    return raw


def test_the_bounds_survive_the_dict_the_store_the_file_model_and_the_command(tmp_path):
    g = EIGHT.with_length_error_bounds(BOUNDS)
    d = g.to_dict()
    assert [leg["length_error_bound_mm"] for leg in d["legs"]] == BOUNDS.tolist()
    np.testing.assert_array_equal(geometry_from_dict(d).length_error_bound_mm, BOUNDS)
    np.testing.assert_array_equal(GeometryFile.model_validate(d).to_geometry().length_error_bound_mm, BOUNDS)
    assert g.digest() != EIGHT.digest()
    store = CalibrationStore.open(tmp_path, "rig8")
    back = store.get(store.add(g, {"model": "paper"}, dataset_hash="0" * 64, source="test").id).to_geometry()
    np.testing.assert_array_equal(back.length_error_bound_mm, BOUNDS)
    assert back.digest() == g.digest()
    req = parse_activate_calibration({"id": "cal-b", "geometry": d}, EIGHT)
    np.testing.assert_array_equal(req.geometry.length_error_bound_mm, BOUNDS)
    # a subset of seven keeps its strings' bounds; one of six has nothing to check
    np.testing.assert_array_equal(g.subset(range(7)).length_error_bound_mm, BOUNDS[:7])
    assert g.subset(range(6)).length_error_bound_mm is None


def test_an_old_record_without_bounds_loads_unchanged(tmp_path):
    d = EIGHT.to_dict()
    assert all("length_error_bound_mm" not in leg for leg in d["legs"])
    old = geometry_from_dict(d)
    assert old.length_error_bound_mm is None and old.digest() == EIGHT.digest() and old.to_dict() == d
    assert EIGHT.with_length_error_bounds(BOUNDS).with_length_error_bounds(None).to_dict() == d


@pytest.mark.parametrize(
    "bad",
    [[-0.01] * 8, [0.0] * 8, [float("nan")] + [0.02] * 7, [0.02] * 7, [0.02] * 9, [0.02] * 7 + [0.6]],
    ids=["negative", "zero", "nan", "too-few", "too-many", "above-alert"],
)
def test_a_bad_bound_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="length_error_bound_mm"):
        EIGHT.with_length_error_bounds(bad)


def test_bounds_on_six_strings_and_on_some_legs_only_are_refused():
    with pytest.raises(ValueError, match="more than six strings"):
        EIGHT.subset(range(6)).with_length_error_bounds([0.02] * 6)
    d = EIGHT.with_length_error_bounds(BOUNDS).to_dict()
    del d["legs"][3]["length_error_bound_mm"]
    with pytest.raises(ValueError, match="some legs"):
        geometry_from_dict(d)
    with pytest.raises(ValueError, match="some legs"):
        GeometryFile.model_validate(d).to_geometry()
    with pytest.raises(CommandError, match="some legs"):
        parse_activate_calibration({"id": "cal-x", "geometry": d}, EIGHT)


@pytest.mark.parametrize("bad", [-0.01, float("nan"), 0.7])
def test_the_command_refuses_a_bad_bound(bad):
    d = EIGHT.with_length_error_bounds(BOUNDS).to_dict()
    d["legs"][7]["length_error_bound_mm"] = bad
    with pytest.raises(CommandError, match="length_error_bound_mm"):
        parse_activate_calibration({"id": "cal-x", "geometry": d}, EIGHT)


def test_the_core_applies_each_strings_bound():
    """String 8 off by 0.08 mm: the one default bound (0.02 mm) finds every sample INCONSISTENT; string 8's measured
    bound of 0.15 mm takes it as consistent, the pose VALID and on the truth. Without the offset both agree."""
    plain, bounded = _acquisition(EIGHT), _acquisition(EIGHT.with_length_error_bounds(BOUNDS))
    a, b = _run(plain, _offset_raw(0.08)), _run(bounded, _offset_raw(0.08))
    assert plain._red is not None and bounded._red is not None
    assert plain._red.string_bounds_mm == [0.02] * 8
    assert bounded._red.string_bounds_mm == BOUNDS.tolist()
    assert all(not s.valid and s.flags & Flags.INCONSISTENT for s in a)
    assert all(s.valid and not s.flags & Flags.STRING_EXCLUDED for s in b)
    err = [float(np.linalg.norm(np.array(s.pos_mm) - _truth(k)[:3])) for k, s in enumerate(b, start=1)]
    assert max(err) < 0.1
    assert all(s.valid for s in _run(_acquisition(EIGHT.with_length_error_bounds(BOUNDS)), _offset_raw(0.0)))


def test_a_new_calibration_brings_its_own_bounds_or_the_default():
    acq = _acquisition(EIGHT.with_length_error_bounds(BOUNDS))
    _run(acq, _offset_raw(0.0), 2)
    assert acq._red is not None and acq._red.string_bounds_mm == BOUNDS.tolist()
    acq.calibration = ActiveCalibration.from_geometry("other", EIGHT)
    _run(acq, _offset_raw(0.0), 1)
    assert acq._red.string_bounds_mm == [Limits().string_noise_mm] * 8


@pytest.mark.parametrize("bad", [[0.02] * 7, [float("nan")] * 8, [-0.02] * 8, [0.0] * 8])
def test_the_tick_state_refuses_bad_bounds_and_keeps_its_own(bad):
    st = redundant_tick.RedundantState(8, CPM, 0.02, 0.5, 3, np.zeros(7))
    st.set_string_bounds(BOUNDS)
    before = st.fn.copy()
    with pytest.raises(ValueError, match="string bounds"):
        st.set_string_bounds(bad)
    np.testing.assert_array_equal(st.fn, before)


# ---------------------------------------------------------------- the exit guide in the N-string FK
def _guided_twin_raw(k: int) -> np.ndarray:
    """The twin's error model with an exit guide (and nothing else) on the eight strings."""
    errors = RigErrorModel(encoder_scale_error=(0.0,) * 8, exit_guide_radius_mm=R_GUIDE_MM)
    return errors.raw_lengths_mm(_truth(k), EIGHT)


def test_the_guided_eight_string_core_matches_the_truth_on_the_twin():
    guided = EIGHT.with_guide(np.full(8, R_GUIDE_MM))
    req = parse_activate_calibration({"id": "cal-guided", "geometry": guided.to_dict()}, EIGHT)
    assert req.geometry.has_guide and req.geometry.n_legs == 8
    pack = ActiveCalibration.from_geometry("g", guided).pack
    assert pack[redundant_tick.CALN_GUIDED] == 1.0
    np.testing.assert_array_equal(
        pack[redundant_tick.CALN_FKB : redundant_tick.CALN_FKB + 56].reshape((8, 7)), guided.fk_base
    )
    with_guide = _run(_acquisition(req.geometry), _guided_twin_raw)
    without = _run(_acquisition(EIGHT), _guided_twin_raw)
    assert all(s.valid and not s.flags & Flags.STRING_EXCLUDED for s in with_guide)
    err = [float(np.linalg.norm(np.array(s.pos_mm) - _truth(k)[:3])) for k, s in enumerate(with_guide, start=1)]
    assert max(err) < 0.03  # the quantisation's (1/60 mm counts)
    # without the guide the wrap r phi (millimetres) makes the strings disagree: nothing VALID
    assert not any(s.valid for s in without)


def test_radius_zero_is_the_unguided_tick_bit_for_bit():
    zero = EIGHT.with_guide(np.zeros(8))
    assert not zero.has_guide
    assert ActiveCalibration.from_geometry("z", zero).pack[redundant_tick.CALN_GUIDED] == 0.0
    # the kernel's guided branch itself, every radius 0: B read as (8, 7) rows, the old arithmetic on every string
    fkb = np.concatenate([EIGHT.base_mm, np.zeros((8, 1)), EIGHT.guide_axis], axis=1)
    plain = ActiveCalibration.from_geometry("z", EIGHT)
    pack = redundant_tick.calibration_pack_n(EIGHT.base_mm, EIGHT.helmet_mm, EIGHT.dl_mm,
                                             plain.pack[redundant_tick.CALN_OPTS : redundant_tick.CALN_SCALE],
                                             EIGHT.length_scale, fkb)  # fmt: skip
    assert pack[redundant_tick.CALN_GUIDED] == 1.0
    acq = _acquisition(EIGHT)
    acq.calibration = ActiveCalibration("z", EIGHT, None, plain.dl_mm, False, pack, plain.suffix)
    a = _run(acq, _offset_raw(0.0), 10)
    b = _run(_acquisition(EIGHT), _offset_raw(0.0), 10)
    assert [(s.pos_mm, s.euler_zyx_rad, s.flags, s.string_residual_mm) for s in a] == [
        (s.pos_mm, s.euler_zyx_rad, s.flags, s.string_residual_mm) for s in b
    ]
    with pytest.raises(ValueError, match="guided_base"):
        redundant_tick.calibration_pack_n(EIGHT.base_mm, EIGHT.helmet_mm, EIGHT.dl_mm, np.zeros(7), None,
                                          np.zeros((8, 7)))  # fmt: skip
