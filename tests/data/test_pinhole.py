"""data/pinhole.py: the numpy projection behind data/arkit, data/colmap_import, data/synth and eval/metrics."""

import numpy as np
import pytest
from onepose_jax.data.pinhole import project_points
from scipy.spatial.transform import Rotation


def _case(seed):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = [0.05, -0.02, 1.5]
    K = np.array([[600.0, 0.0, 320.0], [0.0, 580.0, 240.0], [0.0, 0.0, 1.0]])
    return K, T, rng.uniform(-0.2, 0.2, (20, 3))


def test_matches_the_pinhole_formula():
    K, T, X = _case(0)
    cam = X @ T[:3, :3].T + T[:3, 3]
    expected = np.stack([K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]], 1)
    np.testing.assert_allclose(project_points(K, T, X), expected, rtol=0, atol=1e-9)
    assert project_points(K, T, X).shape == (20, 2)


def test_callers_agree():
    from onepose_jax.data import arkit, synth
    from onepose_jax.eval import metrics as M

    K, T, X = _case(1)
    uv = project_points(K, T, X)
    assert arkit.project_points is project_points
    np.testing.assert_array_equal(synth.project(K, T, X), uv)
    np.testing.assert_allclose(M.project(X @ T[:3, :3].T + T[:3, 3], K), uv, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="behind the camera"):
        synth.project(K, T, X - [0.0, 0.0, 2.0] @ T[:3, :3])  # moved 2 m towards (and past) the camera
    with pytest.raises(ValueError, match="K must be 3x3"):
        M.project(X, np.eye(4))
