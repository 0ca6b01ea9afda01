"""Each string's consistency bound measured from a calibration's own readings (kinematics/redundant_bounds.py).

Seeded readings of the proposed 8-string geometry at the calibration plan's poses, quantised at 60 counts/mm with
uniform noise: the bound covers the noise without covering much more, a noisier string gets a wider bound of its
own, every reading it came from passes the test, and a faulty reading in the data is refused, not absorbed.
"""

from __future__ import annotations

import numpy as np
import pytest

from stringpose.calibration.plans import calibration_plan
from stringpose.config import REPO_ROOT, load_geometry, published_calibration
from stringpose.kinematics import redundant_campaign as rc
from stringpose.kinematics.redundant_bounds import length_error_bounds

G8 = load_geometry(REPO_ROOT / "config" / "geometry-table2-plus-2.yaml")
POSES = calibration_plan(0).poses[::2]  # 369 poses spread over the plan's lattice and rotations


def test_the_bound_covers_the_noise_of_every_string_and_no_reading_it_came_from_fails():
    lengths = rc.calibration_readings(G8, POSES, np.random.default_rng(0))
    b = length_error_bounds(G8, lengths, seeds=POSES)
    assert b.readings == len(POSES) and b.failing_before == 0 and b.scale == 1.0
    # the noise is uniform within +-0.005 mm (sigma 0.0029): the strings alike, 4 sigma each
    assert np.all(b.sigma_mm > 0.0025) and np.all(b.sigma_mm < 0.0035), b.sigma_mm
    assert np.all(b.c_mm >= rc.READING_NOISE_MM) and np.all(b.c_mm < 0.015), b.c_mm


def test_a_noisier_string_gets_a_wider_bound_of_its_own():
    rng = np.random.default_rng(1)
    lengths = rc.calibration_readings(G8, POSES, rng)
    lengths[:, 2] += rng.uniform(-0.03, 0.03, len(POSES))  # string 3's encoder is noisier
    b = length_error_bounds(G8, lengths, seeds=POSES)
    assert int(np.argmax(b.c_mm)) == 2 and b.c_mm[2] > 2.5 * np.median(b.c_mm)
    assert b.c_mm[2] >= 0.03  # it covers that string's own noise


def test_a_faulty_reading_in_the_data_is_refused_and_too_few_or_six_strings_are_refused():
    lengths = rc.calibration_readings(G8, POSES, np.random.default_rng(2))
    lengths[40, 5] += 1.0  # one reading of string 6 off by a millimetre
    with pytest.raises(ValueError, match="faulty string or reading"):
        length_error_bounds(G8, lengths, seeds=POSES)
    with pytest.raises(ValueError, match="at least 80"):
        length_error_bounds(G8, lengths[:20], seeds=POSES[:20])
    with pytest.raises(ValueError, match="more than six strings"):
        length_error_bounds(published_calibration(), lengths[:, :6])
