"""Photometric augmentation: deterministic, bounded, and it never moves image content."""

import dataclasses

import cv2
import numpy as np
import pytest
from onepose_jax.train.augment import NONE, AugmentConfig, augment_image, augment_pair, motion_kernel

# every effect on, strong, so a shift from any of them would show
STRONG = AugmentConfig(blur_prob=1.0, blur_sigma=(1.0, 2.0), motion_prob=1.0, motion_length=(5, 9),
                       jpeg_prob=1.0, noise_std=(0.01, 0.02))


def _texture(size=96, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((size, size)).astype(np.float32), (0, 0), 3.0)
    return (img - img.min()) / (img.max() - img.min())


def _blob(size=97, centre=(48.3, 47.6), sigma=6.0):
    v, u = np.mgrid[:size, :size]
    return np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / (2 * sigma**2)).astype(np.float32)


def test_same_generator_state_same_output_and_seeds_differ():
    img = _texture()
    a = augment_image(img, np.random.default_rng([1, 2, 3]))
    b = augment_image(img, np.random.default_rng([1, 2, 3]))
    c = augment_image(img, np.random.default_rng([1, 2, 4]))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3
    assert a.dtype == np.float32 and a.shape == img.shape and a.min() >= 0 and a.max() <= 1


def test_pair_images_get_independent_draws():
    img = _texture()
    a0, a1 = augment_pair(img, img, np.random.default_rng(5))
    assert np.abs(a0 - a1).mean() > 1e-3


def test_none_config_is_identity():
    img = _texture()
    np.testing.assert_allclose(augment_image(img, np.random.default_rng(0), NONE), img, atol=1e-6)


@pytest.mark.parametrize("seed", range(6))
def test_content_does_not_move(seed):
    """Phase correlation with the original finds no shift, and the centroid of a blob stays put."""
    img = _texture(seed=seed)
    out = augment_image(img, np.random.default_rng(seed), STRONG)
    (dx, dy), _ = cv2.phaseCorrelate(img.astype(np.float64), out.astype(np.float64))
    assert np.hypot(dx, dy) < 0.1
    blob = _blob()
    blurs_only = dataclasses.replace(STRONG, noise_std=(0.0, 0.0), jpeg_prob=0.0)
    out = augment_image(blob, np.random.default_rng(100 + seed), blurs_only)
    v, u = np.mgrid[: blob.shape[0], : blob.shape[1]]

    def centroid(x):
        w = x - np.median(x)  # the contrast change adds a constant; remove it before weighting
        w = np.clip(w, 0, None)
        return np.array([(w * u).sum(), (w * v).sum()]) / w.sum()

    np.testing.assert_allclose(centroid(out), centroid(blob), atol=0.05)


def test_motion_kernel_is_centred_and_normalised():
    for length, angle in ((3, 0.0), (7, 30.0), (9, 117.0)):
        k = motion_kernel(length, angle)
        v, u = np.mgrid[:length, :length]
        assert k.sum() == pytest.approx(1.0, abs=1e-6)
        assert (k * u).sum() == pytest.approx(length // 2, abs=1e-5)
        assert (k * v).sum() == pytest.approx(length // 2, abs=1e-5)
    with pytest.raises(ValueError, match="odd"):
        motion_kernel(4, 0.0)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="grayscale"):
        augment_image(np.zeros((8, 8, 3), np.float32), np.random.default_rng(0))
    with pytest.raises(ValueError, match="float"):
        augment_image(np.zeros((8, 8), np.uint8), np.random.default_rng(0))
    with pytest.raises(ValueError, match="blur_prob"):
        AugmentConfig(blur_prob=1.5)
    with pytest.raises(ValueError, match="contrast"):
        AugmentConfig(contrast=(1.2, 0.8))
