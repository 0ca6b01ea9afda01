"""The one rigid-transform check (kinematics/pose.py ``check_rigid_transform``), as the config and the export use it."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from stringpose.config import ReconstructionConfig
from stringpose.export.transforms import check_registration
from stringpose.kinematics.pose import check_rigid_transform, transform_from_pose


def _rigid() -> np.ndarray:
    return transform_from_pose(np.array([10.0, -20.0, 30.0, 0.3, -0.2, 0.1]))


def test_a_rigid_transform_passes_as_float_4x4():
    T = check_rigid_transform(_rigid().tolist(), "T")
    assert T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_array_equal(T, _rigid())


@pytest.mark.parametrize(
    ("mutate", "words"),
    [
        (lambda T: T[:3, :3] * 1.01, "orthonormal"),  # scaled
        (lambda T: T @ np.diag([1.0, 1.0, -1.0, 1.0]), "det +1"),  # a reflection
        (lambda T: np.vstack([T[:3], [0.0, 0.0, 1e-3, 1.0]]), "last row"),
        (lambda T: T[:3], "4x4"),
        (lambda T: np.where(np.eye(4, dtype=bool), np.nan, T), "finite"),
    ],
)
def test_what_is_not_rigid_is_refused_by_name(mutate, words):
    T = _rigid()
    bad = mutate(T)
    if bad.shape == (3, 3):  # the scaled rotation put back in place
        T = T.copy()
        T[:3, :3] = bad
        bad = T
    with pytest.raises(ValueError, match="the thing") as e:
        check_rigid_transform(bad, "the thing")
    assert words in str(e.value)
    with pytest.raises(ValueError):
        check_registration(bad)


def test_the_config_refuses_a_reflection_and_keeps_a_rigid_registration():
    assert ReconstructionConfig(scanner_from_ring=_rigid().tolist()).scanner_from_ring is not None
    with pytest.raises(ValidationError, match="reconstruction.scanner_from_ring"):
        ReconstructionConfig(scanner_from_ring=(_rigid() @ np.diag([1.0, 1.0, -1.0, 1.0])).tolist())
