"""Crop geometry: hand-made affine, K_crop consistent with warping, the reference's two-stage cut, LINEMOD box."""

import cv2
import numpy as np
import pytest
from onepose_jax.data import crop


def _project(K, T, X):
    x = (K @ (T[:3, :3] @ X.T + T[:3, 3:])).T
    return x[:, :2] / x[:, 2:]


def _pose(rng):
    a = rng.normal(size=3)
    R, _ = cv2.Rodrigues(a * 0.3)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.02, -0.01, 0.6]
    return T


def test_hand_made_affine():
    # box x 100..300 (width 200), y 50..150: s = 512 / 200, centre (200, 100) -> (256, 256)
    corners = np.array([[100.2, 50.9], [300.7, 150.1], [150, 60], [250, 140]] * 2)
    box = crop.box_from_corners(corners)
    assert box.tolist() == [100, 50, 300, 150]
    center, size = crop.box_crop_from_corners(corners)
    assert center.tolist() == [200.0, 100.0] and size == 200.0
    A = crop.crop_affine(center, size, 512)
    s = 512 / 200
    expected = np.array([[s, 0, 256 - s * 200], [0, s, 256 - s * 100]])
    np.testing.assert_allclose(A, expected, rtol=0, atol=1e-12)
    # the two-stage plan composes to the same similarity
    np.testing.assert_allclose(crop.crop_from_corners(corners).A, expected, rtol=0, atol=1e-12)


def test_truncation_toward_zero_not_floor():
    corners = np.array([[-3.7, -1.2], [10.9, 20.99]] * 4)
    assert crop.box_from_corners(corners).tolist() == [-3, -1, 10, 20]


def test_k_crop_projection_matches_affine():
    rng = np.random.default_rng(1)
    K = np.array([[612.0, 0.0, 318.4], [0.0, 605.0, 244.1], [0.0, 0.0, 1.0]])
    T = _pose(rng)
    X = rng.uniform(-0.05, 0.05, size=(50, 3))
    uv = _project(K, T, X)
    bc = crop.crop_from_corners(uv[:8], 512)
    K_crop = bc.intrinsics(K)
    via_affine = uv @ bc.A[:, :2].T + bc.A[:, 2]
    np.testing.assert_allclose(_project(K_crop, T, X), via_affine, rtol=0, atol=1e-9)
    np.testing.assert_allclose(bc.corners_to_crop(uv), via_affine, rtol=0, atol=1e-12)
    # single-affine helpers agree with the two-stage plan
    c, s = crop.box_crop_from_corners(uv[:8])
    np.testing.assert_allclose(crop.crop_intrinsics(K, crop.crop_affine(c, s, 512)), K_crop, atol=1e-9)


def test_warp_puts_a_marked_pixel_where_k_crop_projects_it():
    # a white 2x2 block around one projected point; with scale 2 the block maps to known crop pixels
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    img = np.zeros((480, 640), np.uint8)
    img[240, 320] = 255
    bc = crop.plan_box_crop(np.array([256, 176, 384, 304]), 256)  # 128 px square -> 256: scale 2
    out = bc.image(img, cv2.INTER_NEAREST)
    K_crop = bc.intrinsics(K)
    # the optical axis point projects to the principal point of K_crop
    u, v = K_crop[0, 2], K_crop[1, 2]
    assert (u, v) == (128.0, 128.0)
    assert out[int(v), int(u)] == 255
    assert out.sum() == 255 * 4  # nearest upsampling by 2 makes a 2x2 block


def test_two_stage_cut_blacks_band_outside_box_rows():
    img = np.full((400, 600, 3), 200, np.uint8)
    box = np.array([100, 150, 300, 250])  # 200 wide, 100 tall: the square spans rows 100..300
    bc = crop.plan_box_crop(box, 200)
    out = bc.image(img)
    single = crop.crop_image(img, bc.A, 200)
    assert np.all(out[:45] == 0) and np.all(out[-45:] == 0)  # rows 100..145 and 255..300 of the source
    assert np.all(out[60:140] == 200)
    assert np.all(single == 200)  # single warp keeps image content there


def test_outside_the_image_is_black():
    img = np.full((100, 100), 9, np.uint8)
    out = crop.crop_image(img, crop.crop_affine(np.array([0.0, 0.0]), 100, 100), 100)
    assert np.all(out[:49, :] == 0) and np.all(out[:, :49] == 0)
    assert np.all(out[51:, 51:] == 9)


def test_tall_box_is_cut_to_width():
    box = np.array([0, 0, 50, 200])
    bc = crop.plan_box_crop(box, 100)
    # the crop covers rows 75..125 of the source only: top-left crop pixel is source (0, 75)
    np.testing.assert_allclose(bc.corners_to_crop(np.array([[0.0, 75.0], [50.0, 125.0]])),
                               [[0.0, 0.0], [100.0, 100.0]], atol=1e-12)


def test_linemod_box_expands_30_percent_per_side():
    box = crop.linemod_box(np.array([10.9, 20.2, 100.7, 50.5]))
    assert box.tolist() == [10 - 30, 20 - 15, 10 + 100 + 30, 20 + 50 + 15]
    bc = crop.crop_linemod(np.array([10.9, 20.2, 100.7, 50.5]))
    assert bc.out_size == 256 and bc.cut_size == (160, 80)
    assert bc.image(np.zeros((480, 640, 3), np.uint8)).shape == (256, 256, 3)


@pytest.mark.parametrize("bad", [np.array([5, 5, 5, 9]), np.array([0, 9, 9, 3]), np.array([0.5, 0, 9, 9])])
def test_bad_boxes_raise(bad):
    with pytest.raises(ValueError, match="box"):
        crop.plan_box_crop(bad)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="K must be"):
        crop.crop_intrinsics(np.eye(4), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="A must be"):
        crop.crop_intrinsics(np.eye(3), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        crop.box_from_corners(np.full((8, 2), np.nan))
    with pytest.raises(ValueError, match="positive"):
        crop.crop_affine(np.zeros(2), 0.0, 512)
