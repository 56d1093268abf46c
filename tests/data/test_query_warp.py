"""OnePose++'s query warps (data.homography.homography_sap / sample_homography_sap / warp_query): the
parametrisation's building blocks, the sampled ranges, and that `H K` projects object points to where the
warped image shows them."""

import numpy as np
from onepose_jax.data.homography import homography_sap, sample_homography_sap, warp_query


def test_identity_and_pure_motions():
    np.testing.assert_allclose(homography_sap(48, 64), np.eye(3), atol=1e-12)
    # a rotation by 90 degrees about the image centre (32, 24) of a 64 x 48 image
    H = homography_sap(48, 64, angle_deg=90)
    p = H @ np.array([42.0, 24.0, 1.0])
    np.testing.assert_allclose(p[:2] / p[2], [32.0, 34.0], atol=1e-9)
    # shifts are in units of max(w, h) / 2 = 32 px: tx 0.25 moves by 8 px
    H = homography_sap(48, 64, tx=0.25)
    p = H @ np.array([10.0, 5.0, 1.0])
    np.testing.assert_allclose(p[:2] / p[2], [18.0, 5.0], atol=1e-9)
    # zoom 0.5 halves distances to the centre
    H = homography_sap(48, 64, scale=0.5)
    p = H @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(p[:2] / p[2], [16.0, 12.0], atol=1e-9)
    # perspective v0 only: the centre stays, its last row is (v0 / half, 0, 1 - v0)
    H = homography_sap(48, 64, v0=0.5)
    p = H @ np.array([32.0, 24.0, 1.0])
    np.testing.assert_allclose(p[:2] / p[2], [32.0, 24.0], atol=1e-9)
    np.testing.assert_allclose(H[2] / H[2, 2], np.array([0.5 / 32, 0, 1 - 0.5]) / (1 - 0.5), atol=1e-12)


def test_samples_are_seeded_and_vary():
    a = sample_homography_sap(np.random.default_rng(4), 64, 64)
    b = sample_homography_sap(np.random.default_rng(4), 64, 64)
    c = sample_homography_sap(np.random.default_rng(5), 64, 64)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    # zoom U(0.25, 1) and perspective at most 0.5: the image centre lands within the warped image
    for seed in range(50):
        H = sample_homography_sap(np.random.default_rng(seed), 64, 64)
        p = H @ np.array([32.0, 32.0, 1.0])
        assert p[2] > 0 and np.all(np.abs(p[:2] / p[2] - 32) <= 0.25 * 32 + 1e-9)


def test_warped_intrinsics_project_to_the_warped_image():
    """A bright dot at the projection of an object point, warped, sits at the projection with `H K` (for the
    draws that keep it inside the image; a wrong H K, e.g. K H or H^-1 K, misses by pixels)."""
    size = 64
    K = np.array([[70.0, 0, 31.5], [0, 70.0, 31.5], [0, 0, 1]])
    X = np.array([0.01, -0.015, 0.6])  # camera frame (T = I)
    uv = K @ X
    uv = uv[:2] / uv[2]
    yy, xx = np.mgrid[:size, :size]
    image = np.exp(-((xx - uv[0]) ** 2 + (yy - uv[1]) ** 2) / (2 * 1.5 ** 2)).astype(np.float32)
    checked = 0
    for seed in range(20):
        warped, K2 = warp_query(image, K, sample_homography_sap(np.random.default_rng(seed), size, size))
        assert warped.shape == image.shape and warped.dtype == image.dtype
        p = K2 @ X
        p = p[:2] / p[2]
        if not (6 <= p[0] <= size - 7 and 6 <= p[1] <= size - 7):
            continue
        w = np.clip(warped, 0, None)
        centroid = np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()
        # the warped blob is shrunk by up to 4x and sheared, so its centroid is within half a pixel of p
        np.testing.assert_allclose(centroid, p, atol=0.5, err_msg=f"seed {seed}")
        checked += 1
    assert checked >= 5
