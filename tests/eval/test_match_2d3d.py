"""2D-3D match quality (eval.match_2d3d): reprojection errors under the true pose, the per-frame and summed
figures on a matcher whose wrong matches are known, and the held-out frames."""

import numpy as np
import pytest
from onepose_jax.eval.match_2d3d import Query2D3D, match_quality_2d3d, reprojection_errors

K = np.array([[100.0, 0, 31.5], [0, 100.0, 31.5], [0, 0, 1]])


def _pose(angle: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(angle), np.sin(angle)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = [0.01, 0.0, 0.5]
    return T


def test_reprojection_errors_and_points_behind_the_camera(unchecked):
    T = _pose(0.2)
    X = np.array([[0.0, 0.0, 0.0], [0.02, -0.01, 0.03], [0.0, 0.0, -0.6]])  # the last is behind the camera
    pc = X @ T[:3, :3].T + T[:3, 3]
    uv = (pc @ K.T)[:, :2] / (pc @ K.T)[:, 2:]
    err = reprojection_errors(X, uv + [[3.0, 4.0], [0.0, 0.0], [0.0, 0.0]], K, T)
    np.testing.assert_allclose(err[:2], [5.0, 0.0], atol=1e-9)
    assert np.isinf(err[2])
    with pytest.raises(ValueError, match="3 matched points but 2 matched pixels"):
        reprojection_errors(X, uv[:2], K, T)


def test_figures_of_a_matcher_with_known_errors():
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.04, 0.04, (50, 3))
    queries = [Query2D3D(np.zeros((64, 64), np.float32), K, _pose(a), f"f{i}") for i, a in enumerate((0.0, 0.5))]

    def match(image):
        q = queries[match.calls]
        match.calls += 1
        pc = X @ q.T_cam_obj[:3, :3].T + q.T_cam_obj[:3, 3]
        uv = (pc @ K.T)[:, :2] / (pc @ K.T)[:, 2:]
        uv[:10] += [2.0, 2.0]  # 2.8 px off: correct at 3 px
        uv[10:10 + 5 * (match.calls)] += [0.0, 3.5]  # 5, then 10 wrong matches
        return X, uv

    match.calls = 0
    r = match_quality_2d3d(match, queries, px=3.0)
    assert [f["correct"] for f in r["per_frame"]] == [45, 40] and [f["matches"] for f in r["per_frame"]] == [50, 50]
    s = r["summary"]
    assert s["frames"] == 2 and s["matches"] == 100 and s["correct"] == 85
    assert s["precision"] == pytest.approx(0.85) and s["correct_per_frame"] == 42.5 and s["matches_per_frame"] == 50
    # the breakdown: exact matches within 1 px, the 2.8 px ones within 3, the 3.5 px ones within 8
    assert [f["within"] for f in r["per_frame"]] == [{"1": 35, "3": 45, "8": 50}, {"1": 30, "3": 40, "8": 50}]
    assert s["within"] == {"1": pytest.approx(0.65), "3": pytest.approx(0.85), "8": 1.0}
    match.calls = 0
    assert match_quality_2d3d(match, queries, px=2.0)["summary"]["correct"] == 85 - 20  # the 2.8 px ones


def test_no_matches_give_zero_precision_not_nan():
    q = Query2D3D(np.zeros((64, 64), np.float32), K, _pose(0.0))
    r = match_quality_2d3d(lambda im: (np.zeros((0, 3)), np.zeros((0, 2))), [q])
    assert r["summary"]["precision"] == 0.0 and r["summary"]["matches_per_frame"] == 0.0


def test_sift_baseline_finds_the_points_of_its_own_features():
    """Points made from an image's own SIFT features (back-projected at 0.5 m, their descriptors as the points'):
    the baseline matches the image back to them, each at its own keypoint (a mix-up of the match indices, of
    query and point sides, or of x and y shows as wrong matches)."""
    import cv2
    from onepose_jax.eval.sift import sift_features, sift_matcher_2d3d
    from skimage import data

    image = cv2.resize(data.astronaut()[..., 1], (256, 256)).astype(np.float32) / 255.0
    kps, descs = sift_features(image[None])
    K2 = np.array([[200.0, 0, 127.5], [0, 200.0, 127.5], [0, 0, 1]])
    X = np.concatenate([(kps[0] - K2[:2, 2]) / 200.0 * 0.5, np.full((len(kps[0]), 1), 0.5)], 1)
    r = match_quality_2d3d(sift_matcher_2d3d(X, descs[0]), [Query2D3D(image, K2, np.eye(4))], px=0.5)
    assert r["summary"]["matches"] > 100 and r["summary"]["precision"] > 0.99, r["summary"]
