"""sfm/filters.py: the box filter."""

import numpy as np
import pytest
from onepose_jax.data.arkit import box_corners_from_extents
from onepose_jax.ops.geometry import transform_points
from onepose_jax.sfm.filters import inside_box
from scipy.spatial.transform import Rotation


def test_inside_box_any_orientation():
    corners = box_corners_from_extents(np.array([0.2, 0.1, 0.4]))
    pts = np.array([[0.0, 0.0, 0.0], [0.099, 0.049, 0.199], [0.101, 0.0, 0.0], [0.0, -0.051, 0.0],
                    [0.0, 0.0, 0.21]])
    np.testing.assert_array_equal(inside_box(pts, corners), [True, True, False, False, False])
    np.testing.assert_array_equal(inside_box(pts, corners, margin=0.02), [True] * 5)
    # the same box and points rotated and moved together: the same answer
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_rotvec([0.3, -1.0, 0.5]).as_matrix(), [0.1, 0.2, -0.3]
    np.testing.assert_array_equal(inside_box(transform_points(T, pts), transform_points(T, corners)),
                                  [True, True, False, False, False])


@pytest.mark.usefixtures("unchecked")  # our ValueError, not the shape checker's TypeCheckError
def test_inside_box_needs_eight_corners():
    corners = box_corners_from_extents(np.array([0.2, 0.1, 0.4]))
    with pytest.raises(ValueError, match=r"\[8, 3\]"):
        inside_box(np.zeros((5, 3)), corners[:4])
