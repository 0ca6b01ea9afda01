"""A (re)started core resumes with the calibration store's active calibration."""

from __future__ import annotations

import logging

from stringpose.calibration.store import CalibrationStore
from stringpose.config import Settings, published_calibration
from stringpose.core.acquisition import Limits
from stringpose.core.main import _active_calibration_from_store


def _settings(root) -> Settings:
    return Settings.model_validate({"core": {"calibration_store": str(root)}})


def test_no_store_means_no_active_calibration(tmp_path):
    assert _active_calibration_from_store(_settings(tmp_path / "none"), Limits()) is None


def test_the_active_calibration_is_loaded(tmp_path):
    store = CalibrationStore.open(tmp_path, "rig1")
    store.seed_geometry("paper-table2", published_calibration(), None, "test")
    store.set_active("paper-table2")
    cal = _active_calibration_from_store(_settings(tmp_path), Limits())
    assert cal is not None and cal.id == "paper-table2" and not cal.uncalibrated
    assert (cal.geometry.params == published_calibration().params).all()


def test_a_damaged_pointer_falls_back_with_an_error(tmp_path, caplog):
    store = CalibrationStore.open(tmp_path, "rig1")
    store.active_path.parent.mkdir(parents=True, exist_ok=True)
    store.active_path.write_text("{not json")
    with caplog.at_level(logging.ERROR, logger="stringpose.core"):
        assert _active_calibration_from_store(_settings(tmp_path), Limits()) is None
    assert "not usable" in caplog.text
