"""sfm/pairs.py: pairs from poses."""

import numpy as np
import pytest
from onepose_jax.ops.geometry import make_transform
from onepose_jax.sfm.pairs import pairs_by_rotation, relative_rotation_deg
from scipy.spatial.transform import Rotation


def _poses_about_z(angles_deg):
    R = Rotation.from_euler("z", np.asarray(angles_deg)[:, None], degrees=True).as_matrix()
    return make_transform(R, np.tile([0.0, 0.0, 1.0], (len(angles_deg), 1)))


def test_pairs_by_rotation_selects_the_angle_range_both_ways(unchecked):
    T = _poses_about_z([0.0, 15.0, 30.0, 100.0])
    np.testing.assert_allclose(relative_rotation_deg(T)[0], [0.0, 15.0, 30.0, 100.0], atol=1e-9)
    pairs = pairs_by_rotation(T, 10.0, 40.0)
    assert pairs.tolist() == [[0, 1], [0, 2], [1, 0], [1, 2], [2, 0], [2, 1]]
    assert pairs_by_rotation(T, 0.0, 5.0).shape == (0, 2)  # a frame is never paired with itself
    with pytest.raises(ValueError, match="min_deg <= max_deg"):
        pairs_by_rotation(T, 40.0, 10.0)
    with pytest.raises(ValueError, match=r"poses \[N, 4, 4\]"):
        pairs_by_rotation(T[0], 0.0, 10.0)
