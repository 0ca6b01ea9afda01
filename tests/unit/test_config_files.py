"""Every YAML file in config/ validates against the config model its content calls for.

Geometry files (a top-level ``legs`` list) are GeometryFile; anything else is the Settings tree. New files
are picked up automatically.
"""

from pathlib import Path

import numpy as np
import pytest

from stringpose.config import (
    CONFIG_DIR,
    GeometryFile,
    Settings,
    designed_geometry,
    load_yaml,
    published_calibration,
)

FILES = sorted([*Path(CONFIG_DIR).glob("*.yaml"), *Path(CONFIG_DIR).glob("*.yml")])


def test_there_are_config_files():
    names = {p.name for p in FILES}
    assert {"geometry-designed.yaml", "geometry-published-calibration.yaml"} <= names


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_config_file_validates(path):
    data = load_yaml(path)
    if "legs" in data:
        g = GeometryFile.model_validate(data).to_geometry()
        assert g.base_mm.shape == (g.n_legs, 3) and 6 <= g.n_legs <= 8 and np.all(np.isfinite(g.params))
    else:
        Settings.model_validate(data)


def test_geometry_tables_as_printed():
    d, c = designed_geometry(), published_calibration()
    np.testing.assert_array_equal(d.dl_mm, 0.0)
    np.testing.assert_array_equal(d.base_mm[0], [121.39, 48.35, 73.67])
    np.testing.assert_array_equal(d.helmet_mm[4], [9.27, -117.35, 42.06])
    np.testing.assert_array_equal(c.base_mm[5], [117.71, -46.15, 75.75])
    np.testing.assert_array_equal(c.helmet_mm[2], [-103.85, 48.06, 41.49])
    np.testing.assert_array_equal(c.dl_mm, [1.49, 0.65, 5.43, 4.05, 5.63, 4.33])
    # The paper says the coordinates "each differ by less than 5 mm"; as printed, one does not: leg 1's B_x
    # (121.39 designed, 115.48 calibrated: 5.91 mm). The files keep the printed values.
    diff = np.abs(c.params[:, :6] - d.params[:, :6])
    assert diff.max() == pytest.approx(5.91) and np.argmax(diff) == 0
    assert np.sort(diff.ravel())[-2] < 5.0
