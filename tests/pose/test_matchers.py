"""The 2D-3D matchers' interface (pose.matchers): a plain function becomes a Matcher2D3D; the side rule; which
of the network's matches go on (MatchSelection: confidence order, top-k, the fine std cap, coarse keypoints)."""

import numpy as np
import pytest
from onepose_jax.pose.matchers import Matcher2D3D, MatchSelection, as_matcher_2d3d


def _matches():
    pts = np.arange(15, dtype=np.float64).reshape(5, 3)
    fine = np.arange(10, dtype=np.float64).reshape(5, 2) + 0.25
    coarse = np.arange(10, dtype=np.float64).reshape(5, 2)
    conf = np.array([0.2, 0.9, 0.5, 0.7, 0.1])
    std = np.array([0.1, 0.5, 0.2, 0.05, 0.3])
    return pts, fine, coarse, conf, std


def test_the_default_selection_keeps_every_match_in_order():
    pts, fine, coarse, conf, std = _matches()
    p, x = MatchSelection().apply(pts, fine, coarse, conf, std)
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_array_equal(x, fine)


def test_selection_by_confidence_std_and_keypoints():
    pts, fine, coarse, conf, std = _matches()
    p, x = MatchSelection(order="confidence").apply(pts, fine, coarse, conf, std)
    np.testing.assert_array_equal(p, pts[[1, 3, 2, 0, 4]])
    np.testing.assert_array_equal(x, fine[[1, 3, 2, 0, 4]])
    p, _ = MatchSelection(top_k=3).apply(pts, fine, coarse, conf, std)  # the 3 most confident, network order
    np.testing.assert_array_equal(p, pts[[1, 2, 3]])
    p, _ = MatchSelection(max_std=0.25, order="confidence").apply(pts, fine, coarse, conf, std)
    np.testing.assert_array_equal(p, pts[[3, 2, 0]])
    _, x = MatchSelection(keypoints="coarse").apply(pts, fine, coarse, conf, std)
    np.testing.assert_array_equal(x, coarse)
    with pytest.raises(ValueError, match="top_k must be >= 1"):
        MatchSelection(top_k=0)
    with pytest.raises(ValueError, match="max_std must be > 0"):
        MatchSelection(max_std=float("nan"))


def test_a_function_becomes_a_matcher():
    calls = []

    def match(image):
        calls.append(image.shape)
        return np.zeros((2, 3)), np.zeros((2, 2))

    m = as_matcher_2d3d(match, side=64)
    assert isinstance(m, Matcher2D3D) and m.side == 64 and as_matcher_2d3d(m) is m
    assert len(m.batch(np.zeros((3, 64, 64), np.float32))) == 3 and calls == [(64, 64)] * 3
    with pytest.raises(TypeError, match="a 2D-3D matcher is a callable"):
        as_matcher_2d3d(3)
